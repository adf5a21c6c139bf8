"""Installations: create, list, read, configure."""

from __future__ import annotations

from fastapi import APIRouter

from app import schemas
from app.api.common import Cursor, Id, Limit
from app.api.deps import Admin, Reader, SessionDep
from app.services import audit, baselines, installations, maintenance

router = APIRouter(tags=["installations"])


def _inst(i) -> schemas.InstallationPublic:
    return installations.to_public(i)


# -- installations -------------------------------------------------------------------------------

@router.post("/installations", status_code=201, response_model=schemas.InstallationPublic)
def create_installation(body: schemas.InstallationCreate, s: SessionDep, who: Admin):
    """Register an installation (admin)."""
    inst = installations.create(s, who, body)
    audit.record(s, who, "create", "installation", inst.id, body.model_dump(mode="json"))
    s.commit()
    return _inst(inst)


@router.get("/installations", response_model=schemas.InstallationList)
def list_installations(s: SessionDep, who: Reader, limit: Limit = 100, cursor: Cursor = None):
    """List the tenant's installations, paginated."""
    rows, nxt = installations.list_(s, who, limit, cursor)
    status = baselines.learning_status(s, rows)
    return schemas.InstallationList(items=[installations.to_public(i, status[i.id]) for i in rows], next_cursor=nxt)


@router.get("/installations/{installation_id}", response_model=schemas.InstallationPublic)
def read_installation(installation_id: Id, s: SessionDep, who: Reader):
    """One installation and its configuration."""
    return _inst(installations.get(s, who, installation_id))


@router.patch("/installations/{installation_id}", response_model=schemas.InstallationPublic)
def update_installation(installation_id: Id, body: schemas.InstallationUpdate, s: SessionDep, who: Admin):
    """Change an installation's configuration (admin)."""
    inst = maintenance.update_installation(s, who, installation_id, body)
    audit.record(s, who, "update", "installation", inst.id, body.model_dump(mode="json", exclude_unset=True))
    s.commit()
    return _inst(inst)

