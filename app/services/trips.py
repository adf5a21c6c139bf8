"""Trip ingest: parse and validate against liftcore.trip, store the raw file durably, commit the trip and
its job in one transaction, then dispatch. Re-uploading identical content is idempotent; different
content under the same trip id is a conflict."""

from __future__ import annotations

import contextlib
import datetime as dt
import functools
import json
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

from sqlalchemy import Table, bindparam, func, insert, select
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from app import schemas
from app.core.db import write_lock
from app.core.errors import Conflict, Invalid, NotFound, PayloadTooLarge, TooManyRequests
from app.dispatch import dispatch, dispatch_new
from app.models import Installation, Job, Trip, TripKpi, TripProfile, TripSignal, utcnow
from app.services import calibrations, installations, parameters, rawstore
from app.services.storage import Upload, relpath_for
from app.services.tenants import Principal

if TYPE_CHECKING:
    from liftcore.trip.codecs import Format

log = logging.getLogger(__name__)

EXT = {"parquet": "parquet", "csv": "csv", "json": "json"}


#: Bodies at least this large are parsed at most ``large_upload_parsers`` at a time per API process:
#: a parse holds about twice the decoded table, so N large uploads at once would hold N times that.
LARGE_UPLOAD_BYTES = 4 * 1024 * 1024
_LARGE_PARSES: dict[int, threading.BoundedSemaphore] = {}


@contextlib.contextmanager
def _parse_slot(size: int, settings):
    if size < LARGE_UPLOAD_BYTES:
        yield
        return
    sem = _LARGE_PARSES.setdefault(settings.large_upload_parsers,
                                   threading.BoundedSemaphore(settings.large_upload_parsers))
    if not sem.acquire(timeout=settings.large_upload_wait_s):
        raise TooManyRequests("the server is parsing other large uploads; send this one again shortly",
                              retry_after_s=5)
    try:
        yield
    finally:
        sem.release()


@dataclass(frozen=True)
class Accepted:
    trip_id: int
    job_id: int
    trip_uid: str
    sha256: str
    created: bool
    #: the trip can calibrate the installation's twin (app.services.calibrations.is_commissioning)
    commissioning: bool = False


def _problems(err) -> list[dict]:
    return [{"channel": p.channel or None, "row": p.row, "message": p.message} for p in err.problems]


def _meta_problems(err) -> list[dict]:
    errors = getattr(err, "errors", None)
    if not callable(errors):
        return [{"channel": None, "row": None, "message": str(err)}]
    return [{"channel": None, "row": None,
             "message": f"metadata field '{'.'.join(map(str, e['loc']))}': {e['msg']}"} for e in errors()]


def parse(data: bytes, fmt: Format | None, overrides: dict[str, Any], limits=None):
    """Read and validate a trip log; returns ``(log, format)``. The format is the one given, else
    :func:`liftcore.trip.codecs.detect_format`'s (the same function the reader uses, so what is stored as
    JSON is what parses as JSON). Metadata: the file's own, with ``overrides`` (from the query)
    taking precedence field by field; a file without metadata needs all required fields in the query.
    Raises Invalid listing every problem (channel and row)."""
    from liftcore.trip.codecs import detect_format, read_trip_bytes
    from liftcore.trip.triplog import TripLog, TripLogError, TripMeta
    from liftcore.trip.validation import DEFAULT_LIMITS, validate

    limits = limits or DEFAULT_LIMITS
    fmt = fmt or detect_format(data)
    log_ = failure = None
    try:
        try:
            log_ = read_trip_bytes(data, fmt, limits=limits)
            if overrides:
                base = log_.meta.model_dump()
                merged = {**base, **overrides, "extra": {**base.get("extra", {}), **overrides.get("extra", {})}}
                meta = TripMeta.model_validate(merged)
                log_ = TripLog(meta, log_.columns)
        except TripLogError as err:
            # The file may carry no metadata of its own (e.g. a device's CSV): the query's is all there is.
            if not overrides or not _about_metadata(err):
                raise
            log_ = read_trip_bytes(data, fmt, meta=overrides, limits=limits)
        validate(log_, limits)
    except TripLogError as err:
        failure = Invalid("trip log rejected: " + "; ".join(str(p) for p in err.problems), _problems(err))
    except RecursionError:
        failure = Invalid("trip log rejected: nested too deeply",
                          [{"channel": None, "row": None, "message": "nested too deeply"}])
    except ValueError as err:  # pydantic ValidationError of the merged metadata
        problems = _meta_problems(err)
        failure = Invalid("trip metadata rejected: " + "; ".join(p["message"] for p in problems), problems)
    if failure is not None:
        # Raised here, outside the handlers, and without the table: the answer's exception must not
        # keep the reader's frames (and the decoded table) alive while it travels to the client.
        log_ = None
        raise failure
    return log_, fmt


def _about_metadata(err) -> bool:
    """Whether a read failed on the file's metadata (missing or invalid), so that the query's
    metadata alone may be tried; a table that is too large or malformed is not read twice."""
    return all("metadata" in p.message for p in err.problems)


def check_analysable(log_, travel: tuple[float, float] | None, settings) -> None:
    """What the analysis needs beyond the schema, checked at upload so that an accepted trip can be
    analysed: a start height (inside the installation's travel) and a plausible start time."""
    problems: list[dict[str, Any]] = []
    meta = log_.meta
    h = meta.extra.get("start_height_m")
    if h is None and log_.has("z_cabin"):
        h = float(log_["z_cabin"][0])
    if h is None:
        problems.append({"channel": None, "row": None, "message": (
            "no start height: set metadata extra.start_height_m (or the query's start_height_m) to the "
            "cabin's height at departure, or include a z_cabin channel")})
    elif isinstance(h, bool) or not isinstance(h, (int, float)) or h != h:
        problems.append({"channel": None, "row": None,
                         "message": f"metadata field 'extra.start_height_m': {h!r} is not a number"})
    elif travel is not None and not (travel[0] - 1e-6 <= float(h) <= travel[1] + 1e-6):
        problems.append({"channel": None, "row": None, "message": (
            f"start height {float(h):g} m is outside the installation's travel {travel[0]:g}..{travel[1]:g} m")})
    lo = settings.trip_start_min
    hi = utcnow() + dt.timedelta(seconds=settings.trip_start_ahead_s)
    # Compared as aware datetimes (no conversion, so 0001-01-01T00:00+05:00 cannot overflow).
    if not (lo <= meta.start_time <= hi):
        problems.append({"channel": None, "row": None, "message": (
            f"metadata field 'start_time': {meta.start_time.isoformat()} is outside the plausible window "
            f"{lo.isoformat()} .. {hi.replace(microsecond=0).isoformat()} (the server's clock "
            f"+ {settings.trip_start_ahead_s:g} s)")})
    if problems:
        raise Invalid("trip log rejected: " + "; ".join(p["message"] for p in problems), problems)


@functools.lru_cache(maxsize=256)  # the upload's hot path: no JSON parse per upload
def _travel(preset: str, overrides_json: str) -> tuple[float, float]:
    lp = parameters.lift_params(preset, json.loads(overrides_json))
    return float(lp.motion.lowest), float(lp.motion.highest)


#: Built once, like the upload's other statements: building a select per upload (and computing its
#: cache key) costs more CPU than running it.
_TRAVEL_OF = (select(Installation.preset, Installation.overrides)
              .where(Installation.id == bindparam("installation_id")))


def installation_travel(sessions: sessionmaker[Session], installation_id: int) -> tuple[float, float] | None:
    """The cabin's travel (lowest, highest height) of an installation's lift, or None if unknown."""
    # A plain connection: an ORM session around one read of two columns is pure overhead.
    with sessions.kw["bind"].connect() as conn:
        row = conn.execute(_TRAVEL_OF, {"installation_id": installation_id}).first()
    if row is None:
        return None
    try:
        return _travel(row.preset, json.dumps(row.overrides or {}, sort_keys=True))
    except Invalid:  # a configuration the analysis will report itself
        return None


def _existing(conn: Connection, installation_id: int, trip_uid: str):
    """(trip id, trip uid, sha256, latest job id, metadata, commissioning) of a stored trip, or None."""
    trip = conn.execute(select(Trip.id, Trip.trip_uid, Trip.sha256, Trip.meta, Trip.commissioning)
                        .where(Trip.installation_id == installation_id, Trip.trip_uid == trip_uid)).first()
    if trip is None:
        return None
    job_id = conn.execute(select(Job.id).where(Job.trip_id == trip.id).order_by(Job.id.desc()).limit(1)).scalar()
    return trip.id, trip.trip_uid, trip.sha256, job_id, trip.meta, trip.commissioning


def _changed(stored: dict[str, Any], new: dict[str, Any]) -> list[str]:
    out = []
    for key in sorted(set(stored) | set(new)):
        if key == "extra":
            a, b = stored.get(key) or {}, new.get(key) or {}
            out += [f"extra.{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        elif stored.get(key) != new.get(key):
            out.append(f"{key}: {stored.get(key)!r} -> {new.get(key)!r}")
    return out


def _same_or_conflict(found, sha: str, meta: dict[str, Any] | None = None) -> Accepted:
    trip_id, trip_uid, stored_sha, job_id, stored_meta, commissioning = found
    if stored_sha != sha:
        raise Conflict(f"trip {trip_uid!r} was already uploaded with different content "
                       f"(sha256 {stored_sha[:12]}…, this upload {sha[:12]}…)")
    changed = _changed(stored_meta or {}, meta) if meta is not None else []
    if changed:
        raise Conflict(f"trip {trip_uid!r} was already uploaded with the same content but other metadata "
                       f"({'; '.join(changed)}); a stored trip's metadata is not changed by a re-upload")
    return Accepted(trip_id, job_id, trip_uid, sha, created=False, commissioning=bool(commissioning))


# declarative classes are mapped to Tables, which SQLAlchemy types as the wider FromClause
_TRIPS, _JOBS = cast(Table, Trip.__table__), cast(Table, Job.__table__)
_INSERT_JOB = insert(_JOBS).returning(_JOBS.c.id)
_INSERT_TRIP: dict[str, Any] = {}


def _insert_trip(dialect: str):
    """INSERT of a trip row that does nothing when (installation, trip uid) exists: the unique
    constraint is the idempotency check, no SELECT first. Core statements built once per dialect
    (compiled once, then taken from SQLAlchemy's cache), executed with parameters."""
    stmt = _INSERT_TRIP.get(dialect)
    if stmt is None:
        insert_: Callable[[Table], Any] | None  # the dialect's INSERT with ON CONFLICT, where it has one
        if dialect == "postgresql":
            from sqlalchemy.dialects.postgresql import insert as insert_
        elif dialect == "sqlite":
            from sqlalchemy.dialects.sqlite import insert as insert_
        else:  # pragma: no cover - other backends: a plain INSERT, the IntegrityError is the check
            insert_ = None
        stmt = (insert(_TRIPS) if insert_ is None else
                insert_(_TRIPS).on_conflict_do_nothing(index_elements=["installation_id", "trip_uid"]))
        stmt = _INSERT_TRIP.setdefault(dialect, stmt.returning(_TRIPS.c.id))
    return stmt


def ingest(sessions: sessionmaker[Session], settings, who: Principal, installation_id: int, upload: Upload,
           fmt: Format | None, meta_overrides: dict[str, Any]) -> Accepted:
    """Everything after the body has been received into ``upload`` (not yet written and fsynced).

    The installation was checked for ``who`` (tenant- and device-scoped) before the body was read.
    Order: validate (422 before any disk sync); store the raw file in full (locally: fsync the temp
    file, rename it into place, fsync the directory; in an object store: one PUT carrying its
    SHA-256, read back and compared, :mod:`app.services.rawstore`); then one transaction inserts the trip row (or finds the existing one: same
    content -> the same ids, other content -> 409) and the job row. When that transaction does not
    commit, the placed file is removed again (it is this upload's own file, see
    :mod:`app.services.storage`), unless the commit's outcome is unknown and the trip turns out to be
    stored. The job row is committed with ``dispatched_at`` set, as the caller dispatches right after
    the commit; if that fails the caller clears it (:func:`app.dispatch.dispatch_new`).
    """
    if not who.can_see_installation(installation_id):  # defence in depth
        raise NotFound(f"installation {installation_id} not found")
    data = None
    try:
        with _parse_slot(upload.size, settings):
            data = upload.read()
            try:
                log_, fmt_used = parse(data, fmt, meta_overrides, settings.trip_limits())
            finally:
                data = None  # the body: not kept by an exception's frames either
        check_analysable(log_, installation_travel(sessions, installation_id), settings)
        upload.finish()  # write (if still in memory), hash, fsync
        sha = upload.sha256
        meta = log_.meta
        t = log_["t"]
        key = "trips/" + relpath_for(who.tenant_id, installation_id, sha, EXT[fmt_used])
        store = rawstore.for_settings(settings)
        store.put(upload, key)  # stored in full (and, in an object store, its checksum verified), or raises
    finally:
        upload.discard()
    row = dict(tenant_id=who.tenant_id, installation_id=installation_id, trip_uid=meta.trip_id,
               started_at=meta.start_time.astimezone(dt.timezone.utc), load_kg=meta.load_kg, mode=meta.mode,
               fmt=fmt_used, sha256=sha, size_bytes=upload.size, storage_path=key,
               n_samples=log_.n_rows, duration_s=float(t[-1] - t[0]), meta=meta.model_dump(mode="json"),
               commissioning=calibrations.is_commissioning(log_), created_at=utcnow())
    return _record(sessions.kw["bind"], settings, row, store)


def _record(engine: Engine, settings, row: dict[str, Any], store) -> Accepted:
    """Commit the trip and job rows in one transaction; on any failure remove the stored raw file
    (``row["storage_path"]`` in ``store``) unless a committed trip row refers to it."""
    keep = False
    committing = False
    try:
        with write_lock(engine), engine.connect() as conn:
            tx = conn.begin()
            queued = _queued_jobs(conn, row["tenant_id"], settings.tenant_max_queued_jobs)
            if queued >= settings.tenant_max_queued_jobs:
                found = _existing(conn, row["installation_id"], row["trip_uid"])
                tx.rollback()
                if found is not None:  # an identical re-upload is answered whatever the backlog
                    return _same_or_conflict(found, row["sha256"], row["meta"])
                raise TooManyRequests(f"this tenant has {queued} analysis jobs queued, the limit is "
                                      f"{settings.tenant_max_queued_jobs}; upload again once they are done",
                                      retry_after_s=settings.queued_redispatch_s)
            try:
                trip_id = conn.execute(_insert_trip(engine.dialect.name), row).scalar()
            except IntegrityError:  # pragma: no cover - backends without ON CONFLICT
                trip_id = None
            if trip_id is None:  # this trip id is already stored: idempotent re-upload or conflict
                tx.rollback()
                found = _existing(conn, row["installation_id"], row["trip_uid"])
                if found is None:
                    raise RuntimeError(f"trip {row['trip_uid']!r}: insert conflicted but no row was found")
                return _same_or_conflict(found, row["sha256"], row["meta"])
            now = row["created_at"]
            job_id = conn.execute(_INSERT_JOB, dict(
                tenant_id=row["tenant_id"], trip_id=trip_id, installation_id=row["installation_id"],
                kind="trip_analysis", status="queued", attempts=0,
                max_attempts=settings.job_max_attempts, dispatched_at=now, created_at=now, updated_at=now,
            )).scalar_one()
            committing = True
            tx.commit()
            keep = True
            return Accepted(trip_id, job_id, row["trip_uid"], row["sha256"], created=True,
                            commissioning=row["commissioning"])
    except BaseException:
        if committing:  # the commit's outcome is unknown (e.g. the connection died during COMMIT)
            keep = _stored(engine, row)
        raise
    finally:
        if not keep:
            try:
                store.delete(row["storage_path"])
            except Exception as exc:  # noqa: BLE001 - the store went too: the orphan sweep moves it later
                log.warning("could not remove the unreferenced raw file %s (%s); the orphan sweep will "
                            "quarantine it", row["storage_path"], type(exc).__name__)


def _stored(engine: Engine, row: dict[str, Any]) -> bool:
    """Whether a committed trip row refers to this upload's file; True when that cannot be told
    (keeping an unreferenced file is better than losing a stored trip's)."""
    try:
        with engine.connect() as conn:
            path = conn.execute(select(Trip.storage_path).where(
                Trip.installation_id == row["installation_id"], Trip.trip_uid == row["trip_uid"])).scalar()
        return path == row["storage_path"]
    except Exception as exc:  # noqa: BLE001 - the database is still unreachable
        log.warning("could not tell whether trip %r was committed (%s); keeping its raw file %s",
                    row["trip_uid"], type(exc).__name__, row["storage_path"])
        return True


@functools.lru_cache(maxsize=8)
def _queued_jobs_of(cap: int):
    """The count of one tenant's queued jobs up to ``cap``, built once per cap (see _TRAVEL_OF)."""
    sub = (select(Job.id).where(Job.tenant_id == bindparam("tenant_id"), Job.status == "queued")
           .limit(cap).subquery())
    return select(func.count()).select_from(sub)


def _queued_jobs(conn: Connection, tenant_id: int, cap: int) -> int:
    """The tenant's queued jobs, counted up to ``cap`` (index ix_jobs_tenant_status: at most cap entries read)."""
    return int(conn.execute(_queued_jobs_of(cap), {"tenant_id": tenant_id}).scalar_one())


def get_trip(s: Session, who: Principal, installation_id: int, trip_id: int) -> Trip:
    installations.get(s, who, installation_id)
    trip = s.scalar(select(Trip).where(Trip.id == trip_id, Trip.installation_id == installation_id,
                                       Trip.tenant_id == who.tenant_id))
    if trip is None:
        raise NotFound(f"trip {trip_id} not found in installation {installation_id}")
    return trip


def auto_calibration(sessions: sessionmaker[Session], settings, installation_id: int) -> int | None:
    """After a commissioning trip was stored: the calibration job the installation's setting starts
    (committed, not yet dispatched), if any."""
    with sessions() as s:
        inst = s.get(Installation, installation_id)
        assert inst is not None  # its trip was stored just now
        job = calibrations.after_upload(s, settings, inst)
        if job is None:
            return None
        s.commit()
        return job.id


@dataclass(frozen=True, slots=True)
class TripDetails:
    """A trip with its latest job and what the analysis stored: KPIs, profiles ("up" first) and the
    commissioning channels against their prediction."""

    trip: Trip
    job: Job | None
    kpis: list[TripKpi]
    profiles: list[TripProfile]
    signals: list[TripSignal]


def trip_details(s: Session, trip: Trip) -> TripDetails:
    job = s.scalar(select(Job).where(Job.trip_id == trip.id).order_by(Job.id.desc()).limit(1))
    kpis = list(s.scalars(select(TripKpi).where(TripKpi.trip_id == trip.id).order_by(TripKpi.direction.desc())))
    profiles = list(s.scalars(select(TripProfile).where(TripProfile.trip_id == trip.id)
                              .order_by(TripProfile.direction.desc())))
    signals = list(s.scalars(select(TripSignal).where(TripSignal.trip_id == trip.id).order_by(TripSignal.channel.desc())))
    return TripDetails(trip, job, kpis, profiles, signals)


def list_trips(s: Session, who: Principal, installation_id: int, limit: int = 100,
               cursor: str | None = None) -> tuple[list[Trip], str | None]:
    """Newest first (keyset on started_at, id)."""
    installations.get(s, who, installation_id)
    q = select(Trip).where(Trip.installation_id == installation_id, Trip.tenant_id == who.tenant_id)
    return installations.newest_first_page(s, q, Trip.started_at, Trip.id, limit, cursor,
                                           [(Trip.installation_id, installation_id)])


def list_jobs(s: Session, who: Principal, status: str | None = None, limit: int = 100,
              cursor: str | None = None) -> tuple[list[Job], str | None]:
    """Newest first; a device key sees only its installation's jobs."""
    from app.services.installations import cursor_id, decode_cursor, encode_cursor

    q = select(Job).where(Job.tenant_id == who.tenant_id)
    if who.installation_id is not None:
        q = q.where(Job.installation_id == who.installation_id)
    if status:
        q = q.where(Job.status == status)
    if cursor:
        (after,) = decode_cursor(cursor, 1)
        q = q.where(Job.id < cursor_id(after))
    rows = list(s.scalars(q.order_by(Job.id.desc()).limit(limit + 1)))
    nxt = encode_cursor(rows[limit - 1].id) if len(rows) > limit else None
    return rows[:limit], nxt


def get_job(s: Session, who: Principal, job_id: int) -> Job:
    """The tenant's job (and, for a device key, only its installation's), or NotFound."""
    job = s.scalar(select(Job).where(Job.id == job_id, Job.tenant_id == who.tenant_id))
    if job is not None and who.installation_id is not None and job.installation_id != who.installation_id:
        job = None
    if job is None:
        raise NotFound(f"job {job_id} not found")
    return job


def requeue_failed(s: Session, who: Principal, job_id: int) -> Job:
    """Put a failed job back in the queue (the caller commits, then dispatches)."""
    job = get_job(s, who, job_id)
    if job.status != "failed":
        raise Invalid(f"job {job_id} is {job.status}; only failed jobs can be retried")
    # The last error stays on the row until the retry succeeds; attempts start over.
    job.status, job.attempts, job.worker_id, job.lease_until, job.dispatched_at = "queued", 0, None, None, None
    job.not_before = None
    job.updated_at = utcnow()
    return job


async def upload(state, who: Principal, installation_id: int, chunks: AsyncIterator[bytes], fmt: Format | None,
                 overrides: dict[str, Any], declared_length: str | None) -> schemas.UploadAccepted:
    """One trip upload, as the API route and the dashboard's upload both take it: the body collected
    under the size cap (``chunks``, as they arrive), then ingested (:func:`ingest`), its job
    dispatched, an automatic calibration started where due, and the upload metrics counted.
    ``state`` is the app's state (settings, sessions, queue, metrics, the seen-installations cache);
    404 for other tenants' (or other devices') installations before the body is read."""
    t0 = time.perf_counter()
    m = state.metrics
    cap = state.settings.max_upload_bytes

    def lookup():
        with state.sessions() as s:
            installations.check_visible(s, who, installation_id)

    if not who.can_see_installation(installation_id):
        raise NotFound(f"installation {installation_id} not found")
    seen = (who.tenant_id, installation_id)
    if state.installations_seen.get(seen) is None:
        await run_in_threadpool(lookup)
        state.installations_seen.put(seen, True)
    if declared_length is not None and declared_length.isdigit() and int(declared_length) > cap:
        m.uploads.labels("too_large").inc()
        raise PayloadTooLarge(f"trip upload of {declared_length} bytes exceeds the limit of {cap} bytes")
    # The event loop only collects the body (checking the cap); writing, hashing, fsync, parsing, the
    # transaction and the dispatch run below in one thread-pool call, where they overlap with the
    # other requests (file I/O, hashing, Parquet decoding and the database release the GIL).
    body = Upload(state.settings.tmp_dir, cap)
    try:
        async for chunk in chunks:
            body.write(chunk)  # raises PayloadTooLarge as soon as the cap is passed
        if body.size == 0:
            raise Invalid("empty body: send the trip log as the request body",
                          [{"channel": None, "row": None, "message": "empty body"}])
    except BaseException as exc:
        body.discard()
        if isinstance(exc, PayloadTooLarge):
            m.uploads.labels("too_large").inc()
        raise

    def store() -> tuple[Accepted, bool, int | None]:
        acc = ingest(state.sessions, state.settings, who, installation_id, body, fmt, overrides)
        dispatched = acc.created and dispatch_new(state.sessions, state.queue, acc.job_id)
        calibration_job = None
        if acc.created and acc.commissioning:
            try:
                calibration_job = auto_calibration(state.sessions, state.settings, installation_id)
            except Exception:  # the trip is stored; the next commissioning upload tries again
                log.warning("automatic calibration of installation %s not started", installation_id, exc_info=True)
            if calibration_job is not None:
                dispatch(state.sessions, state.queue, [calibration_job])
        return acc, dispatched, calibration_job

    try:
        acc, dispatched, calibration_job = await run_in_threadpool(store)
    except Invalid:
        m.uploads.labels("invalid").inc()
        raise
    except Exception as exc:
        m.uploads.labels("conflict" if getattr(exc, "status_code", 0) == 409 else "error").inc()
        raise
    if acc.created:
        m.uploads.labels("accepted").inc()
        m.upload_bytes.inc(body.size)
        if not dispatched:
            m.dispatch_failures.inc()
    else:
        m.uploads.labels("duplicate").inc()
    m.request_latency.observe(time.perf_counter() - t0)
    return schemas.UploadAccepted(**acc.__dict__, calibration_job_id=calibration_job,
                                  calibration_url=calibrations.calibration_url(installation_id) if acc.commissioning
                                  else None)
