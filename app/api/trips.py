"""Trips: upload a trip log, list and read trips, the trip's friction-vs-height figure."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Literal

from fastapi import APIRouter, Query, Request

from app import schemas
from app.api.common import Cursor, Id, Instant, Limit
from app.api.deps import SessionDep, StateDep, Uploader, Viewer
from app.core.errors import Invalid
from app.services import calibrations, history, trips

if TYPE_CHECKING:
    from liftcore.trip.codecs import Format

router = APIRouter(tags=["trips"])


CONTENT_TYPES: dict[str, Format | None] = {
    "application/vnd.apache.parquet": "parquet", "application/x-parquet": "parquet", "application/parquet": "parquet",
    "text/csv": "csv", "application/csv": "csv", "application/json": "json",
    "application/octet-stream": None,  # sniffed (Parquet magic, JSON object, else CSV)
}

UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "description": "One trip log (liftcore.trip schema): Parquet (preferred), CSV, or JSON "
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



# -- trips ------------------------------------------------------------------------------------------

def _format(request: Request, fmt: Format | None) -> Format | None:
    if fmt:
        return fmt
    ctype = (request.headers.get("content-type") or "application/octet-stream").split(";")[0].strip().lower()
    if ctype not in CONTENT_TYPES:
        raise _Unsupported(f"unsupported Content-Type {ctype!r}; send one of {', '.join(CONTENT_TYPES)}")
    return CONTENT_TYPES[ctype]


class _Unsupported(Invalid):
    status_code = 415


@router.post("/installations/{installation_id}/trips", status_code=202, response_model=schemas.UploadAccepted,
             openapi_extra=UPLOAD_BODY)
async def upload_trip(
    installation_id: Id, request: Request, state: StateDep, who: Uploader,
    trip_id: Annotated[str | None, Query(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._:-]+$",
                                          description="overrides the file's meta.trip_id")] = None,
    start_time: Annotated[Instant | None, Query(description="timezone-aware ISO 8601")] = None,
    load_kg: Annotated[float | None, Query(ge=0, le=1e5)] = None,
    mode: Literal["service", "commissioning"] | None = None,
    rate_hz: Annotated[float | None, Query(gt=0, le=1e6)] = None,
    start_height_m: Annotated[float | None, Query(ge=-10, le=1000, description="cabin height at departure "
                                                   "(metadata extra.start_height_m)")] = None,
    format: Literal["parquet", "csv", "json"] | None = Query(None, description="default: from Content-Type"),
):
    """Upload one trip log; it is stored durably and analysed in the background (202 with the job)."""
    overrides: dict[str, Any] = {k: v for k, v in {"trip_id": trip_id, "start_time": start_time,
                                                   "load_kg": load_kg, "mode": mode, "rate_hz": rate_hz}.items()
                                 if v is not None}
    if start_height_m is not None:
        overrides["extra"] = {"start_height_m": start_height_m}
    return await trips.upload(state, who, installation_id, request.stream(), _format(request, format), overrides,
                              request.headers.get("content-length"))


def _job(j) -> schemas.JobPublic:
    return schemas.JobPublic.model_validate(j)


def _profile(p) -> schemas.ProfilePublic:
    coverage = (p.meta or {}).get("coverage", {}).get(p.direction) if p.height_basis == "car" else None
    return schemas.ProfilePublic(direction=p.direction, height_basis=p.height_basis, bin_edges=p.bin_edges,
                                 counts=p.counts, estimated=p.estimated, twin=p.twin, deviation=p.deviation,
                                 measured=p.measured, defects=p.defects, cw_twin=p.cw_twin, speed=p.speed,
                                 acceleration=p.acceleration,
                                 coverage=schemas.CoveragePublic(**coverage) if coverage else None)


def _profile_order(p) -> tuple:
    """Up before down, car height before rail height."""
    return (p.direction != "up", p.height_basis != "car")


@router.get("/installations/{installation_id}/trips", response_model=schemas.TripPage)
def list_trips(installation_id: Id, s: SessionDep, who: Viewer, limit: Limit = 100,
               cursor: Cursor = None):
    """List an installation's trips, newest first, paginated."""
    rows, nxt = trips.list_trips(s, who, installation_id, limit, cursor)
    return schemas.TripPage(items=[schemas.TripSummary.model_validate(t) for t in rows], next_cursor=nxt)


@router.get("/installations/{installation_id}/trips/{trip_id}", response_model=schemas.TripPublic)
def read_trip(installation_id: Id, trip_id: Id, s: SessionDep, who: Viewer):
    """One trip with its job, KPIs and friction-vs-height profiles."""
    trip = trips.get_trip(s, who, installation_id, trip_id)
    d = trips.trip_details(s, trip)
    return schemas.TripPublic(
        id=trip.id, installation_id=trip.installation_id, trip_uid=trip.trip_uid, started_at=trip.started_at,
        load_kg=trip.load_kg, mode=trip.mode, fmt=trip.fmt, sha256=trip.sha256, size_bytes=trip.size_bytes,
        n_samples=trip.n_samples, duration_s=trip.duration_s, created_at=trip.created_at,
        commissioning=trip.commissioning, raw_state=trip.raw_state, raw_expired_at=trip.raw_expired_at,
        calibration_url=calibrations.calibration_url(trip.installation_id) if trip.commissioning else None,
        job=_job(d.job) if d.job else None, kpis=[schemas.KpiPublic.model_validate(k) for k in d.kpis],
        profiles=[_profile(p) for p in sorted(d.profiles, key=_profile_order)],
        signals=[schemas.SignalPublic.model_validate(x) for x in d.signals])


@router.get("/installations/{installation_id}/trips/{trip_id}/plot", response_model=schemas.Figure)
def plot_trip(installation_id: Id, trip_id: Id, s: SessionDep, who: Viewer):
    """The trip's friction-vs-height profiles as a Plotly figure."""
    trip = trips.get_trip(s, who, installation_id, trip_id)
    d = trips.trip_details(s, trip)
    return history.trip_figure(d.profiles, f"trip {trip.trip_uid}")


