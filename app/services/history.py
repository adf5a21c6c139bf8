"""KPI history, fleet ranking and plot figures (read side)."""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.models import Alarm, Installation, TripKpi, TripProfile
from app.services import installations
from app.services.tenants import Principal


def kpi_history(s: Session, who: Principal, installation_id: int, *, since: dt.datetime | None = None,
                until: dt.datetime | None = None, direction: str | None = None, limit: int = 100,
                cursor: str | None = None) -> tuple[list[TripKpi], str | None]:
    """Newest first; keyset pagination on (started_at, id) so deep pages cost the same as the first."""
    installations.get(s, who, installation_id)
    q = select(TripKpi).where(TripKpi.installation_id == installation_id, TripKpi.tenant_id == who.tenant_id)
    if direction:
        q = q.where(TripKpi.direction == direction)
    if since:
        q = q.where(TripKpi.started_at >= since)
    if until:
        q = q.where(TripKpi.started_at < until)
    # the equal columns leading ix_trip_kpis_history(_dir), for the cursor's index seek
    prefix = [(TripKpi.installation_id, installation_id)] + ([(TripKpi.direction, direction)] if direction else [])
    return installations.newest_first_page(s, q, TripKpi.started_at, TripKpi.id, limit, cursor, prefix)


def twin_events(s: Session, who: Principal, installation_id: int, *, since: dt.datetime | None = None,
                until: dt.datetime | None = None) -> list[dict[str, Any]]:
    """The installation's calibration events (twin versions made, activated, rolled back) within
    [since, until), oldest first (:func:`app.services.twins.events`)."""
    from app.services import twins

    inst = installations.get(s, who, installation_id)
    return [e for e in twins.events(s, who, inst)
            if (since is None or e["at"] >= since) and (until is None or e["at"] < until)]


def _threshold(inst: Installation) -> float:
    return float(inst.alarm_config.get("threshold_n") or 1.0)


@dataclass(frozen=True, slots=True)
class FleetStanding:
    """One installation's place in the fleet ranking."""

    installation: Installation
    condition: float | None  # latest max |deviation| / threshold over the directions + one per open alarm
    latest: tuple[TripKpi, ...]  # the newest KPI row per direction, "up" first
    open_alarms: tuple[Alarm, ...]  # open and acknowledged, newest first


def fleet(s: Session, who: Principal, limit: int = 1000) -> list[FleetStanding]:
    """Installations ranked by condition (worst first): latest max |deviation| / threshold over the
    directions, plus one per open or acknowledged alarm. Installations without KPIs come last."""
    q = select(Installation).where(Installation.tenant_id == who.tenant_id)
    if who.installation_id is not None:
        q = q.where(Installation.id == who.installation_id)
    insts = list(s.scalars(q.order_by(Installation.id).limit(limit)))
    ids = [i.id for i in insts]
    if not ids:
        return []
    rn = func.row_number().over(partition_by=(TripKpi.installation_id, TripKpi.direction),
                                order_by=(TripKpi.started_at.desc(), TripKpi.id.desc())).label("rn")
    sub = select(TripKpi.id, rn).where(TripKpi.tenant_id == who.tenant_id,
                                       TripKpi.installation_id.in_(ids)).subquery()
    latest = list(s.scalars(select(TripKpi).join(sub, sub.c.id == TripKpi.id).where(sub.c.rn == 1)))
    alarms = list(s.scalars(select(Alarm).where(Alarm.tenant_id == who.tenant_id, Alarm.installation_id.in_(ids),
                                                Alarm.status.in_(("open", "acknowledged")))
                            .order_by(Alarm.raised_at.desc())))
    latest_of: dict[int, list[TripKpi]] = {i: [] for i in ids}
    alarms_of: dict[int, list[Alarm]] = {i: [] for i in ids}
    for k in latest:
        latest_of[k.installation_id].append(k)
    for a in alarms:
        alarms_of[a.installation_id].append(a)
    out = []
    for inst in insts:
        kpis, open_alarms = latest_of[inst.id], alarms_of[inst.id]
        devs = [k.max_abs_deviation for k in kpis if k.max_abs_deviation is not None]
        condition = (max(devs) / _threshold(inst) + len(open_alarms)) if devs else (
            float(len(open_alarms)) if open_alarms else None)
        kpis.sort(key=lambda k: k.direction, reverse=True)
        out.append(FleetStanding(inst, condition, tuple(kpis), tuple(open_alarms)))
    out.sort(key=lambda e: (e.condition is None, -(e.condition or 0.0), e.installation.id))
    return out


def _figure(fig) -> dict[str, Any]:
    # a Plotly figure is a JSON document already (the API returns it, the pages embed it): a dict, not
    # a dataclass
    return json.loads(fig.to_json())


def trip_figure(profiles: list[TripProfile], title: str) -> dict[str, Any]:
    """Friction vs car height per direction (estimated, twin, measured), the deviation (the KPI) vs
    car height, and the deviation on rail height with the trip's defects marked."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=1, cols=3, subplot_titles=("friction vs car height", "deviation (estimated − twin)",
                                                        "deviation on rail height"),
                        shared_yaxes=True)
    for p in profiles:
        e = p.bin_edges
        z = [0.5 * (a + b) for a, b in zip(e[:-1], e[1:])]
        if p.height_basis == "rail":
            fig.add_trace(go.Scatter(x=p.deviation, y=z, name=f"{p.direction}: on the rail", mode="lines"), 1, 3)
            found = p.defects or []
            if found:
                along_z = -1.0 if p.direction == "up" else 1.0  # a defect's size resists the motion
                fig.add_trace(go.Scatter(
                    x=[along_z * d["size_n"] for d in found], y=[d["height"] for d in found], mode="markers",
                    name=f"{p.direction}: defects", marker={"symbol": "x", "size": 10},
                    text=[f"{d['height']:.2f} m" + (f", {d['misalignment_mm']:.2f} mm" if d.get("misalignment_mm")
                                                    is not None else "") for d in found]), 1, 3)
            continue
        fig.add_trace(go.Scatter(x=p.estimated, y=z, name=f"{p.direction}: estimated", mode="lines"), 1, 1)
        fig.add_trace(go.Scatter(x=p.twin, y=z, name=f"{p.direction}: twin", mode="lines",
                                 line={"dash": "dash"}), 1, 1)
        if p.measured is not None:
            fig.add_trace(go.Scatter(x=p.measured, y=z, name=f"{p.direction}: measured", mode="markers"), 1, 1)
        fig.add_trace(go.Scatter(x=p.deviation, y=z, name=f"{p.direction}: deviation", mode="lines"), 1, 2)
    fig.update_layout(title=title, yaxis_title="height (m)", xaxis_title="friction (N)", xaxis2_title="N",
                      xaxis3_title="N")
    return _figure(fig)


EVENT_LABEL = {"created": "twin v{version} made ({source})", "activated": "twin v{version} activated",
               "rolled_back": "rolled back to twin v{version}"}


def history_figure(rows: list[TripKpi], title: str, events: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """The KPIs over trip time per direction, with the calibration events as marked vertical lines
    (activations and roll-backs solid: the twin the later KPIs rest on changed there)."""
    import plotly.graph_objects as go

    fig = go.Figure()
    for e in events:
        if e["kind"] == "created" and e["source"] == "preset":
            continue  # version 1 is the installation's start, not an event on its history
        fig.add_vline(x=e["at"].isoformat(), line_dash="solid" if e["kind"] != "created" else "dot",
                      line_color="#7a5195" if e["kind"] != "created" else "#aaaaaa", line_width=1)
        fig.add_trace(go.Scatter(x=[e["at"].isoformat()], y=[0], mode="markers", showlegend=False,
                                 marker={"symbol": "triangle-up", "size": 10, "color": "#7a5195"},
                                 name="calibration", hovertext=EVENT_LABEL[e["kind"]].format(**e),
                                 hoverinfo="text+x"))
    for d in ("up", "down"):
        rs = sorted((r for r in rows if r.direction == d), key=lambda r: (r.started_at, r.id))
        if not rs:
            continue
        t = [r.started_at.isoformat() for r in rs]
        fig.add_trace(go.Scatter(x=t, y=[r.max_abs_deviation for r in rs], name=f"{d}: max |deviation|",
                                 mode="lines+markers"))
        fig.add_trace(go.Scatter(x=t, y=[r.rms_deviation for r in rs], name=f"{d}: RMS deviation",
                                 mode="lines"))
    fig.update_layout(title=title, xaxis_title="trip start", yaxis_title="N")
    return _figure(fig)
