"""The process an analysis runs in: a child of the worker, held to ``job_memory_mb`` of address space
(``RLIMIT_AS``) and stopped at ``job_timeout_s`` (SIGTERM, then SIGKILL after :data:`KILL_GRACE_S`).

Each worker thread borrows one long-lived child from an :class:`AnalysisPool` per job and gives it back
afterwards, so a job costs a round trip over a pipe (the request: a path and the configuration; the
reply: the pickled :class:`liftcore.monitoring.trip_result.TripAnalysis`), not a process start: the child imports the
analysis and loads the numba code once (``warmup``), when it starts. A child that was killed (time
limit), ran out of memory, or died is not given back; the next job starts a fresh one.

The child only computes. It reads the raw file and parses it itself (the parser's memory is held to the
limit too) and returns the result; the worker writes the results, once, in one transaction
(:func:`app.jobs.trip_analysis.finish`). A child dies with its worker however the worker dies (parent-death
signal SIGKILL; it holds nothing worth a shutdown). It runs in a process group of its own, so signals
to the worker's group (the supervisor's SIGTERM, Ctrl+C) leave the analysis running for the worker's
shutdown to let it finish or hand its job back; the supervisor's SIGKILL of the group kills the worker,
and the parent-death signal then the child.

Which failures are permanent (see :mod:`app.jobs.runner`): running out of the memory limit is, because
the address space an analysis needs depends on the trip and the configuration only, so the same job
needs it again. A time-out is retried (after the back-off, until ``job_max_attempts``): the time an
analysis takes also depends on how loaded the machine is. A child that died otherwise (killed from
outside, e.g. by the kernel's out-of-memory killer) is retried too.
"""

from __future__ import annotations

import argparse
import logging
import os
import pickle
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from typing import Any, Callable

from liftcore.progress import reporting

#: ``(stage, done, total)`` of a long stage of an analysis (``liftcore.progress``)
ProgressCallback = Callable[[str, int, int], None]

log = logging.getLogger(__name__)

#: between SIGTERM and SIGKILL of a child past its time limit
KILL_GRACE_S = 2.0
#: how long a new child may take to import the analysis and warm up before the job counts as failed
START_TIMEOUT_S = 600.0


class AnalysisStopped(Exception):
    """The analysis' process was stopped or died; ``str()`` is the client's sentence."""


class AnalysisTimedOut(AnalysisStopped, TimeoutError):
    """Past ``job_timeout_s`` (a TimeoutError: transient, retried)."""


class AnalysisOutOfMemory(AnalysisStopped):
    """Needed more than ``job_memory_mb`` (permanent)."""


class AnalysisProcessDied(AnalysisStopped, ChildProcessError):
    """The child died without an answer (transient)."""


def analyse_request(fn, request: dict[str, Any]):
    """Read and parse the trip named by ``request`` (see :func:`app.jobs.trip_analysis.analysis_request`)
    and run ``fn`` on it against the request's twin version (:func:`app.jobs.analysis.for_this_trip`):
    what the child does per job (and a worker thread, without a child). Returns ``(result, what was
    done for the twin)``."""
    from liftcore.trip.codecs import read_trip_bytes

    with open(request["path"], "rb") as fh:
        data = fh.read()
    trip_log = read_trip_bytes(data, request["fmt"], meta=request["meta"], limits=request["limits"])
    del data
    from app.jobs.analysis import for_this_trip

    trip_log, trip_twin, twin_info = for_this_trip(trip_log, request.get("twin"), request["twin_version"])
    config = request["config"] if trip_twin is None else trip_twin.configure(request["config"])
    return fn(trip_log, config), twin_info


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling, else a RuntimeError with its type and message."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - any unpicklable exception
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _child_main(argv: list[str] | None = None) -> None:
    """``python -m app.jobs.analysis_process --fd N ...``: serve analyses over the socket ``N``."""
    from app.jobs.supervisor import die_with_parent

    p = argparse.ArgumentParser(prog="python -m app.jobs.analysis_process")
    p.add_argument("--fd", type=int, required=True)
    p.add_argument("--parent-pid", type=int, required=True)
    p.add_argument("--memory-mb", type=int, required=True)
    p.add_argument("--analysis", default=None)
    p.add_argument("--warmup", action="store_true")
    args = p.parse_args(argv)
    conn = Connection(args.fd)
    die_with_parent(signal.SIGKILL)
    if os.getppid() != args.parent_pid:  # the worker died before prctl
        os._exit(0)
    limit = args.memory_mb * 1024 * 1024
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    from app.jobs.analysis import resolve_analysis

    fn, _ = resolve_analysis(args.analysis)
    if args.warmup:
        from app.jobs.analysis import warmup as _warmup

        _warmup()
    conn.send(("ready", os.getpid()))
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):  # the worker closed its end: nothing more to do
            os._exit(0)
        def progress(stage: str, done: int, total: int) -> None:
            # a long stage's progress goes to the worker before the reply (see AnalysisProcess.run)
            conn.send(("progress", {"stage": stage, "done": int(done), "total": int(total)}))

        try:
            with reporting(progress):
                reply = ("ok", analyse_request(fn, request))
        except MemoryError:
            reply = ("memory", None)
        except BaseException as exc:  # noqa: BLE001 - everything goes back to the worker
            reply = ("error", _portable(exc))
        try:
            conn.send(reply)
        except MemoryError:
            reply = ("memory", None)
            conn.send(reply)
        if reply[0] == "memory":  # its heap may be fragmented or half-freed: start afresh next time
            os._exit(0)


class AnalysisProcess:
    """One child (see the module docstring); used by one thread at a time."""

    def __init__(self, spec: str | None, memory_mb: int, warmup: bool):
        from app.jobs.supervisor import spawn

        self.memory_mb = memory_mb
        ours, theirs = socket.socketpair()
        argv = [sys.executable, "-m", "app.jobs.analysis_process", "--fd", str(theirs.fileno()),
                "--parent-pid", str(os.getpid()), "--memory-mb", str(memory_mb)]
        argv += ["--analysis", spec] if spec else []
        argv += ["--warmup"] if warmup else []
        # A plain subprocess (not multiprocessing: no resource-tracker process to outlive the worker),
        # in a process group of its own (spawn): a signal to the worker's group (the supervisor's
        # SIGTERM, a terminal's Ctrl+C) is the worker's to act on (finish or hand back).
        self.proc = spawn(argv, dict(os.environ), pass_fds=[theirs.fileno()])
        theirs.close()
        self.conn = Connection(ours.detach())
        self.ready = False
        self.usable = True

    @property
    def pid(self) -> int | None:
        return self.proc.pid

    def _died(self, when: str) -> AnalysisProcessDied:
        self.usable = False
        code = self._reap()
        how = f"was killed by {signal.Signals(-code).name}" if code is not None and code < 0 \
            else f"exited with status {code}"
        hint = " (possibly the kernel's out-of-memory killer)" if code == -signal.SIGKILL else ""
        return AnalysisProcessDied(f"the analysis process {how}{hint} {when}.")

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> None:
        if self.ready:
            return
        if not self.conn.poll(timeout_s):
            self.stop()
            raise AnalysisProcessDied(f"the analysis process did not start within {timeout_s:g} s.")
        try:
            kind, _ = self.conn.recv()
        except (EOFError, OSError):
            raise self._died("while starting (is LIFTMON_JOB_MEMORY_MB too small for the analysis' "
                             "imports?)") from None
        self.ready = kind == "ready"

    def run(self, request: dict[str, Any], timeout_s: float, on_progress: ProgressCallback | None = None):
        """The analysis' result; raises what the analysis raised, or an :class:`AnalysisStopped`.
        ``on_progress(stage, done, total)`` hears the long stages the child reports on the way."""
        self.wait_ready()
        try:
            self.conn.send(request)
        except OSError:  # it died while idle
            raise self._died("before the analysis") from None
        deadline = time.monotonic() + timeout_s
        while True:
            if not self.conn.poll(max(0.0, deadline - time.monotonic())):
                self.stop()
                raise AnalysisTimedOut(f"the analysis ran past its time limit (LIFTMON_JOB_TIMEOUT_S = "
                                       f"{timeout_s:g} s) and was stopped.")
            try:
                kind, payload = self.conn.recv()
            except (EOFError, OSError):
                raise self._died("during the analysis") from None
            if kind != "progress":
                break
            if on_progress is not None:
                on_progress(payload["stage"], payload["done"], payload["total"])
        if kind == "memory":
            self.usable = False
            self._reap()
            raise AnalysisOutOfMemory(f"the analysis needed more memory than its limit (LIFTMON_JOB_MEMORY_MB = "
                                      f"{self.memory_mb}) and was stopped.")
        if kind == "error":
            raise payload
        return payload

    def alive(self) -> bool:
        return self.proc.poll() is None

    def _reap(self, timeout_s: float = 5.0) -> int | None:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after the grace; returns once the child is gone."""
        self.usable = False
        if self.alive():
            self.proc.terminate()
            self._reap(KILL_GRACE_S)
        self.conn.close()

    def kill(self) -> None:
        self.usable = False
        if self.alive():
            self.proc.kill()
        self._reap()


class AnalysisPool:
    """Idle children, one per worker thread at most; a thread borrows one per job."""

    def __init__(self, spec: str | None, memory_mb: int, warmup: bool):
        self.spec, self.memory_mb, self.warmup = spec, memory_mb, warmup
        self._idle: list[AnalysisProcess] = []
        self._all: set[AnalysisProcess] = set()  # idle and lent out
        self._lock = threading.Lock()
        self.started = 0  # children started so far (a test and the log read it)

    def _new(self) -> AnalysisProcess:
        self.started += 1
        child = AnalysisProcess(self.spec, self.memory_mb, self.warmup)
        self._all.add(child)
        return child

    def prestart(self, n: int) -> None:
        """Start ``n`` children now (they warm up in parallel while the worker starts)."""
        with self._lock:
            self._idle.extend(self._new() for _ in range(n - len(self._idle)))

    def wait_ready(self) -> None:
        """Until every idle child has started and warmed up; one that cannot start is dropped (the
        next job starts another and, should that fail too, fails with the reason)."""
        with self._lock:
            idle = list(self._idle)
        for child in idle:
            try:
                child.wait_ready()
            except AnalysisProcessDied as exc:
                log.error("analysis process pid %s: %s", child.pid, exc)
                with self._lock:
                    self._idle.remove(child)
                    self._all.discard(child)

    def run(self, request: dict[str, Any], timeout_s: float, on_progress: ProgressCallback | None = None):
        with self._lock:
            while self._idle and not self._idle[-1].alive():  # died while idle (killed from outside)
                self._all.discard(self._idle.pop())
            child = self._idle.pop() if self._idle else self._new()
        t0 = time.monotonic()
        try:
            return child.run(request, timeout_s, on_progress)
        finally:
            if child.usable and child.alive():
                with self._lock:
                    self._idle.append(child)
            else:
                log.info("analysis process pid %s retired after %.1f s", child.pid, time.monotonic() - t0)
                child.stop()
                with self._lock:
                    self._all.discard(child)

    def close(self) -> None:
        with self._lock:
            idle, self._idle = self._idle, []
        for child in idle:
            child.stop()
            self._all.discard(child)

    def kill_all(self) -> None:
        """SIGKILL every child, busy ones included, and reap them (the worker's shutdown, once its jobs
        are handed back: what they compute would be discarded anyway)."""
        with self._lock:
            children, self._idle = list(self._all), []
        for child in children:
            child.kill()


if __name__ == "__main__":
    _child_main()
