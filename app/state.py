"""The app's state, one per API process: settings, the database, the queue, the metrics and the
caches every request reads (made by :func:`app.main.create_app`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.core.settings import Settings
from app.dispatch import Queue
from app.metrics import Metrics
from app.services.tenants import KeyCache, RateLimiter, TTLCache


@dataclass
class AppState:
    settings: Settings
    engine: Engine
    sessions: sessionmaker[Session]
    queue: Queue
    metrics: Metrics
    keys: KeyCache
    #: (tenant id, installation id) pairs found in the database within the TTL. Installations are
    #: never deleted nor moved between tenants, so this only saves the upload's pre-body lookup.
    installations_seen: TTLCache
    #: failed key lookups per client address (a bounded table; see RateLimiter)
    auth_failures: RateLimiter
    #: uploads per tenant and minute, in this API process
    uploads: RateLimiter


async def get_state(request: Request) -> AppState:  # async: no thread-pool hop
    return request.app.state.liftmon


StateDep = Annotated[AppState, Depends(get_state)]
