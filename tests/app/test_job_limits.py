"""Each analysis runs in a child process of the worker that is really stopped at its time limit and held
to its memory limit (issue 14); the worker goes on serving afterwards. A real `liftmon worker` with the
fast stand-in analysis (tests/app/fast_analysis.py), whose log names the pid each analysis ran in.

The limits do not depend on the database, so this runs on SQLite only."""

from __future__ import annotations

import pytest
from sqlalchemy import update

from app.core.db import session_scope
from app.models import Job
from tests.app.factories import upload
from tests.app.processes import wait_for
from tests.app.test_lifecycle import _alive
from tests.app.test_worker_processes import _stop, _worker

FAST = "tests.app.fast_analysis:analyse_trip"
MEMORY_MB = 1024  # the stand-in's process needs about 0.6 GB of address space; the hog asks for 2 GB


def _job(sessions, jid) -> Job:
    with sessions() as s:
        return s.get(Job, jid)


def _pids(log, trip: str) -> list[int]:
    return [int(ln.split()[2]) for ln in log.read_text().splitlines() if ln.startswith(f"start {trip} ")]


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_analysis_is_killed_at_its_time_limit_and_held_to_its_memory_limit(client, keys, installation, settings,
                                                                           sessions, tmp_path):
    log = tmp_path / "analyses.log"
    iid = installation["id"]
    acc = {t: upload(client, iid, keys["a_uploader"], trip_id=t).json() for t in ("sleep-1", "hog-1", "ok-1")}
    with session_scope(sessions) as s:
        s.execute(update(Job).values(max_attempts=2))
    worker = _worker(settings, tmp_path / "worker.log", LIFTMON_ANALYSIS=FAST, LIFTMON_TEST_ANALYSIS_LOG=str(log),
                     LIFTMON_JOB_TIMEOUT_S="2", LIFTMON_JOB_MEMORY_MB=str(MEMORY_MB),
                     LIFTMON_JOB_RETRY_BACKOFF_S="0.2", LIFTMON_RECONCILE_INTERVAL_S="0.3")
    try:
        hog = wait_for(lambda: (j := _job(sessions, acc["hog-1"]["job_id"])).status == "failed" and j, 90,
                       "the memory hog to fail")
        assert hog.attempts == 1  # permanent: not retried
        assert hog.error == (f"the analysis needed more memory than its limit (LIFTMON_JOB_MEMORY_MB = {MEMORY_MB}) "
                             "and was stopped.")
        slow = wait_for(lambda: (j := _job(sessions, acc["sleep-1"]["job_id"])).status == "failed" and j, 90,
                        "the sleeper to fail")
        assert slow.attempts == 2  # a time-out is retried (the machine may have been loaded), then failed
        assert slow.error == ("gave up after 2 attempts; the last: the analysis ran past its time limit "
                              "(LIFTMON_JOB_TIMEOUT_S = 2 s) and was stopped.")
        assert slow.duration_s is None
        # each attempt ran in its own child, and that child is gone (not merely abandoned)
        sleepers = _pids(log, "sleep-1")
        assert len(sleepers) == 2 and worker.pid not in sleepers
        assert not any(_alive(p) for p in sleepers + _pids(log, "hog-1"))
        # the worker goes on serving: the job queued behind them, and a new one
        wait_for(lambda: _job(sessions, acc["ok-1"]["job_id"]).status == "done", 60, "ok-1 to be done")
        for t in ("ok-2", "ok-3"):
            later = upload(client, iid, keys["a_uploader"], trip_id=t).json()
            done = wait_for(lambda: (j := _job(sessions, later["job_id"])).status == "done" and j, 60, f"{t} done")
            assert done.attempts == 1
        # a child serves job after job: ok-2 and ok-3 ran in the same process
        assert len(_pids(log, "ok-2")) == 1 and _pids(log, "ok-2") == _pids(log, "ok-3")
    finally:
        _stop(worker)
    assert worker.returncode == 0
    assert not any(_alive(p) for p in _pids(log, "ok-3"))  # the child ends with its worker


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_a_long_stage_of_the_analysis_is_the_jobs_progress_from_the_child_and_the_thread(
        client, keys, installation, settings, sessions, tmp_path, worker):
    """Issue 24: the first trip of a new lift type tunes its estimator (seconds); the stage and its steps
    reach the job's row from the analysis child (over its pipe) and from an in-thread analysis alike."""
    from tests.app import fast_analysis

    iid = installation["id"]
    want = {"stage": fast_analysis.STAGE, "done": fast_analysis.STAGE_STEPS, "total": fast_analysis.STAGE_STEPS}
    # in the worker's thread (the test's queue, job_subprocess off)
    worker.context.analysis = fast_analysis.analyse_trip
    acc = upload(client, iid, keys["a_uploader"], trip_id="stages-thread").json()
    worker.drain()
    job = client.get(f"/api/v1/jobs/{acc['job_id']}", headers=keys["a_viewer"]).json()
    assert job["status"] == "done" and job["progress"] == want
    # in a real worker's analysis child
    acc = upload(client, iid, keys["a_uploader"], trip_id="stages-child").json()
    proc = _worker(settings, tmp_path / "worker.log", LIFTMON_ANALYSIS=FAST, LIFTMON_JOB_MEMORY_MB=str(MEMORY_MB))
    try:
        wait_for(lambda: _job(sessions, acc["job_id"]).status == "done", 90, "the child's job to be done")
    finally:
        _stop(proc)
    job = client.get(f"/api/v1/jobs/{acc['job_id']}", headers=keys["a_viewer"]).json()
    assert job["progress"] == want
