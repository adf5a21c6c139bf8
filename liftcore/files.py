"""Writing files all-or-nothing: the one helper every file the project writes goes through (trip
logs, study pairs and reports, the generated-code cache, FMU binaries, the JSON Schema).

A write goes to a temporary file in the target's directory (so the final ``os.replace`` is an
atomic rename on one filesystem), is flushed and fsynced, replaces the target, and the directory
is fsynced so the rename itself survives a crash. A reader never sees a half-written file, a
concurrent writer of the same content never corrupts it, and on any exception the target is
untouched and the temporary file removed.
"""

from __future__ import annotations

import errno
import json
import os
import tempfile
from pathlib import Path
from typing import IO, Any, Callable


def fsync_dir(directory: str | os.PathLike[str]) -> None:
    """fsync a directory (makes a rename or a new entry in it durable); a no-op where the platform
    has no directory descriptors or the filesystem does not sync directories. An I/O error raises."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], object]) -> Path:
    """Write ``path`` via ``write(fh)`` (a binary file object; what it returns is ignored) all-or-nothing;
    returns the path.

    New files get mode 0o644 (the temporary file is created 0o600); a replaced file keeps its mode.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    fd, tmp_name = tempfile.mkstemp(dir=directory, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        try:
            mode = os.stat(target).st_mode & 0o7777
        except FileNotFoundError:
            mode = 0o644
        os.chmod(tmp_name, mode)
        os.replace(tmp_name, target)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(directory)
    return target


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 1,
                      default: Callable[[Any], Any] | None = float) -> Path:
    """JSON of ``obj``; ``default=float`` writes numpy scalars as numbers."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, default=default))
