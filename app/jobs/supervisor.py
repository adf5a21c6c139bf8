"""The process tree of ``liftmon serve``, and how each of its processes stops.

``serve`` is one supervisor process: it runs the API (in a thread, or as ``--api-processes`` child
processes sharing one listening socket) and starts ``--workers`` worker processes
(``python -m app.cli worker``), restarting any that dies. On SIGTERM or SIGINT it shuts down in order,
within ``shutdown_timeout_s``:

1. stop accepting requests (the API closes its socket; requests in flight may complete);
2. ask every worker to stop (SIGTERM): it takes no new job, lets its running job finish, and hands
   back (:func:`app.jobs.runner.hand_back`) what has not finished shortly before the bound;
3. at the bound, kill (SIGKILL, by process group) whatever is still running;
4. exit 0.

Children never outlive the supervisor, however it dies (SIGKILL and the OOM killer included): each
child asks the kernel for a parent-death signal (:func:`die_with_parent`, Linux ``prctl``) and also
checks that its parent is still the supervisor (:class:`ParentWatch`, every second, for other
systems and for the race before ``prctl``). A worker that finds itself orphaned hands its jobs back at
once and exits, so the restarted service (or another worker) claims them: done once, never twice.

Every child runs in its own process group, so a terminal's Ctrl+C reaches only the supervisor (which
then stops the children in order), and killing a child's group also takes anything it started.
Any other process the service starts should do the same: start through :func:`spawn` with
``supervisor_pid`` in its arguments and call :func:`die_with_parent` and :class:`ParentWatch` first
thing. A worker's analysis processes (:mod:`app.jobs.analysis_process`) are the worker's children, each
in a group of its own, and end with their worker (parent-death SIGKILL).
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NoReturn

from app.core.settings import Settings

if TYPE_CHECKING:
    import uvicorn

log = logging.getLogger("liftmon.supervisor")

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


# -- the child's side -------------------------------------------------------------------------------------

def die_with_parent(sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux ``PR_SET_PDEATHSIG``).

    The "parent" is the *thread* that started this process, so the supervisor starts its children
    from its main thread, which lives as long as the process. Returns False where unsupported; the
    :class:`ParentWatch` poll covers that case.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            log.warning("prctl(PR_SET_PDEATHSIG) failed: %s", os.strerror(ctypes.get_errno()))
            return False
    except (OSError, AttributeError) as exc:
        log.warning("prctl unavailable (%s); relying on the parent-liveness check", exc)
        return False
    return True


@dataclass
class ParentWatch:
    """Is the process that started us still our parent? (An orphan is re-parented to init or a
    subreaper, so ``getppid()`` changes the moment the supervisor dies.)"""

    supervisor_pid: int

    def orphaned(self) -> bool:
        return os.getppid() != self.supervisor_pid

    def start_thread(self, on_orphan: Callable[[], None], interval_s: float = 1.0) -> threading.Thread:
        """Poll in a daemon thread and call ``on_orphan`` once (for processes whose main thread is busy)."""
        def watch() -> None:
            while not self.orphaned():
                time.sleep(interval_s)
            log.warning("supervisor (pid %s) is gone; stopping", self.supervisor_pid)
            on_orphan()

        t = threading.Thread(target=watch, daemon=True, name="parent-watch")
        t.start()
        return t


def attach_to_supervisor(supervisor_pid: int | None) -> ParentWatch | None:
    """What a child does first: parent-death signal, then the check that closes the race with a
    supervisor that died before ``prctl`` (then the caller should exit at once)."""
    if not supervisor_pid:
        return None
    die_with_parent()
    return ParentWatch(supervisor_pid)


def exit_process(status: int) -> NoReturn:
    """End a service process once its shutdown is done: flush the logs and leave without the
    interpreter's teardown, which for a process that loaded numba/llvmlite and numpy takes seconds
    on a loaded machine (measured 1-6 s on 2 busy cores) and would eat into the shutdown bound."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(status)


# -- the supervisor's side --------------------------------------------------------------------------------

def spawn(argv: Sequence[str], env: dict[str, str], pass_fds: Sequence[int] = ()) -> subprocess.Popen:
    """Start a child in its own process group (``process_group=0``; no ``preexec_fn``, which is unsafe
    with threads); the child itself calls :func:`attach_to_supervisor`."""
    return subprocess.Popen(list(argv), env=env, process_group=0, pass_fds=tuple(pass_fds))


def kill_group(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    """Signal the child's process group; only while the child is not yet reaped (afterwards its pid,
    and so its group id, may belong to someone else)."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


@dataclass
class Child:
    role: str  # "worker" or "api"
    argv: list[str]
    proc: subprocess.Popen
    started: float = field(default_factory=time.monotonic)


class Supervisor:
    """``liftmon serve``: the API plus worker processes, and their shutdown (see the module docstring)."""

    RESTART_BACKOFF_S = 2.0  # a worker that dies at once is not restarted in a hot loop

    def __init__(self, settings: Settings, *, host: str, port: int, workers: int, api_processes: int,
                 shutdown_timeout_s: float, env: dict[str, str]):
        self.settings, self.host, self.port = settings, host, port
        self.n_workers, self.api_processes = workers, api_processes
        self.shutdown_timeout_s = shutdown_timeout_s
        self.env = {**env, "LIFTMON_SHUTDOWN_TIMEOUT_S": repr(shutdown_timeout_s)}
        self.children: list[Child] = []
        self.signalled = threading.Event()
        self.force = threading.Event()
        self.signal_name = ""
        self._server: uvicorn.Server | None = None  # when the API runs in this process
        self.log_config: dict | None = None  # app.core.logs' configuration, handed to uvicorn
        self._api_thread: threading.Thread | None = None
        self._sock: socket.socket | None = None

    # signals only record; the main thread does the work (it also started the children, see die_with_parent)
    def _on_signal(self, signum, frame) -> None:
        if self.signalled.is_set():
            self.force.set()  # a second signal: kill now
        self.signal_name = signal.Signals(signum).name
        self.signalled.set()

    def _worker_argv(self) -> list[str]:
        return [sys.executable, "-m", "app.cli", "worker", "--supervisor-pid", str(os.getpid()),
                "--shutdown-timeout", repr(self.shutdown_timeout_s)]

    def _spawn(self, role: str, argv: list[str], pass_fds: Sequence[int] = ()) -> Child:
        child = Child(role, argv, spawn(argv, self.env, pass_fds))
        log.info("started %s process pid %s", role, child.proc.pid)
        return child

    def _start_api(self) -> None:
        import uvicorn

        if self.api_processes == 1:
            config = uvicorn.Config("app.main:create_app", factory=True, host=self.host, port=self.port,
                                    log_level=self.settings.log_level, log_config=self.log_config,
                                    timeout_graceful_shutdown=max(1, int(self.shutdown_timeout_s * 0.8)))
            self._server = uvicorn.Server(config)
            # not the main thread: uvicorn then leaves the signal handlers to us
            self._api_thread = threading.Thread(target=self._server.run, name="api", daemon=True)
            self._api_thread.start()
            return
        sock = socket.socket(socket.AF_INET6 if ":" in self.host else socket.AF_INET)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self.host, self.port))
        sock.listen(2048)
        sock.set_inheritable(True)
        self._sock = sock
        argv = [sys.executable, "-m", "app.jobs.supervisor", "api", "--fd", str(sock.fileno()),
                "--supervisor-pid", str(os.getpid()), "--shutdown-timeout", repr(self.shutdown_timeout_s)]
        for _ in range(self.api_processes):
            self.children.append(self._spawn("api", argv, pass_fds=[sock.fileno()]))

    def _api_failed(self) -> bool:
        if self._api_thread is not None:
            return not self._api_thread.is_alive()
        return all(c.proc.poll() is not None for c in self.children if c.role == "api")

    def _keep_workers(self) -> None:
        for i, c in enumerate(self.children):
            if c.role != "worker" or c.proc.poll() is None:
                continue
            if time.monotonic() - c.started < self.RESTART_BACKOFF_S:
                continue
            log.warning("worker pid %s exited with %s; restarting", c.proc.pid, c.proc.returncode)
            self.children[i] = self._spawn("worker", c.argv)

    def run(self) -> int:
        """Start everything, supervise until a signal (or the API fails), then shut down. Exit status."""
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        status = 0
        try:
            self._start_api()
            for _ in range(self.n_workers):
                self.children.append(self._spawn("worker", self._worker_argv()))
            while not self.signalled.wait(0.5):
                if self._api_failed():
                    log.error("the API server stopped (see above); shutting down")
                    status = 1
                    break
                self._keep_workers()
        finally:
            self.shutdown()
            for s, h in previous.items():
                signal.signal(s, h)
        return status

    def shutdown(self) -> float:
        """Stop in order within ``shutdown_timeout_s``; returns the seconds it took."""
        t0 = time.monotonic()
        deadline = t0 + self.shutdown_timeout_s
        log.info("stopping (%s): API, then %d worker(s); at most %.0f s", self.signal_name or "API stopped",
                 sum(c.role == "worker" for c in self.children), self.shutdown_timeout_s)
        # 1. no new requests (uvicorn closes the socket at its next tick, 0.1 s)
        if self._server is not None:
            self._server.should_exit = True
        for c in self.children:
            if c.role == "api":
                kill_group(c.proc, signal.SIGTERM)
        if self._sock is not None:
            self._sock.close()
        # 2. workers finish or hand back their jobs
        for c in self.children:
            if c.role == "worker":
                kill_group(c.proc, signal.SIGTERM)
        # 3. wait up to the bound, then kill what is left
        while time.monotonic() < deadline and not self.force.is_set():
            api_done = self._api_thread is None or not self._api_thread.is_alive()
            if api_done and all(c.proc.poll() is not None for c in self.children):
                break
            time.sleep(0.05)
        killed = [c for c in self.children if c.proc.poll() is None]
        for c in killed:
            kill_group(c.proc, signal.SIGKILL)
        for c in self.children:
            c.proc.wait()
        if killed:
            log.warning("killed %s after %.1f s: %s", "at once" if self.force.is_set() else "at the bound",
                        time.monotonic() - t0, ", ".join(f"{c.role} pid {c.proc.pid}" for c in killed))
        if self._api_thread is not None and self._api_thread.is_alive():
            assert self._server is not None  # the API thread runs it
            self._server.force_exit = True
            self._api_thread.join(1.0)
        took = time.monotonic() - t0
        log.info("stopped in %.2f s", took)
        return took


def serve(settings: Settings, *, host: str, port: int, workers: int, api_processes: int,
          shutdown_timeout_s: float, env: dict[str, str], log_config: dict | None = None) -> int:
    sup = Supervisor(settings, host=host, port=port, workers=workers, api_processes=api_processes,
                     shutdown_timeout_s=shutdown_timeout_s, env=env)
    sup.log_config = log_config
    return sup.run()


# -- one API child process (--api-processes > 1) ----------------------------------------------------------

def _api_child(argv: Sequence[str] | None = None) -> int:
    """One of several API processes on the supervisor's listening socket (inherited as ``--fd``).
    uvicorn handles SIGTERM (stop accepting, finish requests, exit); an orphan stops the same way."""
    import argparse

    import uvicorn

    from app.core.settings import get_settings

    p = argparse.ArgumentParser(prog="python -m app.jobs.supervisor api")
    p.add_argument("role", choices=("api",))
    p.add_argument("--fd", type=int, required=True)
    p.add_argument("--supervisor-pid", type=int, required=True)
    p.add_argument("--shutdown-timeout", type=float, required=True)
    args = p.parse_args(argv)
    watch = attach_to_supervisor(args.supervisor_pid)
    assert watch is not None  # started by the supervisor, with its pid
    if watch.orphaned():
        return 0
    from app.core.logs import configure

    settings = get_settings()
    server = uvicorn.Server(uvicorn.Config("app.main:create_app", factory=True, fd=args.fd,
                                           log_level=settings.log_level,
                                           log_config=configure(settings.log_level, settings.log_format),
                                           timeout_graceful_shutdown=max(1, int(args.shutdown_timeout * 0.8))))

    def orphan() -> None:
        server.should_exit = True

    watch.start_thread(orphan)
    server.run()
    return 0


if __name__ == "__main__":
    sys.exit(_api_child())
