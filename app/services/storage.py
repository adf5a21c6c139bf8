"""Durable raw-file storage: temp file, fsync, rename into place, fsync the directory.

An upload arrives in pieces, so it is written as it comes (not through
:func:`liftcore.files.atomic_write`, which takes the whole content) and placed by :func:`place`; the
directory fsync is :func:`liftcore.files.fsync_dir`.

Each accepted upload owns its file, ``<sha256>-<random>.<ext>``: nothing else ever refers to it, so
when the database commit that would reference it fails, removing it can never take a file from
another trip (two trips may carry identical bytes, e.g. under different query ``trip_id`` s).
"""

from __future__ import annotations

import hashlib
import io
import os
import secrets
import tempfile
from pathlib import Path

from app.core.errors import PayloadTooLarge
from liftcore.files import fsync_dir

#: Bodies up to this size are received into memory and written to the temp file in one go by
#: :meth:`Upload.finish` (on a worker thread, where the write, the hash and the fsync run outside the
#: event loop); a larger body spills to the temp file as it arrives.
KEEP_IN_MEMORY = 8 * 1024 * 1024


class Upload:
    """A body being received, capped at ``cap`` bytes (PayloadTooLarge as soon as it is passed),
    then written to a temp file under ``tmp_dir``, hashed (SHA-256) and fsynced by :meth:`finish`."""

    def __init__(self, tmp_dir: Path, cap: int, keep_in_memory: int = KEEP_IN_MEMORY):
        self.tmp_dir = tmp_dir
        self.cap = cap
        self.keep_in_memory = keep_in_memory
        self.size = 0
        self.fh: io.FileIO | None = None
        self.path: Path | None = None
        self._sha = hashlib.sha256()
        self._chunks: list[bytes] | None = []
        self._data: bytes | None = None

    def _open(self) -> None:
        try:
            fd, name = tempfile.mkstemp(dir=self.tmp_dir, prefix="upload-", suffix=".part")
        except FileNotFoundError:
            self.tmp_dir.mkdir(parents=True, exist_ok=True)
            fd, name = tempfile.mkstemp(dir=self.tmp_dir, prefix="upload-", suffix=".part")
        self.fh = os.fdopen(fd, "wb", buffering=0)
        self.path = Path(name)

    def _write_file(self, data: bytes) -> None:
        assert self.fh is not None  # opened (_open) before anything is written
        self._sha.update(data)
        view = memoryview(data)
        while view:  # unbuffered file: write(2) may write less than asked
            view = view[self.fh.write(view):]

    def write(self, chunk: bytes) -> None:
        """Take the next chunk of the body (cheap: no disk access until the body is large)."""
        if not chunk:
            return
        self.size += len(chunk)
        if self.size > self.cap:
            raise PayloadTooLarge(f"trip upload exceeds the limit of {self.cap} bytes")
        if self._chunks is not None:
            self._chunks.append(chunk)
            if self.size <= self.keep_in_memory:
                return
            self._open()  # too large to keep: spill what came so far, write the rest as it comes
            for c in self._chunks:
                self._write_file(c)
            self._chunks = None
        else:
            self._write_file(chunk)

    @property
    def sha256(self) -> str:
        """The body's SHA-256 (hex); complete after :meth:`finish`."""
        return self._sha.hexdigest()

    def finish(self) -> None:
        """Write what is held in memory to the temp file, hash it, fsync and close the file."""
        if self.fh is None:
            self._open()
        if self._chunks is not None:
            self._data = self._chunks[0] if len(self._chunks) == 1 else b"".join(self._chunks)
            self._chunks = None
            self._write_file(self._data)
        assert self.fh is not None  # opened above
        os.fsync(self.fh.fileno())
        self.fh.close()

    def discard(self) -> None:
        """Close and remove the temp file, if it is still there (a no-op after :func:`place`)."""
        if self.fh is not None and not self.fh.closed:
            self.fh.close()
        if self.path is not None:
            self.path.unlink(missing_ok=True)
        self._chunks = self._data = None

    def read(self) -> bytes:
        """The whole body (from memory, or from the temp file when it spilled)."""
        if self._data is not None:
            return self._data
        if self._chunks is not None:
            # one copy of the body, not two: the chunks are dropped once joined
            self._data = self._chunks[0] if len(self._chunks) == 1 else b"".join(self._chunks)
            self._chunks = [self._data]
            return self._data
        assert self.fh is not None and self.path is not None  # spilled to the temp file
        self.fh.flush()
        return self.path.read_bytes()


def _mkdirs(d: Path, root: Path) -> None:
    """Create ``d`` (under ``root``) and fsync the parent of every directory created, so that the
    new directory entries survive a crash too."""
    if d.is_dir():
        return
    missing = []
    p = d
    while not p.is_dir():
        missing.append(p)
        p = p.parent
    for m in reversed(missing):
        try:
            m.mkdir()
        except FileExistsError:
            continue
        fsync_dir(m.parent)


def relpath_for(tenant_id: int, installation_id: int, sha256: str, ext: str) -> str:
    """A fresh storage path (relative to the trips dir) for one upload."""
    return f"{tenant_id}/{installation_id}/{sha256}-{secrets.token_hex(6)}.{ext}"


def place(upload: Upload, root: Path, relpath: str) -> Path:
    """Move the finished (fsynced) upload to ``root/relpath`` and fsync the directory: after this
    returns the file survives a crash. Returns the destination."""
    assert upload.path is not None  # finished: written to its temp file
    dest = root / relpath
    _mkdirs(dest.parent, root)
    os.replace(upload.path, dest)
    fsync_dir(dest.parent)
    return dest


def remove(path: Path) -> None:
    """Remove a placed file whose database rows were not committed, durably."""
    try:
        path.unlink()
    except FileNotFoundError:
        return
    fsync_dir(path.parent)


def quarantine(path: Path, root: Path, quarantine_dir: Path) -> bool:
    """Move a raw file under ``root`` to the same relative path under ``quarantine_dir`` (durably;
    a file of that name already there is kept and this one gets a suffix). False when the file
    went meanwhile (another sweeper moved it)."""
    dest = quarantine_dir / path.relative_to(root)
    _mkdirs(dest.parent, quarantine_dir)
    k = 0
    while dest.exists():
        k += 1
        dest = dest.with_name(f"{path.stem}.{k}{path.suffix}")
    try:
        os.replace(path, dest)
    except FileNotFoundError:
        return False
    fsync_dir(dest.parent)
    fsync_dir(path.parent)
    return True


def prepare_data_dir(data_dir: Path) -> None:
    """The data directory, readable by the service's user only (0700): raw trips, the database, the
    session key and the tenants' FMUs are nobody else's, the FMU sandbox's uid included."""
    data_dir.mkdir(parents=True, exist_ok=True)
    os.chmod(data_dir, 0o700)
