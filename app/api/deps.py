"""Request dependencies: the app state, a session per request, the authenticated principal."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.concurrency import run_in_threadpool
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.errors import Forbidden, ServiceError, TooManyRequests
from app.jobs.queue import Queue
from app.metrics import Metrics
from app.services.tenants import KeyCache, Principal, RateLimiter, TTLCache, authenticate
from app.settings import Settings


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


class Unauthorized(ServiceError):
    status_code = 401


async def get_state(request: Request) -> AppState:  # async: no thread-pool hop
    return request.app.state.liftmon


StateDep = Annotated[AppState, Depends(get_state)]


def get_session(state: StateDep) -> Iterator[Session]:
    s = state.sessions()
    try:
        yield s
    except BaseException:
        s.rollback()
        raise
    finally:
        s.close()


SessionDep = Annotated[Session, Depends(get_session)]

_api_key = APIKeyHeader(name="X-API-Key", auto_error=False, description="liftmon API key")
_bearer = HTTPBearer(auto_error=False, description="liftmon API key as a bearer token")


def client_address(request: Request) -> str:
    return request.client.host if request.client else "unknown"


async def get_principal(request: Request, state: StateDep, api_key: Annotated[str | None, Security(_api_key)],
                        bearer: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)]) -> Principal:
    """The caller, from a key verified within the last ``api_key_cache_ttl_s`` (no database access) or
    looked up now (in the thread pool). A client address whose lookups failed
    ``auth_failures_per_minute`` times in the last minute gets 429 without a lookup."""
    key = api_key or (bearer.credentials if bearer else None)
    if not key:
        raise Unauthorized("missing API key: send 'X-API-Key: <key>' or 'Authorization: Bearer <key>'")
    digest = state.keys.digest(key)
    who = state.keys.get(digest)
    if who is not None:
        return who
    addr = client_address(request)
    wait = state.auth_failures.blocked_for(addr)
    if wait:
        raise TooManyRequests(f"too many failed API key lookups from {addr}; try again in {wait:.0f} s",
                              retry_after_s=wait)

    def lookup() -> Principal | None:
        with state.sessions() as s:
            return authenticate(s, key)

    who = await run_in_threadpool(lookup)
    if who is None:
        state.auth_failures.hit(addr)
        raise Unauthorized("invalid or revoked API key")
    state.keys.put(digest, who)
    return who


Caller = Annotated[Principal, Depends(get_principal)]


def require(*roles: str):
    async def check(who: Caller) -> Principal:  # async: no thread-pool hop for a comparison
        if who.role not in roles:
            raise Forbidden(f"this needs a key with role {' or '.join(roles)}; yours is {who.role}")
        return who

    return Depends(check)


async def _uploader(state: StateDep, who: Annotated[Principal, require("uploader", "admin")]) -> Principal:
    """An uploader within its tenant's upload rate (checked before the body is read)."""
    wait = state.uploads.take(who.tenant_id)
    if wait:
        raise TooManyRequests(f"this tenant made {state.settings.tenant_uploads_per_minute} uploads in the last "
                              f"minute, the limit; try again in {wait:.0f} s", retry_after_s=wait)
    return who


# Roles: viewer reads; operator reads and acts on alarms (acknowledge, resolve); uploader uploads
# and reads its jobs; admin does everything. Each route names the roles that may call it.
Reader = Annotated[Principal, require("viewer", "operator", "admin", "uploader")]
Viewer = Annotated[Principal, require("viewer", "operator", "admin")]
Operator = Annotated[Principal, require("operator", "admin")]
Uploader = Annotated[Principal, Depends(_uploader)]
Admin = Annotated[Principal, require("admin")]
