"""The ``trip_analysis`` job kind: a trip, its installation and twin version loaded, the analysis
computed (in the analysis child process when configured), and its profiles, KPIs, signals and
alarms stored with ``done`` in one transaction."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from sqlalchemy import delete
from sqlalchemy.orm import Session

from app.core.db import session_scope
from app.jobs.analysis_process import ProgressCallback, analyse_request
from app.jobs.outcomes import mark_done
from app.models import Installation, Job, Trip, TripKpi, TripProfile, TripSignal, TwinVersion

if TYPE_CHECKING:  # type-only: the context is the runner's, which imports this module
    from app.jobs.runner import JobContext


def load(ctx: JobContext, job_id: int):
    """The job, its trip, the trip's installation and that installation's active twin version."""
    from app.services import twins

    with ctx.sessions() as s:
        job = s.get(Job, job_id)
        assert job is not None and job.trip_id is not None  # claimed by this worker; a trip analysis has its trip
        trip = s.get(Trip, job.trip_id)
        assert trip is not None  # FK (ON DELETE CASCADE): deleting the trip deletes its jobs
        inst = s.get(Installation, trip.installation_id)
        assert inst is not None  # FK, likewise
        twin = twins.active(s, inst)
        s.expunge_all()
        return job, trip, inst, twin


def analysis_request(ctx: JobContext, trip: Trip, inst: Installation, twin: TwinVersion,
                     path: str | None = None) -> dict[str, Any]:
    """What the analysis needs (picklable, for the child process): the raw file, how to read it, the
    installation's configuration against the twin version ``twin`` (with the sizing gate of its
    baselines as they stand, ``app.services.baselines.sizing_gate``), and that version as a
    :class:`liftcore.calibration.twin_file.Twin` when it is calibrated (for :func:`for_this_trip`, in the child)."""
    from app.services import baselines, twin_fmus, twins
    from app.services.installations import analysis_config

    with ctx.sessions() as s:
        gate = baselines.sizing_gate(s, inst)
    config = analysis_config(inst, twin, twin_fmus.twin_fmu_config(ctx.settings, inst.id)).replace(sizing_gate=gate)
    return {"path": path or str(ctx.settings.data_dir / trip.storage_path), "fmt": trip.fmt, "meta": trip.meta or None,
            "limits": ctx.settings.trip_limits(), "config": config, "twin_version": twin.version,
            "twin": twins.to_twin(twin) if twin.calibration is not None else None}


def compute(ctx: JobContext, trip: Trip, inst: Installation, twin: TwinVersion,
            on_progress: ProgressCallback | None = None):
    """Read the stored raw file and run the analysis against the twin version ``twin`` (in a child
    process held to the job's limits when ``ctx.pool`` is set); returns a
    :class:`liftcore.monitoring.trip_result.TripAnalysis`. ``on_progress(stage, done, total)`` hears
    the analysis' long stages (the estimator's tuning on the first trip of a new lift type)."""
    from app.services import rawstore
    from liftcore.monitoring import trip_result
    from liftcore.progress import reporting

    # the raw file itself (a local store), or a copy of its object in this worker's own temp dir
    path, copied = rawstore.local_copy(rawstore.for_settings(ctx.settings), trip.storage_path, ctx.settings.tmp_dir)
    try:
        request = analysis_request(ctx, trip, inst, twin, str(path))
        config = request["config"]
        if ctx.pool is not None:
            result, twin_info = ctx.pool.run(request, ctx.settings.job_timeout_s, on_progress)
        elif on_progress is not None:
            with reporting(on_progress):
                result, twin_info = analyse_request(ctx.analysis, request)
        else:
            result, twin_info = analyse_request(ctx.analysis, request)
    finally:
        if copied:
            path.unlink(missing_ok=True)
    if isinstance(result, dict):
        result = trip_result.TripAnalysis.from_dict(result)
    if isinstance(result, trip_result.TripAnalysis):
        result.meta.update(twin_info)  # stored with the trip's profiles
    if not isinstance(result, trip_result.TripAnalysis):
        raise TypeError(f"{ctx.analysis_name} returned {type(result).__name__}, expected TripAnalysis or dict")
    if len(result.bin_edges) != len(config.bin_edges):
        raise ValueError(f"{ctx.analysis_name} used {len(result.bin_edges)} bin edges, "
                         f"the installation has {len(config.bin_edges)}")
    return result


#: a stage's progress is written to its job at most this often (and at its end)
PROGRESS_EVERY_S = 0.5


def job_progress(ctx: JobContext, job_id: int, worker_id: str) -> ProgressCallback:
    """A callback that writes a long stage's progress to the running job's row (``GET /api/v1/jobs/{id}``
    shows it; the trip page too), fenced on this worker's claim; a database blip costs one update."""
    import logging
    import time

    from sqlalchemy import update

    from app.models import utcnow

    last = [0.0]

    def write(stage: str, done: int, total: int) -> None:
        now = time.monotonic()
        if 0 < done < total and now - last[0] < PROGRESS_EVERY_S:
            return
        last[0] = now
        try:
            with session_scope(ctx.sessions) as s:
                s.execute(update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                          .values(progress={"stage": stage[:200], "done": int(done), "total": int(total)},
                                  updated_at=utcnow())
                          .execution_options(synchronize_session=False))
        except Exception:  # noqa: BLE001 - progress is advisory; the analysis goes on
            logging.getLogger(__name__).warning("job %s: progress not recorded", job_id, exc_info=True)

    return write


def store_results(s: Session, trip: Trip, inst: Installation, analysis, analysis_name: str, twin_version_id: int,
                  evaluate_alarms: bool = True) -> None:
    """Replace the trip's profiles and KPIs (a re-run overwrites, never duplicates), recording the twin
    version they were computed against, and update alarms and the baseline (a new trip's analysis;
    a reanalysis of stored trips leaves both alone: the alarms were raised on what was known then,
    and the baseline has learnt from these trips already)."""
    from app.services import alarms, baselines
    from liftcore.monitoring import rail_defects

    s.execute(delete(TripKpi).where(TripKpi.trip_id == trip.id))
    s.execute(delete(TripProfile).where(TripProfile.trip_id == trip.id))
    s.execute(delete(TripSignal).where(TripSignal.trip_id == trip.id))
    edges = [float(e) for e in analysis.bin_edges]
    meta = {"analysis": analysis_name, **analysis.meta}
    offsets, layout = alarms.cabin_geometry(inst)
    threshold = float(inst.alarm_config.get("threshold_n") or 10.0)
    for name, p in analysis.directions.items():
        d = p.to_dict()
        k = p.kpis
        s.add(TripKpi(tenant_id=trip.tenant_id, installation_id=trip.installation_id, trip_id=trip.id,
                      direction=name, started_at=trip.started_at, n_samples=k.n_samples,
                      rms_deviation=k.rms_deviation, max_abs_deviation=k.max_abs_deviation,
                      max_deviation_height=k.max_deviation_height, mean_f_estimated=k.mean_f_estimated,
                      mean_f_twin=k.mean_f_twin, mean_f_measured=k.mean_f_measured, twin_version_id=twin_version_id))
        s.add(TripProfile(tenant_id=trip.tenant_id, installation_id=trip.installation_id, trip_id=trip.id,
                          direction=name, started_at=trip.started_at, bin_edges=edges, counts=d["count"],
                          estimated=d["estimated"], twin=d["twin"], deviation=d["deviation"],
                          measured=d["measured"], cw_twin=d["cw_twin"], speed=d["speed"],
                          acceleration=d["acceleration"], meta=meta, height_basis="car",
                          twin_version_id=twin_version_id))
        # the deviation on rail height: the analysis' own, or (an analysis that maps nothing) mapped
        # here through the installation's shoe levels, without the twin's size fit
        if p.rail is not None:
            rail, defects = p.rail, list(p.defects)
        else:
            rail, defects = rail_defects.locate_on_rail(analysis.bin_edges, p.deviation, offsets, layout, name, threshold)
        r = rail.to_dict()
        s.add(TripProfile(tenant_id=trip.tenant_id, installation_id=trip.installation_id, trip_id=trip.id,
                          direction=name, started_at=trip.started_at, height_basis="rail",
                          bin_edges=r["bin_edges"], counts=[int(math.ceil(c - 1e-9)) for c in r["coverage"]],
                          estimated=None, twin=None, deviation=r["deviation"], measured=None,
                          defects=[x.to_dict() for x in defects],
                          meta={**meta, "shoe_offsets": r["shoe_offsets"], "fit_rms": r["fit_rms"]},
                          twin_version_id=twin_version_id))
    for channel, sc in analysis.signals.items():
        d = sc.to_dict()
        s.add(TripSignal(tenant_id=trip.tenant_id, installation_id=trip.installation_id, trip_id=trip.id,
                         channel=channel, unit=d["unit"], t=d["t"], measured=d["measured"], estimated=d["estimated"],
                         rms_error=d["rms_error"], error_pct=d["error_pct"], n_samples=d["n_samples"]))
    s.flush()
    if not evaluate_alarms:
        return
    alarms.evaluate(s, inst, trip.id)  # against the baseline before this trip ...
    baselines.update_after_trip(s, inst, trip.id)  # ... which then learns from it


def finish(ctx: JobContext, job_id: int, worker_id: str, trip: Trip, inst: Installation, twin: TwinVersion,
            analysis) -> bool:
    """Results and ``done`` in one transaction, only if we still hold the job."""
    with session_scope(ctx.sessions) as s:
        stored_trip, stored_inst = s.get(Trip, trip.id), s.get(Installation, inst.id)
        assert stored_trip is not None and stored_inst is not None  # both read when the job was loaded
        trip, inst = stored_trip, stored_inst
        store_results(s, trip, inst, analysis, ctx.analysis_name, twin.id)
        if not mark_done(s, job_id, worker_id):
            s.rollback()
            return False
    return True
