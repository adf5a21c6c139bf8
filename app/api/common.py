"""What every router of the HTTP API shares: error responses, path and paging parameters."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import Path, Query
from pydantic import AfterValidator, AwareDatetime

from app import schemas

ERRORS = {code: {"model": schemas.ErrorBody} for code in (400, 401, 403, 404, 409, 413, 415, 422, 503)}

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
