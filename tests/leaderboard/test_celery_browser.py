"""Scale-out path (PostgreSQL + Celery on Redis) and the page in headless Chromium."""

from __future__ import annotations

import shutil
import subprocess
import sys
import uuid

import httpx
import pytest
from lbhelpers import ThreadServer, create_team, env_for, make_settings, upload, wait_status


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.mark.redis
@pytest.mark.postgres
def test_celery_worker_on_redis_scores_and_survives_kill(pg_url, redis_url, tmp_path, gt_phases, submission_tar):
    from leaderboard.app import create_app
    from leaderboard.db import upgrade

    upgrade(pg_url)
    token = create_team(pg_url, "celery-team")
    queue = f"m4d-test-{uuid.uuid4().hex[:8]}"
    data = tmp_path / "data"
    settings = make_settings(pg_url, data, gt_phases, broker_url=redis_url, celery_queue=queue, lease_seconds=5.0)
    env = env_for({"MONACO4D_LB_LEASE_SECONDS": "5", "MONACO4D_LB_VMAF": "false"})

    def worker(extra: dict[str, str], log: str):
        fh = open(tmp_path / log, "ab")
        return subprocess.Popen([sys.executable, "-m", "monaco4d.cli.main", "worker", "--db", pg_url, "--gt",
                                 str(gt_phases), "--data", str(data), "--broker", redis_url, "--queue", queue,
                                 "--no-vmaf", "--log-level", "warning"], env=env | extra, stdout=fh,
                                stderr=subprocess.STDOUT)

    with ThreadServer(create_app(settings)) as srv, \
            httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as c:
        w1 = worker({"MONACO4D_LB_SCORING_DELAY_S": "60"}, "w1.log")
        w2 = None
        try:
            sub_id = upload(c, submission_tar).json()["id"]
            wait_status(c, sub_id, ("scoring",), timeout=60)
            w1.kill()
            w1.wait(10)
            w2 = worker({}, "w2.log")
            info = wait_status(c, sub_id, ("finished", "failed"), timeout=90)
            assert info["status"] == "finished" and info["attempts"] == 2, info
            second = upload(c, submission_tar).json()["id"]
            assert wait_status(c, second, ("finished", "failed"), timeout=60)["attempts"] == 1
        finally:
            for w in (w1, w2):
                if w is not None and w.poll() is None:
                    w.terminate()
                    w.wait(20)
    import redis

    redis.Redis.from_url(redis_url).delete(queue)


@pytest.mark.browser
def test_leaderboard_page_in_headless_chromium(sqlite_url, tmp_path, gt_phases, submission_tar):
    chromium = _chromium()
    if chromium is None:
        pytest.skip("no Chromium executable on PATH")
    sync_api = pytest.importorskip("playwright.sync_api")
    from leaderboard.app import create_app

    token = create_team(sqlite_url, "browser-team")
    app = create_app(make_settings(sqlite_url, tmp_path / "data", gt_phases))
    with ThreadServer(app) as srv:
        with httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as c:
            sub_id = upload(c, submission_tar).json()["id"]
            assert wait_status(c, sub_id, ("finished", "failed"))["status"] == "finished"
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, headless=True,
                                        args=["--no-sandbox", "--disable-gpu"])
            try:
                page = browser.new_page()
                page.goto(f"{srv.url}/?phase=test")
                row = page.locator("#overall tbody tr.row")
                assert row.count() == 1
                assert "browser-team" in row.first.inner_text() and "noisy-gt" in row.first.inner_text()
                assert page.locator("#phase-title").inner_text().startswith("Phase test")
                page.locator("#overall th").nth(5).click()  # client-side sort runs without errors
                # log in and open the team page and the submission detail
                page.goto(f"{srv.url}/login")
                page.fill("input[name=token]", token)
                page.click("button[type=submit]")
                assert "Team browser-team" in page.inner_text("h2")
                page.click(f"a[href='/submissions/{sub_id}']")
                assert "finished" in page.inner_text("body")
            finally:
                browser.close()
