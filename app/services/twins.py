"""Each installation's own twin, versioned: the preset, a calibration's fit or a twin file.

Every installation has a numbered series of twin versions (``app.models.TwinVersion``) and exactly
one active version, whose number is ``installations.twin_version``. The analysis of a trip runs
against the active version (``Twin.configure``) and records it on every KPI and profile
row. Versions are added by creating the installation (version 1: its preset and overrides),
changing its preset or overrides (a ``configuration`` version, activated at once, as before
versions existed), a calibration job (``calibration``: activated only by an admin, and only if its
verdict allows) and loading a twin file (``file``). An activation or roll-back writes an audit row
in its own transaction.

Roll-back is a stack: it deactivates the active version (stamping ``rolled_back_at``) and activates
the most recently activated version that has not itself been rolled back since.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.core.errors import Conflict, Invalid, NotFound
from app.models import Installation, TwinVersion, utcnow
from app.services import audit
from app.services.tenants import Principal


def to_twin(tv: TwinVersion):
    """The version as a :class:`liftcore.calibration.twin_file.Twin`."""
    from liftcore.calibration.twin_file import Twin

    return Twin(tv.preset, {g: dict(v) for g, v in (tv.overrides or {}).items()},
                {k: tuple(float(m) for m in v) for k, v in (tv.mu or {}).items()}, tv.calibration,
                tuple(tv.faults or ()), {k: float(v) for k, v in (tv.channel_gains or {}).items()})


def configuration_twin(inst: Installation):
    """The installation's configured lift (preset and overrides): the prior of its calibrations."""
    from liftcore.calibration.twin_file import Twin

    return Twin(inst.preset, {g: dict(v) for g, v in (inst.overrides or {}).items()})


def add_version(s: Session, who: Principal | None, inst: Installation, twin, source: str, *,
                trip_ids: list[int] | None = None, job_id: int | None = None) -> TwinVersion:
    """Append the next version of ``inst``'s twin (a ``liftcore.calibration.twin_file.Twin``), not activated.
    A twin whose calibration verdict refuses it is stored as not activatable, with the reasons."""
    verdict = (twin.calibration or {}).get("verdict") if twin.calibration else None
    d = twin.to_dict()
    return _add(s, who, inst, source, preset=twin.preset, overrides=d["overrides"], mu=d["mu"],
                channel_gains=d["channel_gains"], faults=d["faults"], calibration=twin.calibration,
                activatable=bool(twin.active), refusal=list((verdict or {}).get("reasons") or []),
                source_trip_ids=list(trip_ids or []), job_id=job_id)


def _add(s: Session, who: Principal | None, inst: Installation, source: str, **fields: Any) -> TwinVersion:
    number = (s.scalar(select(func.max(TwinVersion.version)).where(TwinVersion.installation_id == inst.id)) or 0) + 1
    tv = TwinVersion(tenant_id=inst.tenant_id, installation_id=inst.id, version=number, source=source,
                     created_by_key_id=who.key_id if who else None, created_by_role=who.role if who else None,
                     created_at=utcnow(), **fields)
    s.add(tv)
    s.flush()
    return tv


def _configuration_version(s: Session, who: Principal, inst: Installation, source: str) -> TwinVersion:
    """A version of the installation's preset and overrides, built without importing the twin (the
    API process creates installations; liftcore.calibration would load numba into it)."""
    return _add(s, who, inst, source, preset=inst.preset, overrides={g: dict(v) for g, v in (inst.overrides or {}).items()},
                mu={}, channel_gains={}, faults=[], calibration=None, activatable=True, refusal=[], source_trip_ids=[])


def first_version(s: Session, who: Principal, inst: Installation) -> TwinVersion:
    """Version 1 of a new installation (its preset and overrides), active."""
    tv = _configuration_version(s, who, inst, "preset")
    tv.activated_at = inst.created_at or utcnow()
    inst.twin_version = tv.version
    return tv


def active(s: Session, inst: Installation) -> TwinVersion:
    tv = s.scalar(select(TwinVersion).where(TwinVersion.installation_id == inst.id,
                                            TwinVersion.version == inst.twin_version))
    if tv is None:  # every installation has its version 1 (create, migration 0006)
        raise RuntimeError(f"installation {inst.id} has no twin version {inst.twin_version}")
    return tv


def get(s: Session, inst: Installation, version: int) -> TwinVersion:
    tv = s.scalar(select(TwinVersion).where(TwinVersion.installation_id == inst.id,
                                            TwinVersion.tenant_id == inst.tenant_id, TwinVersion.version == version))
    if tv is None:
        raise NotFound(f"installation {inst.id} has no twin version {version}")
    return tv


def list_(s: Session, inst: Installation) -> list[TwinVersion]:
    return list(s.scalars(select(TwinVersion).where(TwinVersion.installation_id == inst.id)
                          .order_by(TwinVersion.version)))


def _make_active(s: Session, inst: Installation, tv: TwinVersion, now: dt.datetime) -> None:
    from app.services import baselines

    tv.activated_at, tv.rolled_back_at = now, None
    inst.twin_version = tv.version
    # The deviation is measured against the twin: under another version each bin's normal value
    # is another, so the baseline learnt under the old one would judge the new one's trips wrongly
    # (a calibration that removes a 30 N offset would look like a 30 N change). Learn afresh.
    baselines.forget_learned(s, inst)
    s.flush()


def activate(s: Session, who: Principal, inst: Installation, version: int) -> TwinVersion:
    """Make ``version`` the active twin (admin; the caller commits). 409 naming why when its fit was
    refused."""
    tv = get(s, inst, version)
    if not tv.activatable:
        raise Conflict(f"twin version {version} cannot be activated: its calibration was refused ("
                       + "; ".join(tv.refusal or ["no verdict"]) + ")", reasons=list(tv.refusal or []))
    previous = inst.twin_version
    _make_active(s, inst, tv, utcnow())
    audit.record(s, who, "activate", "twin", tv.id, {"installation_id": inst.id, "version": tv.version,
                                                     "previous_version": previous})
    return tv


def rollback(s: Session, who: Principal, inst: Installation) -> TwinVersion:
    """Deactivate the active version and activate the one active before it (admin; the caller commits)."""
    current = active(s, inst)
    target = s.scalar(select(TwinVersion).where(
        TwinVersion.installation_id == inst.id, TwinVersion.id != current.id, TwinVersion.activatable.is_(True),
        TwinVersion.activated_at.is_not(None), TwinVersion.rolled_back_at.is_(None))
        .order_by(TwinVersion.activated_at.desc(), TwinVersion.version.desc()).limit(1))
    if target is None:
        raise Conflict(f"twin version {current.version} is the only version of installation {inst.id} that "
                       "was active: there is nothing to roll back to")
    now = utcnow()
    current.rolled_back_at = now
    _make_active(s, inst, target, now)
    audit.record(s, who, "rollback", "twin", target.id, {"installation_id": inst.id, "version": target.version,
                                                         "rolled_back_version": current.version})
    return target


def configuration_changed(s: Session, who: Principal, inst: Installation) -> TwinVersion:
    """A new preset or overrides: a ``configuration`` version of them, active at once (the twin an
    installation was analysed against before versions existed, and still the meaning of a PATCH)."""
    tv = _configuration_version(s, who, inst, "configuration")
    _make_active(s, inst, tv, utcnow())
    audit.record(s, who, "activate", "twin", tv.id, {"installation_id": inst.id, "version": tv.version,
                                                     "reason": "preset or overrides changed"})
    return tv


def load_file(s: Session, who: Principal, inst: Installation, body: dict[str, Any]) -> TwinVersion:
    """A twin file of ``liftmon calibrate -o TWIN.json`` as the next version (not activated)."""
    from liftcore.calibration.commissioning import CalibrationError
    from liftcore.calibration.twin_file import Twin

    try:
        twin = Twin.from_dict(body, where="twin file")
    except (CalibrationError, AttributeError, TypeError, ValueError) as exc:  # e.g. an override group not a dict
        raise Invalid(str(exc), [{"channel": "body", "row": None, "message": str(exc)}]) from None
    if twin.preset != inst.preset:
        msg = f"the twin file is of preset {twin.preset!r}, installation {inst.id} is {inst.preset!r}"
        raise Invalid(msg, [{"channel": "preset", "row": None, "message": msg}])
    return add_version(s, who, inst, twin, "file")


def events(s: Session, who: Principal, inst: Installation) -> list[dict[str, Any]]:
    """The installation's calibration events, oldest first: every version made, every activation and
    roll-back (from the audit trail)."""
    from app.models import AuditEvent

    versions = {tv.id: tv for tv in list_(s, inst)}
    out = [{"at": tv.created_at, "kind": "created", "version": tv.version, "twin_version_id": tv.id,
            "source": tv.source, "activatable": tv.activatable, "actor_key_id": tv.created_by_key_id}
           for tv in versions.values()]
    if versions:
        rows = s.scalars(select(AuditEvent).where(
            AuditEvent.tenant_id == who.tenant_id, AuditEvent.object_type == "twin",
            AuditEvent.object_id.in_(list(versions))).order_by(AuditEvent.id))
        for ev in rows:
            tv = versions[ev.object_id]
            out.append({"at": ev.at, "kind": "activated" if ev.action == "activate" else "rolled_back",
                        "version": tv.version, "twin_version_id": tv.id, "source": tv.source,
                        "activatable": tv.activatable, "actor_key_id": ev.actor_key_id})
    out.sort(key=lambda e: (e["at"], e["kind"] != "created"))
    return out
