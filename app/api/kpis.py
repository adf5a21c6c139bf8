"""KPI history of an installation and the fleet ranked by rail condition."""

from __future__ import annotations

from fastapi import APIRouter

from app import schemas
from app.api.common import Cursor, Id, Instant, Limit
from app.api.deps import SessionDep, Viewer
from app.services import baselines, history, installations

router = APIRouter(tags=["kpis"])


@router.get("/installations/{installation_id}/kpis", response_model=schemas.KpiPage)
def kpi_history(installation_id: Id, s: SessionDep, who: Viewer, since: Instant | None = None,
                until: Instant | None = None, direction: schemas.Direction | None = None, limit: Limit = 100,
                cursor: Cursor = None):
    """An installation's KPI history, filtered by time and direction, paginated."""
    rows, nxt = history.kpi_history(s, who, installation_id, since=since, until=until, direction=direction,
                                    limit=limit, cursor=cursor)
    events = history.twin_events(s, who, installation_id, since=since, until=until)
    return schemas.KpiPage(items=[schemas.KpiPublic.model_validate(r) for r in rows], next_cursor=nxt,
                           twin_events=[schemas.TwinEventPublic(**e) for e in events])


@router.get("/installations/{installation_id}/kpis/plot", response_model=schemas.Figure)
def plot_kpis(installation_id: Id, s: SessionDep, who: Viewer, since: Instant | None = None,
              until: Instant | None = None, direction: schemas.Direction | None = None, limit: Limit = 1000):
    """An installation's KPI history as a Plotly figure."""
    inst = installations.get(s, who, installation_id)
    rows, _ = history.kpi_history(s, who, installation_id, since=since, until=until, direction=direction, limit=limit)
    events = history.twin_events(s, who, installation_id, since=since, until=until)
    return history.history_figure(rows, f"{inst.name}: deviation KPIs", events)


@router.get("/fleet", response_model=schemas.Fleet, tags=["fleet"])
def fleet(s: SessionDep, who: Viewer):
    """Every installation ranked by rail condition, worst first, with its latest KPIs and open alarms."""
    entries = history.fleet(s, who)
    status = baselines.learning_status(s, [e.installation for e in entries])
    return schemas.Fleet(items=[schemas.FleetEntry(
        installation=installations.to_public(e.installation, status[e.installation.id]), condition=e.condition,
        latest=[schemas.KpiPublic.model_validate(k) for k in e.latest],
        open_alarms=[schemas.AlarmPublic.model_validate(a) for a in e.open_alarms]) for e in entries])

