"""An installation's twin versions, calibrations, reanalyses and what-ifs."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body

from app import schemas
from app.api.common import Id
from app.api.deps import Admin, SessionDep, StateDep, Viewer
from app.dispatch import dispatch
from app.services import audit, calibrations, installations, twins

router = APIRouter(tags=["twins"])

Version = Id


def _summary(tv, inst, cls=schemas.TwinVersionSummary):
    out = cls.model_validate(tv, from_attributes=True)
    out.active = tv.version == inst.twin_version
    return out


def _calibration(inst, job, tv) -> schemas.CalibrationPublic:
    return schemas.CalibrationPublic(id=job.id, installation_id=inst.id, trip_ids=job.params["trip_ids"],
                                     job=schemas.JobPublic.model_validate(job),
                                     twin_version=_summary(tv, inst) if tv is not None else None)


def _reanalysis(inst, job) -> schemas.ReanalysisPublic:
    p = job.progress or {}
    return schemas.ReanalysisPublic(id=job.id, installation_id=inst.id, version=job.params["version"],
                                    twin_version_id=job.params["twin_version_id"], total=len(job.params["trip_ids"]),
                                    done=len(p.get("done", [])), failed=p.get("failed", {}),
                                    skipped=p.get("skipped", {}), job=schemas.JobPublic.model_validate(job))


# -- twin versions -------------------------------------------------------------------------------------

@router.get("/installations/{installation_id}/twins", response_model=schemas.TwinVersionList)
def list_twins(installation_id: Id, s: SessionDep, who: Viewer):
    """The installation's twin versions, oldest first, and which one is active."""
    inst = installations.get(s, who, installation_id)
    return schemas.TwinVersionList(items=[_summary(tv, inst) for tv in twins.list_(s, inst)],
                                   active_version=inst.twin_version)


@router.post("/installations/{installation_id}/twins", status_code=201, response_model=schemas.TwinVersionPublic)
def load_twin(installation_id: Id, s: SessionDep, who: Admin,
              body: dict[str, Any] = Body(description="a twin file made by `liftmon calibrate -o TWIN.json`")):
    """Load a twin file calibrated offline as the next version, not activated (admin)."""
    inst = installations.get(s, who, installation_id)
    tv = twins.load_file(s, who, inst, body)
    s.commit()
    return _summary(tv, inst, schemas.TwinVersionPublic)


@router.get("/installations/{installation_id}/twins/{version}", response_model=schemas.TwinVersionPublic)
def read_twin(installation_id: Id, version: Version, s: SessionDep, who: Viewer):
    """One twin version: parameters, mu_eq tables, channel gains, and the calibration's fit and verdict."""
    inst = installations.get(s, who, installation_id)
    return _summary(twins.get(s, inst, version), inst, schemas.TwinVersionPublic)


@router.post("/installations/{installation_id}/twins/{version}/activate", response_model=schemas.TwinVersionSummary)
def activate_twin(installation_id: Id, version: Version, s: SessionDep, who: Admin):
    """Make a twin version the one new trips are analysed against (admin; 409 if its fit was refused)."""
    inst = installations.get(s, who, installation_id)
    tv = twins.activate(s, who, inst, version)
    s.commit()
    return _summary(tv, inst)


@router.post("/installations/{installation_id}/twins/rollback", response_model=schemas.TwinVersionSummary)
def rollback_twin(installation_id: Id, s: SessionDep, who: Admin):
    """Go back to the twin version that was active before the current one (admin)."""
    inst = installations.get(s, who, installation_id)
    tv = twins.rollback(s, who, inst)
    s.commit()
    return _summary(tv, inst)


# -- calibrations ---------------------------------------------------------------------------------------

@router.post("/installations/{installation_id}/calibrations", status_code=202,
             response_model=schemas.CalibrationPublic)
def start_calibration(installation_id: Id, body: schemas.CalibrationCreate, s: SessionDep, state: StateDep,
                      who: Admin):
    """Calibrate the twin from commissioning trips, as a background job (admin; 422 names missing channels)."""
    inst = installations.get(s, who, installation_id)
    job = calibrations.start_calibration(s, state.settings, who, inst, body.trip_ids)
    assert job.params is not None  # made with its trips
    audit.record(s, who, "calibrate", "installation", inst.id, {"job_id": job.id, "trip_ids": job.params["trip_ids"]})
    s.commit()
    dispatch(state.sessions, state.queue, [job.id])
    s.refresh(job)
    return _calibration(inst, job, None)


@router.get("/installations/{installation_id}/calibrations", response_model=schemas.CalibrationList)
def list_calibrations(installation_id: Id, s: SessionDep, who: Viewer):
    """The installation's calibrations, newest first, with the twin versions they made."""
    inst = installations.get(s, who, installation_id)
    return schemas.CalibrationList(items=[_calibration(inst, j, tv) for j, tv in calibrations.calibrations(s, inst)])


@router.get("/installations/{installation_id}/calibrations/{calibration_id}", response_model=schemas.CalibrationPublic)
def read_calibration(installation_id: Id, calibration_id: Id, s: SessionDep, who: Viewer):
    """One calibration: its job and, when done, its twin version with fit and verdict."""
    inst = installations.get(s, who, installation_id)
    job, tv = calibrations.calibration(s, inst, calibration_id)
    return _calibration(inst, job, tv)


# -- reanalyses -----------------------------------------------------------------------------------------

@router.post("/installations/{installation_id}/reanalyses", status_code=202, response_model=schemas.ReanalysisPublic)
def start_reanalysis(installation_id: Id, body: schemas.ReanalysisCreate, s: SessionDep, state: StateDep,
                     who: Admin):
    """Re-analyse stored trips against a twin version, as a background job (admin)."""
    inst = installations.get(s, who, installation_id)
    job = calibrations.start_reanalysis(s, state.settings, inst, body.version, body.trip_ids)
    assert job.params is not None  # made with its version and trips
    audit.record(s, who, "reanalyse", "installation", inst.id, {"job_id": job.id, "version": job.params["version"],
                                                                "trips": len(job.params["trip_ids"])})
    s.commit()
    dispatch(state.sessions, state.queue, [job.id])
    s.refresh(job)
    return _reanalysis(inst, job)


@router.get("/installations/{installation_id}/reanalyses", response_model=schemas.ReanalysisList)
def list_reanalyses(installation_id: Id, s: SessionDep, who: Viewer):
    """The installation's reanalyses, newest first, with their progress."""
    inst = installations.get(s, who, installation_id)
    return schemas.ReanalysisList(items=[_reanalysis(inst, j) for j in calibrations.reanalyses(s, inst)])


@router.get("/installations/{installation_id}/reanalyses/{reanalysis_id}", response_model=schemas.ReanalysisPublic)
def read_reanalysis(installation_id: Id, reanalysis_id: Id, s: SessionDep, who: Viewer):
    """One reanalysis: trips done, trips that kept their results, and the job."""
    inst = installations.get(s, who, installation_id)
    return _reanalysis(inst, calibrations.reanalysis(s, inst, reanalysis_id))


# -- what-if --------------------------------------------------------------------------------------------

@router.post("/installations/{installation_id}/whatif", response_model=schemas.WhatIfPublic)
def whatif(installation_id: Id, body: schemas.WhatIfRequest, s: SessionDep, who: Viewer):
    """Predict a maintenance action's effect on friction vs height, beside the latest estimate."""
    inst = installations.get(s, who, installation_id)
    return calibrations.whatif(s, inst, body.actions, body.faults, body.load_kg, body.version)
