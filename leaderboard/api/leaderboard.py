"""/api/leaderboard, /api/phases, /api/me, /healthz."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Query
from sqlalchemy import func, select, text
from sqlalchemy.orm import Session

from leaderboard.api.deps import get_session, get_settings, require_team
from leaderboard.config import Settings
from leaderboard.models import STATES, Phase, Submission, Team, utcnow
from leaderboard.schemas import Health, LeaderboardOut, PhaseOut, TeamOut
from leaderboard.services import quotas
from leaderboard.services.board import rows_for_phase
from leaderboard.services.results import COLUMNS

router = APIRouter(tags=["leaderboard"])


@router.get("/api/leaderboard", response_model=LeaderboardOut, responses={404: {}})
def get_leaderboard(phase: str = Query(..., max_length=64), metric_version: str | None = Query(None, max_length=32),
                    sort: str = Query("psnr", max_length=32), order: str = Query("desc", pattern="^(asc|desc)$"),
                    session: Session = Depends(get_session)):
    row = session.scalar(select(Phase).where(Phase.name == phase))
    if row is None:
        raise HTTPException(404, f"unknown phase {phase!r}")
    rows = rows_for_phase(session, row, metric_version, sort, order == "desc")
    return LeaderboardOut(phase=row.name, metric_version=metric_version, columns=[list(c) for c in COLUMNS],
                          rows=rows)


@router.get("/api/phases", response_model=list[PhaseOut])
def list_phases(session: Session = Depends(get_session)):
    return [PhaseOut(name=p.name, public_gt=p.public_gt, sequences=list(p.sequences or []))
            for p in session.scalars(select(Phase).order_by(Phase.name))]


@router.get("/api/me", response_model=TeamOut, responses={401: {}})
def me(team: Team = Depends(require_team), session: Session = Depends(get_session),
       settings: Settings = Depends(get_settings)):
    now = utcnow()
    limit = quotas.limit_for(team, settings.daily_quota)
    used = quotas.used_today(session, team.id, now)
    return TeamOut(name=team.name, daily_quota=limit, used_today=used,
                   retry_after_s=quotas.retry_after_s(now) if used >= limit else None)


@router.get("/healthz", response_model=Health, tags=["ops"])
def healthz(session: Session = Depends(get_session)):
    session.execute(text("SELECT 1"))
    counts = dict.fromkeys(STATES, 0)
    for status, n in session.execute(select(Submission.status, func.count()).group_by(Submission.status)):
        counts[status] = int(n)
    return Health(status="ok", database=True, counts=counts)
