"""Re-scoring after a metric change: finished submissions go back to the queue, results are kept.

A result row is unique per (submission, metric version), so the new scoring adds a row beside the
old one; published tables at the old version stay reproducible (``?metric_version=``).
"""

from __future__ import annotations

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from leaderboard.models import FINISHED, QUEUED, Phase, Result, Submission, utcnow


def current_metric_version() -> str:
    from monaco4d.metrics import METRIC_VERSION

    return str(METRIC_VERSION)


def requeue_for_rescore(session: Session, phase_name: str, version: str | None = None) -> list[str]:
    """Queue every finished submission of the phase lacking a result at ``version`` (default current)."""
    version = version or current_metric_version()
    have = select(Result.submission_id).where(Result.metric_version == version)
    ids = list(session.scalars(
        select(Submission.id).join(Phase).where(Phase.name == phase_name, Submission.status == FINISHED,
                                                Submission.id.not_in(have))
    ))
    session.rollback()
    done = []
    for sub_id in ids:
        res = session.execute(update(Submission).where(Submission.id == sub_id, Submission.status == FINISHED)
                              .values(status=QUEUED, queued_at=utcnow(), enqueued_at=None, attempts=0))
        if res.rowcount == 1:
            done.append(sub_id)
    session.commit()
    return done
