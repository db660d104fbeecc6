"""Leaderboard page under load while scoring runs (loopback only).

Starts ``monaco4d serve`` (SQLite, one in-process scoring thread) on a pre-bound 127.0.0.1 socket,
seeds the board with N teams (one real scoring, its result copied to the others), then measures
requests/s and latency percentiles of ``GET /?phase=test`` from a bounded async client, first idle
and then while submissions are being scored continuously. ``GET /healthz`` in the same run is the
floor (framework + one DB query) the page is compared against.

    python benchmarks/bench_leaderboard.py [--seconds 8] [--concurrency 16] [--teams 50]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "leaderboard"))

import httpx  # noqa: E402
from lbhelpers import ProcServer, env_for, make_gt_root, make_submission, phased_gt, tar_folder  # noqa: E402


async def _load(url: str, seconds: float, concurrency: int) -> tuple[int, list[float], int]:
    lat: list[float] = []
    errors = 0
    stop = time.perf_counter() + seconds
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(limits=limits, timeout=30) as client:

        async def one() -> None:
            nonlocal errors
            while time.perf_counter() < stop:
                t0 = time.perf_counter()
                r = await client.get(url)
                lat.append(time.perf_counter() - t0)
                errors += r.status_code != 200

        await asyncio.gather(*(one() for _ in range(concurrency)))
    return len(lat), lat, errors


def measure(url: str, seconds: float, concurrency: int) -> dict:
    t0 = time.perf_counter()
    n, lat, errors = asyncio.run(_load(url, seconds, concurrency))
    wall = time.perf_counter() - t0
    lat.sort()
    return {"rps": n / wall, "p50_ms": 1000 * statistics.median(lat), "p99_ms": 1000 * lat[int(0.99 * (len(lat) - 1))],
            "n": n, "errors": errors}


def seed(db_url: str, teams: int, token_team: str) -> str:
    from sqlalchemy import select

    from leaderboard.db import make_engine, make_sessionmaker, session_scope
    from leaderboard.models import Team
    from leaderboard.services.tokens import issue_token

    engine = make_engine(db_url)
    with session_scope(make_sessionmaker(engine)) as s:
        team = Team(name=token_team, daily_quota=100000)
        s.add(team)
        s.flush()
        token = issue_token(s, team)
        for i in range(teams):
            s.add(Team(name=f"team-{i:03d}"))
        s.flush()
        assert s.scalar(select(Team).where(Team.name == token_team)) is not None
    engine.dispose()
    return token


def copy_results(db_url: str, source_id: str, teams: int) -> None:
    """Give each seeded team a finished submission with the real result (board rows to render)."""
    from sqlalchemy import select

    from leaderboard.db import make_engine, make_sessionmaker, session_scope
    from leaderboard.models import FINISHED, Result, Submission, Team, utcnow
    from leaderboard.services.submissions import new_submission_id

    engine = make_engine(db_url)
    with session_scope(make_sessionmaker(engine)) as s:
        src = s.get(Submission, source_id)
        res = s.scalar(select(Result).where(Result.submission_id == source_id))
        for team in s.scalars(select(Team).where(Team.name.like("team-%"))):
            sid = new_submission_id()
            s.add(Submission(id=sid, team_id=team.id, phase_id=src.phase_id, status=FINISHED, sha256=src.sha256,
                             size_bytes=src.size_bytes, method_name=f"method-{team.name}", method={},
                             counts_quota=True, attempts=1, created_at=utcnow(), finished_at=utcnow()))
            s.flush()
            s.add(Result(submission_id=sid, metric_version=res.metric_version, summary=res.summary,
                         details=None, psnr=res.psnr))
    engine.dispose()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--concurrency", type=int, default=16)
    ap.add_argument("--teams", type=int, default=50)
    a = ap.parse_args()
    from leaderboard.db import upgrade

    with tempfile.TemporaryDirectory(prefix="m4d-bench-") as tmp:
        tmp = Path(tmp)
        gt = phased_gt(tmp / "gt", make_gt_root(tmp / "gt-root"))
        sub = tar_folder(make_submission(tmp / "gt-root", tmp / "sub"), tmp / "sub.tar")
        db_url = f"sqlite:///{tmp / 'lb.db'}"
        upgrade(db_url)
        token = seed(db_url, a.teams, "bench")
        srv = ProcServer(["--gt", str(gt), "--db", db_url, "--data", str(tmp / "data"), "--workers", "1",
                          "--no-vmaf", "--quota", "100000", "--log-level", "warning"], env_for({}),
                         tmp / "server.log").start()
        try:
            hdr = {"Authorization": f"Bearer {token}"}
            with httpx.Client(base_url=srv.url, headers=hdr, timeout=60) as c:
                first = c.post("/api/submissions", files={"file": ("s.tar", sub.read_bytes())}).json()["id"]
                while c.get(f"/api/submissions/{first}").json()["status"] not in ("finished", "failed"):
                    time.sleep(0.1)
            copy_results(db_url, first, a.teams)
            page = f"{srv.url}/?phase=test"
            measure(page, 2.0, a.concurrency)  # warm-up (connections, caches), not reported
            floor_idle = measure(f"{srv.url}/healthz", a.seconds, a.concurrency)
            idle = measure(page, a.seconds, a.concurrency)
            # continuous scoring: keep the queue non-empty while measuring
            stop = threading.Event()
            scored = [0]

            def feeder() -> None:
                with httpx.Client(base_url=srv.url, headers=hdr, timeout=60) as c:
                    while not stop.is_set():
                        h = c.get("/healthz").json()["counts"]
                        if h["queued"] + h["scoring"] < 2:
                            c.post("/api/submissions", files={"file": ("s.tar", sub.read_bytes())})
                        scored[0] = h["finished"]
                        time.sleep(0.2)

            t = threading.Thread(target=feeder, daemon=True)
            t.start()
            time.sleep(1.0)
            before = scored[0]
            busy = measure(page, a.seconds, a.concurrency)
            floor_busy = measure(f"{srv.url}/healthz", a.seconds, a.concurrency)
            after = scored[0]
            stop.set()
            t.join(10)
        finally:
            srv.close()
    print(f"leaderboard page ({a.teams + 1} rows, concurrency {a.concurrency}, {a.seconds:.0f} s per phase, "
          f"SQLite, 1 uvicorn process, 1 scoring thread)")
    for name, m in (("healthz idle (floor)", floor_idle), ("page idle", idle), ("page while scoring", busy),
                    ("healthz while scoring", floor_busy)):
        print(f"  {name:24s} {m['rps']:8.1f} req/s  p50 {m['p50_ms']:7.1f} ms  p99 {m['p99_ms']:7.1f} ms  "
              f"({m['n']} requests, {m['errors']} errors)")
    print(f"  submissions scored during the busy phases: {after - before}")
    print(f"  page/floor throughput: idle {idle['rps'] / floor_idle['rps']:.2f}, "
          f"while scoring {busy['rps'] / floor_busy['rps']:.2f}; "
          f"p99 while scoring / idle: {busy['p99_ms'] / idle['p99_ms']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
