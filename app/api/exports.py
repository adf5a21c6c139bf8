"""Exports: an installation's KPI history and friction profiles (CSV or Parquet), a trip's profiles
and its raw file. Authenticated by API key, or by the dashboard's session cookie (downloads are GETs,
so they change nothing and need no CSRF token)."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query
from fastapi.responses import FileResponse, Response

from app import schemas
from app.api.common import Id
from app.api.deps import SessionDep, StateDep
from app.auth.keys import key_or_session_viewer
from app.core.errors import Gone, NotFound
from app.services import exports
from app.services.tenants import Principal

router = APIRouter(tags=["exports"])

Format = Annotated[Literal["csv", "parquet"], Query(description="csv or parquet")]
Viewer = Annotated[Principal, Depends(key_or_session_viewer)]
TABLE: dict[int | str, dict[str, Any]] = {
    200: {"content": {"text/csv": {"schema": {"type": "string"}},
                      "application/vnd.apache.parquet": {"schema": {"type": "string", "format": "binary"}}}}}


def _download(table, fmt: str, name: str) -> Response:
    return Response(exports.encode(table, fmt), media_type=exports.FORMATS[fmt],
                    headers={"Content-Disposition": f'attachment; filename="{name}.{fmt}"'})


@router.get("/installations/{installation_id}/kpis/export", response_class=Response, responses=TABLE)
def export_kpis(installation_id: Id, s: SessionDep, who: Viewer, format: Format = "csv",
                direction: schemas.Direction | None = None, since: dt.datetime | None = None,
                until: dt.datetime | None = None):
    """An installation's KPI history (every trip and direction, oldest first) as CSV or Parquet."""
    t = exports.kpi_table(s, who, installation_id, direction=direction, since=since, until=until)
    return _download(t, format, f"installation-{installation_id}-kpis")


@router.get("/installations/{installation_id}/profiles/export", response_class=Response, responses=TABLE)
def export_profiles(installation_id: Id, s: SessionDep, who: Viewer, format: Format = "csv",
                    direction: schemas.Direction | None = None, since: dt.datetime | None = None,
                    until: dt.datetime | None = None):
    """An installation's friction-vs-height profiles, one row per trip, direction and height bin."""
    t = exports.profile_table(s, who, installation_id, direction=direction, since=since, until=until)
    return _download(t, format, f"installation-{installation_id}-profiles")


@router.get("/installations/{installation_id}/trips/{trip_id}/profiles/export", response_class=Response,
            responses=TABLE)
def export_trip_profiles(installation_id: Id, trip_id: Id, s: SessionDep, who: Viewer, format: Format = "csv"):
    """One trip's friction-vs-height profiles (both directions) as CSV or Parquet."""
    from app.services.trips import get_trip

    get_trip(s, who, installation_id, trip_id)
    t = exports.profile_table(s, who, installation_id, trip_id=trip_id)
    return _download(t, format, f"trip-{trip_id}-profiles")


@router.get("/installations/{installation_id}/trips/{trip_id}/raw", response_class=FileResponse,
            responses={200: {"content": {t: {"schema": {"type": "string", "format": "binary"}} for t in (
                "application/vnd.apache.parquet", "text/csv", "application/json", "application/octet-stream")}}})
def export_raw_trip(installation_id: Id, trip_id: Id, s: SessionDep, state: StateDep, who: Viewer):
    """The trip log exactly as uploaded (Parquet, CSV or JSON)."""
    from app.services import rawstore

    trip = exports.raw_trip(s, who, installation_id, trip_id)
    if trip.raw_state != "present":
        when = f" on {trip.raw_expired_at:%Y-%m-%d}" if trip.raw_expired_at else ""
        raise Gone(f"the raw file of trip {trip_id} was deleted{when} by the tenant's retention "
                   "(GET /api/v1/storage); its KPIs, profiles and alarms are kept")
    media = {"parquet": "application/vnd.apache.parquet", "csv": "text/csv", "json": "application/json"}
    store = rawstore.for_settings(state.settings)
    path = store.local_path(trip.storage_path)
    if path is not None:
        if not path.exists():
            raise NotFound(f"the raw file of trip {trip_id} is missing from storage")
        return FileResponse(path, media_type=media.get(trip.fmt, "application/octet-stream"),
                            filename=f"{trip.trip_uid}.{trip.fmt}")
    if not store.exists(trip.storage_path):
        raise NotFound(f"the raw file of trip {trip_id} is missing from storage")
    return Response(store.get(trip.storage_path), media_type=media.get(trip.fmt, "application/octet-stream"),
                    headers={"Content-Disposition": f'attachment; filename="{trip.trip_uid}.{trip.fmt}"'})
