"""Running one job: claim the row atomically, heartbeat its lease, compute, and write every result
and ``done`` in one transaction. A job can run any number of times; results are stored once.

State machine of ``jobs.status``::

    queued --claim--> running --results+done (one transaction)--> done
                         |--exception--> failed --(API retry)--> queued
                         |--lease expired (worker died)--> queued by the reconciler (or failed
                         |   after max_attempts claims)
                         '--worker shutting down--> queued again at once (hand_back; the attempt
                             is not counted)
"""

from __future__ import annotations

import datetime as dt
import importlib
import logging
import math
import os
import socket
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable

from sqlalchemy import delete, or_, update
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.db import make_engine, make_sessionmaker, session_scope
from app.models import Installation, Job, Trip, TripKpi, TripProfile, utcnow
from app.settings import Settings

log = logging.getLogger(__name__)

AnalysisFn = Callable[[Any, dict], Any]


def resolve_analysis(spec: str | None) -> tuple[AnalysisFn, str]:
    """The analysis function: ``spec`` ('module:function', e.g. from ``LIFTMON_ANALYSIS``) if given,
    else ``liftcore.analysis:analyse_trip`` (the twin + the installation's estimator)."""
    spec = spec or "liftcore.analysis:analyse_trip"
    mod, _, fn = spec.partition(":")
    if not fn:
        raise ValueError(f"LIFTMON_ANALYSIS must be 'module:function', got {spec!r}")
    return getattr(importlib.import_module(mod), fn), spec


@dataclass
class JobContext:
    """What a worker needs to run jobs: settings, a session factory, an identity, the analysis."""

    settings: Settings
    engine: Engine
    sessions: sessionmaker[Session]
    worker_id: str
    analysis: AnalysisFn
    analysis_name: str
    #: set when the worker shuts down: no new claims from then on (see :func:`hand_back`)
    stop: threading.Event = field(default_factory=threading.Event)
    #: jobs this process holds (or is about to claim): job id -> the worker id the lease is under
    running: dict[int, str] = field(default_factory=dict)
    #: job ids dequeued after ``stop`` and so not claimed; the shutdown dispatches them again
    declined: list[int] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    @classmethod
    def create(cls, settings: Settings, engine: Engine | None = None) -> "JobContext":
        engine = engine or make_engine(settings)
        fn, name = resolve_analysis(settings.analysis)
        wid = f"{socket.gethostname()}:{os.getpid()}:{threading.get_ident() % 100000}"
        return cls(settings, engine, make_sessionmaker(engine), wid, fn, name)


def _lease(ctx: JobContext, now: dt.datetime) -> dt.datetime:
    return now + dt.timedelta(seconds=ctx.settings.job_lease_s)


def claim(ctx: JobContext, job_id: int, worker_id: str) -> bool:
    """Atomically take a queued job, or a running one whose lease expired (its worker died).

    A conditional UPDATE: of any number of workers racing for the row, exactly one sees rowcount 1.
    """
    now = utcnow()
    with session_scope(ctx.sessions) as s:
        res = s.execute(
            update(Job)
            .where(Job.id == job_id,
                   or_(Job.status == "queued",
                       (Job.status == "running") & (Job.lease_until < now) & (Job.attempts < Job.max_attempts)))
            .values(status="running", attempts=Job.attempts + 1, worker_id=worker_id, lease_until=_lease(ctx, now),
                    heartbeat_at=now, started_at=now, finished_at=None, updated_at=now)
            .execution_options(synchronize_session=False))
        return res.rowcount == 1


def heartbeat(ctx: JobContext, job_id: int, worker_id: str) -> bool:
    """Extend the lease; False when the job is no longer ours (lease lost to another worker)."""
    now = utcnow()
    with session_scope(ctx.sessions) as s:
        res = s.execute(update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                        .values(lease_until=_lease(ctx, now), heartbeat_at=now)
                        .execution_options(synchronize_session=False))
        return res.rowcount == 1


class _Heartbeat(threading.Thread):
    def __init__(self, ctx: JobContext, job_id: int, worker_id: str):
        super().__init__(daemon=True, name=f"heartbeat-{job_id}")
        self.ctx, self.job_id, self.worker_id = ctx, job_id, worker_id
        self.done = threading.Event()
        self.lost = False

    def run(self) -> None:
        period = max(0.2, self.ctx.settings.job_lease_s / 3)
        deadline = time.monotonic() + self.ctx.settings.job_timeout_s
        while not self.done.wait(period):
            if time.monotonic() > deadline:  # hung: let the lease lapse; the reconciler takes it from here
                log.warning("job %s exceeded job_timeout_s; no longer renewing its lease", self.job_id)
                self.lost = True
                return
            try:
                if not heartbeat(self.ctx, self.job_id, self.worker_id):
                    self.lost = True
                    return
            except Exception:  # a database blip: try again next period, the lease has slack
                log.warning("heartbeat for job %s failed", self.job_id, exc_info=True)


def _load(ctx: JobContext, job_id: int):
    with ctx.sessions() as s:
        job = s.get(Job, job_id)
        trip = s.get(Trip, job.trip_id)  # FK: a job always has its trip
        inst = s.get(Installation, trip.installation_id)
        s.expunge_all()
        return job, trip, inst


def compute(ctx: JobContext, trip: Trip, inst: Installation):
    """Read the stored raw file and run the analysis; returns a :class:`liftcore.kpi.TripAnalysis`."""
    from liftcore import io
    from liftcore import kpi

    from app.services.installations import analysis_config

    data = (ctx.settings.data_dir / trip.storage_path).read_bytes()
    trip_log = io.read_trip_bytes(data, trip.fmt, meta=trip.meta or None)
    config = analysis_config(inst)
    result = ctx.analysis(trip_log, config)
    if isinstance(result, dict):
        result = kpi.TripAnalysis.from_dict(result)
    if not isinstance(result, kpi.TripAnalysis):
        raise TypeError(f"{ctx.analysis_name} returned {type(result).__name__}, expected TripAnalysis or dict")
    if len(result.bin_edges) != len(config["bin_edges"]):
        raise ValueError(f"{ctx.analysis_name} used {len(result.bin_edges)} bin edges, "
                         f"the installation has {len(config['bin_edges'])}")
    return result


def store_results(s: Session, trip: Trip, inst: Installation, analysis, analysis_name: str) -> None:
    """Replace the trip's profiles and KPIs (a re-run overwrites, never duplicates) and update alarms."""
    from app.services import alarms, baselines

    from liftcore import kpi

    s.execute(delete(TripKpi).where(TripKpi.trip_id == trip.id))
    s.execute(delete(TripProfile).where(TripProfile.trip_id == trip.id))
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
                      mean_f_twin=k.mean_f_twin, mean_f_measured=k.mean_f_measured))
        s.add(TripProfile(tenant_id=trip.tenant_id, installation_id=trip.installation_id, trip_id=trip.id,
                          direction=name, started_at=trip.started_at, bin_edges=edges, counts=d["count"],
                          estimated=d["estimated"], twin=d["twin"], deviation=d["deviation"],
                          measured=d["measured"], meta=meta, height_basis="car"))
        # the deviation on rail height: the analysis' own, or (an analysis that maps nothing) mapped
        # here through the installation's shoe levels, without the twin's size fit
        if p.rail is not None:
            rail, defects = p.rail, list(p.defects)
        else:
            rail, defects = kpi.locate_on_rail(analysis.bin_edges, p.deviation, offsets, layout, name, threshold)
        r = rail.to_dict()
        s.add(TripProfile(tenant_id=trip.tenant_id, installation_id=trip.installation_id, trip_id=trip.id,
                          direction=name, started_at=trip.started_at, height_basis="rail",
                          bin_edges=r["bin_edges"], counts=[int(math.ceil(c - 1e-9)) for c in r["coverage"]],
                          estimated=None, twin=None, deviation=r["deviation"], measured=None,
                          defects=[x.to_dict() for x in defects],
                          meta={**meta, "shoe_offsets": r["shoe_offsets"], "fit_rms": r["fit_rms"]}))
    s.flush()
    alarms.evaluate(s, inst, trip.id)  # against the baseline before this trip ...
    baselines.update_after_trip(s, inst, trip.id)  # ... which then learns from it


def _finish(ctx: JobContext, job_id: int, worker_id: str, trip: Trip, inst: Installation, analysis) -> bool:
    """Results and ``done`` in one transaction, only if we still hold the job."""
    now = utcnow()
    with session_scope(ctx.sessions) as s:
        job = s.get(Job, job_id)
        trip = s.get(Trip, trip.id)
        inst = s.get(Installation, inst.id)
        store_results(s, trip, inst, analysis, ctx.analysis_name)
        res = s.execute(update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                        .values(status="done", finished_at=now, lease_until=None, error=None, updated_at=now,
                                duration_s=(now - job.started_at).total_seconds() if job.started_at else None)
                        .execution_options(synchronize_session=False))
        if res.rowcount != 1:
            s.rollback()
            return False
    return True


def _fail(ctx: JobContext, job_id: int, worker_id: str, error: str) -> None:
    now = utcnow()
    with session_scope(ctx.sessions) as s:
        s.execute(update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                  .values(status="failed", error=error[-8000:], finished_at=now, lease_until=None, updated_at=now)
                  .execution_options(synchronize_session=False))


def hand_back(ctx: JobContext, job_id: int, worker_id: str) -> bool:
    """Give a running job back (the worker is shutting down): ``running`` -> ``queued`` under the same
    condition as every other transition (we still hold it), with the claim's attempt not counted (the
    job did not fail, we stopped it). Results computed later by this process are then discarded by
    :func:`_finish`'s condition, so the job is done once, by whoever claims it next. False when the
    job is no longer ours (it finished, or its lease was taken over)."""
    now = utcnow()
    with session_scope(ctx.sessions) as s:
        res = s.execute(update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                        .values(status="queued", attempts=Job.attempts - 1, worker_id=None, lease_until=None,
                                heartbeat_at=None, dispatched_at=None, started_at=None, updated_at=now,
                                error=f"handed back by worker {worker_id} at shutdown; re-dispatched")
                        .execution_options(synchronize_session=False))
        return res.rowcount == 1


def run_job(ctx: JobContext, job_id: int) -> str:
    """Run job ``job_id`` if we can claim it. Returns 'done', 'failed', 'skipped' (not claimable:
    done, failed, or held by a live worker; or this worker is stopping) or 'lost' (our lease was taken
    over meanwhile, or the job was handed back at shutdown)."""
    worker_id = f"{ctx.worker_id}:{threading.get_ident() % 100000}"
    # Registered before the claim, under the lock the shutdown takes: a job is either declined here
    # or visible to the shutdown's hand-back, never neither.
    with ctx.lock:
        if ctx.stop.is_set():
            ctx.declined.append(job_id)
            return "skipped"
        ctx.running[job_id] = worker_id
    try:
        return _run_claimed(ctx, job_id, worker_id)
    finally:
        with ctx.lock:
            ctx.running.pop(job_id, None)


def _run_claimed(ctx: JobContext, job_id: int, worker_id: str) -> str:
    if not claim(ctx, job_id, worker_id):
        return "skipped"
    hb = _Heartbeat(ctx, job_id, worker_id)
    hb.start()
    t0 = time.perf_counter()
    try:
        job, trip, inst = _load(ctx, job_id)
        try:
            analysis = compute(ctx, trip, inst)
        except Exception as exc:
            log.warning("job %s failed: %s", job_id, exc)
            _fail(ctx, job_id, worker_id, f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}")
            return "failed"
        if hb.lost or not _finish(ctx, job_id, worker_id, trip, inst, analysis):
            log.warning("job %s: %s; results discarded", job_id,
                        "handed back at shutdown" if ctx.stop.is_set() else "lease lost to another worker")
            return "lost"
        log.info("job %s done in %.3f s", job_id, time.perf_counter() - t0)
        return "done"
    finally:
        hb.done.set()
        hb.join(timeout=5)
