"""The HTTP API, version 1. Routes parse, call a service, shape the answer; nothing else."""

from __future__ import annotations

import datetime as dt
import logging
import time
from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import select

from app import schemas
from app.api.deps import Admin, Reader, SessionDep, StateDep, Uploader, Viewer
from app.errors import Invalid, NotFound, PayloadTooLarge
from app.jobs.reconciler import dispatch, dispatch_new
from app.models import Job, Trip, utcnow
from app.services import alarms, history, installations, trips
from app.services.storage import Upload

log = logging.getLogger(__name__)

ERRORS = {code: {"model": schemas.ErrorBody} for code in (400, 401, 403, 404, 409, 413, 415, 422, 503)}
router = APIRouter(prefix="/api/v1", responses=ERRORS)

Id = Annotated[int, Path(ge=1, le=2**31 - 1)]
Limit = Annotated[int, Query(ge=1, le=1000)]

CONTENT_TYPES = {
    "application/vnd.apache.parquet": "parquet", "application/x-parquet": "parquet", "application/parquet": "parquet",
    "text/csv": "csv", "application/csv": "csv", "application/json": "json",
    "application/octet-stream": None,  # sniffed (Parquet magic, JSON object, else CSV)
}

UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "description": "One trip log (liftcore.io schema): Parquet (preferred), CSV, or JSON "
                       '{"meta": {...}, "columns": {...}}. Metadata in the file may be overridden by the query.',
        "content": {
            "application/vnd.apache.parquet": {"schema": {"type": "string", "format": "binary"}},
            "text/csv": {"schema": {"type": "string"}},
            "application/json": {"schema": {"type": "object", "properties": {
                "meta": {"type": "object"}, "columns": {"type": "object"}}}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


def _inst(i) -> schemas.InstallationPublic:
    return installations.to_public(i)


# -- installations -------------------------------------------------------------------------------

@router.post("/installations", status_code=201, response_model=schemas.InstallationPublic, tags=["installations"])
def create_installation(body: schemas.InstallationCreate, s: SessionDep, who: Admin):
    inst = installations.create(s, who, body)
    s.commit()
    return _inst(inst)


@router.get("/installations", response_model=schemas.InstallationList, tags=["installations"])
def list_installations(s: SessionDep, who: Reader, limit: Limit = 100, cursor: str | None = Query(None, max_length=200)):
    rows, nxt = installations.list_(s, who, limit, cursor)
    return schemas.InstallationList(items=[_inst(i) for i in rows], next_cursor=nxt)


@router.get("/installations/{installation_id}", response_model=schemas.InstallationPublic, tags=["installations"])
def read_installation(installation_id: Id, s: SessionDep, who: Reader):
    return _inst(installations.get(s, who, installation_id))


@router.patch("/installations/{installation_id}", response_model=schemas.InstallationPublic, tags=["installations"])
def update_installation(installation_id: Id, body: schemas.InstallationUpdate, s: SessionDep, who: Admin):
    inst = installations.update(s, who, installation_id, body)
    s.commit()
    return _inst(inst)


# -- trips ------------------------------------------------------------------------------------------

def _format(request: Request, fmt: str | None) -> str | None:
    if fmt:
        return fmt
    ctype = (request.headers.get("content-type") or "application/octet-stream").split(";")[0].strip().lower()
    if ctype not in CONTENT_TYPES:
        raise _Unsupported(f"unsupported Content-Type {ctype!r}; send one of {', '.join(CONTENT_TYPES)}")
    return CONTENT_TYPES[ctype]


class _Unsupported(Invalid):
    status_code = 415


@router.post("/installations/{installation_id}/trips", status_code=202, response_model=schemas.UploadAccepted,
             tags=["trips"], openapi_extra=UPLOAD_BODY)
async def upload_trip(
    installation_id: Id, request: Request, state: StateDep, who: Uploader,
    trip_id: Annotated[str | None, Query(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._:-]+$",
                                          description="overrides the file's meta.trip_id")] = None,
    start_time: Annotated[dt.datetime | None, Query(description="timezone-aware ISO 8601")] = None,
    load_kg: Annotated[float | None, Query(ge=0, le=1e5)] = None,
    mode: Literal["service", "commissioning"] | None = None,
    rate_hz: Annotated[float | None, Query(gt=0, le=1e6)] = None,
    start_height_m: Annotated[float | None, Query(ge=-10, le=1000, description="cabin height at departure "
                                                   "(metadata extra.start_height_m)")] = None,
    format: Literal["parquet", "csv", "json"] | None = Query(None, description="default: from Content-Type"),
):
    t0 = time.perf_counter()
    m = state.metrics
    fmt = _format(request, format)
    cap = state.settings.max_upload_bytes
    declared = request.headers.get("content-length")

    def lookup():  # 404 for other tenants' (or other devices') installations, before reading the body
        with state.sessions() as s:
            installations.check_visible(s, who, installation_id)

    if not who.can_see_installation(installation_id):
        raise NotFound(f"installation {installation_id} not found")
    seen = (who.tenant_id, installation_id)
    if state.installations_seen.get(seen) is None:
        await run_in_threadpool(lookup)
        state.installations_seen.put(seen, True)
    if declared is not None and declared.isdigit() and int(declared) > cap:
        m.uploads.labels("too_large").inc()
        raise PayloadTooLarge(f"trip upload of {declared} bytes exceeds the limit of {cap} bytes")
    overrides = {k: v for k, v in {"trip_id": trip_id, "start_time": start_time, "load_kg": load_kg,
                                   "mode": mode, "rate_hz": rate_hz}.items() if v is not None}
    if start_height_m is not None:
        overrides["extra"] = {"start_height_m": start_height_m}
    # The event loop only collects the body (checking the cap); writing, hashing, fsync, parsing, the
    # transaction and the dispatch run below in one thread-pool call, where they overlap with the
    # other requests (file I/O, hashing, Parquet decoding and the database release the GIL).
    upload = Upload(state.settings.tmp_dir, cap)
    try:
        async for chunk in request.stream():
            upload.write(chunk)  # raises PayloadTooLarge as soon as the cap is passed
        if upload.size == 0:
            raise Invalid("empty body: send the trip log as the request body",
                          [{"channel": None, "row": None, "message": "empty body"}])
    except BaseException as exc:
        upload.discard()
        if isinstance(exc, PayloadTooLarge):
            m.uploads.labels("too_large").inc()
        raise

    def store() -> tuple[trips.Accepted, bool]:
        acc = trips.ingest(state.sessions, state.settings, who, installation_id, upload, fmt, overrides)
        return acc, acc.created and dispatch_new(state.sessions, state.queue, acc.job_id)

    try:
        acc, dispatched = await run_in_threadpool(store)
    except Invalid:
        m.uploads.labels("invalid").inc()
        raise
    except Exception as exc:
        m.uploads.labels("conflict" if getattr(exc, "status_code", 0) == 409 else "error").inc()
        raise
    if acc.created:
        m.uploads.labels("accepted").inc()
        m.upload_bytes.inc(upload.size)
        if not dispatched:
            m.dispatch_failures.inc()
    else:
        m.uploads.labels("duplicate").inc()
    m.request_latency.observe(time.perf_counter() - t0)
    return schemas.UploadAccepted(**acc.__dict__)


def _job(j) -> schemas.JobPublic:
    return schemas.JobPublic.model_validate(j)


def _profile(p) -> schemas.ProfilePublic:
    return schemas.ProfilePublic(direction=p.direction, bin_edges=p.bin_edges, counts=p.counts,
                                 estimated=p.estimated, twin=p.twin, deviation=p.deviation, measured=p.measured)


@router.get("/installations/{installation_id}/trips", response_model=schemas.TripPage, tags=["trips"])
def list_trips(installation_id: Id, s: SessionDep, who: Viewer, limit: Limit = 100,
               cursor: str | None = Query(None, max_length=200)):
    rows, nxt = trips.list_trips(s, who, installation_id, limit, cursor)
    return schemas.TripPage(items=[schemas.TripSummary.model_validate(t) for t in rows], next_cursor=nxt)


@router.get("/installations/{installation_id}/trips/{trip_id}", response_model=schemas.TripPublic, tags=["trips"])
def read_trip(installation_id: Id, trip_id: Id, s: SessionDep, who: Viewer):
    trip = trips.get_trip(s, who, installation_id, trip_id)
    d = trips.trip_details(s, trip)
    return schemas.TripPublic(
        id=trip.id, installation_id=trip.installation_id, trip_uid=trip.trip_uid, started_at=trip.started_at,
        load_kg=trip.load_kg, mode=trip.mode, fmt=trip.fmt, sha256=trip.sha256, size_bytes=trip.size_bytes,
        n_samples=trip.n_samples, duration_s=trip.duration_s, created_at=trip.created_at,
        job=_job(d["job"]) if d["job"] else None, kpis=[schemas.KpiPublic.model_validate(k) for k in d["kpis"]],
        profiles=[_profile(p) for p in d["profiles"]])


@router.get("/installations/{installation_id}/trips/{trip_id}/plot", response_model=schemas.Figure, tags=["plots"])
def plot_trip(installation_id: Id, trip_id: Id, s: SessionDep, who: Viewer):
    trip = trips.get_trip(s, who, installation_id, trip_id)
    d = trips.trip_details(s, trip)
    return history.trip_figure(d["profiles"], f"trip {trip.trip_uid}")


# -- KPIs, fleet, alarms ---------------------------------------------------------------------------------

@router.get("/installations/{installation_id}/kpis", response_model=schemas.KpiPage, tags=["kpis"])
def kpi_history(installation_id: Id, s: SessionDep, who: Viewer, since: dt.datetime | None = None,
                until: dt.datetime | None = None, direction: schemas.Direction | None = None, limit: Limit = 100,
                cursor: str | None = Query(None, max_length=200)):
    rows, nxt = history.kpi_history(s, who, installation_id, since=since, until=until, direction=direction,
                                    limit=limit, cursor=cursor)
    return schemas.KpiPage(items=[schemas.KpiPublic.model_validate(r) for r in rows], next_cursor=nxt)


@router.get("/installations/{installation_id}/kpis/plot", response_model=schemas.Figure, tags=["plots"])
def plot_kpis(installation_id: Id, s: SessionDep, who: Viewer, since: dt.datetime | None = None,
              until: dt.datetime | None = None, direction: schemas.Direction | None = None, limit: Limit = 1000):
    inst = installations.get(s, who, installation_id)
    rows, _ = history.kpi_history(s, who, installation_id, since=since, until=until, direction=direction, limit=limit)
    return history.history_figure(rows, f"{inst.name}: deviation KPIs")


@router.get("/fleet", response_model=schemas.Fleet, tags=["fleet"])
def fleet(s: SessionDep, who: Viewer):
    entries = history.fleet(s, who)
    return schemas.Fleet(items=[schemas.FleetEntry(
        installation=_inst(e["installation"]), condition=e["condition"],
        latest=[schemas.KpiPublic.model_validate(k) for k in e["latest"]],
        open_alarms=[schemas.AlarmPublic.model_validate(a) for a in e["open_alarms"]]) for e in entries])


@router.get("/alarms", response_model=list[schemas.AlarmPublic], tags=["alarms"])
def list_alarms(s: SessionDep, who: Viewer, installation_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
                status: schemas.AlarmStatus | None = None, limit: Limit = 100):
    return [schemas.AlarmPublic.model_validate(a) for a in alarms.list_(s, who, installation_id, status, limit)]


@router.post("/alarms/{alarm_id}/acknowledge", response_model=schemas.AlarmPublic, tags=["alarms"])
def acknowledge_alarm(alarm_id: Id, s: SessionDep, who: Viewer):
    a = alarms.transition(s, who, alarm_id, "acknowledge")
    s.commit()
    return schemas.AlarmPublic.model_validate(a)


@router.post("/alarms/{alarm_id}/resolve", response_model=schemas.AlarmPublic, tags=["alarms"])
def resolve_alarm(alarm_id: Id, s: SessionDep, who: Viewer):
    a = alarms.transition(s, who, alarm_id, "resolve")
    s.commit()
    return schemas.AlarmPublic.model_validate(a)


# -- jobs -------------------------------------------------------------------------------------------------

def _get_job(s, who, job_id: int) -> Job:
    job = s.scalar(select(Job).where(Job.id == job_id, Job.tenant_id == who.tenant_id))
    if job is not None and who.installation_id is not None:
        trip = s.get(Trip, job.trip_id)
        if trip.installation_id != who.installation_id:
            job = None
    if job is None:
        raise NotFound(f"job {job_id} not found")
    return job


@router.get("/jobs", response_model=schemas.JobPage, tags=["jobs"])
def list_jobs(s: SessionDep, who: Reader, status: schemas.JobStatus | None = None, limit: Limit = 100,
              cursor: str | None = Query(None, max_length=200)):
    rows, nxt = trips.list_jobs(s, who, status, limit, cursor)
    return schemas.JobPage(items=[_job(j) for j in rows], next_cursor=nxt)


@router.get("/jobs/{job_id}", response_model=schemas.JobPublic, tags=["jobs"])
def read_job(job_id: Id, s: SessionDep, who: Reader):
    return _job(_get_job(s, who, job_id))


@router.post("/jobs/{job_id}/retry", status_code=202, response_model=schemas.JobPublic, tags=["jobs"])
def retry_job(job_id: Id, s: SessionDep, state: StateDep, who: Admin):
    job = _get_job(s, who, job_id)
    if job.status != "failed":
        raise Invalid(f"job {job_id} is {job.status}; only failed jobs can be retried")
    # The last error stays on the row until the retry succeeds; attempts start over.
    job.status, job.attempts, job.worker_id, job.lease_until, job.dispatched_at = "queued", 0, None, None, None
    job.updated_at = utcnow()
    s.commit()
    dispatch(state.sessions, state.queue, [job.id])
    s.refresh(job)
    return _job(job)
