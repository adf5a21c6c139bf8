"""The seccomp filter of the FMU sandbox, compiled to BPF by libseccomp (through ctypes).

libseccomp (Debian's ``libseccomp2``, on every Debian and Ubuntu system as a dependency of apt
and systemd) resolves syscall names per architecture and writes the filter with its architecture
checks, which a hand-written BPF program would have to repeat; its C API is stable since 2.x, so
the handful of calls below is all the binding needed (the PyPI wrappers are unmaintained, and
Debian's ``python3-seccomp`` exists only for the system interpreter).

The filter allows by default and denies what a model's code never needs and what would widen
its reach: new namespaces and mounts (a way out of the sandbox's view), tracing and reading other
processes' memory, kernel keyrings, BPF, perf, io_uring, module and clock changes, and every
socket family but AF_UNIX (the sandbox has no network; this makes "no network" hold even if a
namespace were misconfigured). Denied calls fail with EPERM (``clone3`` with ENOSYS, so the C
library falls back to ``clone``, whose flags can be checked). A syscall from another ABI (i386's
``int 0x80``, x32) kills the process: libseccomp's default for a foreign architecture.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import functools
import os
import tempfile


class SeccompUnavailable(RuntimeError):
    """libseccomp is not installed, or refused the filter (the message says which)."""


SCMP_ACT_ALLOW = 0x7FFF0000


def _errno(code: int) -> int:
    return 0x00050000 | (code & 0x0000FFFF)  # SCMP_ACT_ERRNO(code)


# enum scmp_compare
SCMP_CMP_NE = 1
SCMP_CMP_MASKED_EQ = 7

AF_UNIX = 1
TIOCSTI = 0x5412
TIOCLINUX = 0x541C
#: clone flags that make a new namespace
CLONE_NAMESPACE_FLAGS = (0x00020000, 0x02000000, 0x04000000, 0x08000000, 0x10000000, 0x20000000, 0x40000000)

#: denied outright (EPERM); names unknown on this architecture are skipped
DENIED = (
    # the sandbox's own walls: namespaces, mounts, root changes
    "unshare", "setns", "mount", "umount", "umount2", "pivot_root", "chroot", "open_tree", "move_mount",
    "fsopen", "fsconfig", "fsmount", "fspick", "mount_setattr",
    # other processes: tracing, their memory, their descriptors, comparing them
    "ptrace", "process_vm_readv", "process_vm_writev", "kcmp", "pidfd_getfd",
    # kernel interfaces a model never needs and that carry most kernel exploits
    "bpf", "perf_event_open", "userfaultfd", "io_uring_setup", "io_uring_enter", "io_uring_register",
    "add_key", "keyctl", "request_key", "open_by_handle_at", "name_to_handle_at", "fanotify_init",
    "lookup_dcookie", "quotactl", "uselib", "personality", "syslog", "vhangup",
    # the machine: modules, reboot, swap, clocks, names, port I/O, accounting
    "init_module", "finit_module", "delete_module", "kexec_load", "kexec_file_load", "reboot", "swapon",
    "swapoff", "settimeofday", "clock_settime", "clock_adjtime", "adjtimex", "sethostname", "setdomainname",
    "iopl", "ioperm", "acct", "nfsservctl",
)


class _ArgCmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int), ("datum_a", ctypes.c_uint64),
                ("datum_b", ctypes.c_uint64)]


@functools.lru_cache(maxsize=1)
def _lib():
    name = ctypes.util.find_library("seccomp") or "libseccomp.so.2"
    try:
        lib = ctypes.CDLL(name, use_errno=True)
    except OSError:
        raise SeccompUnavailable("libseccomp is not installed (Debian: apt-get install libseccomp2)") from None
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_release.argtypes = [ctypes.c_void_p]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_syscall_resolve_name.restype = ctypes.c_int
    lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint,
                                           ctypes.POINTER(_ArgCmp)]
    lib.seccomp_rule_add_array.restype = ctypes.c_int
    lib.seccomp_export_bpf.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.seccomp_export_bpf.restype = ctypes.c_int
    return lib


def _add(lib, ctx, action: int, name: str, *cmps: tuple[int, int, int, int]) -> None:
    nr = lib.seccomp_syscall_resolve_name(name.encode())
    if nr < 0:  # __NR_SCMP_ERROR: not a syscall on this architecture
        return
    args = (_ArgCmp * len(cmps))(*[_ArgCmp(*c) for c in cmps]) if cmps else None
    rc = lib.seccomp_rule_add_array(ctx, action, nr, len(cmps), args)
    if rc < 0 and -rc != errno.EEXIST:
        raise SeccompUnavailable(f"libseccomp refused the rule for {name}: {os.strerror(-rc)}")


@functools.lru_cache(maxsize=1)
def filter_bpf() -> bytes:
    """The sandbox's filter as a BPF program for this machine's architecture (what bwrap's
    ``--seccomp FD`` loads)."""
    lib = _lib()
    ctx = lib.seccomp_init(SCMP_ACT_ALLOW)
    if not ctx:
        raise SeccompUnavailable("seccomp_init failed")
    try:
        eperm = _errno(errno.EPERM)
        for name in DENIED:
            _add(lib, ctx, eperm, name)
        _add(lib, ctx, _errno(errno.ENOSYS), "clone3")  # its flags sit in memory: no filter can read them
        for flag in CLONE_NAMESPACE_FLAGS:
            _add(lib, ctx, eperm, "clone", (0, SCMP_CMP_MASKED_EQ, flag, flag))
        _add(lib, ctx, eperm, "socket", (0, SCMP_CMP_NE, AF_UNIX, 0))
        _add(lib, ctx, eperm, "socketpair", (0, SCMP_CMP_NE, AF_UNIX, 0))
        for request in (TIOCSTI, TIOCLINUX):  # typing into a terminal the sandbox shares
            _add(lib, ctx, eperm, "ioctl", (1, SCMP_CMP_MASKED_EQ, 0xFFFFFFFF, request))
        with tempfile.TemporaryFile() as fh:
            rc = lib.seccomp_export_bpf(ctx, fh.fileno())
            if rc < 0:
                raise SeccompUnavailable(f"seccomp_export_bpf failed: {os.strerror(-rc)}")
            fh.seek(0)
            return fh.read()
    finally:
        lib.seccomp_release(ctx)
