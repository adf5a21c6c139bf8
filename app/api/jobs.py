"""Analysis jobs: list, read, retry a failed one."""

from __future__ import annotations

from fastapi import APIRouter

from app import schemas
from app.api.common import Cursor, Id, Limit
from app.api.deps import Admin, Reader, SessionDep, StateDep
from app.dispatch import dispatch
from app.services import trips

router = APIRouter(tags=["jobs"])


def _job(j) -> schemas.JobPublic:
    return schemas.JobPublic.model_validate(j)


@router.get("/jobs", response_model=schemas.JobPage)
def list_jobs(s: SessionDep, who: Reader, status: schemas.JobStatus | None = None, limit: Limit = 100,
              cursor: Cursor = None):
    """List analysis jobs, filtered by status, paginated."""
    rows, nxt = trips.list_jobs(s, who, status, limit, cursor)
    return schemas.JobPage(items=[_job(j) for j in rows], next_cursor=nxt)


@router.get("/jobs/{job_id}", response_model=schemas.JobPublic)
def read_job(job_id: Id, s: SessionDep, who: Reader):
    """One analysis job: status, attempts, error."""
    return _job(trips.get_job(s, who, job_id))


@router.post("/jobs/{job_id}/retry", status_code=202, response_model=schemas.JobPublic)
def retry_job(job_id: Id, s: SessionDep, state: StateDep, who: Admin):
    """Queue a failed job again (admin)."""
    job = trips.requeue_failed(s, who, job_id)
    s.commit()
    dispatch(state.sessions, state.queue, [job.id])
    s.refresh(job)
    return _job(job)
