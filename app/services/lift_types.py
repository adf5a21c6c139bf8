"""A tenant's lift types from their datasheets (``liftcore.physics.datasheet``): checked and derived when
stored (a datasheet that does not describe a lift is refused naming the field, and nothing is stored),
derived again when read."""

from __future__ import annotations

import tomllib
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app import schemas
from app.core.errors import Conflict, Invalid, NotFound
from app.models import LiftType
from app.services.tenants import Principal
from liftcore.physics import datasheet as ds


def _problem(field: str, message: str) -> Invalid:
    return Invalid(f"{field}: {message}", [{"channel": field, "row": None, "message": message}])


def parse(body: schemas.LiftTypeCreate) -> dict[str, Any]:
    """The datasheet's tables from the request: exactly one of ``toml`` and ``datasheet``."""
    if (body.toml is None) == (body.datasheet is None):
        raise _problem("toml", "give the datasheet as toml (the file's text) or as datasheet (its tables), one of them")
    if body.toml is not None:
        try:
            return tomllib.loads(body.toml)
        except tomllib.TOMLDecodeError as exc:
            raise _problem("toml", f"not a TOML datasheet: {exc}") from None
    assert body.datasheet is not None
    return dict(body.datasheet)


def derive(sheet: dict[str, Any]) -> ds.Derived:
    try:
        return ds.derive(sheet)
    except ds.DatasheetError as exc:
        raise _problem(exc.field, str(exc).split(": ", 1)[-1]) from None


def create(session: Session, who: Principal, body: schemas.LiftTypeCreate) -> LiftType:
    sheet = parse(body)
    lift = derive(sheet)
    row = LiftType(tenant_id=who.tenant_id, name=lift.name, datasheet=sheet)
    session.add(row)
    try:
        session.flush()
    except IntegrityError:
        session.rollback()
        raise Conflict(f"a lift type named {lift.name!r} already exists") from None
    return row


def get(session: Session, who: Principal, lift_type_id: int) -> LiftType:
    """The tenant's lift type; NotFound for another tenant's (never reveal other tenants' ids)."""
    row = session.scalar(select(LiftType).where(LiftType.id == lift_type_id, LiftType.tenant_id == who.tenant_id))
    if row is None:
        raise NotFound(f"lift type {lift_type_id} not found")
    return row


def list_(session: Session, who: Principal) -> list[LiftType]:
    return list(session.scalars(select(LiftType).where(LiftType.tenant_id == who.tenant_id).order_by(LiftType.name)))


def public(row: LiftType) -> schemas.LiftTypePublic:
    """The stored lift type with its parameters derived now. A datasheet that a later derivation refuses
    (stored when an older one accepted it) is shown with the reason and no parameters, never an error."""
    try:
        lift = ds.derive(row.datasheet)
    except ds.DatasheetError as exc:
        return schemas.LiftTypePublic(id=row.id, name=row.name, description=row.datasheet.get("description"),
                                      landings_m=[], parameters=[], problem=str(exc), datasheet=row.datasheet,
                                      created_at=row.created_at)
    return schemas.LiftTypePublic(id=row.id, name=row.name, description=row.datasheet.get("description"),
                                  landings_m=list(lift.landings),
                                  parameters=[schemas.LiftTypeParameter(**r) for r in lift.table()],
                                  datasheet=row.datasheet, created_at=row.created_at)
