"""Real worker processes: SIGKILL mid-job, and a dispatch queue that is down at upload time."""

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.main import create_app
from app.models import Job, TripKpi, TripProfile
from tests.app.conftest import METRICS
from tests.app.factories import upload
from tests.app.processes import wait_for

ROOT = Path(__file__).resolve().parents[2]


def _env(settings, **extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith("LIFTMON_")}
    env.update({"LIFTMON_DATA_DIR": str(settings.data_dir), "LIFTMON_DATABASE_URL": settings.effective_database_url,
                "LIFTMON_JOB_LEASE_S": str(settings.job_lease_s),
                "LIFTMON_RECONCILE_INTERVAL_S": str(settings.reconcile_interval_s),
                "LIFTMON_QUEUED_REDISPATCH_S": str(settings.queued_redispatch_s),
                "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1",
                # the stand-in analysis needs no twin; compiling it here would only cost time
                "LIFTMON_WARMUP": "false"})
    if settings.redis_url:
        env["LIFTMON_REDIS_URL"] = settings.redis_url
    env.update(extra)
    return env


def _worker(settings, log_path: Path, **extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "app.cli", "worker"], cwd=ROOT, env=_env(settings, **extra),
                            stdout=log_path.open("ab"), stderr=subprocess.STDOUT)


def _job(sessions, jid):
    with sessions() as s:
        return s.get(Job, jid)


def _stop(p: subprocess.Popen):
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)  # finish or hand back, then exit (test_lifecycle.py)
        try:
            p.wait(40)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def test_worker_sigkill_mid_job_is_redispatched_once(client, keys, installation, settings, sessions, tmp_path):
    settings = settings.model_copy(update={"job_lease_s": 2.0})
    acc = upload(client, installation["id"], keys["a_uploader"]).json()
    jid = acc["job_id"]
    slow = _worker(settings, tmp_path / "slow.log", LIFTMON_ANALYSIS="tests.app.slow_analysis:analyse_trip",
                   LIFTMON_TEST_ANALYSIS_SLEEP_S="60")
    fast = None
    try:
        wait_for(lambda: _job(sessions, jid).status == "running", 60, "the slow worker to claim the job")
        first = _job(sessions, jid)
        assert first.attempts == 1
        os.kill(slow.pid, signal.SIGKILL)
        slow.wait(10)
        fast = _worker(settings, tmp_path / "fast.log")
        done = wait_for(lambda: (j := _job(sessions, jid)).status == "done" and j, 60, "the job to complete")
        assert done.attempts == 2 and done.worker_id != first.worker_id
        with sessions() as s:
            assert s.scalar(select(func.count()).select_from(TripKpi).where(TripKpi.trip_id == acc["trip_id"])) == 1
            assert s.scalar(select(func.count()).select_from(TripProfile)  # car and rail height, once
                            .where(TripProfile.trip_id == acc["trip_id"])) == 2
    finally:
        if slow.poll() is None:
            slow.kill()
        if fast is not None:
            _stop(fast)
    r = client.get(f"/api/v1/installations/{installation['id']}/trips/{acc['trip_id']}", headers=keys["a_viewer"])
    assert r.json()["job"]["status"] == "done" and len(r.json()["kpis"]) == 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_queue_down_at_upload_job_completes_when_back(settings, keys, sessions, tmp_path):
    redis_server = "/usr/bin/redis-server"
    if not Path(redis_server).exists():
        pytest.fail("redis-server is needed for this test (Debian package redis-server)")
    port = _free_port()
    settings = settings.model_copy(update={"redis_url": f"redis://127.0.0.1:{port}/0"})
    with TestClient(create_app(settings)) as c:
        inst = c.post("/api/v1/installations", json={"name": "q"}, headers=keys["a_admin"]).json()
        assert c.get("/readyz").json()["checks"]["queue"].startswith("unavailable")
        r = upload(c, inst["id"], keys["a_uploader"])
        assert r.status_code == 202, r.text  # accepted although nothing can be dispatched
        jid = r.json()["job_id"]
        assert 'liftmon_dispatch_failures_total 1.0' in c.get("/metrics", headers=METRICS).text
    job = _job(sessions, jid)
    assert job.status == "queued" and job.dispatched_at is None
    redis = subprocess.Popen([redis_server, "--port", str(port), "--bind", "127.0.0.1", "--save", "",
                              "--appendonly", "no", "--dir", str(tmp_path)], stdout=subprocess.DEVNULL)
    worker = None
    try:
        worker = _worker(settings, tmp_path / "worker.log")
        done = wait_for(lambda: (j := _job(sessions, jid)).status == "done" and j, 60, "the job to complete")
        assert done.attempts == 1
    finally:
        if worker is not None:
            _stop(worker)
        redis.terminate()
        redis.wait(10)
