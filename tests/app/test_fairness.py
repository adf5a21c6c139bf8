"""Fair dispatch between tenants (issue 14): tenant A has a backlog of 1,000 queued jobs, then tenant B
uploads one trip; at most two of A's jobs complete between B's upload and B's completion (counted, not
timed). A real `liftmon worker` with the fast stand-in analysis (a few tens of ms a job), on SQLite with
the SQLite queue and on PostgreSQL with Redis.

Without the fair claim B's queue message sits behind A's 1,000 (the queue is first in, first out) and
B would wait for all of them: the test also checks most of A's backlog is still queued when B is done."""

from __future__ import annotations

import uuid

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, insert, select

from app.core.db import session_scope
from app.dispatch import Queue
from app.main import create_app
from app.models import Job, Trip, utcnow
from tests.app.factories import upload
from tests.app.processes import wait_for
from tests.app.test_lifecycle import REDIS_URL
from tests.app.test_worker_processes import _stop, _worker

FAST = "tests.app.fast_analysis:analyse_trip"
BACKLOG = 1000


@pytest.fixture
def queue_settings(settings, backend):
    """SQLite with the SQLite queue; PostgreSQL with a Redis queue of its own name."""
    if backend == "sqlite":
        yield settings
        return
    import redis

    try:
        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2).ping()
    except redis.RedisError as exc:
        pytest.fail(f"Redis at {REDIS_URL} is needed for this test: {exc}")
    st = settings.model_copy(update={"redis_url": REDIS_URL, "queue_name": f"liftmon-test-{uuid.uuid4().hex[:10]}"})
    yield st
    q = Queue(st)
    q.flush()
    q.close()


def _job(sessions, jid) -> Job:
    with sessions() as s:
        return s.get(Job, jid)


def backlog(sessions, queue: Queue, trip_id: int, n: int) -> list[int]:
    """``n`` more trips like ``trip_id`` (the same raw file), each with a queued, dispatched job."""
    with session_scope(sessions) as s:
        t = s.get(Trip, trip_id)
        now = utcnow()
        cols = {c.name: getattr(t, c.name) for c in Trip.__table__.columns if c.name != "id"}
        s.execute(insert(Trip), [{**cols, "trip_uid": f"{t.trip_uid}-{k}"} for k in range(n)])
        ids = list(s.scalars(select(Trip.id).where(Trip.installation_id == t.installation_id, Trip.id != t.id)))
        s.execute(insert(Job), [dict(tenant_id=t.tenant_id, trip_id=i, kind="trip_analysis", status="queued",
                                     attempts=0, max_attempts=3, dispatched_at=now, created_at=now, updated_at=now)
                                for i in ids])
        jobs = list(s.scalars(select(Job.id).where(Job.trip_id.in_(ids)).order_by(Job.id)))
    for j in jobs:  # one message each, as the uploads would have sent
        queue.dispatch(j)
    return jobs


def test_a_tenants_backlog_delays_another_tenants_upload_by_at_most_two_jobs(queue_settings, keys, sessions,
                                                                              tmp_path, backend):
    settings = queue_settings
    with TestClient(create_app(settings)) as c:
        ia = c.post("/api/v1/installations", json={"name": "a"}, headers=keys["a_admin"]).json()["id"]
        ib = c.post("/api/v1/installations", json={"name": "b"}, headers=keys["b_admin"]).json()["id"]
        first = upload(c, ia, keys["a_uploader"], trip_id="a").json()
        backlog(sessions, c.app.state.liftmon.queue, first["trip_id"], BACKLOG - 1)

        def a_done() -> int:
            with sessions() as s:
                return s.scalar(select(func.count()).select_from(Job)
                                .where(Job.tenant_id == first_tenant, Job.status == "done"))

        with sessions() as s:
            first_tenant = s.get(Job, first["job_id"]).tenant_id
        worker = _worker(settings, tmp_path / "worker.log", LIFTMON_ANALYSIS=FAST, LIFTMON_QUEUE_NAME=settings.queue_name)
        try:
            wait_for(lambda: a_done() >= 5, 120, "the worker to work through A's backlog")
            b = upload(c, ib, keys["b_admin"], trip_id="b").json()
            b_job = wait_for(lambda: (j := _job(sessions, b["job_id"])).status == "done" and j, 60,
                             "B's job to be done")
        finally:
            _stop(worker)
    with sessions() as s:
        a_between = s.scalar(select(func.count()).select_from(Job).where(
            Job.tenant_id == first_tenant, Job.status == "done", Job.finished_at > b_job.created_at,
            Job.finished_at <= b_job.finished_at))
        a_queued = s.scalar(select(func.count()).select_from(Job).where(
            Job.tenant_id == first_tenant, Job.status == "queued"))
    print(f"fairness ({backend}): {a_between} of A's jobs completed between B's upload and B's completion; "
          f"{a_queued} of A's {BACKLOG} still queued")
    assert a_between <= 2
    assert a_queued >= BACKLOG - 200  # B did not wait for A's backlog (FIFO order would have made it wait)
