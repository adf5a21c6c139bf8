"""Read queries of the dashboard pages: the ranked, filtered, keyset-paginated fleet; per-installation
sparklines, last trips and open alarms of one page; the deviation heatmap of an installation.

The fleet's rank is the API's condition score (:func:`app.services.history.fleet`): the latest max
|deviation| over the directions divided by the alarm threshold, plus one per open or acknowledged
alarm. It is computed in SQL for every installation of the filter (each latest KPI is one backward
seek of ``ix_trip_kpis_history_dir``, each alarm count one of ``ix_alarms_installation_status``), so
a page costs the same at any depth; pages are cut by the keyset ``(score, id)``.
"""

from __future__ import annotations

import datetime as dt
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import Text, and_, case, cast, exists, func, or_, select, text
from sqlalchemy.orm import Session

from app.core.errors import Invalid
from app.models import Alarm, Installation, Job, Trip, TripKpi, TripProfile
from app.services.installations import decode_cursor, encode_cursor
from app.services.tenants import Principal

ALARM_FILTERS = ("any", "open", "acknowledged", "none")
ACTIVE = ("open", "acknowledged")
SPARK_POINTS = 30


@dataclass
class FleetRow:
    id: int
    name: str
    preset: str
    condition: float | None
    latest_up: float | None
    latest_down: float | None
    threshold_n: float
    n_active_alarms: int
    last_trip_at: dt.datetime | None = None
    alarms: list[Alarm] | None = None
    spark: list[float] | None = None
    baseline: Any = None  # app.schemas.LearningStatus: whether its alarms rest on a learned baseline yet


def _latest_kpi(direction: str):
    return (select(TripKpi.max_abs_deviation)
            .where(TripKpi.installation_id == Installation.id, TripKpi.direction == direction)
            .order_by(TripKpi.started_at.desc(), TripKpi.id.desc()).limit(1)
            .correlate(Installation).scalar_subquery())


def _has_alarm(statuses):
    return exists().where(Alarm.installation_id == Installation.id, Alarm.status.in_(statuses))


def _filtered(who: Principal, name: str | None, preset: str | None, alarm: str):
    conds = [Installation.tenant_id == who.tenant_id]
    if who.installation_id is not None:
        conds.append(Installation.id == who.installation_id)
    if name:
        like = "%" + name.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"
        conds.append(func.lower(Installation.name).like(like.lower(), escape="\\"))
    if preset:
        conds.append(Installation.preset == preset)
    if alarm == "open":
        conds.append(_has_alarm(("open",)))
    elif alarm == "acknowledged":
        conds.append(_has_alarm(("acknowledged",)))
    elif alarm == "none":
        conds.append(~_has_alarm(ACTIVE))
    elif alarm != "any":
        raise Invalid(f"alarm filter must be one of {', '.join(ALARM_FILTERS)}, not {alarm!r}",
                      [{"channel": "alarm", "row": None, "message": "unknown alarm filter"}])
    return conds


SORTS = ("condition", "due")
#: installations with no due date sort after every real one (a date no forecast reaches)
NEVER_DUE = dt.datetime(9999, 12, 31, tzinfo=dt.timezone.utc)


def _bad_cursor() -> Invalid:
    return Invalid("cursor: not a cursor returned by this page",
                   [{"channel": "cursor", "row": None, "message": "malformed cursor"}])


def fleet_page(s: Session, who: Principal, *, name: str | None = None, preset: str | None = None,
               alarm: str = "any", limit: int = 50, cursor: str | None = None, sort: str = "condition"
               ) -> tuple[list[FleetRow], str | None, int]:
    """One page of the fleet, worst first (``sort="due"``: by the earliest forecast due date of each
    installation's active alarms, those without one last); (rows, next cursor, number of installations
    matching). Keyset pages: (rank, id), or (due date, id)."""
    if sort not in SORTS:
        raise Invalid(f"sort must be one of {', '.join(SORTS)}, not {sort!r}",
                      [{"channel": "sort", "row": None, "message": "unknown sort"}])
    conds = _filtered(who, name, preset, alarm)
    n_open = (select(func.count()).select_from(Alarm)
              .where(Alarm.installation_id == Installation.id, Alarm.status.in_(ACTIVE))
              .correlate(Installation).scalar_subquery())
    due = (select(func.min(Alarm.due_at)).where(Alarm.installation_id == Installation.id, Alarm.status.in_(ACTIVE))
           .correlate(Installation).scalar_subquery())
    thr = func.coalesce(Installation.alarm_config["threshold_n"].as_float(), 1.0)
    # OFFSET 0 keeps PostgreSQL from flattening the subquery into the outer one, where each of the
    # many references to up/down/n_open below would run its correlated subquery again (10 s, not
    # 0.1 s, for 10,000 installations)
    columns = [Installation.id, Installation.name, Installation.preset, thr.label("thr"),
               _latest_kpi("up").label("up"), _latest_kpi("down").label("down"), n_open.label("n_open")]
    if sort == "due":
        columns.append(func.coalesce(due, NEVER_DUE).label("due"))
    inner = select(*columns).where(*conds).offset(0).subquery()
    up, down, n = inner.c.up, inner.c.down, inner.c.n_open
    worst = case((up.is_(None), down), (down.is_(None), up), (up >= down, up), else_=down)
    condition = case((worst.is_(None), case((n > 0, n * 1.0), else_=None)), else_=worst / inner.c.thr + n)
    mid = select(inner, condition.label("condition"), func.coalesce(condition, -1.0).label("rank")).subquery()
    q = select(mid)
    if cursor:
        k_s, i_s = decode_cursor(cursor, 2)
        try:
            key, i = (dt.datetime.fromisoformat(k_s) if sort == "due" else float(k_s)), int(i_s)
        except ValueError:
            raise _bad_cursor() from None
        if sort == "due":
            q = q.where(or_(mid.c.due > key, and_(mid.c.due == key, mid.c.id > i)))
        else:
            q = q.where(or_(mid.c.rank < key, and_(mid.c.rank == key, mid.c.id > i)))
    if s.get_bind().dialect.name == "postgresql":
        # the ranking's cost estimate (10,000 correlated seeks) crosses jit_above_cost, and compiling
        # it costs ~50 ms of a ~100 ms query; ends with the transaction
        s.execute(text("SET LOCAL jit = off"))
    order = (mid.c.due, mid.c.id) if sort == "due" else (mid.c.rank.desc(), mid.c.id)
    rows = s.execute(q.order_by(*order).limit(limit + 1)).all()
    nxt = None
    if len(rows) > limit:
        last = rows[limit - 1]
        if sort == "due":
            d = last.due if last.due.tzinfo else last.due.replace(tzinfo=dt.timezone.utc)
            nxt = encode_cursor(d.isoformat(), last.id)
        else:
            nxt = encode_cursor(repr(float(last.rank)), last.id)
    total = s.scalar(select(func.count()).select_from(Installation).where(*conds))
    out = [FleetRow(id=r.id, name=r.name, preset=r.preset, condition=r.condition, latest_up=r.up,
                    latest_down=r.down, threshold_n=float(r.thr), n_active_alarms=int(r.n_open))
           for r in rows[:limit]]
    _decorate(s, who, out)
    return out, nxt, int(total or 0)


def _decorate(s: Session, who: Principal, rows: list[FleetRow]) -> None:
    """Open alarms, last trip time, the recent max-|deviation| trend and the learning status of the
    page's installations."""
    from app.services import baselines

    ids = [r.id for r in rows]
    if not ids:
        return
    by_id = {r.id: r for r in rows}
    configs = list(s.execute(select(Installation.id, Installation.alarm_config).where(Installation.id.in_(ids))))
    for iid, status in baselines.learning_status(s, configs).items():
        by_id[iid].baseline = status
    alarms: dict[int, list[Alarm]] = {}
    spark: dict[int, list[float]] = {}
    for r in rows:
        r.alarms = alarms[r.id] = []
        r.spark = spark[r.id] = []
    for a in s.scalars(select(Alarm).where(Alarm.tenant_id == who.tenant_id, Alarm.installation_id.in_(ids),
                                           Alarm.status.in_(ACTIVE)).order_by(Alarm.height_m)):
        alarms[a.installation_id].append(a)
    for iid, last in s.execute(select(Trip.installation_id, func.max(Trip.started_at))
                               .where(Trip.tenant_id == who.tenant_id, Trip.installation_id.in_(ids))
                               .group_by(Trip.installation_id)):
        if last is not None and last.tzinfo is None:  # SQLite's func.max returns the stored naive text
            last = dt.datetime.fromisoformat(str(last)).replace(tzinfo=dt.timezone.utc)
        elif isinstance(last, str):
            last = dt.datetime.fromisoformat(last).replace(tzinfo=dt.timezone.utc)
        by_id[iid].last_trip_at = last
    rn = func.row_number().over(partition_by=TripKpi.installation_id,
                                order_by=(TripKpi.started_at.desc(), TripKpi.id.desc())).label("rn")
    sub = (select(TripKpi.installation_id, TripKpi.started_at, TripKpi.id, TripKpi.max_abs_deviation, rn)
           .where(TripKpi.tenant_id == who.tenant_id, TripKpi.installation_id.in_(ids)).subquery())
    for iid, v in s.execute(select(sub.c.installation_id, sub.c.max_abs_deviation).where(sub.c.rn <= SPARK_POINTS)
                            .order_by(sub.c.installation_id, sub.c.started_at, sub.c.id)):
        if v is not None:
            spark[iid].append(float(v))


def presets(s: Session, who: Principal) -> list[str]:
    return list(s.scalars(select(Installation.preset).where(Installation.tenant_id == who.tenant_id)
                          .group_by(Installation.preset).order_by(Installation.preset)))


@dataclass
class Heatmap:
    direction: str
    times: list[dt.datetime]      # start of each column (the first trip it averages)
    trips_per_column: int
    centres: list[float]          # bin centres, m
    z: np.ndarray                 # (bins, columns) mean deviation, N; NaN where no sample
    n_trips: int
    skipped_other_bins: int


def deviation_heatmap(s: Session, installation_id: int, *, max_trips: int = 5000,
                      max_columns: int = 600) -> list[Heatmap]:
    """Deviation by height and trip time per direction, from the latest ``max_trips`` profiles of
    each. Consecutive trips are averaged into at most ``max_columns`` columns (a rail defect's band
    persists over trips; the page stays light). Profiles on other bins than the newest are skipped.
    The caller has checked the installation is visible."""
    out = []
    for direction in ("up", "down"):
        # on rail height where the trips have it: a rail defect is a band at its own height (not at
        # its shoe levels' car heights); profiles stored with car height only are shown on car height
        edges = None
        for basis in ("rail", "car"):
            mine = (TripProfile.installation_id == installation_id, TripProfile.direction == direction,
                    TripProfile.height_basis == basis)
            edges = s.scalar(select(TripProfile.bin_edges).where(*mine)
                             .order_by(TripProfile.started_at.desc(), TripProfile.id.desc()).limit(1))
            if edges is not None:
                break
        if edges is None:
            continue
        # Core rows (no ORM), the edges' length rather than the edges, and the deviations as JSON
        # text decoded in one call: 0.15 s instead of 1.2 s for 5,000 trips per direction
        rows = s.connection().execute(
            select(TripProfile.started_at, cast(TripProfile.deviation, Text).label("dev"),
                   func.json_array_length(TripProfile.bin_edges).label("n_edges")).where(*mine)
            .order_by(TripProfile.started_at.desc(), TripProfile.id.desc()).limit(max_trips)).all()
        keep = [r for r in reversed(rows) if r.n_edges == len(edges)]
        nb = len(edges) - 1
        flat = ",".join(r.dev for r in keep).replace("[", "").replace("]", "").replace("null", "nan")
        d = np.fromstring(flat, dtype=float, sep=",")  # numpy's C parser: 4x json.loads here
        if d.size != len(keep) * nb:
            raise ValueError(f"installation {installation_id}: a {direction} profile's deviation does not "
                             f"have one value per height bin ({nb})")
        d = d.reshape(-1, nb)
        per = max(1, -(-len(keep) // max_columns))
        ncol = -(-len(keep) // per)
        pad = ncol * per - len(keep)
        if pad:
            d = np.vstack([d, np.full((pad, nb), np.nan)])
        with warnings.catch_warnings():  # all-NaN cells stay NaN (drawn empty), no warning
            warnings.simplefilter("ignore", RuntimeWarning)
            z = np.nanmean(d.reshape(ncol, per, nb), axis=1).T
        centres = [0.5 * (a + b) for a, b in zip(edges[:-1], edges[1:])]
        out.append(Heatmap(direction, [keep[k * per].started_at for k in range(ncol)], per, centres, z,
                           len(keep), len(rows) - len(keep)))
    return out


def kpi_series(s: Session, installation_id: int, limit: int = 5000) -> list[Any]:
    """The latest ``limit`` KPI rows, oldest first (for the history plot): plain rows with the
    columns the plot reads, not ORM objects (a tenth of the time for 5,000 rows)."""
    rows = s.connection().execute(select(TripKpi.direction, TripKpi.started_at, TripKpi.max_abs_deviation, TripKpi.rms_deviation,
                            TripKpi.max_deviation_height).where(TripKpi.installation_id == installation_id)
                     .order_by(TripKpi.started_at.desc(), TripKpi.id.desc()).limit(limit)).all()
    return list(reversed(rows))


@dataclass(frozen=True, slots=True)
class RecentTrip:
    trip: Trip
    job: Job | None  # the trip's latest analysis job


def recent_trips(s: Session, installation_id: int, limit: int = 20) -> list[RecentTrip]:
    """The installation's newest trips, each with its latest job."""
    trips = list(s.scalars(select(Trip).where(Trip.installation_id == installation_id)
                           .order_by(Trip.started_at.desc(), Trip.id.desc()).limit(limit)))
    ids = [t.id for t in trips]
    jobs: dict[int | None, Job] = {}
    if ids:
        for j in s.scalars(select(Job).where(Job.trip_id.in_(ids)).order_by(Job.id)):
            jobs[j.trip_id] = j  # the latest job per trip wins
    return [RecentTrip(t, jobs.get(t.id)) for t in trips]
