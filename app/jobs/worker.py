"""A worker process (``liftmon worker``): huey consumer threads running jobs, a reconciler, and the
shutdown that never loses or doubles a job.

On SIGTERM or SIGINT (systemd, Docker, Kubernetes, the ``serve`` supervisor, Ctrl+C) the worker

1. takes no new job (the consumer stops dequeuing; a message dequeued meanwhile is declined, and
   dispatched again in step 3);
2. lets its running jobs finish until ``shutdown_timeout_s`` minus a reserve for the next steps;
3. hands back the jobs still running (:func:`app.jobs.runner.hand_back`: ``queued`` again, the
   attempt not counted) and dispatches them, so another worker or the next start claims them;
   whatever this process computes for them afterwards is discarded by the lease condition;
4. exits 0.

A second signal skips step 2. Started by ``serve`` (``--supervisor-pid``), the worker also stops when
the supervisor dies, however it dies (parent-death signal plus a liveness check each second), and
then skips step 2 as well: nobody supervises it any more. Whatever hangs (a warm-up, a database that
does not answer in step 3) is ended at the bound by an alarm whose default action kills the process;
the leases then expire as after SIGKILL and the reconciler re-dispatches the jobs.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time

from huey.consumer import Consumer

from app.core.settings import Settings

log = logging.getLogger("liftmon.worker")

#: share of the shutdown bound (at most this many seconds) kept for handing back and exiting
HAND_BACK_RESERVE_S = 5.0


class _Consumer(Consumer):
    """huey's consumer without its signal handlers: this process's shutdown is :func:`run_worker`'s."""

    def _set_signal_handlers(self) -> None:
        pass


class _StopRequest:
    """SIGTERM/SIGINT recorded for the main thread; a second one makes the stop urgent.

    The first signal also arms an alarm at the bound whose default action ends the process in the
    kernel, so the bound holds whatever the process is doing then (warming up, a database hang)."""

    def __init__(self, bound_s: float) -> None:
        self.bound_s = bound_s
        self.requested = threading.Event()
        self.urgent = threading.Event()
        self.reason = ""
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        for s in (signal.SIGTERM, signal.SIGINT):
            signal.signal(s, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        if self.requested.is_set():
            self.urgent.set()
        else:
            signal.alarm(max(1, math.ceil(self.bound_s)))
        self.reason = self.reason or signal.Signals(signum).name
        self.requested.set()


def drain_deadline(start: float, shutdown_timeout_s: float) -> float:
    """Until when running jobs may finish: the bound less a reserve for handing back and exiting."""
    return start + shutdown_timeout_s - min(HAND_BACK_RESERVE_S, 0.25 * shutdown_timeout_s)


def run_worker(settings: Settings, threads: int, supervisor_pid: int | None = None) -> int:
    from app.dispatch import Queue, dispatch
    from app.jobs.analysis import warmup
    from app.jobs.deliverer import DelivererThread
    from app.jobs.reconciler import ReconcilerThread
    from app.jobs.runner import JobContext, hand_back
    from app.jobs.supervisor import attach_to_supervisor

    stop = _StopRequest(settings.shutdown_timeout_s)
    parent = attach_to_supervisor(supervisor_pid)

    def orphaned() -> bool:
        return parent is not None and parent.orphaned()

    if orphaned():
        log.warning("supervisor (pid %s) already gone; not starting", supervisor_pid)
        return 0
    from app.services import rawstore
    from app.services.storage import prepare_data_dir
    from app.services.twin_fmus import announce_sandbox

    prepare_data_dir(settings.data_dir)
    try:
        rawstore.check(settings)  # a store that cannot work fails here, not at the first trip
    except rawstore.StoreMisconfigured as exc:
        log.error("liftmon worker: %s", exc)
        return 2
    announce_sandbox(settings)
    if settings.warmup and not settings.job_subprocess:  # else each analysis process warms up itself
        warmup()
    if stop.requested.is_set() or orphaned():
        return 0
    ctx = JobContext.create(settings)
    if ctx.pool is not None:
        # Take work only once the analysis can run at once (as after the warm-up without children): a
        # job claimed while its child still starts would hold a lease the whole start, and a worker
        # killed again and again while starting would spend the attempts of the oldest job.
        ctx.pool.prestart(threads)
        ctx.pool.wait_ready()
        if stop.requested.is_set() or orphaned():
            ctx.pool.kill_all()
            return 0
    queue = Queue(settings)
    queue.context = ctx
    log.info("worker %s: queue %s, analysis %s, %d thread(s), stops within %.0f s; %s", ctx.worker_id,
             queue.backend, ctx.analysis_name, threads, settings.shutdown_timeout_s,
             f"each analysis in a child process, at most {settings.job_memory_mb} MB and {settings.job_timeout_s:g} s"
             if ctx.pool is not None else "analyses in the worker's threads, unbounded")
    rec = ReconcilerThread(ctx.sessions, queue, settings)
    rec.start()
    deliverer = DelivererThread(ctx.sessions, settings)
    deliverer.start()
    consumer = _Consumer(queue.huey, workers=threads, worker_type="thread", periodic=False,
                         initial_delay=0.05, max_delay=1.0, backoff=1.5)
    consumer.start()
    next_health = time.monotonic() + 10
    while not stop.requested.wait(1.0):  # the 1 s poll is also the parent-liveness check
        if orphaned():
            stop.reason = f"supervisor pid {supervisor_pid} died"
            stop.urgent.set()
            break
        if time.monotonic() >= next_health:
            consumer.check_worker_health()
            next_health = time.monotonic() + 10
    if orphaned():
        stop.urgent.set()

    # -- shutdown ---------------------------------------------------------------------------------------
    t0 = time.monotonic()
    if not stop.requested.is_set():  # orphaned, noticed by the poll: the same kernel backstop
        signal.alarm(max(1, math.ceil(settings.shutdown_timeout_s)))
    with ctx.lock:
        ctx.stop.set()
        busy = [j for j in ctx.running if j > 0]  # (a negative key: a thread still claiming)
    consumer.stop_flag.set()
    log.info("worker stopping (%s): %s", stop.reason,
             f"job(s) {busy} running, finishing or handing back" if busy else "no job running")
    until = t0 if stop.urgent.is_set() else drain_deadline(t0, settings.shutdown_timeout_s)
    huey_threads = [t for _, t in consumer.worker_threads]
    while time.monotonic() < until and not stop.urgent.is_set() and not orphaned():
        if not any(t.is_alive() for t in huey_threads):
            break
        time.sleep(0.05)
    with ctx.lock:
        held = {j: w for j, w in ctx.running.items() if j > 0}
        declined = list(ctx.declined)
    handed = []
    for job_id, worker_id in held.items():
        try:
            if hand_back(ctx, job_id, worker_id):
                handed.append(job_id)
        except Exception:  # database down: the lease expires and the reconciler requeues it
            log.warning("could not hand back job %s; its lease will expire", job_id, exc_info=True)
    if ctx.pool is not None:  # after the hand-back: a killed analysis cannot count as a failed attempt
        ctx.pool.kill_all()
    again = handed + [j for j in declined if j not in handed]
    if again:
        dispatch(ctx.sessions, queue, again)
    rec.stop.set()
    deliverer.stop.set()
    log.info("worker stopped in %.2f s; handed back %s%s", time.monotonic() - t0, handed or "none",
             f", re-dispatched declined {declined}" if declined else "")
    ctx.engine.dispose()
    queue.close()
    signal.alarm(0)
    # a job thread may still be computing what we handed back: the caller ends the process
    # (supervisor.exit_process) without waiting for it
    return 0
