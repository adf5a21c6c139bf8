"""Maintenance: the plan (installations to visit within a horizon, by forecast due date: JSON, CSV,
iCalendar) and the actions technicians record, each verified by the trips after it."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query
from fastapi.responses import Response

from app import schemas
from app.api.common import Id, Limit
from app.api.deps import Operator, SessionDep
from app.auth.keys import key_or_session_viewer
from app.core.errors import Invalid
from app.services import maintenance
from app.services.tenants import Principal

router = APIRouter(tags=["maintenance"])

Viewer = Annotated[Principal, Depends(key_or_session_viewer)]
Horizon = Annotated[str, Query(max_length=16, description="how far ahead: 30d, 2w, 12h or a number of days")]
PlanFormat = Annotated[Literal["json", "csv", "ics"], Query(description="json, csv or ics (iCalendar)")]
MEDIA = {"csv": "text/csv", "ics": "text/calendar"}
RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"content": {"application/json": {"schema": {"$ref": "#/components/schemas/Plan"}},
                      **{m: {"schema": {"type": "string"}} for m in MEDIA.values()}}}}


@router.get("/plan", response_model=schemas.Plan, responses=RESPONSES)
def get_plan(s: SessionDep, who: Viewer, horizon: Horizon = "30d", format: PlanFormat = "json"):
    """The installations with a rail defect forecast to reach its maintenance limit within ``horizon``
    (overdue ones first), each with its defects: height, rail, mm, growth and due date."""
    try:
        span = maintenance.parse_horizon(horizon)
    except ValueError as exc:
        raise Invalid(str(exc), [{"channel": "horizon", "row": None, "message": str(exc)}]) from None
    plan = maintenance.plan_public(maintenance.plan(s, who, span), span)
    if format == "json":
        return plan
    body = maintenance.plan_csv(plan).encode() if format == "csv" else maintenance.plan_ical(plan)
    return Response(body, media_type=MEDIA[format],
                    headers={"Content-Disposition": f'attachment; filename="liftmon-plan.{format}"'})


@router.post("/installations/{installation_id}/maintenance-actions", response_model=schemas.MaintenanceActionPublic,
             status_code=201)
def record_maintenance_action(installation_id: Id, body: schemas.MaintenanceActionCreate, s: SessionDep,
                              who: Operator):
    """Record a maintenance action (operator or admin): a realigned joint (height, rail), lubrication, new
    shoe liners. On an alarm's defect it is verified by the trips that start after it: the alarm closes
    as "repair confirmed" when they are back within the baseline there, or stays open as "repair not
    effective" when they are not (``status`` and ``verdict``)."""
    action = maintenance.record_action(s, who, installation_id, body)
    s.commit()
    return schemas.MaintenanceActionPublic.model_validate(action)


@router.get("/installations/{installation_id}/maintenance-actions",
            response_model=list[schemas.MaintenanceActionPublic])
def list_maintenance_actions(installation_id: Id, s: SessionDep, who: Viewer, limit: Limit = 100):
    """The installation's maintenance actions, latest first, with their verdicts."""
    return [schemas.MaintenanceActionPublic.model_validate(a)
            for a in maintenance.list_actions(s, who, installation_id, limit)]
