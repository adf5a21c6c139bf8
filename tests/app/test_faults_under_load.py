"""Faults under load (issue 14): trips are uploaded to a real API process (`liftmon serve --workers 0`)
while the test SIGKILLs worker processes (`liftmon worker`, restarted at once) at random moments and
restarts the API process (alternately SIGKILL and SIGTERM). At the end every accepted trip (a 202) has
its row, one job that is done, exactly one set of KPIs and profiles, and its raw file; no job is
queued or running and nothing was quarantined. On SQLite (SQLite queue) and PostgreSQL (Redis queue).

The suite runs a reduced size; the issue's full size is
``LIFTMON_FAULT_TRIPS=2000 LIFTMON_FAULT_KILLS=20 LIFTMON_FAULT_RESTARTS=2`` (same test, same checks).
The analysis is the fast stand-in (tests/app/fast_analysis.py), so the size is set by the service.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
from sqlalchemy import func, select

from app.core.db import session_scope
from app.models import Installation, Job, Trip, TripKpi, TripProfile
from app.services.tenants import create_key
from liftcore.trip.codecs import write_trip_bytes
from liftcore.trip.triplog import TripLog
from tests.app.factories import trip_log
from tests.app.processes import kill_all, service_processes, wait_for
from tests.app.test_fairness import queue_settings  # noqa: F401 - the fixture
from tests.app.test_lifecycle import _free_port

ROOT = Path(__file__).resolve().parents[2]
FAST = "tests.app.fast_analysis:analyse_trip"
TRIPS = int(os.environ.get("LIFTMON_FAULT_TRIPS", "200"))
KILLS = int(os.environ.get("LIFTMON_FAULT_KILLS", "5"))
RESTARTS = int(os.environ.get("LIFTMON_FAULT_RESTARTS", "1"))
WORKERS = 2
UPLOADERS = 4


def _env(settings) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("LIFTMON_")}
    env.update({"LIFTMON_DATA_DIR": str(settings.data_dir), "LIFTMON_DATABASE_URL": settings.effective_database_url,
                "LIFTMON_QUEUE_NAME": settings.queue_name, "LIFTMON_ANALYSIS": FAST, "LIFTMON_WARMUP": "false",
                # a killed worker's job is taken over within seconds, a lost message re-sent within seconds
                "LIFTMON_JOB_LEASE_S": "2", "LIFTMON_RECONCILE_INTERVAL_S": "0.5", "LIFTMON_QUEUED_REDISPATCH_S": "2",
                "LIFTMON_JOB_RETRY_BACKOFF_S": "0.5", "LIFTMON_SHUTDOWN_TIMEOUT_S": "5",
                # a job taken over after a kill is the oldest, so claimed next, and may be the one running
                # at the next kill too: giving up after max attempts is correct (test_hardening.py checks
                # it) but not what this test is about, so kills alone must not exhaust a job's attempts
                "LIFTMON_JOB_MAX_ATTEMPTS": "8",
                "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"})
    if settings.redis_url:
        env["LIFTMON_REDIS_URL"] = settings.redis_url
    return env


class Fleet:
    """The API process and the worker processes of one run, with the faults the test injects."""

    def __init__(self, settings, logs: Path):
        self.env, self.logs = _env(settings), logs
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.api: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []
        self.kills = self.restarts = 0
        self.lock = threading.Lock()

    def _start(self, argv: list[str], name: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "app.cli", *argv], cwd=ROOT, env=self.env,
                                stdout=(self.logs / f"{name}.log").open("ab"), stderr=subprocess.STDOUT,
                                start_new_session=True)

    def start_api(self) -> None:
        self.api = self._start(["serve", "--workers", "0", "--port", str(self.port)], "api")

        def ready():
            assert self.api.poll() is None, (self.logs / "api.log").read_text()[-3000:]
            try:
                return httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200
            except httpx.TransportError:
                return False
        wait_for(ready, 90, "the API to answer /readyz")

    def restart_api(self, sig: int) -> None:
        self.api.send_signal(sig)
        self.api.wait(30)
        self.restarts += 1
        self.start_api()

    def start_workers(self) -> None:
        self.workers = [self._start(["worker"], f"worker-{k}") for k in range(WORKERS)]

    def kill_a_worker(self, rng: random.Random) -> None:
        with self.lock:
            k = rng.randrange(len(self.workers))
            os.kill(self.workers[k].pid, signal.SIGKILL)
            self.workers[k].wait(10)
            self.kills += 1
            self.workers[k] = self._start(["worker"], f"worker-{k}")

    def stop(self) -> None:
        for p in [*self.workers, self.api]:
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in [*self.workers, self.api]:
            if p is not None:
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def _body(template: TripLog, uid: str) -> bytes:
    return write_trip_bytes(TripLog(template.meta.model_copy(update={"trip_id": uid}), template.columns),
                               "parquet")


def _upload_all(fleet: Fleet, key: str, inst_id: int, template: TripLog, uids: list[str],
                accepted: dict[str, int], errors: list[str]) -> None:
    """Upload every trip until it gets a 202 (the API may be down: retry; an upload cut off mid-way is
    sent again, and an idempotent re-upload answers 202 too)."""
    headers = {"X-API-Key": key, "Content-Type": "application/vnd.apache.parquet"}
    with httpx.Client(timeout=30) as http:
        for uid in uids:
            body = _body(template, uid)
            for _ in range(600):
                try:
                    r = http.post(f"{fleet.url}/api/v1/installations/{inst_id}/trips", content=body, headers=headers)
                except httpx.TransportError:
                    time.sleep(0.1)
                    continue
                if r.status_code == 202:
                    accepted[uid] = r.json()["trip_id"]
                    break
                if r.status_code in (429, 503):
                    time.sleep(float(r.headers.get("retry-after", "1")))
                    continue
                errors.append(f"{uid}: {r.status_code} {r.text[:200]}")
                break
            else:
                errors.append(f"{uid}: never accepted")


def upload_under_faults(fleet: Fleet, key: str, name: str, template: TripLog, uids: list[str], rng: random.Random,
                        kills: int, after_kill=lambda n: None) -> tuple[int, dict[str, int]]:
    """Start the API, one installation and the workers, upload every trip from ``UPLOADERS`` threads and,
    spread over the upload phase, SIGKILL a worker (restarted at once) ``kills`` times, calling
    ``after_kill(n)`` after the n-th (the test's own fault). Returns the installation and the accepted
    trips (uid -> trip id) once every upload is answered."""
    accepted: dict[str, int] = {}
    errors: list[str] = []
    fleet.start_api()
    inst = httpx.post(f"{fleet.url}/api/v1/installations", json={"name": name, "preset": "test-bench"},
                      headers={"X-API-Key": key}, timeout=30).json()["id"]
    fleet.start_workers()
    uploaders = [threading.Thread(target=_upload_all, args=(fleet, key, inst, template, uids[k::UPLOADERS],
                                                            accepted, errors)) for k in range(UPLOADERS)]
    for u in uploaders:
        u.start()
    for n in range(1, kills + 1):
        while len(accepted) < len(uids) * n / (kills + 1) * rng.uniform(0.8, 1.0) and any(u.is_alive() for u in uploaders):
            time.sleep(0.02)
        time.sleep(rng.uniform(0, 0.3))
        fleet.kill_a_worker(rng)
        after_kill(n)
    for u in uploaders:
        u.join(600)
    assert not errors, errors[:5]
    return inst, accepted


def test_trips_uploaded_while_workers_are_killed_and_the_api_restarts(queue_settings, sessions, tmp_path,  # noqa: F811
                                                                     backend):
    settings = queue_settings
    with session_scope(sessions) as s:
        _, key = create_key(s, "load", "admin")
    template = trip_log("fault")
    uids = [f"fault-{k:05d}" for k in range(TRIPS)]
    fleet = Fleet(settings, tmp_path)
    rng = random.Random(14)
    t0 = time.monotonic()
    try:
        # the faults, spread over the upload phase: kills at random moments, the API restarts between them
        restart_at = sorted(rng.sample(range(1, KILLS + 1), min(RESTARTS, KILLS)))

        def restart(n: int) -> None:
            if n in restart_at:
                fleet.restart_api(signal.SIGKILL if fleet.restarts % 2 == 0 else signal.SIGTERM)
        inst, accepted = upload_under_faults(fleet, key, "load", template, uids, rng, KILLS, restart)
        uploaded_s = time.monotonic() - t0

        def settled():
            with sessions() as s:
                left = s.scalar(select(func.count()).select_from(Job).where(Job.status.in_(("queued", "running"))))
            return left == 0
        wait_for(settled, 60 + TRIPS * 0.5, "every job to be done")
        took = time.monotonic() - t0
    finally:
        fleet.stop()
        kill_all(service_processes(-1, f"LIFTMON_DATA_DIR={settings.data_dir}"))

    with sessions() as s:
        trips = {t.trip_uid: t for t in s.scalars(select(Trip).where(Trip.installation_id == inst))}
        jobs = Counter(s.scalars(select(Job.trip_id)))
        status = Counter(s.scalars(select(Job.status)))
        attempts = Counter(s.scalars(select(Job.attempts)))
        kpis = Counter(s.scalars(select(TripKpi.trip_id)))
        profiles = Counter(s.execute(select(TripProfile.trip_id, TripProfile.direction, TripProfile.height_basis)).all())
        n_dirs = Counter(r[0] for r in profiles)
        durations = sorted(d for d in s.scalars(select(Job.duration_s)) if d is not None) or [float("nan")]
        failed = list(s.execute(select(Job.id, Job.attempts, Job.error).where(Job.status != "done")).all())
        assert s.scalar(select(func.count()).select_from(Installation)) == 1
    print(f"faults under load ({backend}{' + redis' if settings.redis_url else ''}): {len(accepted)} trips accepted, "
          f"{fleet.kills} worker SIGKILLs, {fleet.restarts} API restarts, uploads {uploaded_s:.1f} s, all done "
          f"{took:.1f} s (median job {durations[len(durations) // 2] * 1000:.0f} ms); jobs {dict(status)}, attempts {dict(sorted(attempts.items()))}, "
          f"{sum(kpis.values())} KPI rows, {sum(profiles.values())} profile rows")
    assert fleet.kills == KILLS and fleet.restarts == min(RESTARTS, KILLS)
    assert set(accepted) == set(uids) and set(trips) == set(accepted)
    assert {accepted[u] for u in accepted} == {t.id for t in trips.values()}
    assert status == {"done": len(trips)}, failed[:5]  # none queued, running or failed
    assert all(jobs[t.id] == 1 for t in trips.values())  # a re-sent upload made no second job
    # exactly one set of results per trip: one KPI row per direction, one car and one rail profile each
    assert all(kpis[t.id] == 1 for t in trips.values()), Counter(kpis.values())
    assert set(profiles.values()) == {1} and all(n_dirs[t.id] == 2 for t in trips.values())
    missing = [t.trip_uid for t in trips.values() if not (settings.data_dir / t.storage_path).is_file()]
    assert not missing, missing[:5]
    assert not settings.quarantine_dir.exists() or not any(settings.quarantine_dir.rglob("*.*"))
