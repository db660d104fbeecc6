"""Migrations, tokens, quotas and the compare-and-set state machine (no server)."""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac

import pytest


def test_migrations_match_models_and_downgrade(db_url):
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    from leaderboard.db import current_revision, downgrade, head_revision, make_engine, upgrade
    from leaderboard.models import Base

    assert current_revision(db_url) == head_revision()
    engine = make_engine(db_url)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    engine.dispose()
    assert diff == []
    downgrade(db_url, "base")
    assert current_revision(db_url) is None
    upgrade(db_url)
    assert current_revision(db_url) == head_revision()


def test_tokens_hashed_prefixed_constant_time(sqlite_url):
    from sqlalchemy import select

    from leaderboard.db import make_engine, make_sessionmaker
    from leaderboard.models import ApiToken, Team
    from leaderboard.services import tokens

    engine = make_engine(sqlite_url)
    with make_sessionmaker(engine)() as s:
        team = Team(name="t")
        s.add(team)
        s.flush()
        tok = tokens.issue_token(s, team)
        peppered = tokens.issue_token(s, team, pepper="k")
        s.commit()
        rows = s.scalars(select(ApiToken)).all()
        assert all(tok not in (r.token_hash, r.prefix) for r in rows)
        assert rows[0].token_hash == hashlib.sha256(tok.encode()).hexdigest()
        assert rows[1].token_hash == hmac.new(b"k", peppered.encode(), hashlib.sha256).hexdigest()
        assert tok.startswith(rows[0].prefix + "_")
        assert tokens.authenticate(s, tok).name == "t"
        assert tokens.authenticate(s, peppered, pepper="k").name == "t"
        assert tokens.authenticate(s, peppered) is None
        assert tokens.authenticate(s, tok[:-1] + ("A" if tok[-1] != "A" else "B")) is None
        assert tokens.authenticate(s, "") is None and tokens.authenticate(s, "m4d_x_y") is None
        tokens.revoke_tokens(s, team)
        s.commit()
        assert tokens.authenticate(s, tok) is None
    engine.dispose()


def test_retry_after_counts_to_utc_midnight():
    from leaderboard.services.quotas import retry_after_s

    now = dt.datetime(2026, 1, 1, 23, 59, 30, tzinfo=dt.UTC)
    assert retry_after_s(now) == 30
    assert retry_after_s(dt.datetime(2026, 1, 1, 0, 0, 0, tzinfo=dt.UTC)) == 86400


@pytest.fixture
def world(db_url):
    from leaderboard.db import make_engine, make_sessionmaker
    from leaderboard.models import Phase, Team

    engine = make_engine(db_url)
    factory = make_sessionmaker(engine)
    with factory() as s:
        s.add_all([Team(name="a", daily_quota=3), Phase(name="test", public_gt=False, sequences=["s"])])
        s.commit()
    yield factory
    engine.dispose()


def _new(i, key=None, sha="0" * 64):
    from leaderboard.services.submissions import NewSubmission

    return NewSubmission(id=f"{i:032x}", team_id=1, phase_id=1, sha256=sha, size_bytes=1, filename="x.tar",
                         archive_kind="tar", method_name="m", method={}, idempotency_key=key)


def test_state_machine_cas_lease_and_sweeper(world):
    from leaderboard.models import FAILED, FINISHED, QUEUED, SCORING, Result, Submission
    from leaderboard.services import quotas
    from leaderboard.services import submissions as subs

    with world() as s:
        for i in range(3):
            subs.insert_with_quota(s, _new(i), 10)
        with pytest.raises(quotas.QuotaExceeded):
            subs.insert_with_quota(s, _new(9), 10)
        for i in range(3):
            assert subs.mark_queued(s, f"{i:032x}")
        assert not subs.mark_queued(s, f"{0:032x}")  # only uploaded -> queued
        a = subs.claim_next(s, "w1", 60)
        assert a == f"{0:032x}"
        assert not subs.claim(s, a, "w2", 60)  # a live lease cannot be taken: duplicate delivery is a no-op
        assert subs.heartbeat(s, a, "w1", 60) and not subs.heartbeat(s, a, "w2", 60)
        later = subs.utcnow() + dt.timedelta(seconds=120)
        assert subs.claim(s, a, "w2", 60, now=later)  # expired lease: reclaimed
        assert not subs.finish(s, a, "w1", "v1", {"mean": {"psnr": 30.0}}, None)  # the old owner lost it
        assert subs.finish(s, a, "w2", "v1", {"mean": {"psnr": 30.0}}, None)
        assert not subs.finish(s, a, "w2", "v1", {"mean": {"psnr": 31.0}}, None)
        s.expire_all()
        sub = s.get(Submission, a)
        assert sub.status == FINISHED and sub.attempts == 2 and len(sub.results) == 1
        assert sub.results[0].psnr == 30.0
        # sweeper: an expired lease goes back to queued, past max_attempts it fails without counting
        b = subs.claim_next(s, "w3", 1)
        rep = subs.sweep(s, max_attempts=3, requeue_after_s=300, now=subs.utcnow() + dt.timedelta(seconds=5))
        assert rep.requeued == [b]
        s.expire_all()
        assert s.get(Submission, b).status == QUEUED
        assert b in rep.resend
        for _ in range(2):
            assert subs.claim(s, b, "w4", 1)
            subs.sweep(s, max_attempts=3, requeue_after_s=300, now=subs.utcnow() + dt.timedelta(seconds=5))
        s.expire_all()
        gone = s.get(Submission, b)
        assert gone.status == FAILED and gone.failure_kind == "platform" and not gone.counts_quota
        assert quotas.used_today(s, 1, subs.utcnow()) == 2
        c = f"{2:032x}"
        assert subs.claim(s, c, "w5", 60)
        assert s.get(Submission, c).status == SCORING
        assert subs.release_for_retry(s, c, "w5", "boom", max_attempts=3) == QUEUED
        assert s.query(Result).count() == 1


def test_idempotency_key_unique_per_team(world):
    from leaderboard.services import submissions as subs

    with world() as s:
        sub1, created1 = subs.insert_with_quota(s, _new(1, key="k"), 10)
        sub2, created2 = subs.insert_with_quota(s, _new(2, key="k"), 10)
        assert created1 and not created2 and sub2.id == sub1.id
        with pytest.raises(subs.IdempotencyConflict):
            subs.insert_with_quota(s, _new(3, key="k", sha="1" * 64), 10)


def test_rescore_keeps_old_results(world):
    from leaderboard.models import QUEUED, Submission
    from leaderboard.services import submissions as subs
    from leaderboard.services.board import rows_for_phase
    from leaderboard.services.rescore import current_metric_version, requeue_for_rescore

    with world() as s:
        subs.insert_with_quota(s, _new(1), 10)
        sid = f"{1:032x}"
        subs.mark_queued(s, sid)
        assert subs.claim(s, sid, "w", 60)
        assert subs.finish(s, sid, "w", "0.9-old", {"mean": {"psnr": 20.0}, "sequences": {}}, None)
        assert requeue_for_rescore(s, "test") == [sid]
        s.expire_all()
        assert s.get(Submission, sid).status == QUEUED
        from leaderboard.models import Phase

        phase = s.get(Phase, 1)
        assert [r["overall"]["psnr"] for r in rows_for_phase(s, phase)] == [20.0]  # still published
        assert subs.claim(s, sid, "w", 60)
        assert subs.finish(s, sid, "w", current_metric_version(), {"mean": {"psnr": 21.0}, "sequences": {}}, None)
        s.expire_all()
        assert sorted(r.metric_version for r in s.get(Submission, sid).results) == sorted(
            ["0.9-old", current_metric_version()])
        assert [r["overall"]["psnr"] for r in rows_for_phase(s, phase)] == [21.0]
        assert [r["overall"]["psnr"] for r in rows_for_phase(s, phase, "0.9-old")] == [20.0]
        assert requeue_for_rescore(s, "test") == []  # already at the current version
