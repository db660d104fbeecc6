"""Re-scoring after a metric change: finished submissions go back to the queue, results are kept.

A result row is unique per (submission, metric version), so the new scoring adds a row beside the
old one; published tables at the old version stay reproducible (``?metric_version=``). Submissions
whose files retention purged are skipped: there is nothing left to score.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from leaderboard.models import FINISHED, QUEUED, Phase, Result, Submission, utcnow


def current_metric_version() -> str:
    from monaco4d.metrics import METRIC_VERSION

    return str(METRIC_VERSION)


def _lacking(phase_name: str, version: str):
    """Finished submissions of the phase without a result at ``version``."""
    have = select(Result.submission_id).where(Result.metric_version == version)
    return (select(Submission.id).join(Phase)
            .where(Phase.name == phase_name, Submission.status == FINISHED, Submission.id.not_in(have)))


def requeue_for_rescore(session: Session, phase_name: str, version: str | None = None) -> list[str]:
    """Queue every finished submission of the phase lacking a result at ``version`` (default current).

    Submissions whose files retention purged cannot be scored again and are left alone (see
    :func:`purged_lacking`)."""
    version = version or current_metric_version()
    ids = list(session.scalars(_lacking(phase_name, version).where(Submission.files_purged_at.is_(None))))
    session.rollback()
    done = []
    for sub_id in ids:
        # files_purged_at in the compare-and-set: a purge that marked the row meanwhile wins
        res = session.execute(update(Submission).where(Submission.id == sub_id, Submission.status == FINISHED,
                                                       Submission.files_purged_at.is_(None))
                              .values(status=QUEUED, queued_at=utcnow(), enqueued_at=None, attempts=0))
        if res.rowcount == 1:
            done.append(sub_id)
    session.commit()
    return done


def purged_lacking(session: Session, phase_name: str, version: str | None = None) -> list[tuple[str, dt.datetime]]:
    """(id, purged at) of the submissions a rescore skips: lacking ``version`` but files purged."""
    version = version or current_metric_version()
    q = _lacking(phase_name, version).where(Submission.files_purged_at.is_not(None))
    rows = [(sub_id, at) for sub_id, at in session.execute(q.add_columns(Submission.files_purged_at)
                                                           .order_by(Submission.files_purged_at))]
    session.rollback()
    return rows
