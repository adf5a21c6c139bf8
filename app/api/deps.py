"""Request dependencies: the app state, a session per request, the authenticated principal."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.errors import Forbidden, ServiceError
from app.jobs.queue import Queue
from app.metrics import Metrics
from app.services.tenants import Principal, authenticate
from app.settings import Settings


@dataclass
class AppState:
    settings: Settings
    engine: Engine
    sessions: sessionmaker[Session]
    queue: Queue
    metrics: Metrics


class Unauthorized(ServiceError):
    status_code = 401


def get_state(request: Request) -> AppState:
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


def get_principal(state: StateDep, api_key: Annotated[str | None, Security(_api_key)],
                  bearer: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)]) -> Principal:
    key = api_key or (bearer.credentials if bearer else None)
    if not key:
        raise Unauthorized("missing API key: send 'X-API-Key: <key>' or 'Authorization: Bearer <key>'")
    with state.sessions() as s:
        who = authenticate(s, key)
    if who is None:
        raise Unauthorized("invalid or revoked API key")
    return who


Caller = Annotated[Principal, Depends(get_principal)]


def require(*roles: str):
    def check(who: Caller) -> Principal:
        if who.role not in roles:
            raise Forbidden(f"this needs a key with role {' or '.join(roles)}; yours is {who.role}")
        return who

    return Depends(check)


Reader = Annotated[Principal, require("viewer", "admin", "uploader")]
Viewer = Annotated[Principal, require("viewer", "admin")]
Uploader = Annotated[Principal, require("uploader", "admin")]
Admin = Annotated[Principal, require("admin")]
