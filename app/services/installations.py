"""Installations: a lift's parameters (preset + overrides), twin version, estimator, bins, alarm rules."""

from __future__ import annotations

import base64
import datetime as dt
from collections.abc import Sequence
from typing import Any

from sqlalchemy import select, tuple_
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app import schemas
from app.core.errors import Conflict, Invalid, NotFound
from app.models import Installation, LiftType, TwinVersion
from app.services import baselines, parameters
from app.services.tenants import Principal
from liftcore.analysis_config import DEFAULT_DEFECT_THRESHOLD_N, AnalysisConfig, EstimatorChoice, TwinFMUConfig
from liftcore.monitoring import binning

#: the preset an installation of a lift type overrides (its parameters are all the lift type's: the
#: base only names the stored form, preset + overrides, that twin versions and calibrations share)
LIFT_TYPE_BASE = "mid-rise"


def default_bins(preset: str, overrides: dict[str, dict[str, float]]) -> schemas.BinConfig:
    lp = parameters.lift_params(preset, overrides)
    return schemas.BinConfig(z_min=float(lp.motion.lowest), z_max=float(lp.motion.highest),
                             width_m=binning.bin_width(lp))


def _lift_type_parameters(session: Session, who: Principal,
                          body: schemas.InstallationCreate) -> tuple[str, dict[str, dict[str, float]], LiftType | None]:
    """The preset and overrides a new installation stores: the body's, or its lift type's derived
    parameters as overrides of :data:`LIFT_TYPE_BASE` with the body's overrides on top."""
    if body.lift_type is None:
        return body.preset, body.overrides, None
    from app.services import lift_types
    from liftcore.physics.params import preset as preset_params

    if "preset" in body.model_fields_set:
        raise Invalid("lift_type: give a lift type or a preset, not both (a lift type's parameters are all its own)",
                      [{"channel": "lift_type", "row": None, "message": "preset given too"}])
    row = session.scalar(select(LiftType).where(LiftType.id == body.lift_type, LiftType.tenant_id == who.tenant_id))
    if row is None:  # another tenant's lift type is as unknown as one that does not exist
        raise Invalid(f"lift_type: no lift type {body.lift_type} (GET /api/v1/lift-types lists yours)",
                      [{"channel": "lift_type", "row": None, "message": "unknown lift type"}])
    derived = lift_types.derive(row.datasheet)
    overrides = derived.params.overrides_from(preset_params(LIFT_TYPE_BASE))
    for group, values in body.overrides.items():
        overrides.setdefault(group, {}).update(values)
    return LIFT_TYPE_BASE, overrides, row


def to_public(inst: Installation, status: schemas.LearningStatus | None = None) -> schemas.InstallationPublic:
    """The installation as the API shows it; ``status`` (its baseline's learning status) is read
    from the installation's session when not given (lists pass it, read for all at once)."""
    if status is None:
        from sqlalchemy.orm import object_session

        session = object_session(inst)
        assert session is not None  # an installation the API shows was just read in a session
        status = baselines.learning_status(session, [inst])[inst.id]
    lift_type = None
    if inst.lift_type_id is not None:
        from sqlalchemy.orm import object_session

        session = object_session(inst)
        row = session.get(LiftType, inst.lift_type_id) if session is not None else None
        lift_type = schemas.LiftTypeRef(id=row.id, name=row.name) if row is not None else None
    return schemas.InstallationPublic(
        id=inst.id, name=inst.name, preset=inst.preset, overrides=inst.overrides, lift_type=lift_type,
        twin_version=str(inst.twin_version), estimator=schemas.EstimatorConfig(**inst.estimator),
        alarms=schemas.AlarmConfig(**inst.alarm_config), bins=schemas.BinConfig(**inst.bins),
        calibration=schemas.CalibrationConfig(**(inst.calibration_config or {})), baseline=status,
        created_at=inst.created_at, updated_at=inst.updated_at)


def analysis_config(inst: Installation, twin: TwinVersion, twin_fmu: TwinFMUConfig | None = None) -> AnalysisConfig:
    """What ``liftcore.analysis.analyse_trip`` is configured with for a trip of ``inst`` (the one place
    the service builds it; see app.jobs.trip_analysis.compute): the installation's estimator, bins and
    alarm threshold, the twin version ``twin``'s preset, overrides, mu_eq tables and channel gains,
    and the installation's own twin FMU if it has one (``app.services.twin_fmus.twin_fmu_config``)."""
    from app.services import twins

    b, est = inst.bins, dict(inst.estimator or {})
    config = AnalysisConfig(
        preset=twin.preset, bin_edges=tuple(binning.height_bins(b["z_min"], b["z_max"], b["width_m"])),
        estimator=EstimatorChoice(**{k: str(v) for k, v in est.items() 
                                 if k in ("model", "sensors", "cw_friction") and v is not None}),
        load_level=str(est.get("load_level") or "auto"),
        threshold_n=float((inst.alarm_config or {}).get("threshold_n") or DEFAULT_DEFECT_THRESHOLD_N),
        twin_fmu=twin_fmu, installation_id=inst.id, twin_version=int(twin.version), twin_version_id=twin.id)
    return twins.to_twin(twin).configure(config)


def get(session: Session, who: Principal, installation_id: int) -> Installation:
    """The installation if the caller may see it; otherwise NotFound (never reveal other tenants' ids)."""
    inst = session.scalar(select(Installation).where(Installation.id == installation_id,
                                                     Installation.tenant_id == who.tenant_id))
    if inst is None or not who.can_see_installation(inst.id):
        raise NotFound(f"installation {installation_id} not found")
    return inst


def check_visible(session: Session, who: Principal, installation_id: int) -> None:
    """Like :func:`get` without loading the row: NotFound unless the caller may see it."""
    found = session.execute(select(Installation.id).where(Installation.id == installation_id,
                                                          Installation.tenant_id == who.tenant_id)).first()
    if found is None or not who.can_see_installation(installation_id):
        raise NotFound(f"installation {installation_id} not found")


def _twin_version_problem(msg: str) -> Invalid:
    return Invalid(f"twin_version: {msg}", [{"channel": "twin_version", "row": None, "message": msg}])


def create(session: Session, who: Principal, body: schemas.InstallationCreate) -> Installation:
    from app.services import twins

    preset, overrides, lift_type = _lift_type_parameters(session, who, body)
    parameters.lift_params(preset, overrides)
    if body.twin_version != "1":
        raise _twin_version_problem(f"a new installation's twin is version 1 (its preset and overrides), not "
                                    f"{body.twin_version!r}; later versions come from calibrations")
    bins = body.bins or default_bins(preset, overrides)
    inst = Installation(tenant_id=who.tenant_id, name=body.name, preset=preset, overrides=overrides,
                        lift_type_id=lift_type.id if lift_type is not None else None, twin_version=1, estimator=body.estimator.model_dump(),
                        alarm_config=body.alarms.model_dump(), bins=bins.model_dump(),
                        calibration_config=body.calibration.model_dump(), created_at=dt.datetime.now(dt.timezone.utc))
    session.add(inst)
    try:
        session.flush()
    except IntegrityError:
        session.rollback()
        raise Conflict(f"an installation named {body.name!r} already exists") from None
    twins.first_version(session, who, inst)
    return inst


def update(session: Session, who: Principal, installation_id: int, body: schemas.InstallationUpdate) -> Installation:
    from app.services import twins

    inst = get(session, who, installation_id)
    changes = body.model_dump(exclude_unset=True, exclude_none=True)
    preset = changes.get("preset", inst.preset)
    overrides = changes.get("overrides", inst.overrides)
    reconfigured = (preset, overrides) != (inst.preset, inst.overrides)
    if reconfigured:
        parameters.lift_params(preset, overrides)
    wanted = changes.get("twin_version")  # text in the API: "1", "2", ...
    if wanted is not None and wanted != str(inst.twin_version) and reconfigured:
        raise _twin_version_problem("set either twin_version or preset/overrides (which make a new version), "
                                    "not both")
    if wanted is not None and wanted != str(inst.twin_version):
        if not (wanted.isascii() and wanted.isdigit() and 0 < len(wanted) <= 9):
            raise _twin_version_problem(f"{wanted!r} is not a version number (GET .../twins lists them)")
        try:
            twins.activate(session, who, inst, int(wanted))
        except NotFound as exc:
            raise _twin_version_problem(exc.message) from None
    if "name" in changes:
        inst.name = changes["name"]
    inst.preset, inst.overrides = preset, overrides
    if reconfigured:
        twins.configuration_changed(session, who, inst)
    if body.calibration is not None:
        inst.calibration_config = body.calibration.model_dump()
    if body.estimator is not None:
        inst.estimator = body.estimator.model_dump()
    if body.alarms is not None:
        inst.alarm_config = body.alarms.model_dump()
    if body.bins is not None:
        inst.bins = body.bins.model_dump()
    elif "preset" in changes:
        inst.bins = default_bins(preset, overrides).model_dump()
    try:
        session.flush()
    except IntegrityError:
        session.rollback()
        raise Conflict(f"an installation named {inst.name!r} already exists") from None
    return inst


def encode_cursor(*parts: Any) -> str:
    return base64.urlsafe_b64encode("|".join(str(p) for p in parts).encode()).decode().rstrip("=")


def decode_cursor(cursor: str, n: int) -> list[str]:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        parts = raw.split("|")
        if len(parts) != n:
            raise ValueError
        return parts
    except (ValueError, UnicodeDecodeError):
        raise Invalid("cursor: not a cursor returned by this API",
                      [{"channel": "cursor", "row": None, "message": "malformed cursor"}]) from None


_BAD_CURSOR = "cursor: not a cursor returned by this API"


def _bad_cursor() -> Invalid:
    return Invalid(_BAD_CURSOR, [{"channel": "cursor", "row": None, "message": "malformed cursor"}])


def cursor_id(text: str) -> int:
    """A row id from a cursor: ASCII digits only, inside the id range (so neither '²' nor a
    23-digit number reaches int() or the database)."""
    if not (0 < len(text) <= 10 and text.isascii() and text.isdigit()) or int(text) > 2**31 - 1:
        raise _bad_cursor()
    return int(text)


def cursor_time(text: str) -> dt.datetime:
    """A timezone-aware time from a cursor, inside the range every backend can store."""
    try:
        t = dt.datetime.fromisoformat(text)
    except ValueError:
        raise _bad_cursor() from None
    if t.tzinfo is None or not (dt.datetime(1, 1, 2, tzinfo=dt.timezone.utc) <= t
                                <= dt.datetime(9999, 12, 30, tzinfo=dt.timezone.utc)):
        raise _bad_cursor()
    return t


def newest_first_page(session: Session, q, time_col, id_col, limit: int, cursor: str | None,
                      prefix: Sequence[tuple[Any, Any]] = ()):
    """One page of ``q`` newest first, keyset-paginated on (time, id).

    The cursor condition is one row-value comparison over the index's columns,
    ``(*prefix, time, id) < (*values, t, i)``, where ``prefix`` are the (column, value) pairs ``q``
    already holds equal and that lead the index (e.g. the installation id), so that the whole
    comparison lines up with the index from its first column and PostgreSQL can start the backward
    index scan at the cursor (benchmarks/run.py history: page 401 of 100 000 KPI rows, 1.3 ms and
    no rows filtered; 8.4 ms filtering 40 000 newer rows with the comparison on (time, id) alone).
    """
    if cursor:
        ts, rid = decode_cursor(cursor, 2)
        c_t, c_id = cursor_time(ts), cursor_id(rid)
        cols = [c for c, _ in prefix] + [time_col, id_col]
        vals = [v for _, v in prefix] + [c_t, c_id]
        q = q.where(tuple_(*cols) < tuple_(*vals))
    rows = list(session.scalars(q.order_by(time_col.desc(), id_col.desc()).limit(limit + 1)))
    nxt = None
    if len(rows) > limit:
        last = rows[limit - 1]
        nxt = encode_cursor(getattr(last, time_col.key).isoformat(), getattr(last, id_col.key))
    return rows[:limit], nxt


def list_(session: Session, who: Principal, limit: int = 100, cursor: str | None = None) -> tuple[list[Installation], str | None]:
    q = select(Installation).where(Installation.tenant_id == who.tenant_id)
    if who.installation_id is not None:
        q = q.where(Installation.id == who.installation_id)
    if cursor:
        (after,) = decode_cursor(cursor, 1)
        q = q.where(Installation.id > cursor_id(after))
    rows = list(session.scalars(q.order_by(Installation.id).limit(limit + 1)))
    nxt = encode_cursor(rows[limit - 1].id) if len(rows) > limit else None
    return rows[:limit], nxt
