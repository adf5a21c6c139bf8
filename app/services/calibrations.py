"""Calibrations, reanalyses and what-ifs of an installation's twin (the request side).

A calibration or reanalysis is a durable job (``jobs.kind``), run by the workers like a trip
analysis (:mod:`app.jobs.twin_jobs`); the routes only check the request and queue the job.
"""

from __future__ import annotations

import math
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.core.errors import Invalid, NotFound
from app.core.settings import Settings
from app.models import Installation, Job, Trip, TripProfile, TwinVersion, utcnow
from app.services import rawstore, twins
from app.services.tenants import Principal


def is_commissioning(log) -> bool:
    """Whether a trip log can calibrate a twin: the commissioning channels and a known load
    (``liftcore.calibration.commissioning``: the API process checks uploads without loading the twin)."""
    from liftcore.calibration.commissioning import CalibrationError, check_commissioning

    try:
        check_commissioning(log)
    except CalibrationError:
        return False
    return True


def calibration_url(installation_id: int) -> str:
    return f"/api/v1/installations/{installation_id}/calibrations"


def _trips(s: Session, inst: Installation, trip_ids: list[int], field: str) -> list[Trip]:
    """The installation's trips of these ids, in order; one 422 naming every id it does not have."""
    ids = list(dict.fromkeys(int(t) for t in trip_ids))
    found = {t.id: t for t in s.scalars(select(Trip).where(Trip.id.in_(ids), Trip.installation_id == inst.id,
                                                           Trip.tenant_id == inst.tenant_id))}
    missing = [t for t in ids if t not in found]
    if missing:
        msg = f"installation {inst.id} has no trip(s) {', '.join(map(str, missing))}"
        raise Invalid(f"{field}: {msg}", [{"channel": field, "row": None, "message": msg}])
    return [found[t] for t in ids]


def _new_job(s: Session, settings: Settings, inst: Installation, kind: str, params: dict[str, Any]) -> Job:
    now = utcnow()
    job = Job(tenant_id=inst.tenant_id, installation_id=inst.id, trip_id=None, kind=kind, status="queued",
              attempts=0, max_attempts=settings.job_max_attempts, params=params, created_at=now, updated_at=now)
    s.add(job)
    s.flush()
    return job


def start_calibration(s: Session, settings: Settings, who: Principal | None, inst: Installation,
                      trip_ids: list[int]) -> Job:
    """Queue a calibration from the installation's commissioning trips (the caller commits, then
    dispatches). Each trip is read here: one without the commissioning channels or its load is
    refused (422) naming what it lacks, before any job exists."""
    from liftcore.calibration.commissioning import CalibrationError, check_commissioning

    trips = _trips(s, inst, trip_ids, "trip_ids")
    problems: list[dict[str, Any]] = []
    for t in trips:
        try:
            check_commissioning(rawstore.read_log(settings, t))
        except CalibrationError as exc:
            problems.append({"channel": "trip_ids", "row": t.id, "message": str(exc)})
    if problems:
        raise Invalid("calibration refused: " + "; ".join(p["message"] for p in problems), problems)
    creator = {"key_id": who.key_id, "role": who.role} if who else None
    return _new_job(s, settings, inst, "calibration", {"trip_ids": [t.id for t in trips], "created_by": creator})


def after_upload(s: Session, settings: Settings, inst: Installation) -> Job | None:
    """With ``calibration.auto``: a calibration job from the commissioning trips uploaded since the
    last calibration, once there are ``min_trips`` of them (the caller commits, then dispatches)."""
    cfg = inst.calibration_config or {}
    if not cfg.get("auto"):
        return None
    since = s.scalar(select(func.max(Job.created_at)).where(Job.installation_id == inst.id,
                                                             Job.kind == "calibration"))
    q = select(Trip.id).where(Trip.installation_id == inst.id, Trip.commissioning.is_(True))
    if since is not None:
        q = q.where(Trip.created_at > since)
    ids = list(s.scalars(q.order_by(Trip.started_at, Trip.id).limit(20)))
    if len(ids) < int(cfg.get("min_trips") or 2):
        return None
    return _new_job(s, settings, inst, "calibration", {"trip_ids": ids, "created_by": None, "auto": True})


def _jobs(s: Session, inst: Installation, kind: str) -> list[Job]:
    return list(s.scalars(select(Job).where(Job.installation_id == inst.id, Job.tenant_id == inst.tenant_id,
                                            Job.kind == kind).order_by(Job.id.desc()).limit(200)))


def _job(s: Session, inst: Installation, kind: str, job_id: int) -> Job:
    job = s.scalar(select(Job).where(Job.id == job_id, Job.installation_id == inst.id,
                                     Job.tenant_id == inst.tenant_id, Job.kind == kind))
    if job is None:
        raise NotFound(f"installation {inst.id} has no {kind} {job_id}")
    return job


def calibrations(s: Session, inst: Installation) -> list[tuple[Job, TwinVersion | None]]:
    jobs = _jobs(s, inst, "calibration")
    made = {tv.job_id: tv for tv in s.scalars(select(TwinVersion).where(
        TwinVersion.installation_id == inst.id, TwinVersion.job_id.in_([j.id for j in jobs])))} if jobs else {}
    return [(j, made.get(j.id)) for j in jobs]


def calibration(s: Session, inst: Installation, job_id: int) -> tuple[Job, TwinVersion | None]:
    job = _job(s, inst, "calibration", job_id)
    return job, s.scalar(select(TwinVersion).where(TwinVersion.job_id == job.id))


def start_reanalysis(s: Session, settings: Settings, inst: Installation, version: int | None,
                     trip_ids: list[int] | None) -> Job:
    """Queue a reanalysis of stored trips against a twin version (default: the active one)."""
    tv = twins.get(s, inst, version) if version is not None else twins.active(s, inst)
    if trip_ids is None:
        ids = list(s.scalars(select(Trip.id).where(Trip.installation_id == inst.id).order_by(Trip.started_at, Trip.id)))
    else:
        ids = [t.id for t in _trips(s, inst, trip_ids, "trip_ids")]
    if not ids:
        raise Invalid(f"installation {inst.id} has no trips to reanalyse",
                      [{"channel": "trip_ids", "row": None, "message": "no trips"}])
    return _new_job(s, settings, inst, "reanalysis", {"twin_version_id": tv.id, "version": tv.version,
                                                      "trip_ids": ids})


def reanalyses(s: Session, inst: Installation) -> list[Job]:
    return _jobs(s, inst, "reanalysis")


def reanalysis(s: Session, inst: Installation, job_id: int) -> Job:
    return _job(s, inst, "reanalysis", job_id)


def _finite(obj) -> bool:
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return all(_finite(v) for v in obj)
    return True


def whatif(s: Session, inst: Installation, actions: list[str], faults: list[str], load_kg: float,
           version: int | None) -> dict[str, Any]:
    """``liftcore.calibration.whatif`` on a twin version, beside the latest stored profile per direction."""
    from liftcore.calibration import whatif as twin_whatif
    from liftcore.calibration.commissioning import CalibrationError
    from liftcore.physics.rails import parse_fault

    tv = twins.get(s, inst, version) if version is not None else twins.active(s, inst)
    try:
        parsed = [twin_whatif.parse_action(a) for a in actions]
    except (CalibrationError, ValueError) as exc:
        raise Invalid(f"actions: {exc}", [{"channel": "actions", "row": None, "message": str(exc)}]) from None
    try:
        extra = [parse_fault(f) for f in faults]
    except ValueError as exc:
        raise Invalid(f"faults: {exc}", [{"channel": "faults", "row": None, "message": str(exc)}]) from None
    try:
        prediction = twin_whatif.whatif(twins.to_twin(tv), parsed, extra_faults=extra, load_kg=load_kg)
    except CalibrationError as exc:
        raise Invalid(f"actions: {exc}", [{"channel": "actions", "row": None, "message": str(exc)}]) from None
    if not _finite(prediction):  # e.g. a fault of metres or a load of tonnes on the bench
        msg = "the twin's prediction with these faults and this load is not finite; use sizes the lift can have"
        raise Invalid(msg, [{"channel": "faults", "row": None, "message": msg}])
    current: dict[str, Any] = {}
    for direction in ("up", "down"):
        p = s.scalar(select(TripProfile).where(TripProfile.installation_id == inst.id,
                                               TripProfile.direction == direction, TripProfile.height_basis == "car")
                     .order_by(TripProfile.started_at.desc(), TripProfile.id.desc()).limit(1))
        current[direction] = None if p is None else {
            "trip_id": p.trip_id, "twin_version_id": p.twin_version_id, "bin_edges_m": p.bin_edges,
            "estimated_N": p.estimated, "twin_N": p.twin, "deviation_N": p.deviation}
    return {"version": tv.version, "prediction": prediction, "current": current}
