"""The sandbox every run of foreign code goes through: a tenant's FMU computes a twin and nothing else.

A user's FMU is native code. Each run of it (the upload's check, every trip analysis with it,
``liftmon fmu check``) is a Python child started by :func:`run_python` inside bubblewrap
(Debian's ``bubblewrap``, ``bwrap`` >= 0.10) with:

* **its own namespaces**: user, PID, mount, network, IPC, UTS and cgroup. It sees only the
  operating system's ``/usr`` (and the loader's cache), the Python environment and liftcore, all
  read-only, the files it was given (the FMU, its mapping) read-only, a private ``/tmp`` of
  ``Limits.tmp_mb`` (a size-limited tmpfs, gone with the run), and its own ``/proc`` and ``/dev``.
  Not the data directory, not the database, not another tenant's file, not the host's ``/tmp``.
  It talks to its caller through stdin, stdout and stderr only.
* **no network**: a network namespace with nothing but its own loopback (the service's port on
  the host's loopback is not there), and a seccomp filter that refuses every socket family but
  AF_UNIX (:mod:`liftcore.fmi.seccomp`), with namespace, mount, ptrace, BPF, keyring and similar
  calls.
* **an empty environment**: ``PATH``, ``HOME=/tmp``, a locale and single-threaded BLAS; never a
  ``LIFTMON_*`` value, a database URL or a token.
* **no new privileges** (bwrap sets ``PR_SET_NO_NEW_PRIVS`` before loading the filter), no
  capabilities, no further user namespaces (``--disable-userns``).
* **limits**: address space, CPU time, file size, open files and tasks (RLIMIT_NPROC, threads
  included), and the wall time; every process it started is gone when the run ends, because the
  PID namespace dies with its first process (a double-forked daemon included).
* **another user**: when the service runs as root, the sandbox runs as an unprivileged uid of its
  own (``SANDBOX_UID_BASE`` + a per-run offset), so it cannot signal or read the service's
  processes and files even by number; under a non-root service it runs as that user, but in its
  own user and PID namespaces, where no service process exists to be signalled or read.

Root needs one extra step: bwrap, started as the sandbox uid, cannot reach paths that only root
may traverse (a Python under ``/root``, the data directory at mode 0700). Those are bind-mounted,
in a private mount namespace of the starting child only (gone with it), onto an empty
world-traversable staging folder first, and bwrap binds them from there.

Where the sandbox cannot start (no bwrap, an old one, no libseccomp, user namespaces disabled),
:func:`availability` says why and what to enable; :func:`run_python` then raises
:class:`SandboxUnavailable` unless the caller passed ``unsandboxed=True`` (an operator's explicit
choice on a host they trust), which runs the child with the limits and the empty environment only.
"""

from __future__ import annotations

import ctypes
import functools
import os
import re
import selectors
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

#: the uids a root service runs its sandboxes as: base + (launcher pid % span), one per run
SANDBOX_UID_BASE = 200_000
SANDBOX_UID_SPAN = 50_000
#: the uid and gid the sandboxed code sees (nobody)
INSIDE_ID = 65534
#: bwrap's ``--size`` (a size-limited tmpfs) arrived in 0.10.0
MIN_BWRAP = (0, 10, 0)
#: where the files a run is given appear inside the sandbox
INPUTS = "/sandbox/in"

CLONE_NEWNS = 0x00020000
MS_RDONLY, MS_BIND, MS_REC, MS_PRIVATE, MS_REMOUNT = 1, 4096, 16384, 1 << 18, 32


class SandboxUnavailable(RuntimeError):
    """The sandbox cannot start on this host (the message says why and what to enable)."""


@dataclass(frozen=True)
class Limits:
    """What one sandboxed run may use."""

    timeout_s: float = 60.0  # wall time; the run is killed after it
    memory_mb: int = 2048  # address space (RLIMIT_AS)
    cpu_s: int | None = None  # CPU time (RLIMIT_CPU); default: the wall time + 5 s (the wall time speaks first)
    processes: int = 32  # tasks of the sandbox user, threads included (RLIMIT_NPROC)
    open_files: int = 256  # RLIMIT_NOFILE
    file_mb: int = 256  # the largest file it may write (RLIMIT_FSIZE)
    tmp_mb: int = 256  # its private /tmp (a tmpfs of this size)
    output_mb: int = 512  # what the caller reads of its stdout before it kills the run


@dataclass(frozen=True)
class Completed:
    """A finished run: exit status (negative: killed by that signal), its output, and why it was
    stopped if it was (``"timeout"``, ``"output"``), else None."""

    returncode: int
    stdout: bytes
    stderr: bytes
    stopped: str | None = None
    sandboxed: bool = True
    seconds: float = 0.0

    @property
    def signal(self) -> int | None:
        """The signal that ended the run's process, if one did (bwrap's PID 1 reports its child's
        death by signal N as exit status 128 + N)."""
        if self.returncode < 0:
            return -self.returncode
        if self.sandboxed and self.returncode > 128 and (self.returncode - 128) in signal.valid_signals():
            return self.returncode - 128
        return None


# --- can it run here? ---------------------------------------------------------------------------------

def _bwrap() -> str | None:
    return shutil.which("bwrap")


def _bwrap_version(path: str) -> tuple[int, ...] | None:
    try:
        out = subprocess.run([path, "--version"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.TimeoutExpired):
        return None
    m = re.search(r"(\d+)\.(\d+)(?:\.(\d+))?", out)
    return tuple(int(g or 0) for g in m.groups()) if m else None


@functools.lru_cache(maxsize=1)
def availability() -> str | None:
    """None when the sandbox works on this host, else why not and what to enable (checked once
    per process: bwrap, its version, libseccomp, and a real run of the interpreter inside)."""
    if not sys.platform.startswith("linux"):
        return f"the FMU sandbox needs Linux (namespaces, seccomp); this is {sys.platform}"
    path = _bwrap()
    if path is None:
        return ("the FMU sandbox needs bubblewrap (bwrap), which is not installed: "
                "apt-get install bubblewrap (Debian/Ubuntu), dnf install bubblewrap (Fedora)")
    version = _bwrap_version(path)
    if version is None or version < MIN_BWRAP:
        have = ".".join(map(str, version)) if version else "unknown"
        return (f"the FMU sandbox needs bubblewrap >= {'.'.join(map(str, MIN_BWRAP))} (for a size-limited "
                f"/tmp); {path} is version {have}")
    from liftcore.fmi import seccomp

    try:
        seccomp.filter_bpf()
    except seccomp.SeccompUnavailable as exc:
        return f"the FMU sandbox needs libseccomp: {exc}"
    try:
        done = _run([sys.executable, "-I", "-S", "-c", "print('ok')"], binds={}, stdin=None,
                    limits=Limits(timeout_s=30.0), probe=True)
    except OSError as exc:
        return f"the FMU sandbox could not start bwrap: {exc}"
    if done.returncode != 0 or done.stdout.strip() != b"ok":
        err = done.stderr.decode(errors="replace").strip().splitlines()
        why = err[-1] if err else f"exit status {done.returncode}"
        return (f"the FMU sandbox could not start ({why}): the host must allow user namespaces for "
                f"unprivileged users (sysctl kernel.unprivileged_userns_clone=1 where it exists, "
                f"user.max_user_namespaces > 0; on Ubuntu 24.04 and later also "
                f"kernel.apparmor_restrict_unprivileged_userns=0 or an AppArmor profile for bwrap; in a "
                f"container, a seccomp profile that allows clone/unshare of user namespaces)")
    return None


def require(unsandboxed: bool = False) -> None:
    """Raise :class:`SandboxUnavailable` unless the sandbox works here or ``unsandboxed`` was chosen."""
    problem = availability()
    if problem is not None and not unsandboxed:
        raise SandboxUnavailable(problem + "; FMU twins are refused until it works (or the operator "
                                 "allows unsandboxed FMU runs on a host they trust)")


# --- the run -------------------------------------------------------------------------------------------

#: the sandboxed interpreter's first code: liftcore's folder on the path, then :func:`_main`
_BOOT = "import sys; sys.path.insert(0, sys.argv[1]); from liftcore.fmi.sandbox import _main; _main(sys.argv[2:])"


def _liftcore_dir() -> str:
    import liftcore

    return os.path.realpath(Path(liftcore.__file__).parent)


def _python_paths() -> list[str]:
    """What the child interpreter needs to import liftcore, numpy and fmpy, and nothing else
    (not the working directory, not the repository: only the liftcore package of a source install)."""
    paths = [os.path.realpath(sys.base_prefix), os.path.realpath(sys.prefix), _liftcore_dir()]
    out: list[str] = []
    for p in paths:
        if not any(p == q or p.startswith(q.rstrip("/") + "/") for q in out):
            out = [q for q in out if not q.startswith(p.rstrip("/") + "/")] + [p]
    return out


def _others_can_reach(path: str) -> bool:
    """Whether a user with no rights but 'others' can traverse to ``path`` and read it."""
    p = Path(path)
    for parent in reversed(p.parents):
        try:
            if not os.stat(parent).st_mode & 0o001:
                return False
        except OSError:
            return False
    try:
        mode = os.stat(p).st_mode
    except OSError:
        return False
    need = 0o005 if p.is_dir() else 0o004
    return (mode & need) == need


def _environment() -> dict[str, str]:
    return {"PATH": "/usr/local/bin:/usr/bin:/bin", "HOME": "/tmp", "TMPDIR": "/tmp", "LANG": "C.UTF-8",
            "PYTHONDONTWRITEBYTECODE": "1", "PYTHONHASHSEED": "0", "OPENBLAS_NUM_THREADS": "1",
            "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1",
            "NUMBA_CACHE_DIR": "/tmp/numba"}


def _system_binds() -> list[str]:
    """The operating system's read-only part: /usr, the loader's cache, and /lib, /lib64, /bin,
    /sbin as the host has them (symlinks into /usr on merged-/usr systems)."""
    args: list[str] = ["--ro-bind", "/usr", "/usr"]
    for top in ("/lib", "/lib64", "/lib32", "/libx32", "/bin", "/sbin"):
        if os.path.islink(top):
            args += ["--symlink", os.readlink(top), top]
        elif os.path.isdir(top):
            args += ["--ro-bind", top, top]
    for f in ("/etc/ld.so.cache", "/etc/ld.so.conf", "/etc/localtime"):
        if os.path.exists(f):
            args += ["--ro-bind", f, f]
    if os.path.isdir("/etc/ld.so.conf.d"):
        args += ["--ro-bind", "/etc/ld.so.conf.d", "/etc/ld.so.conf.d"]
    return args


def _rlimits(limits: Limits) -> list[tuple[int, int]]:
    import resource

    cpu = int(limits.cpu_s if limits.cpu_s is not None else int(limits.timeout_s + 0.999) + 5)
    return [(resource.RLIMIT_AS, int(limits.memory_mb) << 20), (resource.RLIMIT_CPU, cpu),
            (resource.RLIMIT_FSIZE, int(limits.file_mb) << 20), (resource.RLIMIT_NOFILE, int(limits.open_files)),
            (resource.RLIMIT_CORE, 0)]


def _libc():
    return ctypes.CDLL(None, use_errno=True)


def _preexec(rlimits, stage: list[tuple[bytes, bytes]], uid: int | None):
    """In the child, between fork and exec of bwrap: its own session; as root, the staging binds
    in a private mount namespace, then the sandbox's uid; the limits."""
    import resource

    libc = _libc() if stage else None

    def run():
        os.setsid()
        if stage:
            if libc.unshare(CLONE_NEWNS) != 0:
                os._exit(121)
            if libc.mount(b"none", b"/", None, MS_REC | MS_PRIVATE, None) != 0:
                os._exit(122)
            for src, dst in stage:
                if libc.mount(src, dst, None, MS_BIND | MS_REC, None) != 0:
                    os._exit(123)
                libc.mount(b"none", dst, None, MS_REMOUNT | MS_BIND | MS_RDONLY, None)
        for which, value in rlimits:
            resource.setrlimit(which, (value, value))
        if uid is not None:
            os.setgroups([])
            os.setgid(uid)
            os.setuid(uid)
    return run


def _bwrap_args(binds: dict[str, str], sources: dict[str, str], limits: Limits, seccomp_fd: int | None) -> list[str]:
    args = [_bwrap() or "bwrap", "--unshare-all", "--unshare-user", "--disable-userns",
            "--uid", str(INSIDE_ID), "--gid", str(INSIDE_ID), "--hostname", "sandbox",
            "--die-with-parent", "--new-session", "--clearenv"]
    for k, v in _environment().items():
        args += ["--setenv", k, v]
    # its private /tmp first: a Python environment or source tree that lives under the host's /tmp
    # is bound on top of it, not hidden by it
    args += ["--size", str(int(limits.tmp_mb) << 20), "--perms", "1777", "--tmpfs", "/tmp"]
    args += _system_binds()
    for inside in _python_paths():
        args += ["--ro-bind", sources.get(inside, inside), inside]
    for inside, host in binds.items():
        args += ["--ro-bind", sources.get(host, host), inside]
    # the root (bwrap's tmpfs holding the mount points) and /dev read-only: the sized /tmp is the
    # only place it can write, so neither disk nor memory fills through files
    args += ["--proc", "/proc", "--dev", "/dev", "--remount-ro", "/dev", "--remount-ro", "/", "--chdir", "/tmp"]
    if seccomp_fd is not None:
        args += ["--seccomp", str(seccomp_fd)]
    return args + ["--"]


def _collect(proc: subprocess.Popen, stdin: bytes | None, timeout_s: float, max_out: int) -> tuple[bytes, bytes, str | None]:
    """stdin written, stdout and stderr read (stderr's last 64 kB), within the wall time and the
    output cap; the run's process group killed when either is exceeded."""
    sel = selectors.DefaultSelector()
    out, err = bytearray(), bytearray()
    pending = memoryview(stdin or b"")
    if proc.stdin is not None:
        if pending:
            os.set_blocking(proc.stdin.fileno(), False)
            sel.register(proc.stdin, selectors.EVENT_WRITE)
        else:
            proc.stdin.close()
    assert proc.stdout is not None and proc.stderr is not None  # the run's Popen pipes both
    sel.register(proc.stdout, selectors.EVENT_READ)
    sel.register(proc.stderr, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    stopped = None
    while sel.get_map():
        left = deadline - time.monotonic()
        if left <= 0:
            stopped = "timeout"
            break
        for key, _ in sel.select(min(left, 1.0)):
            if key.fileobj is proc.stdin:
                try:
                    n = os.write(key.fd, pending[:65536])
                except (BrokenPipeError, BlockingIOError) as exc:
                    if isinstance(exc, BlockingIOError):
                        continue
                    n = len(pending)
                pending = pending[n:]
                if not pending:
                    sel.unregister(proc.stdin)
                    proc.stdin.close()
                continue
            chunk = os.read(key.fd, 1 << 16)
            if not chunk:
                sel.unregister(key.fileobj)
                continue
            if key.fileobj is proc.stdout:
                out += chunk
                if len(out) > max_out:
                    stopped = "output"
            else:
                err += chunk
                if len(err) > 1 << 16:
                    del err[: len(err) - (1 << 16)]
        if stopped:
            break
    if stopped:
        _kill(proc)
    sel.close()
    return bytes(out), bytes(err), stopped


def _kill(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # bwrap's session; the PID namespace dies with it
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.kill()
    except ProcessLookupError:
        pass


def _run(argv: list[str], *, binds: dict[str, str], stdin: bytes | None, limits: Limits,
         unsandboxed: bool = False, probe: bool = False) -> Completed:
    t0 = time.perf_counter()
    rlimits = _rlimits(limits)
    root = os.geteuid() == 0
    staging = None
    seccomp_fd = None
    pass_fds: tuple[int, ...] = ()
    try:
        if unsandboxed:
            cmd = list(argv)
            preexec = _preexec(rlimits, [], None)
            env = _environment()
            env.pop("NUMBA_CACHE_DIR")
        else:
            from liftcore.fmi import seccomp

            sources: dict[str, str] = {}
            stage: list[tuple[bytes, bytes]] = []
            uid = None
            if root:
                uid = SANDBOX_UID_BASE + os.getpid() % SANDBOX_UID_SPAN
                staging = tempfile.mkdtemp(prefix="liftmon-sandbox-")
                os.chmod(staging, 0o711)
                for i, host in enumerate(sorted(set(_python_paths()) | set(binds.values()))):
                    if _others_can_reach(host):
                        continue
                    dst = os.path.join(staging, str(i))
                    sources[host] = dst
                    if os.path.isdir(host):
                        os.mkdir(dst)
                    elif not os.stat(host).st_mode & 0o004:  # a file only its owner reads: a copy
                        shutil.copyfile(host, dst)
                        os.chmod(dst, 0o444)
                        continue
                    else:
                        open(dst, "wb").close()
                    stage.append((host.encode(), dst.encode()))
            seccomp_fd = os.memfd_create("liftmon-seccomp", 0)
            os.write(seccomp_fd, seccomp.filter_bpf())
            os.lseek(seccomp_fd, 0, os.SEEK_SET)
            pass_fds = (seccomp_fd,)
            cmd = _bwrap_args(binds, sources, limits, seccomp_fd) + list(argv)
            preexec = _preexec(rlimits, stage, uid)
            env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin")}  # for bwrap itself; --clearenv inside
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                env=env, preexec_fn=preexec, pass_fds=pass_fds, close_fds=True)
        try:
            out, err, stopped = _collect(proc, stdin, limits.timeout_s, int(limits.output_mb) << 20)
        finally:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                _kill(proc)
                proc.wait()
        return Completed(proc.returncode, out, err, stopped, not unsandboxed, time.perf_counter() - t0)
    finally:
        if seccomp_fd is not None:
            os.close(seccomp_fd)
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)


def run_python(module: str, args: list[str], *, files: Mapping[str, str | os.PathLike] | None = None,
               stdin: bytes | None = None, limits: Limits = Limits(), unsandboxed: bool = False) -> Completed:
    """``python -m MODULE ARGS`` in the sandbox. ``files`` maps a name to a host file (or folder)
    that appears read-only at ``INPUTS/name`` inside (:func:`inside`); everything else the child
    gets through ``stdin`` and gives through its stdout and stderr.

    Raises :class:`SandboxUnavailable` where the sandbox cannot start, unless ``unsandboxed``."""
    require(unsandboxed)
    unsandboxed = unsandboxed and availability() is not None
    binds: dict[str, str] = {}
    for name, host in (files or {}).items():
        if "/" in name or name in ("", ".", ".."):
            raise ValueError(f"a sandbox file name must be a plain name, got {name!r}")
        host = os.path.realpath(host)
        if not os.path.exists(host):
            raise FileNotFoundError(host)
        binds[f"{INPUTS}/{name}"] = host
    if unsandboxed:  # no mount namespace: the child reads the host paths themselves
        args = [binds.get(a, a) for a in args]
    # the child imports the very liftcore its caller runs (a source tree on sys.path, not only an
    # installed one): its folder goes first on the child's path (isolated mode ignores PYTHONPATH)
    root = os.path.dirname(_liftcore_dir())
    argv = [sys.executable, "-I", "-c", _BOOT, root, str(int(limits.processes)), module, *args]
    return _run(argv, binds=binds, stdin=stdin, limits=limits, unsandboxed=unsandboxed)


def inside(name: str) -> str:
    """Where the file given to :func:`run_python` as ``files[name]`` is, inside the sandbox."""
    return f"{INPUTS}/{name}"


def _main(argv: list[str]) -> None:
    """The sandbox's first Python code (trusted, before any foreign code loads): the task limit,
    counted in the sandbox's own user namespace, then the module."""
    import resource
    import runpy

    processes, module, rest = int(argv[0]), argv[1], argv[2:]
    resource.setrlimit(resource.RLIMIT_NPROC, (processes, processes))
    sys.argv = [module, *rest]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


