"""The HTTP API, version 1: one router per resource, each thin (parse, call a service, shape the answer).

Queries and state changes live in ``app.services``; this package only wires them to HTTP.
"""

from fastapi import APIRouter

from app.api import alarms, exports, installations, jobs, kpis, trips
from app.api.common import ERRORS

router = APIRouter(prefix="/api/v1", responses=ERRORS)
for _resource in (installations, trips, kpis, alarms, jobs, exports):
    router.include_router(_resource.router)
