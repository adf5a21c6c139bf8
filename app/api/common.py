"""What every router of the HTTP API shares: error responses, path and paging parameters."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import Path, Query
from pydantic import AfterValidator, AwareDatetime

from app import schemas

_RETRY_AFTER = {"Retry-After": {"description": "whole seconds to wait before trying again",
                                "schema": {"type": "integer", "minimum": 1}}}
ERRORS: dict[int | str, dict] = {code: {"model": schemas.ErrorBody} for code in (400, 401, 403, 404, 409, 410, 413, 415, 422)}
# every authenticated operation: after repeated failed key lookups from an address (or over a
# tenant's quota) the answer is 429 with Retry-After; 503 with Retry-After while the database is down
ERRORS[429] = {"model": schemas.ErrorBody, "headers": _RETRY_AFTER,
               "description": "too many failed API key lookups from this address, or over a quota"}
ERRORS[503] = {"model": schemas.ErrorBody, "headers": _RETRY_AFTER,
               "description": "the database is unreachable (Retry-After), or a feature cannot run on this host"}

Id = Annotated[int, Path(ge=1, le=2**31 - 1)]
Limit = Annotated[int, Query(ge=1, le=1000)]
Cursor = Annotated[str | None, Query(max_length=200, description="opaque cursor of the previous page")]


_EARLIEST = dt.datetime(1, 1, 2, tzinfo=dt.timezone.utc)
_LATEST = dt.datetime(9999, 12, 30, tzinfo=dt.timezone.utc)


def _storable(t: dt.datetime) -> dt.datetime:
    # Compared as aware datetimes: no conversion that could overflow (0001-01-01T00:00+05:00).
    if not _EARLIEST <= t <= _LATEST:
        raise ValueError("time outside 0001-01-02 .. 9999-12-30 UTC")
    return t


#: A point in time in a query: ISO 8601 with a time zone (a naive time is ambiguous across a fleet).
Instant = Annotated[AwareDatetime, AfterValidator(_storable)]
