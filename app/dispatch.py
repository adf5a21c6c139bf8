"""Dispatch of job ids through huey: SqliteHuey under the data dir, or RedisHuey with ``LIFTMON_REDIS_URL``.

The queue is only a doorbell. Losing a message (queue down at upload time, a worker killed after
dequeuing) costs latency, never a job: the reconciler re-dispatches from the ``jobs`` table.

Below the services (which queue jobs) and the jobs (which run them): the API, the dashboard and
the services dispatch through :func:`dispatch`; a worker sets :attr:`Queue.context` (its
``app.jobs.runner.JobContext``), whose ``run`` the task calls.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

from huey import RedisHuey, SqliteHuey
from huey.api import Huey
from huey.storage import SqliteStorage
from sqlalchemy import update
from sqlalchemy.orm import Session, sessionmaker

from app.core.db import session_scope
from app.core.settings import Settings
from app.models import Job, utcnow

log = logging.getLogger(__name__)

TASK_NAME = "liftmon.run_job"


class _SqliteQueueStorage(SqliteStorage):
    """SqliteHuey's storage with ``synchronous=NORMAL`` (WAL): an enqueue is a commit without an
    fsync. A power loss may drop the last messages, never corrupt the file; the reconciler
    re-dispatches their jobs from the ``jobs`` table (the queue is only a doorbell)."""

    def _create_connection(self):
        conn = super()._create_connection()
        conn.execute("pragma synchronous=NORMAL")
        return conn


def _make_huey(settings: Settings) -> Huey:
    if settings.redis_url:
        import redis

        # Fail fast when Redis is down (the upload is accepted anyway); socket_timeout must exceed
        # huey's blocking read_timeout (1 s).
        pool = redis.ConnectionPool.from_url(settings.redis_url, socket_connect_timeout=2, socket_timeout=10,
                                             health_check_interval=30)
        return RedisHuey(settings.queue_name, connection_pool=pool, results=False)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    return SqliteHuey(settings.queue_name, filename=str(settings.data_dir / "queue.db"), results=False,
                      timeout=10, storage_class=_SqliteQueueStorage)


class Queue:
    """A huey instance with the one task liftmon uses: run the job with this id."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.huey = _make_huey(settings)
        self.context: Any = None  # a worker's app.jobs.runner.JobContext: what runs the job
        self.on_dispatch: Callable[[int], None] | None = None

        def run_job(job_id: int):
            if self.context is None:
                raise RuntimeError("this process has no job context (not a worker)")
            return self.context.run(int(job_id))

        self._task = self.huey.task(name=TASK_NAME)(run_job)

    @property
    def backend(self) -> str:
        return "redis" if self.settings.redis_url else "sqlite"

    def dispatch(self, job_id: int) -> None:
        """Enqueue ``job_id``; raises if the queue is unreachable (callers decide what that means)."""
        self._task(int(job_id))

    def ping(self) -> int:
        """The number of pending messages; raises when the queue is unreachable."""
        return int(self.huey.pending_count())

    def drain(self, max_tasks: int | None = None) -> int:
        """Run pending tasks in this process (tests and one-shot tools); returns how many ran."""
        n = 0
        while max_tasks is None or n < max_tasks:
            task = self.huey.dequeue()
            if task is None:
                break
            self.huey.execute(task)
            self.huey.ack(task)
            n += 1
        return n

    def flush(self) -> None:
        self.huey.flush()

    def close(self) -> None:
        storage = self.huey.storage
        pool = getattr(storage, "pool", None)
        if pool is not None:
            pool.disconnect()


def mark_dispatched(sessions: sessionmaker[Session], job_ids: list[int]) -> None:
    if not job_ids:
        return
    with session_scope(sessions) as s:
        s.execute(update(Job).where(Job.id.in_(job_ids)).values(dispatched_at=utcnow())
                  .execution_options(synchronize_session=False))


def dispatch(sessions: sessionmaker[Session], queue: Queue, job_ids: list[int]) -> list[int]:
    """Dispatch the jobs; returns the ids that reached the queue (the others stay queued).

    ``dispatched_at`` is set before the messages are sent (a worker claims only dispatched jobs, and
    may get the message at once) and cleared again for those that could not be sent."""
    if not job_ids:
        return []
    try:
        mark_dispatched(sessions, job_ids)
    except Exception as exc:  # database down: nothing is sent, the next round tries again
        log.warning("could not record dispatch of jobs %s (%s); not sent", job_ids, type(exc).__name__)
        return []
    sent = []
    for jid in job_ids:
        try:
            queue.dispatch(jid)
        except Exception as exc:  # queue down: the reconciler will try again
            log.warning("dispatch of job %s failed (%s: %s); it stays queued", jid, type(exc).__name__, exc)
            break
        sent.append(jid)
    unsent = job_ids[len(sent):]
    if unsent:
        try:
            with session_scope(sessions) as s:
                s.execute(update(Job).where(Job.id.in_(unsent)).values(dispatched_at=None)
                          .execution_options(synchronize_session=False))
        except Exception as exc:  # then they wait for queued_redispatch_s instead
            log.warning("could not clear dispatched_at of jobs %s (%s)", unsent, type(exc).__name__)
    return sent


def dispatch_new(sessions: sessionmaker[Session], queue: Queue, job_id: int) -> bool:
    """Dispatch a job committed with ``dispatched_at`` already set (the upload path: one commit fewer).
    When the queue is down, clear ``dispatched_at`` so the next reconcile round dispatches it."""
    try:
        queue.dispatch(job_id)
        return True
    except Exception as exc:
        log.warning("dispatch of job %s failed (%s: %s); the reconciler will dispatch it", job_id,
                    type(exc).__name__, exc)
    try:
        with session_scope(sessions) as s:
            s.execute(update(Job).where(Job.id == job_id).values(dispatched_at=None)
                      .execution_options(synchronize_session=False))
    except Exception as exc:  # then it waits for queued_redispatch_s instead
        log.warning("could not clear dispatched_at of job %s (%s)", job_id, type(exc).__name__)
    return False
