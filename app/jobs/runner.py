"""Running one job: claim the row atomically, heartbeat its lease, compute, and write every result
and ``done`` in one transaction. A job can run any number of times; results are stored once.

Queue messages are wake-up calls, not assignments: a worker that gets one claims the job it is
fairest to run next (:func:`claim_next`: of the tenants with a dispatched job waiting, the one with
the fewest jobs running, then the one served longest ago; its oldest such job), so a tenant's backlog of a thousand
jobs delays another tenant's single upload by at most the jobs already running. One message per
dispatched job still keeps the count of messages equal to the count of waiting jobs, which the
reconciler's re-dispatch relies on.

Each analysis runs in a child process held to a memory limit and stopped at its time limit
(:mod:`app.jobs.analysis_process`); the results are written here, by the worker, in one transaction.

State machine of ``jobs.status``::

    queued --claim--> running --results+done (one transaction)--> done
                         |--permanent error--> failed --(API retry)--> queued
                         |--transient error--> queued again after a back-off (not_before), or
                         |                     failed after max_attempts claims
                         |--lease expired (worker died)--> queued by the reconciler (or failed
                         |   after max_attempts claims)
                         '--worker shutting down--> queued again at once (hand_back; the attempt
                             is not counted)

A *permanent* error is one that running the job again cannot change: the trip's data or the
installation's configuration cannot be analysed (a value error of the analysis, an unreadable raw
file). A *transient* one may pass: the database or the file system failed, a concurrent writer won
a unique constraint, the analysis ran past its time limit (the machine may be loaded). Running out
of the job's memory limit is permanent (the same analysis of the same trip needs the same memory).
The job's ``error`` is one sentence for the client; the
traceback goes to the worker's log only.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass, field

from sqlalchemy import func, or_, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, aliased, sessionmaker

from app.core.db import execute_dml, make_engine, make_sessionmaker, session_scope
from app.core.settings import Settings
from app.jobs import study_job, twin_jobs
from app.jobs.analysis import AnalysisFn, resolve_analysis
from app.jobs.analysis_process import AnalysisPool
from app.jobs.outcomes import client_error, is_transient, mark_done
from app.jobs.trip_analysis import compute, finish, job_progress, load
from app.models import Job, utcnow

log = logging.getLogger(__name__)

@dataclass
class JobContext:
    """What a worker needs to run jobs: settings, a session factory, an identity, the analysis."""

    settings: Settings
    engine: Engine
    sessions: sessionmaker[Session]
    worker_id: str
    analysis: AnalysisFn
    analysis_name: str
    #: set when the worker shuts down: no new claims from then on (see :func:`hand_back`)
    stop: threading.Event = field(default_factory=threading.Event)
    #: jobs this process holds (or is about to claim): job id -> the worker id the lease is under
    running: dict[int, str] = field(default_factory=dict)
    #: job ids dequeued after ``stop`` and so not claimed; the shutdown dispatches them again
    declined: list[int] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    #: the child processes analyses run in (``job_subprocess``); None: in the calling thread
    pool: AnalysisPool | None = None

    @classmethod
    def create(cls, settings: Settings, engine: Engine | None = None) -> "JobContext":
        engine = engine or make_engine(settings)
        fn, name = resolve_analysis(settings.analysis)
        wid = f"{socket.gethostname()}:{os.getpid()}:{threading.get_ident() % 100000}"
        pool = AnalysisPool(settings.analysis, settings.job_memory_mb, settings.warmup) \
            if settings.job_subprocess else None
        return cls(settings, engine, make_sessionmaker(engine), wid, fn, name, pool=pool)

    def run(self, job_id: int) -> str:
        """Run the job ``job_id`` (what the queue's task calls in a worker: :func:`run_job`)."""
        return run_job(self, job_id)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
        self.engine.dispose()


def _lease(ctx: JobContext, now: dt.datetime) -> dt.datetime:
    return now + dt.timedelta(seconds=ctx.settings.job_lease_s)


def claim(ctx: JobContext, job_id: int, worker_id: str) -> bool:
    """Atomically take a queued job, or a running one whose lease expired (its worker died).

    A conditional UPDATE: of any number of workers racing for the row, exactly one sees rowcount 1.
    """
    now = utcnow()
    with session_scope(ctx.sessions) as s:
        res = execute_dml(
            s,
            update(Job)
            .where(Job.id == job_id, or_(Job.not_before.is_(None), Job.not_before <= now),
                   or_(Job.status == "queued",
                       (Job.status == "running") & (Job.lease_until < now) & (Job.attempts < Job.max_attempts)))
            .values(status="running", attempts=Job.attempts + 1, worker_id=worker_id, lease_until=_lease(ctx, now),
                    heartbeat_at=now, started_at=now, finished_at=None, updated_at=now)
            .execution_options(synchronize_session=False))
        return res.rowcount == 1


def next_fair_job(s: Session, now: dt.datetime) -> int | None:
    """The job to run next: of the tenants with a due, dispatched queued job, the one with the fewest
    jobs running, then the one whose latest job started longest ago (never first), then the lowest
    tenant id; that tenant's oldest such job. Each subquery is an index lookup
    (``ix_jobs_tenant_status``, ``ix_jobs_tenant_started``), the same SQL on SQLite and PostgreSQL.

    Only dispatched jobs: each has a message on its way, so a message never takes the place of a job
    still without one (back from a back-off, handed back, its lease expired; the reconciler or the
    shutdown dispatches those), and the messages stay as many as the jobs they can claim."""
    due = (Job.status == "queued") & Job.dispatched_at.is_not(None) \
        & or_(Job.not_before.is_(None), Job.not_before <= now)
    waiting = select(Job.tenant_id).where(due).distinct().subquery()
    other = aliased(Job)
    running = (select(func.count()).select_from(other)
               .where(other.tenant_id == waiting.c.tenant_id, other.status == "running").scalar_subquery())
    last_start = select(func.max(other.started_at)).where(other.tenant_id == waiting.c.tenant_id).scalar_subquery()
    tenant = s.scalar(select(waiting.c.tenant_id)
                      .order_by(running, last_start.asc().nulls_first(), waiting.c.tenant_id).limit(1))
    if tenant is None:
        return None
    return s.scalar(select(Job.id).where(due, Job.tenant_id == tenant).order_by(Job.id).limit(1))


def claim_next(ctx: JobContext, worker_id: str, tries: int = 8) -> int | None:
    """Claim the fairest job (:func:`next_fair_job`); None when none is waiting. Workers racing for
    the same job: the loser of :func:`claim`'s conditional UPDATE picks again."""
    for _ in range(tries):
        with ctx.sessions() as s:
            job_id = next_fair_job(s, utcnow())
        if job_id is None:
            return None
        if claim(ctx, job_id, worker_id):
            return job_id
    return None


def heartbeat(ctx: JobContext, job_id: int, worker_id: str) -> bool:
    """Extend the lease; False when the job is no longer ours (lease lost to another worker)."""
    now = utcnow()
    with session_scope(ctx.sessions) as s:
        res = execute_dml(s, update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                             .values(lease_until=_lease(ctx, now), heartbeat_at=now)
                             .execution_options(synchronize_session=False))
        return res.rowcount == 1


#: with analyses in child processes, how long past job_timeout_s the lease is still renewed
HEARTBEAT_SLACK_S = 30.0


class _Heartbeat(threading.Thread):
    def __init__(self, ctx: JobContext, job_id: int, worker_id: str):
        super().__init__(daemon=True, name=f"heartbeat-{job_id}")
        self.ctx, self.job_id, self.worker_id = ctx, job_id, worker_id
        self.done = threading.Event()
        self.lost = False
        self.timeout_s = ctx.settings.job_timeout_s  # a study job sets its own (see _run_claimed)
        self.deadline = time.monotonic() + self.timeout_s

    def progressed(self) -> None:
        """A job of many steps (a reanalysis) finished one: its time limit counts from here."""
        self.deadline = time.monotonic() + self.timeout_s

    def run(self) -> None:
        period = max(0.2, self.ctx.settings.job_lease_s / 3)
        # a child process is killed at job_timeout_s: the lease lapses only if this worker is stuck
        slack = HEARTBEAT_SLACK_S if self.ctx.pool is not None else 0.0
        self.deadline = time.monotonic() + self.timeout_s + slack
        while not self.done.wait(period):
            if time.monotonic() > self.deadline:  # hung: let the lease lapse; the reconciler takes it from here
                log.warning("job %s exceeded job_timeout_s; no longer renewing its lease", self.job_id)
                self.lost = True
                return
            try:
                if not heartbeat(self.ctx, self.job_id, self.worker_id):
                    self.lost = True
                    return
            except Exception:  # a database blip: try again next period, the lease has slack
                log.warning("heartbeat for job %s failed", self.job_id, exc_info=True)


def _fail(ctx: JobContext, job_id: int, worker_id: str, error: str) -> None:
    now = utcnow()
    with session_scope(ctx.sessions) as s:
        s.execute(update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                  .values(status="failed", error=error[:2000], finished_at=now, lease_until=None, updated_at=now)
                  .execution_options(synchronize_session=False))


def hand_back(ctx: JobContext, job_id: int, worker_id: str) -> bool:
    """Give a running job back (the worker is shutting down): ``running`` -> ``queued`` under the same
    condition as every other transition (we still hold it), with the claim's attempt not counted (the
    job did not fail, we stopped it). Results computed later by this process are then discarded by
    :func:`finish`'s condition, so the job is done once, by whoever claims it next. False when the
    job is no longer ours (it finished, or its lease was taken over)."""
    now = utcnow()
    with session_scope(ctx.sessions) as s:
        res = execute_dml(s, update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                             .values(status="queued", attempts=Job.attempts - 1, worker_id=None, lease_until=None,
                                     heartbeat_at=None, dispatched_at=None, started_at=None, updated_at=now,
                                     error=f"handed back by worker {worker_id} at shutdown; re-dispatched")
                             .execution_options(synchronize_session=False))
        return res.rowcount == 1


def _wait_for_store(ctx: JobContext, job_id: int, worker_id: str, error: str) -> bool:
    """The job's raw file could not be fetched because the object store is down: queued again after
    the store's Retry-After, its attempt not counted (an outage of any length loses no trip's
    analysis; the job itself did not fail). False when the job is no longer ours."""
    now = utcnow()
    with session_scope(ctx.sessions) as s:
        res = execute_dml(s, update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                          .values(status="queued", attempts=Job.attempts - 1, worker_id=None, lease_until=None,
                                  heartbeat_at=None, dispatched_at=None, started_at=None, updated_at=now,
                                  not_before=now + dt.timedelta(seconds=ctx.settings.storage_retry_after_s),
                                  error=f"waiting for the raw-trip store: {error}"[:2000])
                          .execution_options(synchronize_session=False))
        return res.rowcount == 1


def _retry_later(ctx: JobContext, job_id: int, worker_id: str, error: str) -> str:
    """Put a job that failed transiently back in the queue after a back-off, or fail it once it
    has had its attempts. Returns the new status."""
    now = utcnow()
    with session_scope(ctx.sessions) as s:
        job = s.get(Job, job_id)
        if job is None or job.worker_id != worker_id or job.status != "running":
            return "lost"
        if job.attempts >= job.max_attempts:
            job.status, job.finished_at = "failed", now
            job.error = f"gave up after {job.attempts} attempts; the last: {error}"[:2000]
        else:
            delay = ctx.settings.job_retry_backoff_s * min(2 ** (job.attempts - 1), 16)
            job.status, job.worker_id, job.dispatched_at = "queued", None, None
            job.not_before = now + dt.timedelta(seconds=delay)
            job.error = f"attempt {job.attempts}: {error} Retried after {delay:g} s."[:2000]
        job.lease_until, job.updated_at = None, now
        return job.status


def run_job(ctx: JobContext, job_id: int) -> str:
    """A queue message for ``job_id`` arrived: claim the fairest waiting job (:func:`claim_next`,
    usually another tenant's when this one has a backlog) and run it. Returns 'done', 'failed',
    'retry' (a transient error: queued again after a back-off), 'skipped' (nothing claimable: all
    done, failed, backing off, or held by live workers; or this worker is stopping) or 'lost' (our
    lease was taken over meanwhile, or the job was handed back at shutdown)."""
    worker_id = f"{ctx.worker_id}:{threading.get_ident() % 100000}"
    # Registered before the claim, under the lock the shutdown takes: a message is either declined
    # here or its claimed job visible to the shutdown's hand-back, never neither. The key is this
    # thread's until the claim names the job.
    slot = -threading.get_ident()
    with ctx.lock:
        if ctx.stop.is_set():
            ctx.declined.append(job_id)
            return "skipped"
        ctx.running[slot] = worker_id
    claimed = None
    try:
        claimed = claim_next(ctx, worker_id)
        with ctx.lock:
            del ctx.running[slot]
            late = claimed is not None and ctx.stop.is_set()
            if claimed is not None and not late:
                ctx.running[claimed] = worker_id
        if late:  # claimed while the shutdown began: give it back at once, for the shutdown to dispatch
            assert claimed is not None  # late is only ever set for a claimed job
            hand_back(ctx, claimed, worker_id)
            with ctx.lock:
                ctx.declined.append(claimed)
            return "skipped"
        if claimed is None:
            return "skipped"
        return _run_claimed(ctx, claimed, worker_id)
    finally:
        with ctx.lock:
            ctx.running.pop(slot, None)
            if claimed is not None:
                ctx.running.pop(claimed, None)


def _work(ctx: JobContext, job_id: int, worker_id: str, hb: _Heartbeat, kind: str) -> bool:
    """Compute the claimed job and store its results; False when they were discarded (lease lost)."""
    if kind == "trip_analysis":
        job, trip, inst, twin = load(ctx, job_id)
        analysis = compute(ctx, trip, inst, twin, job_progress(ctx, job_id, worker_id))
        return not hb.lost and finish(ctx, job_id, worker_id, trip, inst, twin, analysis)
    if kind == study_job.studies.KIND:
        with ctx.sessions() as s:
            job = s.get(Job, job_id)
            assert job is not None  # claimed by this worker just now
            s.expunge(job)
        result = study_job.run(ctx, job, worker_id)
        if hb.lost:
            return False
        with session_scope(ctx.sessions) as s:
            if not mark_done(s, job_id, worker_id, {"result": result}):
                s.rollback()
                return False
        return True

    return twin_jobs.run(ctx, kind, job_id, worker_id, hb)


def _run_claimed(ctx: JobContext, job_id: int, worker_id: str) -> str:
    with ctx.sessions() as s:
        job = s.get(Job, job_id)
        assert job is not None  # claimed by this worker just now
        kind = job.kind
    hb = _Heartbeat(ctx, job_id, worker_id)
    if kind == study_job.studies.KIND:
        hb.timeout_s = study_job.TIMEOUT_S
    hb.start()
    t0 = time.perf_counter()
    try:
        try:
            finished = _work(ctx, job_id, worker_id, hb, kind)
        except Exception as exc:
            from app.services.rawstore import StoreCorrupt, StoreUnavailable

            if isinstance(exc, (StoreUnavailable, StoreCorrupt)):  # the object store, not the job: no attempt spent
                log.warning("job %s: the raw-trip store is unavailable (%s); queued again", job_id, exc.message)
                return "retry" if _wait_for_store(ctx, job_id, worker_id, exc.message) else "lost"
            transient = is_transient(exc)
            log.warning("job %s failed (%s): %s", job_id, "transient" if transient else "permanent", exc,
                        exc_info=True)
            error = client_error(exc, transient, "the study" if kind == study_job.studies.KIND else "the analysis")
            if transient:
                return "retry" if _retry_later(ctx, job_id, worker_id, error) == "queued" else "failed"
            _fail(ctx, job_id, worker_id, error)
            return "failed"
        if not finished:
            log.warning("job %s: %s; results discarded", job_id,
                        "handed back at shutdown" if ctx.stop.is_set() else "lease lost to another worker")
            return "lost"
        log.info("job %s done in %.3f s", job_id, time.perf_counter() - t0)
        return "done"
    finally:
        hb.done.set()
        hb.join(timeout=5)
