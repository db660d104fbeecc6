"""Per-team daily quota (UTC day), counted inside the submission insert transaction.

The first statement of that transaction updates the team row: on PostgreSQL this takes the row lock
that serialises concurrent submissions of one team; on SQLite it takes the database write lock with a
fresh snapshot. The count that follows therefore sees every committed submission of the team, and
two parallel uploads cannot both take the last slot.
"""

from __future__ import annotations

import datetime as dt
import math

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from leaderboard.models import Submission, Team


def day_start(now: dt.datetime) -> dt.datetime:
    return now.astimezone(dt.UTC).replace(hour=0, minute=0, second=0, microsecond=0)


def retry_after_s(now: dt.datetime) -> int:
    """Seconds until the quota resets (next UTC midnight), at least 1."""
    nxt = day_start(now) + dt.timedelta(days=1)
    return max(1, math.ceil((nxt - now).total_seconds()))


def lock_team(session: Session, team_id: int, now: dt.datetime) -> None:
    session.execute(update(Team).where(Team.id == team_id).values(last_submission_at=now))


def used_today(session: Session, team_id: int, now: dt.datetime) -> int:
    """Submissions of today that count: everything except platform failures."""
    return int(
        session.scalar(
            select(func.count(Submission.id)).where(
                Submission.team_id == team_id,
                Submission.created_at >= day_start(now),
                Submission.counts_quota.is_(True),
            )
        )
        or 0
    )


def limit_for(team: Team, default: int) -> int:
    return default if team.daily_quota is None else team.daily_quota


class QuotaExceeded(Exception):
    def __init__(self, limit: int, retry_after: int):
        self.limit, self.retry_after = limit, retry_after
        super().__init__(f"daily submission quota of {limit} reached; retry in {retry_after} s")
