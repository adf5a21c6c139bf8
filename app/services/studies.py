"""Selection studies run by the service: an admin starts one as a background job (``jobs.kind`` =
``study``, no trip); the worker runs :func:`liftcore.study.run.run_study` into the tenant's study
directory and records its progress on the job row (:mod:`app.jobs.study_job`); the study page reads
its ``results.json``.

A tenant's studies live under ``<data_dir>/studies/tenant-<id>/NAME``; studies an operator puts
directly under ``<data_dir>/studies/NAME`` (``liftmon study --out``) are shown to every tenant
(they hold synthetic lifts of a preset, no tenant's data).
"""

from __future__ import annotations

import re
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import schemas
from app.core.errors import Conflict, NotFound
from app.models import Job, utcnow
from app.services.tenants import Principal

KIND = "study"
_NAME = re.compile(schemas.STUDY_NAME)


def root(data_dir: Path) -> Path:
    return Path(data_dir) / "studies"


def tenant_dir(data_dir: Path, tenant_id: int) -> Path:
    return root(data_dir) / f"tenant-{int(tenant_id)}"


def results_path(data_dir: Path, tenant_id: int, name: str, settings=None) -> Path | None:
    """The results.json of study ``name`` as this tenant sees it: its own, else a shared one. With
    ``settings`` whose raw store is an object store, a study a worker ran elsewhere is fetched from it."""
    if not _NAME.match(name):
        return None
    own = tenant_dir(data_dir, tenant_id) / name / "results.json"
    if settings is not None:
        from app.services import rawstore

        rawstore.fetch(settings, own)
    for base in (tenant_dir(data_dir, tenant_id), root(data_dir)):
        p = base / name / "results.json"
        if p.is_file():
            return p
    return None


def names(data_dir: Path, tenant_id: int, settings=None) -> list[str]:
    """Study names with results the tenant sees (its own, wherever a worker ran them, and the shared ones)."""
    found = {p.parent.name for base in (tenant_dir(data_dir, tenant_id), root(data_dir))
             for p in base.glob("*/results.json") if base.is_dir()}
    if settings is not None:
        from app.services import rawstore

        found |= {key.split("/")[-2] for key in rawstore.published(settings, tenant_dir(data_dir, tenant_id))
                  if key.endswith("/results.json")}
    return sorted(n for n in found if _NAME.match(n))


def start(s: Session, who: Principal, body: schemas.StudyCreate, data_dir: Path) -> Job:
    """Queue a study job (the caller commits, then dispatches). 409 when the name is taken: a study
    of this tenant with this name is queued or running, or its results exist."""
    prior = latest(s, who, body.name)
    if prior is not None and prior.status in ("queued", "running"):
        raise Conflict(f"study {body.name!r} is already queued or running (job {prior.id})")
    if prior is not None and prior.status == "failed":
        raise Conflict(f"study {body.name!r} failed (job {prior.id}); retry that job (POST /api/v1/jobs/{prior.id}/retry) "
                       f"to resume it from its finished pairs, or choose another name")
    if results_path(data_dir, who.tenant_id, body.name) is not None or (tenant_dir(data_dir, who.tenant_id) / body.name).exists():
        raise Conflict(f"a study named {body.name!r} exists already; choose another name")
    now = utcnow()
    job = Job(tenant_id=who.tenant_id, trip_id=None, kind=KIND, status="queued", attempts=0,
              params=body.model_dump(), progress=None, created_at=now, updated_at=now)
    s.add(job)
    s.flush()
    return job


def get(s: Session, who: Principal, job_id: int) -> Job:
    job = s.scalar(select(Job).where(Job.id == job_id, Job.tenant_id == who.tenant_id, Job.kind == KIND))
    if job is None:
        raise NotFound(f"study job {job_id} not found")
    return job


def latest(s: Session, who: Principal, name: str) -> Job | None:
    """The tenant's newest job for study ``name``, if any."""
    return s.scalar(select(Job).where(Job.tenant_id == who.tenant_id, Job.kind == KIND,
                                      Job.params["name"].as_string() == name).order_by(Job.id.desc()).limit(1))


def public(job: Job) -> schemas.StudyJobPublic:
    assert job.params is not None  # a study job is created with its params
    return schemas.StudyJobPublic(job_id=job.id, name=job.params["name"], status=job.status, params=job.params,
                                  progress=job.progress, error=job.error, created_at=job.created_at,
                                  started_at=job.started_at, finished_at=job.finished_at,
                                  duration_s=job.duration_s, result=job.result)
