"""Issue 14: quotas and throttles (429 + Retry-After), 409 on changed metadata, re-dispatch that does not
multiply queue messages, transient failures retried with back-off and permanent ones failed at once
with a sentence, quarantined raw files re-ingested."""

from __future__ import annotations

import datetime as dt
import os
import time

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, update
from sqlalchemy.exc import OperationalError

from app.core.db import session_scope
from app.jobs import runner
from app.jobs.reconciler import reconcile, reingest_quarantined, sweep_orphan_files
from app.main import create_app
from app.models import Job, Trip, utcnow
from app.services.tenants import RateLimiter
from tests.app.factories import upload


def _client(settings, **over):
    return TestClient(create_app(settings.model_copy(update=over)))


def _inst(c, keys, name="q"):
    r = c.post("/api/v1/installations", json={"name": name}, headers=keys["a_admin"])
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_upload_rate_per_tenant_is_429_with_retry_after(settings, keys):
    with _client(settings, tenant_uploads_per_minute=3) as c:
        iid = _inst(c, keys)
        for k in range(3):
            assert upload(c, iid, keys["a_uploader"], trip_id=f"r{k}").status_code == 202
        r = upload(c, iid, keys["a_uploader"], trip_id="r3")
        assert r.status_code == 429 and 1 <= int(r.headers["retry-after"]) <= 60
        assert "3 uploads in the last minute" in r.json()["detail"]
        other = c.post("/api/v1/installations", json={"name": "b"}, headers=keys["b_admin"]).json()
        assert upload(c, other["id"], keys["b_admin"], trip_id="b0").status_code == 202  # B is not throttled
        limiter = c.app.state.liftmon.uploads
        limiter.clock = lambda: time.monotonic() + 61  # the window is over
        assert upload(c, iid, keys["a_uploader"], trip_id="r3").status_code == 202


def test_queued_jobs_quota_is_429_but_identical_reuploads_still_answer(settings, keys):
    with _client(settings, tenant_max_queued_jobs=2) as c:
        iid = _inst(c, keys)
        first = upload(c, iid, keys["a_uploader"], trip_id="q0")
        assert first.status_code == 202 and upload(c, iid, keys["a_uploader"], trip_id="q1").status_code == 202
        r = upload(c, iid, keys["a_uploader"], trip_id="q2")
        assert r.status_code == 429 and r.headers["retry-after"].isdigit()
        assert "2 analysis jobs queued" in r.json()["detail"]
        again = upload(c, iid, keys["a_uploader"], trip_id="q0")
        assert again.status_code == 202 and again.json() == {**first.json(), "created": False}


def test_failed_key_lookups_are_throttled_per_client_address(settings, keys):
    with _client(settings, auth_failures_per_minute=3) as c:
        good = keys["a_viewer"]
        assert c.get("/api/v1/installations", headers=good).status_code == 200  # verified: cached
        for k in range(3):
            assert c.get("/api/v1/installations", headers={"X-API-Key": f"lm_{k:012d}_guess"}).status_code == 401
        r = c.get("/api/v1/installations", headers={"X-API-Key": "lm_000000000009_guess"})
        assert r.status_code == 429 and r.headers["retry-after"].isdigit()
        assert "too many failed API key lookups" in r.json()["detail"]
        assert c.get("/api/v1/installations", headers=good).status_code == 200  # a cached key still works
        c.app.state.liftmon.auth_failures.clock = lambda: time.monotonic() + 61
        assert c.get("/api/v1/installations", headers={"X-API-Key": "lm_x_y"}).status_code == 401


def test_rate_limiter_memory_is_bounded():
    lim = RateLimiter(2, window_s=60, max_entries=100)
    for k in range(10_000):
        lim.hit(f"10.0.{k // 256}.{k % 256}")
    assert len(lim) == 100
    assert lim.blocked_for("10.0.39.15") == 0.0  # counted once
    lim.hit("10.0.39.15")
    assert lim.blocked_for("10.0.39.15") > 0


def test_reupload_with_changed_metadata_is_409_saying_what_changed(client, keys, installation):
    iid = installation["id"]
    assert upload(client, iid, keys["a_uploader"], params={"load_kg": 3.5}).status_code == 202
    r = upload(client, iid, keys["a_uploader"], params={"load_kg": 4.0})
    assert r.status_code == 409
    assert "same content but other metadata" in r.json()["detail"] and "load_kg: 3.5 -> 4.0" in r.json()["detail"]
    assert upload(client, iid, keys["a_uploader"], params={"load_kg": 3.5}).json()["created"] is False


def test_redispatch_does_not_multiply_queue_messages(client, keys, installation, sessions, settings):
    queue = client.app.state.liftmon.queue
    for k in range(6):
        assert upload(client, installation["id"], keys["a_uploader"], trip_id=f"m{k}").status_code == 202
    assert queue.ping() == 6
    later = utcnow() + dt.timedelta(seconds=settings.queued_redispatch_s + 1)
    for round_ in range(4):  # workers are slow, no message is lost: nothing is re-sent
        assert reconcile(sessions, queue, settings, now=later + dt.timedelta(seconds=round_))["dispatched"] == 0
    assert queue.ping() == 6
    queue.huey.dequeue()  # two messages lost (e.g. a worker killed after dequeuing)
    queue.huey.dequeue()
    assert reconcile(sessions, queue, settings, now=later)["dispatched"] == 2
    assert queue.ping() == 6
    queue.flush()  # the queue lost everything (Redis restarted without persistence)
    assert reconcile(sessions, queue, settings, now=later)["dispatched"] == 6
    assert reconcile(sessions, queue, settings, now=later + dt.timedelta(seconds=1))["dispatched"] == 0
    assert queue.ping() == 6


@pytest.fixture
def ctx(settings, client):
    c = runner.JobContext.create(settings)
    yield c
    c.engine.dispose()


def _job(sessions, jid) -> Job:
    with sessions() as s:
        return s.get(Job, jid)


def test_transient_failure_is_retried_after_a_backoff(client, keys, installation, sessions, settings, ctx):
    jid = upload(client, installation["id"], keys["a_uploader"]).json()["job_id"]
    real, calls = ctx.analysis, []

    def flaky(log, config):
        calls.append(1)
        if len(calls) == 1:
            raise OperationalError("SELECT", {}, ConnectionError("/srv/db.sock: connection reset"))
        return real(log, config)

    ctx.analysis = flaky
    assert runner.run_job(ctx, jid) == "retry"
    job = _job(sessions, jid)
    assert job.status == "queued" and job.dispatched_at is None and job.attempts == 1
    assert job.not_before > utcnow() + dt.timedelta(seconds=settings.job_retry_backoff_s * 0.9)
    assert job.error.startswith("attempt 1: the analysis hit a transient OperationalError")
    assert "/srv" not in job.error and "Traceback" not in job.error
    assert runner.run_job(ctx, jid) == "skipped"  # backing off: not claimable yet
    assert reconcile(sessions, client.app.state.liftmon.queue, settings)["dispatched"] == 0
    due = job.not_before + dt.timedelta(seconds=1)
    with session_scope(sessions) as s:  # time passes
        s.execute(update(Job).where(Job.id == jid).values(not_before=utcnow() - dt.timedelta(seconds=1)))
    assert reconcile(sessions, client.app.state.liftmon.queue, settings, now=due)["dispatched"] == 1
    assert runner.run_job(ctx, jid) == "done"
    assert _job(sessions, jid).status == "done" and len(calls) == 2


def test_transient_failures_give_up_after_max_attempts(client, keys, installation, sessions, settings, ctx):
    jid = upload(client, installation["id"], keys["a_uploader"]).json()["job_id"]
    ctx.analysis = lambda log, config: (_ for _ in ()).throw(TimeoutError("timed out"))
    for attempt in range(settings.job_max_attempts):
        with session_scope(sessions) as s:  # the back-off is over and the reconciler dispatched it
            s.execute(update(Job).where(Job.id == jid).values(not_before=None, dispatched_at=utcnow()))
        want = "retry" if attempt < settings.job_max_attempts - 1 else "failed"
        assert runner.run_job(ctx, jid) == want
    job = _job(sessions, jid)
    assert job.status == "failed" and job.error.startswith(f"gave up after {settings.job_max_attempts} attempts")


def test_permanent_failure_fails_at_once_with_a_sentence(client, keys, installation, sessions, ctx):
    jid = upload(client, installation["id"], keys["a_uploader"]).json()["job_id"]

    def broken(log, config):
        raise ValueError(f"estimator diverged at sample 17\n  File \"{os.getcwd()}/liftcore/x.py\", line 3")

    ctx.analysis = broken
    assert runner.run_job(ctx, jid) == "failed"
    job = _job(sessions, jid)
    assert job.attempts == 1 and job.status == "failed"
    assert job.error == "the analysis failed: ValueError: estimator diverged at sample 17."
    r = client.get(f"/api/v1/jobs/{jid}", headers=keys["a_uploader"]).json()
    assert r["error"] == job.error and "Traceback" not in r["error"] and os.getcwd() not in r["error"]


def test_missing_raw_file_fails_at_once_without_paths(client, keys, installation, sessions, settings, ctx):
    acc = upload(client, installation["id"], keys["a_uploader"]).json()
    with sessions() as s:
        (settings.data_dir / s.get(Trip, acc["trip_id"]).storage_path).unlink()
    assert runner.run_job(ctx, acc["job_id"]) == "failed"
    err = _job(sessions, acc["job_id"]).error
    assert "raw file could not be read" in err and str(settings.data_dir) not in err


def test_quarantined_files_are_reingested_after_a_database_restore(client, keys, installation, sessions, settings):
    """A database restored from a backup older than some uploads: their raw files are the only copy.
    The sweep quarantines them (never deletes); reingest brings back their trips and jobs."""
    iid = installation["id"]
    kept = upload(client, iid, keys["a_uploader"], trip_id="before-backup").json()
    lost = [upload(client, iid, keys["a_uploader"], trip_id=f"after-backup-{k}", seed=k).json() for k in range(2)]
    with session_scope(sessions) as s:  # the restore: the later rows are gone
        for a in lost:
            s.execute(Job.__table__.delete().where(Job.trip_id == a["trip_id"]))
            s.execute(Trip.__table__.delete().where(Trip.id == a["trip_id"]))
    files = sorted(p for p in settings.trips_dir.rglob("*") if p.is_file())
    old = time.time() - settings.orphan_age_s - 60
    for f in files:
        os.utime(f, (old, old))
    assert sweep_orphan_files(sessions, settings)["quarantined"] == 2
    assert len(list(settings.quarantine_dir.rglob("*.parquet"))) == 2
    queue = client.app.state.liftmon.queue
    queue.flush()
    assert reingest_quarantined(sessions, queue, settings) == {"reingested": 2, "already_stored": 0, "kept": 0}
    assert list(settings.quarantine_dir.rglob("*.parquet")) == []
    with sessions() as s:
        uids = set(s.scalars(select(Trip.trip_uid)))
        assert uids == {"before-backup", "after-backup-0", "after-backup-1"}
        assert s.scalar(select(func.count()).select_from(Job).where(Job.status == "queued")) == 3
    assert queue.ping() == 2  # the re-ingested trips' jobs were dispatched
    listed = client.get(f"/api/v1/installations/{iid}/trips", headers=keys["a_viewer"]).json()["items"]
    assert {t["trip_uid"] for t in listed} == uids and kept["trip_uid"] in uids
    assert reingest_quarantined(sessions, queue, settings) == {"reingested": 0, "already_stored": 0, "kept": 0}


def test_quarantined_file_that_cannot_be_ingested_stays(sessions, settings, keys):
    bad = settings.quarantine_dir / "1" / "999" / ("0" * 64 + "-abc.parquet")
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"PAR1 broken")
    counts = reingest_quarantined(sessions, None, settings)
    assert counts == {"reingested": 0, "already_stored": 0, "kept": 1} and bad.exists()


def test_reingest_command(settings, sessions, keys):
    import subprocess
    import sys

    from tests.app.factories import trip_bytes

    with TestClient(create_app(settings)) as c:
        iid = _inst(c, keys, "cli")
    from app.models import Installation

    with sessions() as s:
        tenant = s.get(Installation, iid).tenant_id
    f = settings.quarantine_dir / str(tenant) / str(iid) / ("a" * 64 + "-0123456789ab.parquet")
    f.parent.mkdir(parents=True)
    f.write_bytes(trip_bytes(trip_id="from-quarantine"))
    env = {**os.environ, "LIFTMON_DATA_DIR": str(settings.data_dir),
           "LIFTMON_DATABASE_URL": settings.effective_database_url}
    r = subprocess.run([sys.executable, "-m", "app.cli", "reingest", "--no-dispatch"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "1 trip(s) re-ingested, 0 already stored, 0 kept" in r.stdout
    with sessions() as s:
        assert s.scalar(select(Trip.trip_uid).where(Trip.installation_id == iid)) == "from-quarantine"
    assert not f.exists()


def test_one_unresolved_alarm_per_bin_is_enforced_by_the_database(client, keys, installation, sessions):
    """Two trips finishing at once must not both raise the alarm of one bin (PostgreSQL runs them
    concurrently): a partial unique index refuses the second while the first is unresolved."""
    from sqlalchemy.exc import IntegrityError

    from app.models import Alarm, Installation

    def alarm(status="open"):
        with sessions() as s:
            tenant = s.get(Installation, installation["id"]).tenant_id
        return Alarm(tenant_id=tenant, installation_id=installation["id"], direction="up", rule="k_of_n",
                     bin_index=7, height_m=1.0, height_lo_m=0.9, height_hi_m=1.1, deviation_n=5.0, status=status,
                     message="x")

    with session_scope(sessions) as s:
        s.add(alarm())
    with pytest.raises(IntegrityError):
        with session_scope(sessions) as s:
            s.add(alarm("acknowledged"))
    with session_scope(sessions) as s:  # resolved ones are history: any number
        s.add(alarm("resolved"))
        s.add(alarm("resolved"))
    with sessions() as s:
        assert s.scalar(select(func.count()).select_from(Alarm)) == 3


def test_large_uploads_are_parsed_one_at_a_time(settings):
    """N large uploads at once would hold N decoded tables: a second large parse waits for the first
    (and gets 429 when its wait is over); small uploads never wait."""
    import threading

    from app.core.errors import TooManyRequests
    from app.services import trips

    st = settings.model_copy(update={"large_upload_wait_s": 0.2})
    entered, release = threading.Event(), threading.Event()

    def first():
        with trips._parse_slot(trips.LARGE_UPLOAD_BYTES, st):
            entered.set()
            release.wait(10)

    t = threading.Thread(target=first)
    t.start()
    assert entered.wait(10)
    with pytest.raises(TooManyRequests):
        with trips._parse_slot(trips.LARGE_UPLOAD_BYTES + 1, st):
            pass
    with trips._parse_slot(trips.LARGE_UPLOAD_BYTES - 1, st):  # small: no slot needed
        pass
    release.set()
    t.join(10)
    with trips._parse_slot(trips.LARGE_UPLOAD_BYTES, st):  # free again
        pass
