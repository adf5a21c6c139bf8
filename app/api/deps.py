"""Request dependencies of the API's routes: the app state, a session per request, the caller and
the roles a route needs (the caller's authentication itself is :mod:`app.auth`)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends
from sqlalchemy.orm import Session

from app.auth.keys import Unauthorized, get_principal  # noqa: F401  (the routes' names)
from app.core.errors import Forbidden, TooManyRequests
from app.services.tenants import Principal
from app.state import AppState, StateDep, get_state  # noqa: F401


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
