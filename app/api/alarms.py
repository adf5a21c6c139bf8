"""Alarms: list across the fleet or per installation, acknowledge, resolve."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app import schemas
from app.api.common import Id, Limit
from app.api.deps import Operator, SessionDep, Viewer
from app.services import alarms, maintenance

router = APIRouter(tags=["alarms"])


@router.get("/alarms", response_model=list[schemas.AlarmPublic])
def list_alarms(s: SessionDep, who: Viewer, installation_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
                status: schemas.AlarmStatus | None = None, limit: Limit = 100):
    """Alarms across the fleet or of one installation, filtered by status."""
    return [schemas.AlarmPublic.model_validate(a) for a in alarms.list_(s, who, installation_id, status, limit)]


@router.post("/alarms/{alarm_id}/acknowledge", response_model=schemas.AlarmPublic)
def acknowledge_alarm(alarm_id: Id, s: SessionDep, who: Operator):
    """Acknowledge an open alarm (operator or admin)."""
    a = alarms.transition(s, who, alarm_id, "acknowledge")
    s.commit()
    return schemas.AlarmPublic.model_validate(a)


@router.post("/alarms/{alarm_id}/resolve", response_model=schemas.AlarmPublic)
def resolve_alarm(alarm_id: Id, s: SessionDep, who: Operator):
    """Resolve an alarm (operator or admin)."""
    a = alarms.transition(s, who, alarm_id, "resolve")
    s.commit()
    return schemas.AlarmPublic.model_validate(a)




@router.get("/alarms/{alarm_id}/sizes", response_model=list[schemas.DefectSize])
def alarm_sizes(alarm_id: Id, s: SessionDep, who: Viewer):
    """The defect's size per trip that showed it, oldest first: the series its growth forecast is fitted to."""
    return [schemas.DefectSize.model_validate(o) for o in maintenance.sizes(s, alarms.get(s, who, alarm_id))]
