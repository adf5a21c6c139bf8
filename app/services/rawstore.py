"""Where raw trip files live: the local data directory (the embedded default) or an S3-compatible
object store (``LIFTMON_STORAGE_URL=s3://bucket/prefix``).

Keys are the trips' ``storage_path`` (``trips/<tenant>/<installation>/<sha256>-<random>.<ext>``), under
the data directory or under the bucket's prefix. Each accepted upload owns its key (see
:mod:`app.services.storage`), so removing a key whose rows did not commit can never take another
trip's file.

Durability is the same on both: :meth:`put` returns only once the whole file is stored. On disk that
is a temp file, fsync, rename, directory fsync. In S3 the object is written in one PUT that carries
the body's SHA-256 and MD5 (``x-amz-checksum-sha256``, ``Content-MD5``), so a store that checks them
refuses a body damaged on the way, and is then read back (HEAD) and compared with what the upload
hashed: its size, its ETag (a single PUT's is the MD5 of what the store holds; some servers, moto's
among them, check neither header) and its SHA-256 where the store keeps one. A mismatch deletes the
object and answers 503: only an object that is the upload's is ever referenced by a row.
An object store that cannot be reached (connection refused, timeouts, 5xx, throttling) raises
:class:`StoreUnavailable`, which the API answers with 503 and Retry-After: nothing was stored, so
nothing is referenced, and the client sends the trip again.

The client library is boto3 (AWS's own SDK): it speaks every S3-compatible server (MinIO, Ceph, R2,
moto's server in the tests), signs requests, takes the endpoint and credentials from the usual
environment (``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, profiles, instance
roles), and retries transient errors itself. A configuration that cannot work (unknown scheme, no such
bucket, refused credentials, no endpoint) fails at start (:func:`check`) with the setting named, never
at the first upload.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import logging
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from app.core.errors import ServiceError
from app.services import storage

log = logging.getLogger(__name__)

TRIPS = "trips/"
QUARANTINE = "quarantine/"


class StoreUnavailable(ServiceError):
    """The object store did not answer (or answered that it is overloaded): try again later."""

    status_code = 503

    def __init__(self, message: str, retry_after_s: int = 5):
        super().__init__(message, retry_after=max(1, int(retry_after_s)))


class StoreCorrupt(ServiceError):
    """What the store holds is not what was sent (size or checksum): nothing refers to it."""

    status_code = 503

    def __init__(self, message: str, retry_after_s: int = 5):
        super().__init__(message, retry_after=max(1, int(retry_after_s)))


class StoreMisconfigured(ValueError):
    """The storage settings cannot work; the message names the setting."""


@dataclass(frozen=True)
class StoredObject:
    key: str
    size: int
    modified: float  # unix seconds


class LocalStore:
    """Raw files under the data directory (one host: the API and the workers share it)."""

    kind = "local"

    def __init__(self, data_dir: Path):
        self.root = Path(data_dir)

    def describe(self) -> str:
        return f"local directory {self.root}"

    def check(self) -> None:
        return None  # the data directory is created and checked at start (storage.prepare_data_dir)

    def put(self, upload: storage.Upload, key: str) -> None:
        storage.place(upload, self.root, key)

    def get(self, key: str) -> bytes:
        return (self.root / key).read_bytes()

    def local_path(self, key: str) -> Path | None:
        """The file itself (no copy needed): a local store's readers open it directly."""
        return self.root / key

    def exists(self, key: str) -> bool:
        return (self.root / key).is_file()

    def delete(self, key: str) -> None:
        storage.remove(self.root / key)

    def list(self, prefix: str) -> Iterator[StoredObject]:
        base = self.root / prefix
        if not base.is_dir():
            return
        for p in base.rglob("*"):
            try:
                st = p.stat()
            except FileNotFoundError:
                continue
            if p.is_file():
                yield StoredObject(p.relative_to(self.root).as_posix(), st.st_size, st.st_mtime)

    def quarantine(self, key: str) -> bool:
        """Move the file to the same path under ``quarantine/`` (False: it went meanwhile)."""
        if not key.startswith(TRIPS):
            return False
        return storage.quarantine(self.root / key, self.root / TRIPS.rstrip("/"), self.root / QUARANTINE.rstrip("/"))


def _b64_sha256(hex_digest: str) -> str:
    return base64.b64encode(bytes.fromhex(hex_digest)).decode()


class S3Store:
    """Raw files as objects of one bucket under a prefix."""

    kind = "s3"

    def __init__(self, bucket: str, prefix: str, client: Any, retry_after_s: int = 5, endpoint: str | None = None):
        self.bucket, self.prefix, self.client = bucket, prefix, client
        self.retry_after_s = retry_after_s
        self.endpoint = endpoint

    def describe(self) -> str:
        return f"s3://{self.bucket}/{self.prefix}" + (f" at {self.endpoint}" if self.endpoint else "")

    def _key(self, key: str) -> str:
        return self.prefix + key

    def _unavailable(self, what: str, exc: Exception) -> StoreUnavailable:
        log.warning("object store %s: %s failed: %s: %s", self.describe(), what, type(exc).__name__, exc)
        return StoreUnavailable(f"the raw-trip store is unavailable ({what}: {type(exc).__name__}); "
                                "nothing was stored, send it again later", self.retry_after_s)

    def _call(self, what: str, fn, **kw):
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            return fn(**kw)
        except ClientError as exc:
            status = int(exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0)
            code = str(exc.response.get("Error", {}).get("Code", ""))
            if status >= 500 or status == 429 or code in TRANSIENT_CODES:
                raise self._unavailable(what, exc) from None
            if code in DAMAGED_CODES:  # the store refused a body that did not match its checksum
                raise StoreCorrupt(f"the raw-trip store refused the body as damaged ({code}); not stored, "
                                   "send it again", self.retry_after_s) from None
            raise
        except BotoCoreError as exc:  # connection refused, timeouts, closed connections
            raise self._unavailable(what, exc) from None

    def check(self) -> None:
        from botocore.exceptions import BotoCoreError, ClientError, NoCredentialsError

        try:
            self.client.head_bucket(Bucket=self.bucket)
        except NoCredentialsError:
            raise StoreMisconfigured("LIFTMON_STORAGE_URL: no credentials for the object store (set "
                                     "AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, or a profile or role)") from None
        except ClientError as exc:
            status = int(exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0)
            if status == 404:
                raise StoreMisconfigured(f"LIFTMON_STORAGE_URL: bucket {self.bucket!r} does not exist at "
                                         f"{self.endpoint or 'the default endpoint'}") from None
            if status in (301, 400, 401, 403):
                raise StoreMisconfigured(f"AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY: the object store refused "
                                         f"them for bucket {self.bucket!r} (HTTP {status})") from None
            raise StoreMisconfigured(f"LIFTMON_STORAGE_URL: bucket {self.bucket!r}: HTTP {status} "
                                     f"({exc.response.get('Error', {}).get('Code')})") from None
        except BotoCoreError as exc:
            raise StoreMisconfigured(f"AWS_ENDPOINT_URL: cannot reach the object store "
                                     f"{self.endpoint or '(default endpoint)'}: {type(exc).__name__}") from None

    def put(self, upload: storage.Upload, key: str) -> None:
        self.put_bytes(key, upload.read(), upload.sha256)

    def put_bytes(self, key: str, body: bytes, sha256_hex: str | None = None) -> None:
        """One object, stored in full and verified (see the module's text)."""
        sha = _b64_sha256(sha256_hex or hashlib.sha256(body).hexdigest())
        md5 = hashlib.md5(body, usedforsecurity=False)
        self._call("put", self.client.put_object, Bucket=self.bucket, Key=self._key(key), Body=body,
                   ChecksumSHA256=sha, ContentMD5=base64.b64encode(md5.digest()).decode(), ContentLength=len(body))
        head = self._call("verify", self.client.head_object, Bucket=self.bucket, Key=self._key(key),
                          ChecksumMode="ENABLED")
        size, etag, stored_sha = int(head.get("ContentLength", -1)), str(head.get("ETag", "")).strip('"'), \
            head.get("ChecksumSHA256")
        # a single PUT's ETag is the MD5 of what the store holds (on servers that also keep the SHA-256 it
        # is compared too; a server that verified either header would have refused a damaged body)
        plain_etag = len(etag) == 32 and "-" not in etag
        if (size != len(body) or (plain_etag and etag != md5.hexdigest())
                or (stored_sha is not None and str(stored_sha).split("-")[0] != sha)):
            self.delete(key)
            raise StoreCorrupt(f"the raw-trip store holds {size} bytes (MD5 {etag}) for the {len(body)} bytes sent "
                               f"(MD5 {md5.hexdigest()}): damaged on the way, not stored; send it again",
                               self.retry_after_s)

    def get(self, key: str) -> bytes:
        from botocore.exceptions import ClientError

        try:
            r = self._call("get", self.client.get_object, Bucket=self.bucket, Key=self._key(key))
        except ClientError as exc:
            if str(exc.response.get("Error", {}).get("Code")) in ("NoSuchKey", "404"):
                raise FileNotFoundError(f"{self.describe()}: no object {key}") from None
            raise
        return r["Body"].read()

    def local_path(self, key: str) -> Path | None:
        return None

    def exists(self, key: str) -> bool:
        from botocore.exceptions import ClientError

        try:
            self._call("head", self.client.head_object, Bucket=self.bucket, Key=self._key(key))
            return True
        except ClientError as exc:
            if int(exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0) == 404:
                return False
            raise

    def delete(self, key: str) -> None:
        self._call("delete", self.client.delete_object, Bucket=self.bucket, Key=self._key(key))

    def list(self, prefix: str) -> Iterator[StoredObject]:
        token = None
        while True:
            kw: dict[str, Any] = {"Bucket": self.bucket, "Prefix": self._key(prefix)}
            if token:
                kw["ContinuationToken"] = token
            page = self._call("list", self.client.list_objects_v2, **kw)
            for o in page.get("Contents", ()):
                yield StoredObject(o["Key"][len(self.prefix):], int(o["Size"]), o["LastModified"].timestamp())
            if not page.get("IsTruncated"):
                return
            token = page.get("NextContinuationToken")

    def quarantine(self, key: str) -> bool:
        """Copy the object to the same path under ``quarantine/`` (a name already there gets a suffix),
        then delete it: an object is never lost between the two (copy first)."""
        if not key.startswith(TRIPS) or not self.exists(key):
            return False
        dest = QUARANTINE + key[len(TRIPS):]
        stem, dot, ext = dest.rpartition(".")
        k = 0
        while self.exists(dest):
            k += 1
            dest = f"{stem}.{k}{dot}{ext}"
        self._call("quarantine", self.client.copy_object, Bucket=self.bucket, Key=self._key(dest),
                   CopySource={"Bucket": self.bucket, "Key": self._key(key)})
        self.delete(key)
        return True


DAMAGED_CODES = {"BadDigest", "InvalidDigest", "XAmzContentSHA256Mismatch", "InvalidChecksum"}
TRANSIENT_CODES = {"SlowDown", "ServiceUnavailable", "InternalError", "RequestTimeout", "RequestTimeTooSkewed",
                   "Throttling", "ThrottlingException"}


def parse_url(url: str | None) -> tuple[str, str, str]:
    """(kind, bucket, prefix) of a storage URL: none -> the local data directory; ``s3://bucket[/prefix]``.
    Raises StoreMisconfigured naming the setting."""
    if not url:
        return "local", "", ""
    parts = urlsplit(url)
    if parts.scheme != "s3":
        raise StoreMisconfigured(f"LIFTMON_STORAGE_URL: unknown scheme {parts.scheme or '(none)'!r} in {url!r}; "
                                 "leave it unset for the data directory, or give s3://BUCKET/PREFIX")
    if not parts.netloc:
        raise StoreMisconfigured(f"LIFTMON_STORAGE_URL: {url!r} names no bucket (s3://BUCKET/PREFIX)")
    prefix = parts.path.strip("/")
    return "s3", parts.netloc, f"{prefix}/" if prefix else ""


def _s3_client(endpoint: str | None):
    import boto3
    from botocore.config import Config

    config = Config(retries={"max_attempts": 3, "mode": "standard"}, connect_timeout=5, read_timeout=30,
                    s3={"addressing_style": "path"} if endpoint else None,
                    request_checksum_calculation="when_required", response_checksum_validation="when_required")
    return boto3.session.Session().client("s3", endpoint_url=endpoint or None, config=config)


@functools.lru_cache(maxsize=16)
def _store(kind: str, where: str, prefix: str, data_dir: str, endpoint: str | None, retry_after_s: int):
    if kind == "local":
        return LocalStore(Path(data_dir))
    return S3Store(where, prefix, _s3_client(endpoint), retry_after_s, endpoint)


def for_settings(settings) -> LocalStore | S3Store:
    """The store the settings name (one per process and configuration: an S3 client is thread-safe)."""
    kind, where, prefix = parse_url(settings.storage_url)
    endpoint = settings.s3_endpoint_url or os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    return _store(kind, where, prefix, str(settings.data_dir), endpoint if kind == "s3" else None,
                  int(settings.storage_retry_after_s))


def check(settings) -> LocalStore | S3Store:
    """At start: the store, or StoreMisconfigured naming what is wrong."""
    store = for_settings(settings)
    store.check()
    return store


def local_copy(store, key: str, tmp_dir: Path) -> tuple[Path, bool]:
    """A path the analysis child can open: the file itself (local store) or a temp copy of the object
    (S3; the caller removes it when the second value is True)."""
    path = store.local_path(key)
    if path is not None:
        return path, False
    tmp_dir.mkdir(parents=True, exist_ok=True)
    data = store.get(key)
    dest = tmp_dir / f"fetch-{os.getpid()}-{time.monotonic_ns()}-{Path(key).name}"
    dest.write_bytes(data)
    return dest, True


def read_log(settings, trip):
    """The stored raw file of ``trip`` (a :class:`app.models.Trip`) as a
    :class:`liftcore.trip.triplog.TripLog`, read from the store with the upload's limits."""
    from liftcore.trip.codecs import read_trip_bytes

    data = for_settings(settings).get(trip.storage_path)
    return read_trip_bytes(data, trip.fmt, meta=trip.meta or None, limits=settings.trip_limits())


# -- small shared files: what one process writes and another reads (tenants' twin FMUs, studies) ------------
#
# Raw trips are the store's main business; a few small files of the data directory are written by one
# side and read by the other too (a tenant's FMU: uploaded through the API, checked and run by workers;
# a study: run by a worker, shown by the API). With an object store each such file is also an object
# under its path relative to the data directory, so no disk is shared: :func:`publish` after writing it
# locally, :func:`fetch` before reading it (a missing local copy is fetched; ``fresh`` re-reads a file
# that changes in place, like an FMU's ``current.json``). With the local store both are no-ops.

def publish(settings, path: Path) -> None:
    """Make a file of the data directory readable by the other processes (an object, with S3)."""
    store = for_settings(settings)
    if store.kind != "s3":
        return
    key = Path(path).resolve().relative_to(Path(settings.data_dir).resolve()).as_posix()
    assert isinstance(store, S3Store)
    store.put_bytes(key, Path(path).read_bytes())


def fetch(settings, path: Path, fresh: bool = False) -> bool:
    """Whether the data-directory file ``path`` exists here, fetched from the store first when it is not
    (or, ``fresh``, always: a file other processes rewrite). False: it exists nowhere."""
    import tempfile

    store = for_settings(settings)
    path = Path(path)
    if store.kind != "s3" or (path.is_file() and not fresh):
        return path.is_file()
    key = path.resolve().relative_to(Path(settings.data_dir).resolve()).as_posix()
    try:
        data = store.get(key)
    except FileNotFoundError:
        return path.is_file() and not fresh
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".fetch-")
    os.fchmod(fd, 0o644)  # an FMU is read by the sandbox's own uid (the data directory keeps others out)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)
    return True


def published(settings, prefix_path: Path) -> list[str]:
    """The data-directory paths (relative) of the objects under ``prefix_path`` (empty without S3)."""
    store = for_settings(settings)
    if store.kind != "s3":
        return []
    prefix = Path(prefix_path).resolve().relative_to(Path(settings.data_dir).resolve()).as_posix().rstrip("/") + "/"
    return [o.key for o in store.list(prefix)]
