"""Exports of what the dashboard shows: KPI history and friction profiles as CSV or Parquet tables.

Columns carry the API's names (:class:`app.schemas.KpiPublic`); profiles are exported long, one row
per (trip, direction, height bin), with the bin's edges and centre in m and the frictions in N.
Times are UTC (ISO 8601 in CSV, timestamp[us, UTC] in Parquet).
"""

from __future__ import annotations

import datetime as dt
import io

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import Trip, TripKpi, TripProfile
from app.services import installations
from app.services.tenants import Principal

FORMATS = {"csv": "text/csv; charset=utf-8", "parquet": "application/vnd.apache.parquet"}

KPI_COLUMNS = ("trip_id", "trip_uid", "direction", "started_at", "n_samples", "rms_deviation", "max_abs_deviation",
               "max_deviation_height", "mean_f_estimated", "mean_f_twin", "mean_f_measured")
PROFILE_COLUMNS = ("trip_id", "trip_uid", "direction", "height_basis", "started_at", "bin_lo_m", "bin_hi_m",
                   "height_m", "count", "estimated_n", "twin_n", "deviation_n", "measured_n", "cw_twin_n")
_TS = pa.timestamp("us", tz="UTC")
KPI_SCHEMA = pa.schema([("trip_id", pa.int64()), ("trip_uid", pa.string()), ("direction", pa.string()),
                        ("started_at", _TS), ("n_samples", pa.int64())]
                       + [(c, pa.float64()) for c in KPI_COLUMNS[5:]])
PROFILE_SCHEMA = pa.schema([("trip_id", pa.int64()), ("trip_uid", pa.string()), ("direction", pa.string()),
                            ("height_basis", pa.string()), ("started_at", _TS), ("bin_lo_m", pa.float64()),
                            ("bin_hi_m", pa.float64()), ("height_m", pa.float64()), ("count", pa.int64())]
                           + [(c, pa.float64()) for c in PROFILE_COLUMNS[9:]])


def _window(q, col, since: dt.datetime | None, until: dt.datetime | None):
    if since:
        q = q.where(col >= since)
    if until:
        q = q.where(col < until)
    return q


def kpi_table(s: Session, who: Principal, installation_id: int, *, direction: str | None = None,
              since: dt.datetime | None = None, until: dt.datetime | None = None) -> pa.Table:
    installations.check_visible(s, who, installation_id)
    q = (select(TripKpi, Trip.trip_uid).join(Trip, Trip.id == TripKpi.trip_id)
         .where(TripKpi.installation_id == installation_id, TripKpi.tenant_id == who.tenant_id))
    if direction:
        q = q.where(TripKpi.direction == direction)
    q = _window(q, TripKpi.started_at, since, until).order_by(TripKpi.started_at, TripKpi.id)
    cols: dict[str, list] = {c: [] for c in KPI_COLUMNS}
    for k, uid in s.execute(q):
        for c in KPI_COLUMNS:
            cols[c].append(uid if c == "trip_uid" else getattr(k, c))
    return pa.table(cols, schema=KPI_SCHEMA)


def profile_table(s: Session, who: Principal, installation_id: int, *, trip_id: int | None = None,
                  direction: str | None = None, since: dt.datetime | None = None,
                  until: dt.datetime | None = None) -> pa.Table:
    installations.check_visible(s, who, installation_id)
    q = (select(TripProfile, Trip.trip_uid).join(Trip, Trip.id == TripProfile.trip_id)
         .where(TripProfile.installation_id == installation_id, TripProfile.tenant_id == who.tenant_id))
    if trip_id is not None:
        q = q.where(TripProfile.trip_id == trip_id)
    if direction:
        q = q.where(TripProfile.direction == direction)
    q = _window(q, TripProfile.started_at, since, until).order_by(TripProfile.started_at, TripProfile.id)
    cols: dict[str, list] = {c: [] for c in PROFILE_COLUMNS}
    for p, uid in s.execute(q):
        e = p.bin_edges
        nb = len(e) - 1
        meas = p.measured or [None] * nb
        none = [None] * nb  # a rail-height row has only the deviation (estimated and twin are on car height)
        cols["trip_id"] += [p.trip_id] * nb
        cols["trip_uid"] += [uid] * nb
        cols["direction"] += [p.direction] * nb
        cols["height_basis"] += [p.height_basis] * nb
        cols["started_at"] += [p.started_at] * nb
        cols["bin_lo_m"] += e[:-1]
        cols["bin_hi_m"] += e[1:]
        cols["height_m"] += [0.5 * (a + b) for a, b in zip(e[:-1], e[1:])]
        cols["count"] += list(p.counts)
        cols["estimated_n"] += list(p.estimated) if p.estimated is not None else none
        cols["twin_n"] += list(p.twin) if p.twin is not None else none
        cols["deviation_n"] += list(p.deviation)
        cols["measured_n"] += list(meas)
        cols["cw_twin_n"] += list(p.cw_twin) if p.cw_twin is not None else none
    return pa.table(cols, schema=PROFILE_SCHEMA)


def encode(table: pa.Table, fmt: str) -> bytes:
    buf = io.BytesIO()
    if fmt == "parquet":
        pq.write_table(table, buf)
    else:
        pacsv.write_csv(table, buf)
    return buf.getvalue()


def raw_trip(s: Session, who: Principal, installation_id: int, trip_id: int) -> Trip:
    """The trip row whose raw file (``storage_path`` in the raw store) is asked for."""
    from app.services.trips import get_trip

    return get_trip(s, who, installation_id, trip_id)
