"""An installation's own FMU as its twin (admin): upload a version, read the current one, revert."""

from __future__ import annotations

import base64
import binascii
from typing import Any, Literal

from fastapi import APIRouter, Response
from pydantic import BaseModel, Field

from app.api.common import Id
from app.api.deps import Admin, Reader, SessionDep, StateDep
from app.errors import Invalid
from app.services import twin_fmus

router = APIRouter(tags=["installations"])


class TwinFmuUpload(BaseModel):
    fmu_base64: str = Field(description="the FMI 2.0 FMU (zip), base64-encoded")
    mapping: dict[str, Any] | None = Field(None, description="liftmon FMU mapping (liftcore/fmi/mapping.schema.json); "
                                                             "default: FMU names that are liftmon quantities")
    kind: Literal["me", "cs"] | None = Field(None, description="FMI kind to run if the FMU offers both (default cs)")


class TwinFmuPublic(BaseModel):
    installation_id: int
    version: int
    sha256: str
    size: int
    kind: str
    kinds: list[str]
    model: str | None = None
    generation_tool: str | None = None
    states: int
    inputs: list[str]
    outputs: list[str]
    smoke: str
    uploaded_at: str


@router.put("/installations/{installation_id}/twin-fmu", response_model=TwinFmuPublic)
def upload_twin_fmu(installation_id: Id, body: TwinFmuUpload, s: SessionDep, state: StateDep, who: Admin):
    """Make an FMU (with its mapping) the installation's twin, as a new version, after checking it (admin)."""
    try:
        data = base64.b64decode(body.fmu_base64, validate=True)
    except (binascii.Error, ValueError):
        raise Invalid("fmu_base64 is not valid base64") from None
    # (a sync endpoint: FastAPI runs it on a worker thread, so the smoke run's child process does
    # not block the event loop)
    meta = twin_fmus.upload(s, state.settings, who, installation_id, data, body.mapping, body.kind)
    return TwinFmuPublic.model_validate(meta, from_attributes=True)


@router.get("/installations/{installation_id}/twin-fmu", response_model=TwinFmuPublic)
def read_twin_fmu(installation_id: Id, s: SessionDep, state: StateDep, who: Reader):
    """The installation's current twin FMU (404: it uses the native twin)."""
    meta = twin_fmus.current(s, state.settings, who, installation_id)
    return TwinFmuPublic.model_validate(meta, from_attributes=True)


@router.delete("/installations/{installation_id}/twin-fmu", status_code=204)
def revert_twin_fmu(installation_id: Id, s: SessionDep, state: StateDep, who: Admin):
    """Back to the native twin (admin); uploaded versions are kept."""
    twin_fmus.revert(s, state.settings, who, installation_id)
    return Response(status_code=204)
