"""Dispatch of job ids through huey: SqliteHuey under the data dir, or RedisHuey with ``LIFTMON_REDIS_URL``.

The queue is only a doorbell. Losing a message (queue down at upload time, a worker killed after
dequeuing) costs latency, never a job: the reconciler re-dispatches from the ``jobs`` table.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Callable

from huey import RedisHuey, SqliteHuey
from huey.api import Huey
from huey.storage import SqliteStorage

from app.settings import Settings

if TYPE_CHECKING:  # pragma: no cover
    from app.jobs.runner import JobContext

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
        self.context: JobContext | None = None
        self.on_dispatch: Callable[[int], None] | None = None

        def run_job(job_id: int):
            from app.jobs.runner import run_job as _run

            if self.context is None:
                raise RuntimeError("this process has no job context (not a worker)")
            return _run(self.context, int(job_id))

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
