"""Who is calling: the API key (or bearer token) verified against the tenants' keys, with a cache
and a brute-force limiter; and the dashboard's downloads, which take a key or the session cookie."""

from __future__ import annotations

from typing import Annotated

from fastapi import Request, Security
from fastapi.concurrency import run_in_threadpool
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from app.auth.session import current_session
from app.core.errors import Forbidden, ServiceError, TooManyRequests
from app.services.tenants import Principal, authenticate
from app.state import StateDep


class Unauthorized(ServiceError):
    status_code = 401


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


async def key_or_session_viewer(request: Request) -> Principal:
    """For read-only API routes the dashboard links to (downloads): an API key when one is sent
    (resolved exactly as :func:`get_principal` does), else the session cookie. Role
    viewer or admin."""
    from fastapi.security.utils import get_authorization_scheme_param

    key = request.headers.get("x-api-key")
    scheme, cred = get_authorization_scheme_param(request.headers.get("authorization"))
    bearer = None
    if scheme.lower() == "bearer" and cred:
        from fastapi.security import HTTPAuthorizationCredentials

        bearer = HTTPAuthorizationCredentials(scheme=scheme, credentials=cred)
    if key or bearer:
        who = await get_principal(request, request.app.state.liftmon, key, bearer)
    else:
        ws = await current_session(request)
        if ws is None:
            raise Unauthorized("missing API key: send 'X-API-Key: <key>' or 'Authorization: Bearer <key>', "
                               "or sign in to the dashboard")
        who = ws.principal
    if who.role not in ("viewer", "operator", "admin"):
        raise Forbidden(f"this needs a key with role viewer or admin; yours is {who.role}")
    return who
