"""Lift types from their datasheets: create (admin), list and read (any role of the tenant)."""

from __future__ import annotations

from fastapi import APIRouter

from app import schemas
from app.api.common import Id
from app.api.deps import Admin, Reader, SessionDep
from app.services import audit, lift_types

router = APIRouter(tags=["lift types"])


@router.post("/lift-types", status_code=201, response_model=schemas.LiftTypePublic)
def create_lift_type(body: schemas.LiftTypeCreate, s: SessionDep, who: Admin):
    """Store a lift type from its datasheet (admin): the parameters are derived and returned, each with
    its source; a datasheet that is incomplete, out of range or inconsistent is refused (422) naming
    the field, and nothing is stored."""
    row = lift_types.create(s, who, body)
    audit.record(s, who, "lift_type.create", "lift_type", row.id, {"name": row.name})
    s.commit()
    return lift_types.public(row)


@router.get("/lift-types", response_model=list[schemas.LiftTypePublic])
def list_lift_types(s: SessionDep, who: Reader):
    """The tenant's lift types, by name."""
    return [lift_types.public(r) for r in lift_types.list_(s, who)]


@router.get("/lift-types/{lift_type_id}", response_model=schemas.LiftTypePublic)
def get_lift_type(lift_type_id: Id, s: SessionDep, who: Reader):
    """One lift type with its derived parameters."""
    return lift_types.public(lift_types.get(s, who, lift_type_id))
