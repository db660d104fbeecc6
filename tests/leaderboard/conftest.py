"""Fixtures of the leaderboard tests: a GT root in the serve layout, databases, servers, teams."""

from __future__ import annotations

import os
import sys
import uuid
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from lbhelpers import make_gt_root, make_submission, phased_gt, tar_folder  # noqa: E402

PG_ADMIN_URL = os.environ.get("MONACO4D_TEST_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
REDIS_URL = os.environ.get("MONACO4D_TEST_REDIS", "redis://127.0.0.1:6379/15")


@pytest.fixture(scope="session")
def gt_dataset(request, tmp_path_factory) -> Path:
    """The project's ``tiny_root`` synthetic dataset; a hand-made root where the generator is unavailable."""
    try:
        return request.getfixturevalue("tiny_root")
    except Exception:  # generator missing or broken: the leaderboard tests still run on a small root
        return make_gt_root(tmp_path_factory.mktemp("lbgt") / "root")


@pytest.fixture(scope="session")
def gt_phases(gt_dataset, tmp_path_factory) -> Path:
    return phased_gt(tmp_path_factory.mktemp("phases") / "gt", gt_dataset)


@pytest.fixture(scope="session")
def submission_dir(gt_dataset, tmp_path_factory) -> Path:
    return make_submission(gt_dataset, tmp_path_factory.mktemp("sub") / "submission")


@pytest.fixture(scope="session")
def submission_tar(submission_dir, tmp_path_factory) -> Path:
    return tar_folder(submission_dir, tmp_path_factory.mktemp("subtar") / "submission.tar")


def _pg_reachable() -> bool:
    try:
        import psycopg

        with psycopg.connect("host=127.0.0.1 port=5432 user=postgres dbname=postgres", connect_timeout=2):
            return True
    except Exception:
        return False


@pytest.fixture(scope="session")
def pg_server() -> str:
    if not _pg_reachable():
        pytest.skip("PostgreSQL not reachable on 127.0.0.1:5432")
    return PG_ADMIN_URL


@pytest.fixture
def pg_url(pg_server):
    """A uniquely named, freshly created PostgreSQL database, dropped afterwards."""
    import psycopg

    name = f"m4d_lb_test_{uuid.uuid4().hex[:12]}"
    with psycopg.connect("host=127.0.0.1 port=5432 user=postgres dbname=postgres", autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    yield f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    with psycopg.connect("host=127.0.0.1 port=5432 user=postgres dbname=postgres", autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request, tmp_path):
    """A fresh database upgraded with Alembic: a SQLite file per test, or a PostgreSQL database."""
    from leaderboard.db import upgrade

    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'lb.db'}"
    else:
        url = request.getfixturevalue("pg_url")
    upgrade(url)
    return url


@pytest.fixture
def sqlite_url(tmp_path):
    from leaderboard.db import upgrade

    url = f"sqlite:///{tmp_path / 'lb.db'}"
    upgrade(url)
    return url


@pytest.fixture
def redis_url():
    try:
        import redis

        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2).ping()
    except Exception:
        pytest.skip("Redis not reachable on 127.0.0.1:6379")
    return REDIS_URL
