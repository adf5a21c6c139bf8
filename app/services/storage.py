"""Durable raw-file storage: temp file, fsync, rename into a content-addressed path, fsync the dir."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

from app.errors import PayloadTooLarge


class Upload:
    """A body being received into a temp file under ``tmp_dir``, hashed on the way, capped at ``cap``."""

    def __init__(self, tmp_dir: Path, cap: int):
        tmp_dir.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=tmp_dir, prefix="upload-", suffix=".part")
        self.fh = os.fdopen(fd, "wb")
        self.path = Path(name)
        self.cap = cap
        self.size = 0
        self._sha = hashlib.sha256()

    def write(self, chunk: bytes) -> None:
        self.size += len(chunk)
        if self.size > self.cap:
            raise PayloadTooLarge(f"trip upload exceeds the limit of {self.cap} bytes")
        self._sha.update(chunk)
        self.fh.write(chunk)

    @property
    def sha256(self) -> str:
        return self._sha.hexdigest()

    def finish(self) -> None:
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.fh.close()

    def discard(self) -> None:
        if not self.fh.closed:
            self.fh.close()
        self.path.unlink(missing_ok=True)

    def read(self) -> bytes:
        return self.path.read_bytes()


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit(upload: Upload, root: Path, relpath: str) -> bool:
    """Move the finished upload to ``root/relpath`` durably. Content-addressed paths make this
    idempotent: when the file already exists it holds the same bytes and the upload is dropped.
    Returns True when a new file was created."""
    dest = root / relpath
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists():
        upload.discard()
        return False
    os.replace(upload.path, dest)
    _fsync_dir(dest.parent)
    return True
