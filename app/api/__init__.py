"""The HTTP API, version 1: one router per resource, each thin (parse, call a service, shape the answer).

Queries and state changes live in ``app.services``; this package only wires them to HTTP.
"""

from fastapi import APIRouter

from app.api import (
    alarms,
    baselines,
    exports,
    installations,
    jobs,
    kpis,
    lift_types,
    maintenance,
    raw_storage,
    studies,
    trips,
    twin_fmus,
    twins,
    webhooks,
)
from app.api.common import ERRORS

router = APIRouter(prefix="/api/v1", responses=ERRORS)
for _resource in (installations, trips, kpis, alarms, baselines, jobs, exports, webhooks, twin_fmus, twins, studies,
                  lift_types, maintenance, raw_storage):
    router.include_router(_resource.router)
