"""Raw-trip retention: each tenant's raw files are kept for its retention (``tenants.raw_retention_days``,
else ``LIFTMON_RAW_RETENTION_DAYS``, 90) after their upload, then deleted; what the dashboard reads (KPIs,
profiles, alarms, defect sizes) stays.

Kept whatever their age, for as long as they are what something rests on:

* commissioning trips (a calibration's evidence, a few per installation);
* the trips a twin version was calibrated from (``twin_versions.source_trip_ids``);
* the trips an active alarm rests on: the ones that showed it, raised it, last updated it, or sized it.

A released trip (its alarm resolved, the calibration's version gone) expires by age like any other.

The sweep (:func:`sweep`) is durable and resumable, and safe to run in several workers at once. Per
batch: (1) one transaction moves the batch's unkept trips past their retention from ``present`` to
``expiring`` (a conditional UPDATE: two sweepers cannot both take a trip); (2) each ``expiring`` trip is
checked again (kept now? back to ``present``), its raw file deleted when it is still there, and the
row marked ``expired`` in the same conditional way. A crash between the two, or in the middle of (2),
leaves ``expiring`` rows that the next sweep finishes: a file is deleted at most once (a gone file is
not deleted again) and never one that is kept.
"""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass

from sqlalchemy import and_, func, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.core.db import execute_dml, session_scope
from app.models import Alarm, DefectObservation, Installation, Tenant, Trip, TwinVersion, utcnow
from app.services import rawstore

log = logging.getLogger(__name__)

ACTIVE = ("open", "acknowledged")
BATCH = 500


def retention_days(s: Session, tenant_id: int, settings) -> int:
    days = s.scalar(select(Tenant.raw_retention_days).where(Tenant.id == tenant_id))
    return int(days) if days else int(settings.raw_retention_days)


def kept_trip_ids(s: Session, tenant_id: int) -> set[int]:
    """The tenant's trips whose raw file is kept whatever its age (see the module's text)."""
    kept: set[int] = set()
    for ids in s.scalars(select(TwinVersion.source_trip_ids).join(Installation, Installation.id == TwinVersion.installation_id)
                         .where(Installation.tenant_id == tenant_id)):
        kept.update(int(t) for t in ids or ())
    for trip_ids, raised, last in s.execute(select(Alarm.trip_ids, Alarm.raised_by_trip_id, Alarm.last_trip_id)
                                            .where(Alarm.tenant_id == tenant_id, Alarm.status.in_(ACTIVE))):
        kept.update(int(t) for t in trip_ids or ())
        kept.update(int(t) for t in (raised, last) if t is not None)
    kept.update(s.scalars(select(DefectObservation.trip_id).join(Alarm, Alarm.id == DefectObservation.alarm_id)
                          .where(DefectObservation.tenant_id == tenant_id, Alarm.status.in_(ACTIVE))))
    return kept


@dataclass
class SweepCounts:
    marked: int = 0
    expired: int = 0
    kept_back: int = 0  # marked, then found kept (an alarm raised meanwhile): present again

    def as_dict(self) -> dict[str, int]:
        return {"marked": self.marked, "expired": self.expired, "kept_back": self.kept_back}


def _mark(sessions: sessionmaker[Session], settings, now: dt.datetime, batch: int) -> int:
    """Phase 1, per tenant: its unkept trips past its retention, ``present`` -> ``expiring``."""
    marked = 0
    with sessions() as s:
        tenants = list(s.scalars(select(Tenant.id)))
    for tenant_id in tenants:
        with session_scope(sessions) as s:
            cutoff = now - dt.timedelta(days=retention_days(s, tenant_id, settings))
            kept = kept_trip_ids(s, tenant_id)
            old = [t for t in s.scalars(select(Trip.id).where(
                Trip.tenant_id == tenant_id, Trip.raw_state == "present", Trip.created_at < cutoff,
                Trip.commissioning.is_(False)).order_by(Trip.id).limit(batch + len(kept)))
                if t not in kept][:batch]
            if old:
                res = execute_dml(s, update(Trip).where(Trip.id.in_(old), Trip.raw_state == "present")
                                  .values(raw_state="expiring").execution_options(synchronize_session=False))
                marked += res.rowcount
    return marked


def _finish(sessions: sessionmaker[Session], settings, now: dt.datetime, batch: int, counts: SweepCounts) -> None:
    """Phase 2: every ``expiring`` trip (this sweep's, or a crashed one's): kept now -> present again;
    else its file deleted (when still there) and the row ``expired``."""
    store = rawstore.for_settings(settings)
    while True:
        with sessions() as s:
            rows = list(s.execute(select(Trip.id, Trip.tenant_id, Trip.storage_path)
                                  .where(Trip.raw_state == "expiring").order_by(Trip.id).limit(batch)))
            kept = {tenant: kept_trip_ids(s, tenant) for tenant in {r.tenant_id for r in rows}}
        if not rows:
            return
        for r in rows:
            with session_scope(sessions) as s:
                if r.id in kept[r.tenant_id]:
                    res = execute_dml(s, update(Trip).where(Trip.id == r.id, Trip.raw_state == "expiring")
                                      .values(raw_state="present").execution_options(synchronize_session=False))
                    counts.kept_back += res.rowcount
                    continue
            if store.exists(r.storage_path):  # a resumed sweep finds it gone and deletes nothing again
                store.delete(r.storage_path)
            with session_scope(sessions) as s:
                res = execute_dml(s, update(Trip).where(Trip.id == r.id, Trip.raw_state == "expiring")
                                  .values(raw_state="expired", raw_expired_at=now)
                                  .execution_options(synchronize_session=False))
                counts.expired += res.rowcount


def sweep(sessions: sessionmaker[Session], settings, now: dt.datetime | None = None, batch: int = BATCH) -> dict[str, int]:
    """Expire the raw files past their tenants' retention (see the module's text); returns counts."""
    now = now or utcnow()
    counts = SweepCounts()
    while True:
        n = _mark(sessions, settings, now, batch)
        counts.marked += n
        _finish(sessions, settings, now, batch, counts)
        if n < batch:
            break
    if counts.expired or counts.kept_back:
        log.info("retention: %s", counts.as_dict())
    return counts.as_dict()


def usage(s: Session, tenant_id: int, settings) -> dict:
    """The tenant's raw storage: bytes and files present, files expired, its retention."""
    present = s.execute(select(func.count(), func.coalesce(func.sum(Trip.size_bytes), 0))
                        .where(Trip.tenant_id == tenant_id, Trip.raw_state != "expired")).one()
    expired = s.scalar(select(func.count()).select_from(Trip).where(
        and_(Trip.tenant_id == tenant_id, Trip.raw_state == "expired")))
    own = s.scalar(select(Tenant.raw_retention_days).where(Tenant.id == tenant_id))
    return {"raw_bytes": int(present[1]), "raw_files": int(present[0]), "expired_files": int(expired or 0),
            "raw_retention_days": int(own) if own else int(settings.raw_retention_days),
            "retention_is_default": not own, "store": rawstore.for_settings(settings).kind}


def set_retention(s: Session, tenant_id: int, days: int | None) -> None:
    tenant = s.get(Tenant, tenant_id)
    assert tenant is not None  # the caller's principal is of this tenant
    tenant.raw_retention_days = days
    s.flush()
