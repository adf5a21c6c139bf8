"""The audit trail: who changed an alarm, an installation, a twin or a lift type, and what they changed.

:func:`record` adds the row to the caller's session, so it commits (or rolls back) with the change
it describes: there is no change without its audit row and no audit row without its change.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import AuditEvent, utcnow
from app.services.tenants import Principal

OBJECT_TYPES = ("alarm", "installation", "twin", "lift_type", "tenant")


def record(s: Session, who: Principal, action: str, object_type: str, object_id: int,
           details: dict[str, Any] | None = None) -> AuditEvent:
    """Add one audit row for ``who`` doing ``action`` (e.g. 'acknowledge') on an object."""
    if object_type not in OBJECT_TYPES:
        raise ValueError(f"audit object_type must be one of {OBJECT_TYPES}, not {object_type!r}")
    ev = AuditEvent(tenant_id=who.tenant_id, at=utcnow(), actor_key_id=who.key_id, actor_role=who.role,
                    action=action, object_type=object_type, object_id=int(object_id), details=details or {})
    s.add(ev)
    return ev


def history(s: Session, who: Principal, object_type: str, object_id: int, limit: int = 100) -> list[AuditEvent]:
    """The tenant's audit rows of one object, oldest first."""
    return list(s.scalars(select(AuditEvent).where(
        AuditEvent.tenant_id == who.tenant_id, AuditEvent.object_type == object_type,
        AuditEvent.object_id == object_id).order_by(AuditEvent.id).limit(limit)))
