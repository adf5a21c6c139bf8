"""Selection studies as background jobs: an admin starts one, anyone of the tenant reads its progress."""

from __future__ import annotations

from fastapi import APIRouter

from app import schemas
from app.api.common import Id
from app.api.deps import Admin, SessionDep, StateDep, Viewer
from app.dispatch import dispatch
from app.services import studies

router = APIRouter(tags=["studies"])


@router.post("/studies", status_code=202, response_model=schemas.StudyJobPublic)
def start_study(body: schemas.StudyCreate, s: SessionDep, state: StateDep, who: Admin):
    """Start a model-sensor selection study (the paper's Figure 6) as a background job (admin);
    its page is /study/NAME. 409 when a study of that name exists or is running."""
    job = studies.start(s, who, body, state.settings.data_dir)
    s.commit()
    dispatch(state.sessions, state.queue, [job.id])
    s.refresh(job)
    return studies.public(job)


@router.get("/studies/{study_job_id}", response_model=schemas.StudyJobPublic)
def read_study(study_job_id: Id, s: SessionDep, who: Viewer):
    """A study job: status, progress (pairs done of total) while it runs, its result when done."""
    return studies.public(studies.get(s, who, study_job_id))
