"""The installation-wide jobs: a calibration (commissioning trips -> a new twin version) and a
reanalysis (stored trips -> their KPI rows against a chosen twin version).

Both run under the same claim, lease and heartbeat as a trip analysis (:mod:`app.jobs.runner`), and
write under the same condition (the job is still ours). A calibration writes its twin version and
``done`` in one transaction. A reanalysis writes each trip's new rows together with the job's
progress in one transaction per trip: a crash or a lost lease leaves every trip either with its
old rows or with its new ones, never half, and the next attempt resumes after the trips recorded
as done. A trip whose analysis fails permanently keeps its old rows and is named in the progress.
"""

from __future__ import annotations

import logging

from sqlalchemy import update

from app.core.db import execute_dml, session_scope
from app.jobs.outcomes import client_error, is_transient, mark_done
from app.jobs.trip_analysis import compute, store_results
from app.models import Installation, Job, Trip, TwinVersion, utcnow

log = logging.getLogger(__name__)


def run(ctx, kind: str, job_id: int, worker_id: str, hb) -> bool:
    """Run a claimed job of ``kind`` under the heartbeat ``hb`` (``app.jobs.runner._Heartbeat``);
    False when its results were discarded (the lease was lost)."""
    if kind == "calibration":
        return run_calibration(ctx, job_id, worker_id, hb)
    if kind == "reanalysis":
        return run_reanalysis(ctx, job_id, worker_id, hb)
    if kind == "twin_fmu_check":
        return run_twin_fmu_check(ctx, job_id, worker_id, hb)
    raise ValueError(f"unknown job kind {kind!r}")


def _job_and_installation(ctx, job_id: int) -> tuple[Job, Installation]:
    with ctx.sessions() as s:
        job = s.get(Job, job_id)
        inst = s.get(Installation, job.installation_id)
        s.expunge_all()
        return job, inst


def run_calibration(ctx, job_id: int, worker_id: str, hb) -> bool:
    """Fit the twin from the job's commissioning trips (prior: the installation's configured preset
    and overrides) and store it as the next twin version, refused or not, with ``done``."""
    from app.services import baselines, twins
    from app.services.rawstore import read_log
    from app.services.tenants import Principal
    from liftcore.calibration.calibrate import calibrate

    job, inst = _job_and_installation(ctx, job_id)
    assert job.params is not None  # a calibration job is created with its params (app.services.calibrations)
    trip_ids = [int(t) for t in job.params["trip_ids"]]
    with ctx.sessions() as s:
        trips = [s.get(Trip, t) for t in trip_ids]
        s.expunge_all()
    logs = [read_log(ctx.settings, t) for t in trips]
    twin = calibrate(logs, inst.preset, prior=twins.configuration_twin(inst))
    if hb.lost:
        return False
    creator = job.params.get("created_by") or {}
    who = Principal(tenant_id=inst.tenant_id, key_id=creator.get("key_id") or "", role=creator.get("role") or "",
                    installation_id=None) if creator else None
    with session_scope(ctx.sessions) as s:
        current = s.get(Installation, inst.id)
        assert current is not None  # the job's own installation (deleting it deletes the job)
        inst = current
        tv = twins.add_version(s, who, inst, twin, "calibration", trip_ids=trip_ids, job_id=job_id)
        # the commissioning trips (test weights, known loads) are not service trips: whatever the
        # verdict, the baseline does not learn from them (activating a version starts a fresh one)
        baselines.without_trips(s, inst, trip_ids)
        if not mark_done(s, job_id, worker_id, {"progress": {"twin_version_id": tv.id, "version": tv.version}}):
            s.rollback()
            return False
    return True


def run_twin_fmu_check(ctx, job_id: int, worker_id: str, hb) -> bool:
    """Check an uploaded FMU in the sandbox; passed, it becomes the installation's twin (a new
    version); the verdict and its reasons are the job's progress (``app.services.twin_fmus.run_check``)."""
    from app.services import twin_fmus

    with ctx.sessions() as s:
        job = s.get(Job, job_id)
        s.expunge(job)
    with session_scope(ctx.sessions) as s:
        s.execute(update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                  .values(progress={"stage": "checking in the sandbox"}, updated_at=utcnow())
                  .execution_options(synchronize_session=False))
    progress = twin_fmus.run_check(ctx.settings, job)
    if hb.lost:
        return False  # a version it made is found by the next attempt, not made twice
    with session_scope(ctx.sessions) as s:
        if not mark_done(s, job_id, worker_id, {"progress": progress}):
            s.rollback()
            return False
    log.info("twin FMU check job %s: %s", job_id, progress["verdict"])
    return True


def _progress(job: Job) -> dict:
    assert job.params is not None  # a reanalysis job is created with its params (app.services.calibrations)
    p = dict(job.progress or {})
    p.setdefault("done", [])
    p.setdefault("failed", {})
    p.setdefault("skipped", {})  # trips whose raw file expired (retention): nothing to analyse again
    p.setdefault("total", len(job.params["trip_ids"]))
    return p


def run_reanalysis(ctx, job_id: int, worker_id: str, hb) -> bool:
    """Analyse each of the job's trips against its twin version; each trip's rows replace the old
    ones in one transaction with the progress (see the module docstring). ``job_timeout_s`` bounds
    each trip, not the whole job (however many trips it has)."""

    job, inst = _job_and_installation(ctx, job_id)
    assert job.params is not None  # a reanalysis job is created with its params (app.services.calibrations)
    progress = _progress(job)
    with ctx.sessions() as s:
        twin = s.get(TwinVersion, int(job.params["twin_version_id"]))
        s.expunge_all()
    finished = ({int(t) for t in progress["done"]} | {int(t) for t in progress["failed"]}
                | {int(t) for t in progress["skipped"]})
    for trip_id in (int(t) for t in job.params["trip_ids"]):
        if trip_id in finished:
            continue
        if hb.lost or ctx.stop.is_set():
            return False
        with ctx.sessions() as s:
            trip = s.get(Trip, trip_id)
            s.expunge_all()
        analysis = failure = skipped = None
        if trip is None or trip.installation_id != inst.id:
            failure = "the trip is no longer stored"
        elif trip.raw_state != "present":
            skipped = (f"its raw file expired{f' on {trip.raw_expired_at:%Y-%m-%d}' if trip.raw_expired_at else ''} "
                       "(retention): its stored results are kept as they were")
        else:
            try:
                analysis = compute(ctx, trip, inst, twin)
            except Exception as exc:
                if is_transient(exc):
                    raise  # the whole job is retried and resumes here
                log.warning("reanalysis job %s: trip %s failed: %s", job_id, trip_id, exc, exc_info=True)
                failure = client_error(exc, False)
        with session_scope(ctx.sessions) as s:
            if analysis is not None:
                stored_trip, stored_inst = s.get(Trip, trip_id), s.get(Installation, inst.id)
                assert stored_trip is not None and stored_inst is not None  # both read just before the analysis
                store_results(s, stored_trip, stored_inst, analysis, ctx.analysis_name, twin.id, evaluate_alarms=False)
                progress["done"] = [*progress["done"], trip_id]
            elif skipped is not None:
                progress["skipped"] = {**progress["skipped"], str(trip_id): skipped}
            else:
                progress["failed"] = {**progress["failed"], str(trip_id): failure}
            res = execute_dml(s, update(Job)
                              .where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                              .values(progress=progress, updated_at=utcnow())
                              .execution_options(synchronize_session=False))
            if res.rowcount != 1:
                s.rollback()
                return False
        hb.progressed()
    with session_scope(ctx.sessions) as s:
        if not mark_done(s, job_id, worker_id):
            s.rollback()
            return False
    return True
