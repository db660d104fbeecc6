"""Leaderboard rows of a phase: the latest result per (team, method), plus "reported in paper" rows.

A submission that holds any result is listed with its newest result (or the newest at the requested
metric version), whatever its state: one being re-scored after a metric change stays published
with its old numbers until the new result lands. Rows are read with one column-only query (never
the per-frame details), and :func:`board_stamp` gives a cheap change marker for page caching.
"""

from __future__ import annotations

import math
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from leaderboard.models import Phase, ReferenceEntry, Result, Submission, Team
from leaderboard.services.results import COLUMNS, overall_metrics, sequence_metrics

SCORED_HERE, PAPER = "scored here", "reported in paper"
SORT_KEYS = {k for k, _ in COLUMNS}


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) else None


def board_stamp(session: Session, phase: Phase) -> tuple:
    """Changes whenever a row of the phase's board could change (new result, new reference row)."""
    res = session.execute(
        select(func.max(Result.id), func.count(Result.id)).join(Submission, Submission.id == Result.submission_id)
        .where(Submission.phase_id == phase.id)
    ).one()
    ref = session.execute(select(func.max(ReferenceEntry.id), func.count(ReferenceEntry.id))
                          .where(ReferenceEntry.phase_id == phase.id)).one()
    return (phase.id, *res, *ref)


def rows_for_phase(session: Session, phase: Phase, metric_version: str | None = None, sort: str = "psnr",
                   descending: bool = True) -> list[dict]:
    newest = select(func.max(Result.id).label("rid")).group_by(Result.submission_id)
    if metric_version is not None:
        newest = newest.where(Result.metric_version == metric_version)
    q = (
        select(Team.name, Submission.team_id, Submission.method_name, Submission.id, Submission.created_at,
               Result.metric_version, Result.summary)
        .join(Result, Result.submission_id == Submission.id)
        .join(Team, Team.id == Submission.team_id)
        .where(Submission.phase_id == phase.id, Result.id.in_(newest.scalar_subquery()))
        .order_by(Submission.created_at.desc())
    )
    rows: list[dict] = []
    seen: set[tuple[int, str]] = set()
    for team_name, team_id, method_name, sub_id, created_at, version, summary in session.execute(q):
        if (team_id, method_name) in seen:  # the team's latest submission of this method only
            continue
        seen.add((team_id, method_name))
        rows.append(dict(team=team_name, method=method_name or "(unnamed)", source=SCORED_HERE,
                         submission_id=sub_id, metric_version=version, time_self_reported=True,
                         overall=overall_metrics(summary), sequences=sequence_metrics(summary),
                         submitted_at=created_at))
    for ref in session.scalars(select(ReferenceEntry).where(ReferenceEntry.phase_id == phase.id)).all():
        rows.append(dict(team=ref.citation or "paper", method=ref.method_name, source=PAPER, submission_id=None,
                         metric_version=None, time_self_reported=True, overall=overall_metrics(ref.summary),
                         sequences=sequence_metrics(ref.summary), submitted_at=ref.created_at))
    sort = sort if sort in SORT_KEYS else "psnr"

    def key(r: dict) -> tuple[bool, float]:  # rows without the metric go last in either direction
        v = _num(r["overall"].get(sort))
        return (v is None, 0.0 if v is None else (-v if descending else v))

    rows.sort(key=key)
    rank = 0
    for r in rows:
        if r["source"] == SCORED_HERE:
            rank += 1
            r["rank"] = rank
        else:
            r["rank"] = None
    return rows
