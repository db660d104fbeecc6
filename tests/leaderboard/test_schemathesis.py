"""Property-based API fuzzing (schemathesis 4.x) against the live server: never a 5xx."""

from __future__ import annotations

import pytest
from lbhelpers import ThreadServer, create_team, make_settings

schemathesis = pytest.importorskip("schemathesis")


def test_openapi_fuzz_finds_no_server_errors(sqlite_url, tmp_path, gt_phases, submission_tar):
    from hypothesis import HealthCheck, given, settings

    from leaderboard.app import create_app

    token = create_team(sqlite_url, "fuzz", quota=1000)
    app = create_app(make_settings(sqlite_url, tmp_path / "data", gt_phases, workers=0,
                                   max_upload_bytes=200_000))
    with ThreadServer(app) as srv:
        schema = schemathesis.openapi.from_url(f"{srv.url}/openapi.json")
        ops = [r.ok() for r in schema.get_all_operations()]
        assert {op.path for op in ops} >= {"/api/submissions", "/api/leaderboard", "/healthz"}
        failures: list[str] = []
        def fuzz(op, auth: dict) -> None:
            @settings(max_examples=6, deadline=None, database=None, suppress_health_check=list(HealthCheck))
            @given(case=op.as_strategy())
            def run(case):
                resp = case.call(base_url=srv.url, headers=auth, timeout=30)
                if resp.status_code >= 500:
                    failures.append(f"{case.method} {case.formatted_path}: {resp.status_code} {resp.text[:200]}")

            run()

        for op in ops:
            for auth in ({"Authorization": f"Bearer {token}"}, {}):
                fuzz(op, auth)
        assert failures == []
