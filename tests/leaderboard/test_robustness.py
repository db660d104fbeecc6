"""Races, streamed oversize bodies, broken files inside valid archives, paper rows, Celery settings."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from lbhelpers import ThreadServer, create_team, make_settings, tar_folder, upload, wait_status


@pytest.fixture
def server(db_url, tmp_path, gt_phases):
    from leaderboard.app import create_app

    token = create_team(db_url, "racer", quota=3)
    app = create_app(make_settings(db_url, tmp_path / "data", gt_phases, workers=0, max_upload_bytes=1_000_000))
    with ThreadServer(app) as srv:
        srv.token, srv.db_url, srv.data = token, db_url, tmp_path / "data"
        yield srv


def test_parallel_uploads_never_exceed_quota(server, submission_tar):
    def one(_):
        with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {server.token}"}, timeout=60) as c:
            r = upload(c, submission_tar)
            return r.status_code, r.headers.get("retry-after")

    with ThreadPoolExecutor(8) as ex:
        results = list(ex.map(one, range(8)))
    codes = sorted(code for code, _ in results)
    assert codes == [202] * 3 + [429] * 5
    assert all(ra is not None and int(ra) > 0 for code, ra in results if code == 429)
    with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {server.token}"}) as c:
        assert len(c.get("/api/submissions").json()["submissions"]) == 3
    # the losers left nothing behind: exactly three extracted submissions and three archives
    assert len(list((server.data / "submissions").iterdir())) == 3
    assert len(list((server.data / "uploads").iterdir())) == 3


def test_streamed_body_without_length_is_cut_at_the_limit(server):
    boundary = "xyz"

    def body():
        yield f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="a.tar"\r\n\r\n'.encode()
        for _ in range(40):  # 40 x 64 KiB = 2.5 MiB > 1 MB limit, sent chunked (no Content-Length)
            yield b"\0" * 65536
        yield f"\r\n--{boundary}--\r\n".encode()

    with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {server.token}"}) as c:
        r = c.post("/api/submissions", content=body(),
                   headers={"content-type": f"multipart/form-data; boundary={boundary}"})
        assert r.status_code == 413
    assert list((server.data / "uploads").iterdir()) == []


def test_sweeper_promotes_stuck_uploaded_rows(db_url, tmp_path):
    from leaderboard.db import make_engine, make_sessionmaker
    from leaderboard.models import QUEUED, Phase, Submission, Team
    from leaderboard.services import submissions as subs

    engine = make_engine(db_url)
    factory = make_sessionmaker(engine)
    with factory() as s:
        s.add_all([Team(name="a"), Phase(name="test", sequences=[])])
        s.commit()
        for i in range(2):
            subs.insert_with_quota(s, subs.NewSubmission(f"{i:032x}", 1, 1, "0" * 64, 1, "x", "tar", "m", {}, None),
                                   10)
        rep = subs.sweep(s, max_attempts=3, requeue_after_s=300, uploaded_grace_s=0.0,
                         files_ok=lambda sid: sid.endswith("0"))
        assert rep.promoted == [f"{0:032x}"] and rep.failed == [f"{1:032x}"]
        s.expire_all()
        assert s.get(Submission, f"{0:032x}").status == QUEUED
        lost = s.get(Submission, f"{1:032x}")
        assert lost.status == "failed" and lost.failure_kind == "platform" and not lost.counts_quota
    engine.dispose()


def test_corrupt_png_behind_valid_header_is_the_teams_failure(sqlite_url, tmp_path, gt_phases, submission_dir):
    from leaderboard.app import create_app

    broken = tmp_path / "broken"
    shutil.copytree(submission_dir, broken)
    victim = sorted(broken.rglob("*.png"))[-1]
    victim.write_bytes(victim.read_bytes()[:80])  # IHDR intact, image data cut off
    tar = tar_folder(broken, tmp_path / "broken.tar")
    token = create_team(sqlite_url, "t")
    with ThreadServer(create_app(make_settings(sqlite_url, tmp_path / "data", gt_phases))) as srv, \
            httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as c:
        info = wait_status(c, upload(c, tar).json()["id"], ("finished", "failed"))
        assert info["status"] == "failed" and info["failure_kind"] == "user", info
        assert victim.name in info["error"] and info["attempts"] == 1


def test_reference_rows_marked_reported_in_paper(sqlite_url, tmp_path, gt_phases):
    from leaderboard.app import create_app

    summary = tmp_path / "paper.json"
    summary.write_text(json.dumps({"sequences": {"s": {"psnr": 31.5, "vmaf": 80.0}},
                                   "mean": {"psnr": 31.5, "vmaf": 80.0, "time_per_frame_s": 3.9}}))
    app = create_app(make_settings(sqlite_url, tmp_path / "data", gt_phases))  # creates the phases
    r = subprocess.run([sys.executable, "-m", "monaco4d.cli.main", "admin", "add-reference", "--phase", "test",
                        "--method", "FastFlowGS (paper)", "--citation", "Paper Tab. 2", str(summary),
                        "--db", sqlite_url], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    with ThreadServer(app) as srv:
        board = httpx.get(f"{srv.url}/api/leaderboard", params={"phase": "test"}).json()
        assert [(x["method"], x["source"], x["rank"]) for x in board["rows"]] == [
            ("FastFlowGS (paper)", "reported in paper", None)]
        assert board["rows"][0]["overall"]["psnr"] == 31.5
        page = httpx.get(f"{srv.url}/?phase=test").text
        assert "FastFlowGS (paper)" in page and 'data-source="reported in paper"' in page


def test_celery_settings_follow_the_design():
    from leaderboard.config import Settings
    from leaderboard.workers.celery_app import celery_config, make_celery

    s = Settings(broker_url="redis://127.0.0.1:6379/0", score_wall_seconds=1000)
    conf = celery_config(s)
    assert conf["task_acks_late"] and conf["task_reject_on_worker_lost"]
    assert conf["worker_prefetch_multiplier"] == 1
    assert s.score_wall_seconds < conf["task_soft_time_limit"] < conf["task_time_limit"]
    assert conf["broker_transport_options"]["visibility_timeout"] > conf["task_time_limit"]
    app = make_celery(s)
    assert app.conf.task_acks_late and "leaderboard.score" in app.tasks


def test_stale_staging_files_are_removed(tmp_path):
    import os
    import time

    from leaderboard.config import Settings
    from leaderboard.services.uploads import remove_stale_staging

    s = Settings(data_dir=tmp_path)
    s.uploads_dir.mkdir(parents=True)
    s.sandbox_dir.mkdir(parents=True)
    old, fresh, staging = s.uploads_dir / ".incoming-old", s.uploads_dir / ".incoming-new", s.sandbox_dir / ".x-abc"
    old.write_bytes(b"x")
    fresh.write_bytes(b"x")
    (staging / "seq").mkdir(parents=True)
    keep = s.uploads_dir / "0123.tar"
    keep.write_bytes(b"x")
    past = time.time() - 7200
    for p in (old, staging, keep):
        os.utime(p, (past, past))
    assert sorted(remove_stale_staging(s)) == sorted([old, staging])
    assert fresh.exists() and keep.exists() and not old.exists() and not staging.exists()
