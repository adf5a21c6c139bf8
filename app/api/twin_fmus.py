"""An installation's own FMU as its twin (admin): upload a version, read the current one, revert."""

from __future__ import annotations

import base64
import binascii
import datetime as dt
from typing import Any, Literal

from fastapi import APIRouter, Response
from pydantic import BaseModel, Field

from app.api.common import Id
from app.api.deps import Admin, Reader, SessionDep, StateDep, Viewer
from app.core.errors import Invalid
from app.dispatch import dispatch
from app.services import audit, twin_fmus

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


class TwinFmuCheckPublic(BaseModel):
    """The check of an uploaded FMU, a job: it runs in the FMU sandbox on a worker; the FMU becomes
    the installation's twin (``version``) only when ``verdict`` is ``passed``."""

    job_id: int
    installation_id: int
    status: str = Field(description="the job's status: queued, running, done, failed")
    stage: str | None = Field(None, description="what the check is doing")
    verdict: Literal["passed", "refused"] | None = Field(None, description="null until the check is done")
    reasons: list[str] = Field(default_factory=list, description="why the FMU is not usable as the twin")
    version: int | None = Field(None, description="the twin FMU version it became (passed)")
    checks: dict[str, Any] | None = None
    error: str | None = Field(None, description="why the job failed (e.g. the sandbox cannot start on the worker)")
    sha256: str
    url: str
    created_at: dt.datetime
    finished_at: dt.datetime | None = None


def _check_public(job) -> TwinFmuCheckPublic:
    p = job.progress or {}
    return TwinFmuCheckPublic(job_id=job.id, installation_id=job.installation_id, status=job.status,
                              stage=p.get("stage"), verdict=p.get("verdict"), reasons=p.get("reasons") or [],
                              version=p.get("version"), checks=p.get("checks"), error=job.error,
                              sha256=job.params["sha256"],
                              url=f"/api/v1/installations/{job.installation_id}/twin-fmu/checks/{job.id}",
                              created_at=job.created_at, finished_at=job.finished_at)


@router.put("/installations/{installation_id}/twin-fmu", response_model=TwinFmuCheckPublic, status_code=202)
def upload_twin_fmu(installation_id: Id, body: TwinFmuUpload, s: SessionDep, state: StateDep, who: Admin):
    """Upload an FMU (with its mapping) to become the installation's twin (admin): answers 202 with
    its check, a job run in the FMU sandbox; the FMU becomes the twin only when the check passed."""
    try:
        data = base64.b64decode(body.fmu_base64, validate=True)
    except (binascii.Error, ValueError):
        raise Invalid("fmu_base64 is not valid base64") from None
    job = twin_fmus.upload(s, state.settings, who, installation_id, data, body.mapping, body.kind)
    assert job.params is not None  # the check's job carries the staged FMU's params
    audit.record(s, who, "upload twin FMU", "installation", installation_id,
                 {"job_id": job.id, "sha256": job.params["sha256"]})
    try:
        s.commit()
    except BaseException:
        twin_fmus.discard_staged(state.settings, job)
        raise
    dispatch(state.sessions, state.queue, [job.id])
    s.refresh(job)
    return _check_public(job)


@router.get("/installations/{installation_id}/twin-fmu/checks", response_model=list[TwinFmuCheckPublic])
def list_twin_fmu_checks(installation_id: Id, s: SessionDep, who: Viewer):
    """The installation's FMU checks, newest first."""
    return [_check_public(j) for j in twin_fmus.checks(s, who, installation_id)]


@router.get("/installations/{installation_id}/twin-fmu/checks/{job_id}", response_model=TwinFmuCheckPublic)
def read_twin_fmu_check(installation_id: Id, job_id: Id, s: SessionDep, who: Viewer):
    """One FMU check: its status, stage, and verdict with reasons."""
    return _check_public(twin_fmus.check_job(s, who, installation_id, job_id))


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
