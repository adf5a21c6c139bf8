"""Finding the processes of a service under test, from /proc (Linux): by session id, and by an
environment entry unique to the test, so that a child re-parented to init (an orphan) is found too."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path


def _stat(pid: str) -> tuple[str, int, int] | None:
    """(state, ppid, session id) of a process from /proc/<pid>/stat (the command may hold spaces)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()
    return fields[0], int(fields[1]), int(fields[3])


def service_processes(session_id: int, env_entry: str) -> list[int]:
    """Live (not zombie) processes in session ``session_id`` or with ``env_entry`` ('NAME=value')
    in their environment; never this process."""
    found = []
    needle = env_entry.encode()
    for pid in filter(str.isdigit, os.listdir("/proc")):
        st = _stat(pid)
        if st is None or st[0] == "Z" or int(pid) == os.getpid():
            continue
        if st[2] == session_id:
            found.append(int(pid))
            continue
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes()
        except OSError:
            continue
        if needle in env.split(b"\0"):
            found.append(int(pid))
    return found


def kill_all(pids: list[int]) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def wait_for(pred, timeout: float, what: str):
    """``pred()``'s first truthy value, polled every 0.1 s; AssertionError naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
