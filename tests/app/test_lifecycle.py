"""Stopping the service as an operator does (issue 16): `liftmon serve` and `liftmon worker` run as
real processes and are stopped with SIGTERM, SIGINT, or SIGKILL of the server process.

Each stop must leave no process of the service behind after the bound (found by session id, and by
the test's unique data directory in the environment, so a re-parented orphan is found too), and the
job running at that moment must be neither lost nor done twice (``tests/app/slow_analysis.py`` logs
every analysis' start and end); a restart on the same data directory serves again.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.core.db import make_engine, make_sessionmaker, session_scope
from app.core.settings import Settings
from app.dispatch import mark_dispatched
from app.jobs.runner import JobContext, claim, hand_back, run_job
from app.jobs.trip_analysis import compute, finish, load
from app.main import create_app
from app.models import Job, TripKpi
from app.services.tenants import create_key
from tests.app.factories import trip_bytes, upload
from tests.app.processes import kill_all, service_processes, wait_for

ROOT = Path(__file__).resolve().parents[2]
SLOW = "tests.app.slow_analysis:analyse_trip"
SLACK_S = 2.0  # signal delivery and interpreter exit, on top of the bound


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _base_env(data_dir: Path, log: Path, **extra) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("LIFTMON_")}
    env.update({"LIFTMON_DATA_DIR": str(data_dir), "LIFTMON_ANALYSIS": SLOW, "LIFTMON_TEST_ANALYSIS_LOG": str(log),
                "LIFTMON_RECONCILE_INTERVAL_S": "1", "LIFTMON_WARMUP": "false", "OPENBLAS_NUM_THREADS": "1",
                "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"})
    env.update(extra)
    return env


def analyses(log: Path, trip: str) -> tuple[int, int]:
    """How many analyses of ``trip`` started and how many completed."""
    lines = log.read_text().split("\n") if log.exists() else []
    return (sum(ln.startswith(f"start {trip} ") for ln in lines), sum(ln.startswith(f"end {trip} ") for ln in lines))


class Served:
    """One `liftmon serve` process (its own session, so its session id finds every process it starts)."""

    def __init__(self, data_dir: Path, log: Path, *, timeout_s: float, sleep_s: float, workers: int = 2,
                 api_processes: int = 1):
        self.data_dir, self.log, self.timeout_s = data_dir, log, timeout_s
        self.marker = f"LIFTMON_DATA_DIR={data_dir}"
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.out = data_dir.parent / f"serve-{self.port}.log"
        env = _base_env(data_dir, log, LIFTMON_TEST_ANALYSIS_SLEEP_S=str(sleep_s))
        self.proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(self.port),
                                      "--workers", str(workers), "--api-processes", str(api_processes),
                                      "--shutdown-timeout", str(timeout_s)],
                                     cwd=ROOT, env=env, stdout=self.out.open("wb"), stderr=subprocess.STDOUT,
                                     start_new_session=True)
        self.workers = workers

    def wait_ready(self) -> None:
        def ready():
            assert self.proc.poll() is None, self.out.read_text()
            try:
                return httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200
            except httpx.TransportError:
                return False
        wait_for(ready, 90, "serve to answer /readyz")
        # every worker is up (it logs its queue before taking work)
        wait_for(lambda: self.out.read_text().count(": queue sqlite,") >= self.workers, 60, "the workers to start")

    def processes(self) -> list[int]:
        return service_processes(self.proc.pid, self.marker)

    def stop(self, sig: int, bound_s: float) -> float:
        """Send ``sig`` to the server process; seconds until no process of the service is left (at
        most ``bound_s`` + slack, else the test fails with the survivors)."""
        t0 = time.monotonic()
        os.kill(self.proc.pid, sig)
        deadline = t0 + bound_s + SLACK_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None and not self.processes():
                return time.monotonic() - t0
            time.sleep(0.05)
        left = self.processes()
        kill_all(left)
        raise AssertionError(f"{signal.Signals(sig).name}: processes {left} still running "
                             f"{bound_s + SLACK_S:.0f} s later\n{self.out.read_text()[-3000:]}")

    def kill_all(self) -> None:
        kill_all(self.processes())
        if self.proc.poll() is None:
            self.proc.wait(10)


def _job(sessions, job_id: int) -> Job:
    with sessions() as s:
        return s.get(Job, job_id)


def _upload(url: str, key: str, inst_id: int, trip: str) -> int:
    r = httpx.post(f"{url}/api/v1/installations/{inst_id}/trips", content=trip_bytes("parquet", trip_id=trip),
                   headers={"X-API-Key": key, "Content-Type": "application/vnd.apache.parquet"}, timeout=30)
    assert r.status_code == 202, r.text
    return r.json()["job_id"]


def test_hand_back_requeues_the_job_and_discards_late_results(client, keys, installation, settings, sessions):
    """The race a shutdown opens: the analysis finishes after its job was handed back. Its results
    must be dropped (the job is still queued, for whoever claims it next), and the next run stores once."""
    first = upload(client, installation["id"], keys["a_uploader"], trip_id="h1").json()
    second = upload(client, installation["id"], keys["a_uploader"], trip_id="h2").json()
    ctx = JobContext.create(settings)
    try:
        jid, wid = first["job_id"], "test:1:1"
        assert claim(ctx, jid, wid)
        _, trip, inst, twin = load(ctx, jid)
        analysis = compute(ctx, trip, inst, twin)
        assert hand_back(ctx, jid, wid)
        job = _job(sessions, jid)
        assert (job.status, job.worker_id, job.lease_until, job.attempts) == ("queued", None, None, 0)
        assert not finish(ctx, jid, wid, trip, inst, twin, analysis)  # too late: not ours any more
        assert not hand_back(ctx, jid, wid)

        def kpis():
            with sessions() as s:
                return s.scalar(select(func.count()).select_from(TripKpi).where(TripKpi.trip_id == first["trip_id"]))
        assert kpis() == 0
        mark_dispatched(ctx.sessions, [jid])  # a handed-back job is claimed once dispatched again (the shutdown does)
        assert run_job(ctx, jid) == "done"
        assert _job(sessions, jid).attempts == 1 and kpis() == 1
        # once stopping, a dequeued job is declined (for the shutdown to dispatch again), not claimed
        ctx.stop.set()
        assert run_job(ctx, second["job_id"]) == "skipped" and ctx.declined == [second["job_id"]]
        assert _job(sessions, second["job_id"]).status == "queued" and not ctx.running
    finally:
        ctx.engine.dispose()


def test_serve_stops_its_workers_on_sigterm_sigint_and_sigkill(tmp_path):
    """One data directory, four starts: SIGTERM hands the running job back, SIGINT lets it finish,
    SIGKILL of the server leaves no orphan (the workers hand back), and every restart serves."""
    data, log = tmp_path / "data", tmp_path / "analyses.log"
    started: list[Served] = []
    measured = {}
    engine = None
    try:
        # -- 1. SIGTERM while a long job runs: the bound (3 s) is shorter than the job -> handed back
        a = Served(data, log, timeout_s=3, sleep_s=600)
        started.append(a)
        a.wait_ready()
        engine = make_engine(Settings(data_dir=data))
        sessions = make_sessionmaker(engine)
        with session_scope(sessions) as s:
            _, key = create_key(s, "ops", "admin")
        inst = httpx.post(f"{a.url}/api/v1/installations", json={"name": "bench-1", "preset": "test-bench"},
                          headers={"X-API-Key": key}, timeout=30).json()
        j1 = _upload(a.url, key, inst["id"], "t1")
        wait_for(lambda: analyses(log, "t1")[0] == 1, 60, "a worker to start analysing t1")
        assert _job(sessions, j1).status == "running"
        measured["serve SIGTERM (job handed back), bound 3 s"] = a.stop(signal.SIGTERM, a.timeout_s)
        assert a.proc.returncode == 0, a.out.read_text()[-2000:]
        job = _job(sessions, j1)
        assert (job.status, job.worker_id, job.attempts) == ("queued", None, 0), (job.status, job.error)
        assert "handed back" in job.error
        assert analyses(log, "t1") == (1, 0)

        # -- 2. restart: the handed-back job is done once; SIGINT while a short job runs -> it finishes
        b = Served(data, log, timeout_s=30, sleep_s=4, workers=1)
        started.append(b)
        b.wait_ready()
        done = wait_for(lambda: (j := _job(sessions, j1)).status == "done" and j, 60, "t1 to be done after restart")
        assert done.attempts == 1
        assert analyses(log, "t1") == (2, 1)  # the interrupted start, then one complete analysis
        j2 = _upload(b.url, key, inst["id"], "t2")
        wait_for(lambda: analyses(log, "t2")[0] == 1, 60, "a worker to start analysing t2")
        measured["serve SIGINT (job finishes), bound 30 s"] = b.stop(signal.SIGINT, b.timeout_s)
        assert b.proc.returncode == 0
        job = _job(sessions, j2)
        assert (job.status, job.attempts) == ("done", 1) and analyses(log, "t2") == (1, 1)

        # -- 3. SIGKILL of the server process: the orphaned workers notice, hand back and exit
        c = Served(data, log, timeout_s=30, sleep_s=600)
        started.append(c)
        c.wait_ready()
        j3 = _upload(c.url, key, inst["id"], "t3")
        wait_for(lambda: analyses(log, "t3")[0] == 1, 60, "a worker to start analysing t3")
        measured["serve SIGKILL (orphans hand back), no bound but 'a few seconds': 5 s"] = c.stop(signal.SIGKILL, 5)
        job = _job(sessions, j3)
        assert (job.status, job.worker_id, job.attempts) == ("queued", None, 0), (job.status, job.error)

        # -- 4. restart once more, the API in two processes: t3 is done once, the earlier trips stay
        d = Served(data, log, timeout_s=30, sleep_s=0, workers=1, api_processes=2)
        started.append(d)
        d.wait_ready()
        done = wait_for(lambda: (j := _job(sessions, j3)).status == "done" and j, 60, "t3 to be done after restart")
        assert done.attempts == 1 and analyses(log, "t3") == (2, 1)
        trips = httpx.get(f"{d.url}/api/v1/installations/{inst['id']}/trips", headers={"X-API-Key": key},
                          timeout=30).json()["items"]
        assert len(trips) == 3
        measured["serve --api-processes 2 SIGTERM (idle), bound 30 s"] = d.stop(signal.SIGTERM, d.timeout_s)
        assert analyses(log, "t1") == (2, 1) and analyses(log, "t2") == (1, 1)
    finally:
        for sv in started:
            sv.kill_all()
        if engine is not None:
            engine.dispose()
    for what, secs in measured.items():
        print(f"shutdown time: {what}: {secs:.2f} s")


# -- `liftmon worker` on its own, PostgreSQL + Redis ------------------------------------------------------

REDIS_URL = os.environ.get("LIFTMON_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")


@pytest.fixture
def pg_redis_settings(db_url, tmp_path):
    import redis

    try:
        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2).ping()
    except redis.RedisError as exc:
        pytest.fail(f"Redis at {REDIS_URL} is needed for this test: {exc}")
    settings = Settings(data_dir=tmp_path / "data", database_url=db_url, redis_url=REDIS_URL,
                        queue_name=f"liftmon-test-{uuid.uuid4().hex[:10]}", job_lease_s=30.0,
                        reconcile_interval_s=1.0, queued_redispatch_s=60.0)
    yield settings
    from app.dispatch import Queue

    q = Queue(settings)
    q.flush()
    q.close()


def _worker(settings: Settings, log: Path, out: Path, *, sleep_s: float, timeout_s: float) -> subprocess.Popen:
    env = _base_env(settings.data_dir, log, LIFTMON_DATABASE_URL=settings.effective_database_url,
                    LIFTMON_REDIS_URL=settings.redis_url, LIFTMON_QUEUE_NAME=settings.queue_name,
                    LIFTMON_JOB_LEASE_S=str(settings.job_lease_s), LIFTMON_TEST_ANALYSIS_SLEEP_S=str(sleep_s))
    return subprocess.Popen([sys.executable, "-m", "app.cli", "worker", "--shutdown-timeout", str(timeout_s)],
                            cwd=ROOT, env=env, stdout=out.open("ab"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def _sigterm(proc: subprocess.Popen, bound_s: float, marker: str) -> float:
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(bound_s + SLACK_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError(f"worker still running {bound_s + SLACK_S:.0f} s after SIGTERM") from None
    took = time.monotonic() - t0
    left = service_processes(proc.pid, marker)
    assert not left, f"processes {left} outlived the worker"
    return took


@pytest.mark.parametrize("db_url", ["postgresql"], indirect=True)  # the scale-out set-up; serve covers SQLite
def test_worker_sigterm_hands_back_or_finishes_on_postgresql_redis(pg_redis_settings, backend, tmp_path):
    settings = pg_redis_settings
    log, marker = tmp_path / "analyses.log", f"LIFTMON_DATA_DIR={settings.data_dir}"
    engine = make_engine(settings)
    sessions = make_sessionmaker(engine)
    with session_scope(sessions) as s:
        _, admin = create_key(s, "ops", "admin")
        _, uploader = create_key(s, "ops", "uploader")
    procs: list[subprocess.Popen] = []
    measured = {}
    try:
        with TestClient(create_app(settings)) as c:
            inst = c.post("/api/v1/installations", json={"name": "bench-1", "preset": "test-bench"},
                          headers={"X-API-Key": admin}).json()
            r = upload(c, inst["id"], {"X-API-Key": uploader}, trip_id="w1")
            assert r.status_code == 202, r.text
            j1 = r.json()["job_id"]
            # a long job and a 3 s bound: handed back, and a second worker does it once
            slow = _worker(settings, log, tmp_path / "slow.log", sleep_s=600, timeout_s=3)
            procs.append(slow)
            wait_for(lambda: analyses(log, "w1")[0] == 1, 60, "the worker to start analysing w1")
            measured["worker SIGTERM (job handed back), bound 3 s"] = _sigterm(slow, 3, marker)
            assert slow.returncode == 0
            job = _job(sessions, j1)
            assert (job.status, job.worker_id, job.attempts) == ("queued", None, 0), (job.status, job.error)
            fast = _worker(settings, log, tmp_path / "fast.log", sleep_s=4, timeout_s=30)
            procs.append(fast)
            done = wait_for(lambda: (j := _job(sessions, j1)).status == "done" and j, 60, "w1 to be done")
            assert done.attempts == 1 and analyses(log, "w1") == (2, 1)
            # a short job and a 30 s bound: it finishes before the worker exits
            r = upload(c, inst["id"], {"X-API-Key": uploader}, trip_id="w2")
            j2 = r.json()["job_id"]
            wait_for(lambda: analyses(log, "w2")[0] == 1, 60, "the worker to start analysing w2")
            measured["worker SIGTERM (job finishes), bound 30 s"] = _sigterm(fast, 30, marker)
            job = _job(sessions, j2)
            assert (job.status, job.attempts) == ("done", 1) and analyses(log, "w2") == (1, 1)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        engine.dispose()
    for what, secs in measured.items():
        print(f"shutdown time ({backend} + redis): {what}: {secs:.2f} s")


# -- each of the two ways a child notices its supervisor's death, on its own -----------------------------

# each child says "ready" in one write(2) of a whole line (atomic on a pipe): two print()s sharing the
# parent's stdout could interleave as "readyready\n\n"
_PRCTL_CHILD = ("import os, time; from app.jobs.supervisor import die_with_parent; assert die_with_parent()\n"
                "os.write(1, b'ready\\n'); time.sleep(120)")
_POLL_CHILD = ("import os, sys, time; from app.jobs.supervisor import ParentWatch; w = ParentWatch(os.getppid())\n"
               "os.write(1, b'ready\\n')\nwhile not w.orphaned(): time.sleep(0.2)\nsys.exit(0)")
_PARENT = ("import subprocess, sys, time\n"
           "kids = [subprocess.Popen([sys.executable, '-c', c]) for c in sys.argv[1:]]\n"
           "print(*(k.pid for k in kids), flush=True)\ntime.sleep(120)")


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_parent_death_signal_and_liveness_check_each_end_an_orphan(tmp_path):
    """A parent (standing in for the supervisor) starts one child that relies on PR_SET_PDEATHSIG
    alone and one that relies on the getppid poll alone; SIGKILL of the parent ends both."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, _PRCTL_CHILD, _POLL_CHILD], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, text=True, start_new_session=True)
    kids = [int(p) for p in parent.stdout.readline().split()]
    try:
        assert len(kids) == 2
        assert [parent.stdout.readline().strip() for _ in kids] == ["ready", "ready"]  # both set up
        assert all(_alive(k) for k in kids), "a child exited while its parent was alive"
        t0 = time.monotonic()
        parent.kill()
        parent.wait()
        wait_for(lambda: not any(_alive(k) for k in kids), 10, f"the orphans {kids} to exit")
        print(f"orphans gone {time.monotonic() - t0:.2f} s after SIGKILL of their parent")
    finally:
        kill_all([k for k in kids if _alive(k)])
