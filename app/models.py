"""Database models (SQLAlchemy 2). Every row below ``tenants`` carries ``tenant_id`` so every query can
be scoped by it; the migrations in ``app/migrations/`` create exactly these tables (``alembic check``)."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

JOB_STATES = ("queued", "running", "done", "failed")
#: uploader: uploads trips; viewer: reads; operator: reads and acknowledges/resolves alarms; admin: all.
ROLES = ("uploader", "viewer", "operator", "admin")
ALARM_STATES = ("open", "acknowledged", "resolved")


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


class UTCDateTime(TypeDecorator):
    """Timezone-aware UTC datetimes on both backends (SQLite stores naive text)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        return value.astimezone(dt.timezone.utc)

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=dt.timezone.utc)
        return value.astimezone(dt.timezone.utc)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map = {dt.datetime: UTCDateTime, dict[str, Any]: JSON, list[Any]: JSON}


class Tenant(Base):
    __tablename__ = "tenants"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    #: days a raw trip file is kept after its upload (null: the service's LIFTMON_RAW_RETENTION_DAYS) (0016)
    raw_retention_days: Mapped[int | None] = mapped_column(Integer)


class ApiKey(Base):
    """An API key: the public ``key_id`` finds the row, only a SHA-256 of the secret is stored."""

    __tablename__ = "api_keys"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    key_id: Mapped[str] = mapped_column(String(32), unique=True)
    secret_hash: Mapped[str] = mapped_column(String(64))
    role: Mapped[str] = mapped_column(String(16))
    # An uploader key may be bound to one installation (a device); it sees nothing else.
    installation_id: Mapped[int | None] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"))
    label: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[dt.datetime | None]


class LiftType(Base):
    """A tenant's lift type: its datasheet (``liftcore.physics.datasheet``, the TOML file's tables as JSON),
    checked and derived when stored; the parameters are derived again from it when read, so they follow
    the derivation's code, not a copy taken once."""

    __tablename__ = "lift_types"
    __table_args__ = (UniqueConstraint("tenant_id", "name", name="uq_lift_types_tenant_name"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    datasheet: Mapped[dict[str, Any]]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Installation(Base):
    __tablename__ = "installations"
    __table_args__ = (UniqueConstraint("tenant_id", "name", name="uq_installations_tenant_name"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    preset: Mapped[str] = mapped_column(String(64))
    overrides: Mapped[dict[str, Any]] = mapped_column(default=dict)
    #: the tenant's lift type the installation was created from (its parameters are then the lift
    #: type's, derived at creation, as overrides of ``preset``); None for an installation of a preset
    lift_type_id: Mapped[int | None] = mapped_column(ForeignKey("lift_types.id", ondelete="SET NULL"), default=None)
    #: the active twin version's number (a row of ``twin_versions``; the API's ``twin_version`` field
    #: shows it as text); changed only by activating or rolling back a version
    twin_version: Mapped[int] = mapped_column(Integer)
    estimator: Mapped[dict[str, Any]] = mapped_column(default=dict)
    alarm_config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    bins: Mapped[dict[str, Any]] = mapped_column(default=dict)
    #: when an uploaded commissioning trip starts a calibration (``schemas.CalibrationConfig``)
    calibration_config: Mapped[dict[str, Any]] = mapped_column(default=dict, server_default="{}")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)


TWIN_SOURCES = ("preset", "configuration", "calibration", "file")


class TwinVersion(Base):
    """One version of an installation's twin (``liftcore.calibration.twin_file.Twin``): its parameters, mu_eq
    tables and channel gains, and for a calibration the fit (uncertainties, quality) and verdict.

    ``source``: ``preset`` (version 1 of an installation: its preset and overrides), ``configuration``
    (a change of preset or overrides), ``calibration`` (a calibration job's fit) or ``file`` (a twin
    file made by ``liftmon calibrate``). A version whose verdict refuses it (``activatable`` false)
    is kept as a record of the fit and can never become active. Versions are never changed except for
    their activation and roll-back times.
    """

    __tablename__ = "twin_versions"
    __table_args__ = (UniqueConstraint("installation_id", "version", name="uq_twin_versions_installation_version"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    installation_id: Mapped[int] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"))
    version: Mapped[int] = mapped_column(Integer)
    source: Mapped[str] = mapped_column(String(16))
    #: the free-text twin version the installation carried before versions existed (migration 0006)
    label: Mapped[str | None] = mapped_column(String(64))
    preset: Mapped[str] = mapped_column(String(64))
    overrides: Mapped[dict[str, Any]] = mapped_column(default=dict)
    mu: Mapped[dict[str, Any]] = mapped_column(default=dict)
    channel_gains: Mapped[dict[str, Any]] = mapped_column(default=dict)
    faults: Mapped[list[Any]] = mapped_column(default=list)
    #: the fit's record (``Twin.calibration``: cabin and drive estimates with uncertainties, fit
    #: quality, verdict); None for the preset
    calibration: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    activatable: Mapped[bool] = mapped_column(Boolean)
    #: why it may not be activated (the verdict's reasons); empty when it may
    refusal: Mapped[list[Any]] = mapped_column(default=list)
    source_trip_ids: Mapped[list[Any]] = mapped_column(default=list)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    #: who made it: the API key's public id and role (never its secret); None for the migration's
    created_by_key_id: Mapped[str | None] = mapped_column(String(32))
    created_by_role: Mapped[str | None] = mapped_column(String(16))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    #: when it last became active, and when it was last rolled back (cleared when activated again)
    activated_at: Mapped[dt.datetime | None]
    rolled_back_at: Mapped[dt.datetime | None]


class Trip(Base):
    __tablename__ = "trips"
    __table_args__ = (
        UniqueConstraint("installation_id", "trip_uid", name="uq_trips_installation_trip_uid"),
        Index("ix_trips_installation_started", "installation_id", "started_at"),
        Index("ix_trips_raw_state_created", "raw_state", "created_at"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    installation_id: Mapped[int] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"))
    trip_uid: Mapped[str] = mapped_column(String(200))
    started_at: Mapped[dt.datetime]
    load_kg: Mapped[float | None] = mapped_column(Float)
    mode: Mapped[str] = mapped_column(String(32))
    fmt: Mapped[str] = mapped_column(String(16))
    sha256: Mapped[str] = mapped_column(String(64))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    storage_path: Mapped[str] = mapped_column(String(500))
    n_samples: Mapped[int] = mapped_column(Integer)
    duration_s: Mapped[float] = mapped_column(Float)
    # The effective trip-log metadata (file meta with the upload's query overrides), to re-read the file.
    meta: Mapped[dict[str, Any]] = mapped_column(default=dict)
    #: the log has the commissioning channels (f_rope_cabin, a_cabin, z_cabin) and a known load
    commissioning: Mapped[bool] = mapped_column(Boolean, default=False, server_default=text("false"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    # the raw file's life (app.services.retention, 0016): present; expiring (its deletion decided, the file
    # possibly still there: a resumed sweep finishes it); expired (deleted; KPIs, profiles, alarms kept)
    raw_state: Mapped[str] = mapped_column(String(16), default="present", server_default="present")
    raw_expired_at: Mapped[dt.datetime | None]


JOB_KINDS = ("trip_analysis", "calibration", "reanalysis", "study")


class Job(Base):
    """The durable record of a background job; the queue only carries its id."""

    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_status_lease", "status", "lease_until"),
                      Index("ix_jobs_tenant_status", "tenant_id", "status"),
                      # the fair claim's "whose latest job started longest ago" (app.jobs.runner.next_fair_job)
                      Index("ix_jobs_tenant_started", "tenant_id", "started_at"))
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    #: a trip analysis' trip; None for the kinds of no trip (calibration, reanalysis, study)
    trip_id: Mapped[int | None] = mapped_column(ForeignKey("trips.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(32), default="trip_analysis")
    installation_id: Mapped[int | None] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"),
                                                        index=True)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    worker_id: Mapped[str | None] = mapped_column(String(200))
    lease_until: Mapped[dt.datetime | None]
    heartbeat_at: Mapped[dt.datetime | None]
    dispatched_at: Mapped[dt.datetime | None]
    # A transient failure's back-off: the job is neither dispatched nor claimed before this.
    not_before: Mapped[dt.datetime | None]
    started_at: Mapped[dt.datetime | None]
    finished_at: Mapped[dt.datetime | None]
    duration_s: Mapped[float | None] = mapped_column(Float)
    error: Mapped[str | None] = mapped_column(Text)
    #: what a job of no trip works on (a calibration: trip ids; a reanalysis: the twin version; a study:
    #: name, preset, models, sensors, trips)
    params: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    #: while it runs: ``done``, ``total`` units of work and a ``note`` (written by the job's runner; a
    #: reanalysis writes it in each trip's own transaction)
    progress: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    #: what it produced (a study: where its results.json is, its recommendation's first pair)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class TripKpi(Base):
    """Per-trip, per-direction scalar KPIs; the history and fleet queries read this table."""

    __tablename__ = "trip_kpis"
    __table_args__ = (
        UniqueConstraint("trip_id", "direction", name="uq_trip_kpis_trip_direction"),
        Index("ix_trip_kpis_history", "installation_id", "started_at", "id"),
        Index("ix_trip_kpis_history_dir", "installation_id", "direction", "started_at", "id"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    installation_id: Mapped[int] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"))
    trip_id: Mapped[int] = mapped_column(ForeignKey("trips.id", ondelete="CASCADE"))
    direction: Mapped[str] = mapped_column(String(8))
    started_at: Mapped[dt.datetime]
    n_samples: Mapped[int] = mapped_column(Integer)
    rms_deviation: Mapped[float | None] = mapped_column(Float)
    max_abs_deviation: Mapped[float | None] = mapped_column(Float)
    max_deviation_height: Mapped[float | None] = mapped_column(Float)
    mean_f_estimated: Mapped[float | None] = mapped_column(Float)
    mean_f_twin: Mapped[float | None] = mapped_column(Float)
    mean_f_measured: Mapped[float | None] = mapped_column(Float)
    #: the twin version the row was computed against
    twin_version_id: Mapped[int | None] = mapped_column(ForeignKey("twin_versions.id", ondelete="SET NULL"))


HEIGHT_BASES = ("car", "rail")


class TripProfile(Base):
    """Profiles of one trip and direction on fixed height bins, one row per ``height_basis``.

    ``car``: friction vs the cabin's guide reference height on the installation's bins (estimated,
    twin, measured, deviation; ``counts`` samples per bin). ``rail``: the deviation mapped onto rail
    height through the cabin's shoe levels (``liftcore.monitoring.rail_mapping.map_to_rail``) on the bins extended by the
    shoe offsets; ``estimated``/``twin``/``measured`` are None (friction levels are the whole car's,
    not a rail height's), ``counts`` the shoe-level passes that informed each bin, and ``defects`` the
    trip's defects found on it (``liftcore.monitoring.rail_defects.Defect.to_dict``).
    """

    __tablename__ = "trip_profiles"
    __table_args__ = (UniqueConstraint("trip_id", "direction", "height_basis",
                                       name="uq_trip_profiles_trip_direction_basis"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    installation_id: Mapped[int] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"), index=True)
    trip_id: Mapped[int] = mapped_column(ForeignKey("trips.id", ondelete="CASCADE"))
    direction: Mapped[str] = mapped_column(String(8))
    height_basis: Mapped[str] = mapped_column(String(8), default="car", server_default="car")
    started_at: Mapped[dt.datetime]
    bin_edges: Mapped[list[Any]]
    counts: Mapped[list[Any]]
    estimated: Mapped[list[Any] | None] = mapped_column(JSON)
    twin: Mapped[list[Any] | None] = mapped_column(JSON)
    deviation: Mapped[list[Any]]
    measured: Mapped[list[Any] | None] = mapped_column(JSON)
    defects: Mapped[list[Any] | None] = mapped_column(JSON)
    #: car rows: the twin's counterweight guide friction (N) on the same car-height bins
    cw_twin: Mapped[list[Any] | None] = mapped_column(JSON)
    #: car rows: how the car passed each bin, its mean speed (m/s) and acceleration along the travel
    #: (m/s^2): what the alarm rules compare a trip's bin with (liftcore.monitoring.coverage); None
    #: on rows stored before they were recorded (their bins count as passed at speed)
    speed: Mapped[list[Any] | None] = mapped_column(JSON)
    acceleration: Mapped[list[Any] | None] = mapped_column(JSON)
    meta: Mapped[dict[str, Any]] = mapped_column(default=dict)
    twin_version_id: Mapped[int | None] = mapped_column(ForeignKey("twin_versions.id", ondelete="SET NULL"))


class TripSignal(Base):
    """A commissioning channel of one trip against the estimator's prediction of it (the model's output
    equation on the smoothed state): ``t`` (s since departure), ``measured`` and ``estimated``
    downsampled for plotting; ``rms_error`` and ``error_pct`` (of the measured RMS) over every sample
    (``liftcore.monitoring.trip_result.SignalComparison``)."""

    __tablename__ = "trip_signals"
    __table_args__ = (UniqueConstraint("trip_id", "channel", name="uq_trip_signals_trip_channel"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    installation_id: Mapped[int] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"), index=True)
    trip_id: Mapped[int] = mapped_column(ForeignKey("trips.id", ondelete="CASCADE"))
    channel: Mapped[str] = mapped_column(String(32))
    unit: Mapped[str] = mapped_column(String(16))
    t: Mapped[list[Any]]
    measured: Mapped[list[Any]]
    estimated: Mapped[list[Any]]
    rms_error: Mapped[float] = mapped_column(Float)
    error_pct: Mapped[float | None] = mapped_column(Float)
    n_samples: Mapped[int] = mapped_column(Integer)


class Alarm(Base):
    """One rail defect whose deviation persisted over recent trips (k of n, or CUSUM): one alarm per
    defect, not per bin; ``direction`` is ``both`` when the up and down trips agree on it.

    ``height_basis`` says which height ``height_m``/``height_lo_m``/``height_hi_m`` are on: ``rail``
    (raised since defects are located on the rail) or ``car`` (raised before, on the car's bins).
    """

    __tablename__ = "alarms"
    __table_args__ = (
        Index("ix_alarms_installation_status", "installation_id", "status"),
        # One unresolved alarm per peak bin (on its height basis), direction and rule: two trips
        # finishing at once cannot both raise it (the loser's transaction fails and its job is
        # retried, finding the alarm).
        Index("uq_alarms_unresolved_bin", "installation_id", "height_basis", "direction", "rule", "bin_index", unique=True,
              sqlite_where=text("status IN ('open', 'acknowledged')"),
              postgresql_where=text("status IN ('open', 'acknowledged')")),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    installation_id: Mapped[int] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"))
    direction: Mapped[str] = mapped_column(String(8))
    rule: Mapped[str] = mapped_column(String(40))  # the rules that fired, joined by "+" (0011)
    bin_index: Mapped[int] = mapped_column(Integer)
    height_basis: Mapped[str] = mapped_column(String(8), default="car", server_default="car")
    height_m: Mapped[float] = mapped_column(Float)
    height_lo_m: Mapped[float] = mapped_column(Float)
    height_hi_m: Mapped[float] = mapped_column(Float)
    deviation_n: Mapped[float] = mapped_column(Float)
    joint_m: Mapped[float | None] = mapped_column(Float)
    segment: Mapped[int | None] = mapped_column(Integer)
    rail_side: Mapped[str | None] = mapped_column(String(16))
    misalignment_mm: Mapped[float | None] = mapped_column(Float)
    misalignment_sd_mm: Mapped[float | None] = mapped_column(Float)
    # the change in the installation's own baseline spreads (baseline mode), and the trips that showed it
    deviation_spreads: Mapped[float | None] = mapped_column(Float)
    trip_ids: Mapped[list[Any] | None] = mapped_column(JSON)
    status: Mapped[str] = mapped_column(String(16), default="open")
    message: Mapped[str] = mapped_column(Text)
    raised_by_trip_id: Mapped[int | None] = mapped_column(ForeignKey("trips.id", ondelete="SET NULL"))
    last_trip_id: Mapped[int | None] = mapped_column(ForeignKey("trips.id", ondelete="SET NULL"))
    raised_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    acknowledged_at: Mapped[dt.datetime | None]
    resolved_at: Mapped[dt.datetime | None]
    # the growth forecast (app.services.maintenance, 0014): the model chosen on the defect's sizes, its
    # rate now, and when it reaches the installation's maintenance limit (null: it does not), with an interval
    growth_model: Mapped[str | None] = mapped_column(String(16))
    growth_mm_per_day: Mapped[float | None] = mapped_column(Float)
    maintenance_limit_mm: Mapped[float | None] = mapped_column(Float)
    due_at: Mapped[dt.datetime | None]
    due_lo_at: Mapped[dt.datetime | None]
    due_hi_at: Mapped[dt.datetime | None]
    forecast_note: Mapped[str | None] = mapped_column(Text)
    # when the "alarm.due" event was emitted (once per alarm: its due date entered the plan's horizon)
    due_notified_at: Mapped[dt.datetime | None]


class DefectObservation(Base):
    """One trip's own size of an alarm's defect (its twin fit, ``liftcore.monitoring.defect_size``): the
    series the growth forecast is fitted to. Written in the trip job's results transaction; one per
    alarm and trip, so a retried job cannot count a trip twice."""

    __tablename__ = "defect_observations"
    __table_args__ = (UniqueConstraint("alarm_id", "trip_id", name="uq_defect_observations_alarm_trip"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    alarm_id: Mapped[int] = mapped_column(ForeignKey("alarms.id", ondelete="CASCADE"), index=True)
    trip_id: Mapped[int] = mapped_column(ForeignKey("trips.id", ondelete="CASCADE"))
    observed_at: Mapped[dt.datetime]  # the trip's start: a backlog analysed late keeps its real times
    misalignment_mm: Mapped[float] = mapped_column(Float)
    misalignment_sd_mm: Mapped[float | None] = mapped_column(Float)
    load_fraction: Mapped[float | None] = mapped_column(Float)


MAINTENANCE_KINDS = ("realign", "lubricate", "replace_liners")
ACTION_STATES = ("verifying", "confirmed", "not_effective", "recorded")


class MaintenanceAction(Base):
    """What a technician did on an installation (0015): realigned a joint (at a height, on a rail),
    lubricated the rails, replaced the shoe liners. An action on an alarm's defect is ``verifying``
    until the trips after it confirm it (the alarm resolved) or show the change persists
    (``not_effective``, the alarm left open); one on no alarm is ``recorded``."""

    __tablename__ = "maintenance_actions"
    __table_args__ = (Index("ix_maintenance_actions_installation", "installation_id", "status"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    installation_id: Mapped[int] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"))
    alarm_id: Mapped[int | None] = mapped_column(ForeignKey("alarms.id", ondelete="SET NULL"))
    kind: Mapped[str] = mapped_column(String(32))
    height_m: Mapped[float | None] = mapped_column(Float)
    rail: Mapped[str | None] = mapped_column(String(16))
    note: Mapped[str | None] = mapped_column(Text)
    performed_at: Mapped[dt.datetime]
    recorded_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    recorded_by: Mapped[str] = mapped_column(String(32))
    status: Mapped[str] = mapped_column(String(16))
    verdict: Mapped[str | None] = mapped_column(Text)
    trips_judged: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    decided_at: Mapped[dt.datetime | None]


class AuditEvent(Base):
    """Who changed what: one row per change of an alarm, an installation or a twin, written in the
    change's own transaction (:func:`app.services.audit.record`)."""

    __tablename__ = "audit_events"
    __table_args__ = (Index("ix_audit_events_object", "tenant_id", "object_type", "object_id", "id"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"))
    at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    actor_key_id: Mapped[str] = mapped_column(String(32))
    actor_role: Mapped[str] = mapped_column(String(16))
    action: Mapped[str] = mapped_column(String(64))
    object_type: Mapped[str] = mapped_column(String(32))
    object_id: Mapped[int] = mapped_column(Integer)
    details: Mapped[dict[str, Any]] = mapped_column(default=dict)


WEBHOOK_EVENTS = ("alarm.raised", "alarm.updated", "alarm.resolved", "alarm.due")
DELIVERY_STATES = ("pending", "sending", "delivered", "failed")


class Webhook(Base):
    """A receiver of alarm events: the whole tenant's (``installation_id`` null) or one installation's.
    ``secret`` signs each body (HMAC-SHA256); it is returned once at creation and never logged."""

    __tablename__ = "webhooks"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    installation_id: Mapped[int | None] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"))
    url: Mapped[str] = mapped_column(String(2000))
    secret: Mapped[str] = mapped_column(String(128))
    events: Mapped[list[Any]]
    description: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    deleted_at: Mapped[dt.datetime | None]


class NotificationEvent(Base):
    """The outbox: an alarm event, written in the transaction that changed the alarm, so an event
    exists exactly when its change committed. Deliveries fan it out to the webhooks of that moment."""

    __tablename__ = "notification_events"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    installation_id: Mapped[int | None] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"))
    alarm_id: Mapped[int | None] = mapped_column(ForeignKey("alarms.id", ondelete="SET NULL"))
    kind: Mapped[str] = mapped_column(String(32))
    payload: Mapped[dict[str, Any]]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class WebhookDelivery(Base):
    """One event to one webhook. Its id is the delivery id the receiver de-duplicates on: retries
    (after a timeout, a 5xx, or a worker that died mid-request) send the same id again."""

    __tablename__ = "webhook_deliveries"
    __table_args__ = (
        UniqueConstraint("event_id", "webhook_id", name="uq_webhook_deliveries_event_webhook"),
        Index("ix_webhook_deliveries_due", "status", "next_attempt_at"),
        Index("ix_webhook_deliveries_webhook", "webhook_id", "id"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    webhook_id: Mapped[int] = mapped_column(ForeignKey("webhooks.id", ondelete="CASCADE"))
    event_id: Mapped[int] = mapped_column(ForeignKey("notification_events.id", ondelete="CASCADE"))
    # Deliveries of one alarm to one webhook go out in event order: a later one waits for the earlier.
    order_key: Mapped[str] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16), default="pending")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    next_attempt_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    lease_until: Mapped[dt.datetime | None]
    last_status_code: Mapped[int | None] = mapped_column(Integer)
    last_error: Mapped[str | None] = mapped_column(Text)
    delivered_at: Mapped[dt.datetime | None]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class DeviationBaseline(Base):
    """An installation's learned deviation profile for one direction (``liftcore.monitoring.baseline.Baseline``
    as JSON), on its rail-height bins; deleted to relearn."""

    __tablename__ = "deviation_baselines"
    __table_args__ = (UniqueConstraint("installation_id", "direction", name="uq_deviation_baselines_installation_direction"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tenant_id: Mapped[int] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    installation_id: Mapped[int] = mapped_column(ForeignKey("installations.id", ondelete="CASCADE"))
    direction: Mapped[str] = mapped_column(String(8))
    trips: Mapped[int] = mapped_column(Integer, default=0)
    last_trip_id: Mapped[int | None] = mapped_column(ForeignKey("trips.id", ondelete="SET NULL"))
    state: Mapped[dict[str, Any]]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)
