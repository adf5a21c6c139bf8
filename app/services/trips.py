"""Trip ingest: parse and validate against liftcore.io, store the raw file durably, commit the trip and
its job in one transaction, then dispatch. Re-uploading identical content is idempotent; different
content under the same trip id is a conflict."""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.db import session_scope
from app.errors import Conflict, Invalid, NotFound
from app.models import Installation, Job, Trip, TripKpi, TripProfile, utcnow
from app.services import installations
from app.services.storage import Upload, commit
from app.services.tenants import Principal

log = logging.getLogger(__name__)

EXT = {"parquet": "parquet", "csv": "csv", "json": "json"}


@dataclass(frozen=True)
class Accepted:
    trip_id: int
    job_id: int
    trip_uid: str
    sha256: str
    created: bool


def _problems(err) -> list[dict]:
    return [{"channel": p.channel or None, "row": p.row, "message": p.message} for p in err.problems]


def parse(data: bytes, fmt: str | None, overrides: dict[str, Any]):
    """Read and validate a trip log. Metadata: the file's own, with ``overrides`` (from the query)
    taking precedence field by field; a file without metadata needs all required fields in the query.
    Raises Invalid listing every problem (channel and row)."""
    from liftcore import io

    try:
        try:
            log_ = io.read_trip_bytes(data, fmt)
            if overrides:
                base = log_.meta.model_dump()
                merged = {**base, **overrides, "extra": {**base.get("extra", {}), **overrides.get("extra", {})}}
                meta = io.TripMeta.model_validate(merged)
                log_ = io.TripLog(meta, log_.columns)
        except io.TripLogError:
            if not overrides:
                raise
            # The file may carry no metadata of its own (e.g. a device's CSV): the query's is all there is.
            log_ = io.read_trip_bytes(data, fmt, meta=overrides)
        io.validate(log_)
    except io.TripLogError as err:
        raise Invalid("trip log rejected: " + "; ".join(str(p) for p in err.problems), _problems(err)) from None
    except ValueError as err:  # pydantic ValidationError of the merged metadata
        errors = getattr(err, "errors", None)
        problems = ([{"channel": None, "row": None,
                      "message": f"metadata field '{'.'.join(map(str, e['loc']))}': {e['msg']}"} for e in errors()]
                    if callable(errors) else [{"channel": None, "row": None, "message": str(err)}])
        raise Invalid("trip metadata rejected: " + "; ".join(p["message"] for p in problems), problems) from None
    return log_


def _existing(s: Session, installation_id: int, trip_uid: str) -> tuple[Trip, Job] | None:
    trip = s.scalar(select(Trip).where(Trip.installation_id == installation_id, Trip.trip_uid == trip_uid))
    if trip is None:
        return None
    job = s.scalar(select(Job).where(Job.trip_id == trip.id).order_by(Job.id.desc()).limit(1))
    return trip, job


def _same_or_conflict(found: tuple[Trip, Job], sha: str) -> Accepted:
    trip, job = found
    if trip.sha256 != sha:
        raise Conflict(f"trip {trip.trip_uid!r} was already uploaded with different content "
                       f"(sha256 {trip.sha256[:12]}…, this upload {sha[:12]}…)")
    return Accepted(trip.id, job.id, trip.trip_uid, sha, created=False)


def ingest(sessions: sessionmaker[Session], settings, who: Principal, inst: Installation, upload: Upload,
           fmt: str | None, meta_overrides: dict[str, Any]) -> Accepted:
    """Everything after the body has been received into ``upload`` (a finished temp file).

    ``inst`` was looked up for ``who`` (tenant- and device-scoped) before the body was read. The new
    job row is committed with ``dispatched_at`` set, as the caller dispatches right after the commit;
    if that fails the caller clears it (:func:`app.jobs.reconciler.dispatch_new`).
    """
    if inst.tenant_id != who.tenant_id or not who.can_see_installation(inst.id):  # defence in depth
        raise NotFound(f"installation {inst.id} not found")
    try:
        log_ = parse(upload.read(), fmt, meta_overrides)
        fmt_used = fmt or _sniffed(upload)
        sha = upload.sha256
        meta = log_.meta
        with sessions() as s:
            found = _existing(s, inst.id, meta.trip_id)
            if found is not None:
                return _same_or_conflict(found, sha)
        rel = f"{who.tenant_id}/{inst.id}/{sha}.{EXT[fmt_used]}"
        commit(upload, settings.trips_dir, rel)
    finally:
        upload.discard()
    t = log_["t"]
    try:
        with session_scope(sessions) as s:
            trip = Trip(tenant_id=who.tenant_id, installation_id=inst.id, trip_uid=meta.trip_id,
                        started_at=meta.start_time.astimezone(dt.timezone.utc), load_kg=meta.load_kg,
                        mode=meta.mode, fmt=fmt_used, sha256=sha, size_bytes=upload.size,
                        storage_path=f"trips/{rel}", n_samples=log_.n_rows, duration_s=float(t[-1] - t[0]),
                        meta=meta.model_dump(mode="json"))
            s.add(trip)
            s.flush()
            job = Job(tenant_id=who.tenant_id, trip_id=trip.id, kind="trip_analysis", status="queued",
                      max_attempts=settings.job_max_attempts, dispatched_at=utcnow())
            s.add(job)
            s.flush()
            accepted = Accepted(trip.id, job.id, trip.trip_uid, sha, created=True)
    except IntegrityError:  # a concurrent upload of the same trip id won the race
        with sessions() as s:
            found = _existing(s, inst.id, meta.trip_id)
        if found is None:
            raise
        return _same_or_conflict(found, sha)
    return accepted


def _sniffed(upload: Upload) -> str:
    with open(upload.path, "rb") as fh:
        head = fh.read(64)
    if head.startswith(b"PAR1"):
        return "parquet"
    if head.lstrip()[:1] == b"{":
        return "json"
    return "csv"


def get_trip(s: Session, who: Principal, installation_id: int, trip_id: int) -> Trip:
    installations.get(s, who, installation_id)
    trip = s.scalar(select(Trip).where(Trip.id == trip_id, Trip.installation_id == installation_id,
                                       Trip.tenant_id == who.tenant_id))
    if trip is None:
        raise NotFound(f"trip {trip_id} not found in installation {installation_id}")
    return trip


def trip_details(s: Session, trip: Trip) -> dict[str, Any]:
    job = s.scalar(select(Job).where(Job.trip_id == trip.id).order_by(Job.id.desc()).limit(1))
    kpis = list(s.scalars(select(TripKpi).where(TripKpi.trip_id == trip.id).order_by(TripKpi.direction.desc())))
    profiles = list(s.scalars(select(TripProfile).where(TripProfile.trip_id == trip.id)
                              .order_by(TripProfile.direction.desc())))
    return {"trip": trip, "job": job, "kpis": kpis, "profiles": profiles}


def list_trips(s: Session, who: Principal, installation_id: int, limit: int = 100,
               cursor: str | None = None) -> tuple[list[Trip], str | None]:
    """Newest first (keyset on started_at, id)."""
    installations.get(s, who, installation_id)
    q = select(Trip).where(Trip.installation_id == installation_id, Trip.tenant_id == who.tenant_id)
    return installations.newest_first_page(s, q, Trip.started_at, Trip.id, limit, cursor)


def list_jobs(s: Session, who: Principal, status: str | None = None, limit: int = 100,
              cursor: str | None = None) -> tuple[list[Job], str | None]:
    """Newest first; a device key sees only its installation's jobs."""
    from app.services.installations import decode_cursor, encode_cursor

    q = select(Job).where(Job.tenant_id == who.tenant_id)
    if who.installation_id is not None:
        q = q.join(Trip, Trip.id == Job.trip_id).where(Trip.installation_id == who.installation_id)
    if status:
        q = q.where(Job.status == status)
    if cursor:
        (after,) = decode_cursor(cursor, 1)
        if not after.isdigit():
            raise Invalid("cursor: not a cursor returned by this API")
        q = q.where(Job.id < int(after))
    rows = list(s.scalars(q.order_by(Job.id.desc()).limit(limit + 1)))
    nxt = encode_cursor(rows[limit - 1].id) if len(rows) > limit else None
    return rows[:limit], nxt
