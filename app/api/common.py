"""What every router of the HTTP API shares: error responses, path and paging parameters."""

from __future__ import annotations

from typing import Annotated

from fastapi import Path, Query

from app import schemas

ERRORS = {code: {"model": schemas.ErrorBody} for code in (400, 401, 403, 404, 409, 413, 415, 422, 503)}

Id = Annotated[int, Path(ge=1, le=2**31 - 1)]
Limit = Annotated[int, Query(ge=1, le=1000)]
Cursor = Annotated[str | None, Query(max_length=200, description="opaque cursor of the previous page")]
