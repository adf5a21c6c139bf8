"""A tenant's raw trip storage: how much is stored and how long raw files are kept."""

from __future__ import annotations

from fastapi import APIRouter

from app import schemas
from app.api.deps import Admin, SessionDep, StateDep, Viewer
from app.services import audit, retention

router = APIRouter(tags=["storage"])


@router.get("/storage", response_model=schemas.StorageUsage)
def storage_usage(s: SessionDep, state: StateDep, who: Viewer):
    """The tenant's raw trip files: bytes and files stored, files expired by retention, the retention."""
    return retention.usage(s, who.tenant_id, state.settings)


@router.put("/storage", response_model=schemas.StorageUsage)
def update_retention(body: schemas.RetentionUpdate, s: SessionDep, state: StateDep, who: Admin):
    """Set the tenant's raw-file retention in days (admin; null: the service's default). The next
    retention sweep applies it; KPIs, profiles and alarms are never deleted."""
    retention.set_retention(s, who.tenant_id, body.raw_retention_days)
    audit.record(s, who, "retention", "tenant", who.tenant_id, {"raw_retention_days": body.raw_retention_days})
    s.commit()
    return retention.usage(s, who.tenant_id, state.settings)
