"""Request/response schemas (pydantic), in the ``Base/Create/Update/Public`` style."""

from __future__ import annotations

import datetime as dt
from typing import TYPE_CHECKING, Any, Literal

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, model_validator

from liftcore.physics.params import preset_names

MODELS = tuple(f"x{i}" for i in range(1, 14)) + ("x5np",)
SENSOR_SETS = tuple(f"y{i}" for i in range(1, 19))
# Literal of a computed tuple: pydantic reads it at run time, mypy cannot (the names are generated once, here)
ModelName = Literal[MODELS]  # type: ignore[valid-type]
SensorSet = Literal[SENSOR_SETS]  # type: ignore[valid-type]
Direction = Literal["up", "down"]
AlarmDirection = Literal["up", "down", "both"]
HeightBasis = Literal["car", "rail"]
JobStatus = Literal["queued", "running", "done", "failed"]
AlarmStatus = Literal["open", "acknowledged", "resolved"]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class EstimatorConfig(Strict):
    """Which reduced model and sensor set the EKF uses; ``x5np`` is "x5 without the pulley states"."""

    model: ModelName = "x5np"
    sensors: SensorSet = "y6"
    cw_friction: Literal["twin", "estimated", "zero"] = Field(
        "twin", description="Counterweight friction: the twin's prediction as virtual input (default), "
        "estimated as a second unknown input, or neglected.")
    load_level: Literal["auto", "project", "keep"] = Field(
        "auto", description="A trip's load level (the part of its deviation that a load error explains, "
        "dL x (g + a)): 'auto' takes it out where the load is not known exactly (load_kg missing, or marked in "
        "the trip's meta.extra as a weighing-device reading, load_source 'weighing-device' with "
        "load_tolerance_kg, or as an estimate) and keeps it where the load is known (test weights); 'project' "
        "always takes it out; 'keep' never. Taking it out removes a trip's uniform friction change with it.")


class AlarmConfig(Strict):
    """When an installation raises alarms.

    ``mode = "baseline"`` (default): each rail-height bin and direction learns the installation's own
    normal deviation (centre and spread, ``liftcore.monitoring.baseline``) from its first ``learn_trips`` trips and
    keeps it current slowly; a bin fires when its deviation from that baseline exceeds ``z_threshold``
    spreads in ``k`` of the last ``n`` trips, or when a CUSUM of it (slack ``cusum_slack_z``, limit
    ``cusum_limit_z``, in spreads) catches slow growth. While a bin is still learning it cannot fire.
    ``mode = "absolute"``: a bin fires when |deviation| exceeds ``threshold_n`` in k of n trips (and/or
    the CUSUM in N). Either way, contiguous firing bins are one defect, and one defect (both directions
    merged where they agree) is one alarm. ``threshold_n`` is also the level above which a single
    trip's rail profile reports a defect."""

    mode: Literal["baseline", "absolute"] = Field("baseline", description="learned baseline or absolute threshold")
    threshold_n: float = Field(10.0, gt=0, le=1e6, description="deviation threshold, N (absolute mode; per-trip defects)")
    k: int = Field(3, ge=1, le=100)
    n: int = Field(5, ge=1, le=100)
    cusum_slack_n: float | None = Field(None, ge=0, le=1e6)
    cusum_limit_n: float | None = Field(None, gt=0, le=1e7)
    learn_trips: int = Field(10, ge=3, le=1000, description="trips each bin learns its baseline from")
    z_threshold: float = Field(7.0, gt=0, le=1e3, description="deviation from the baseline, in spreads")
    spread_floor_n: float = Field(0.5, gt=0, le=1e4, description="smallest spread a bin may learn, N")
    adapt_weight: float = Field(0.02, ge=0, lt=1, description="weight of each new trip in the slow update")
    adapt_limit: float = Field(3.0, gt=0, le=1e3, description="a bin adapts only to trips within this many spreads")
    cusum_slack_z: float | None = Field(2.0, ge=0, le=1e3)
    cusum_limit_z: float | None = Field(30.0, gt=0, le=1e4)
    cusum_clip_z: float | None = Field(18.0, gt=0, le=1e4, description="each trip's z counts at most this much in "
                                       "the CUSUM (spreads): one wild trip alone cannot fire it")
    min_change_n: float = Field(2.0, ge=0, le=1e4, description="the smallest change on the rail an alarm is raised "
                                "for, N per shoe level (a 0.1 mm joint: about 7 N on the mid-rise, 2.5 N on the bench)")
    maintenance_limit_mm: float = Field(1.0, gt=0, le=50, description=(
        "the joint misalignment at which a defect is due for realignment, mm: its growth forecast's due date "
        "is when it reaches this (the README says why 1 mm)"))
    plan_horizon_days: float = Field(30.0, gt=0, le=3650, description=(
        "an alarm.due webhook event is sent once, when a defect's forecast due date comes within this many days"))

    @model_validator(mode="after")
    def _k_le_n(self):
        if self.k > self.n:
            raise ValueError(f"k ({self.k}) must not exceed n ({self.n}): the rule could never fire")
        if (self.cusum_slack_n is None) != (self.cusum_limit_n is None):
            raise ValueError("set both cusum_slack_n and cusum_limit_n, or neither")
        if (self.cusum_slack_z is None) != (self.cusum_limit_z is None):
            raise ValueError("set both cusum_slack_z and cusum_limit_z, or neither")
        return self

    def baseline_rule(self):
        from liftcore.monitoring.baseline import BaselineRule

        return BaselineRule(learn_trips=self.learn_trips, spread_floor_n=self.spread_floor_n,
                            adapt_weight=self.adapt_weight, adapt_limit=self.adapt_limit,
                            z_threshold=self.z_threshold, k=self.k, n=self.n,
                            cusum_slack=self.cusum_slack_z, cusum_limit=self.cusum_limit_z,
                            cusum_clip=self.cusum_clip_z, min_change_n=self.min_change_n)


class BinConfig(Strict):
    """Fixed height bins [z_min, z_max) of width ``width_m``; default: the preset's travel, 5 cm (test-bench)
    or 25 cm (mid-rise)."""

    z_min: float = Field(ge=-1e3, le=1e3)
    z_max: float = Field(ge=-1e3, le=1e3)
    width_m: float = Field(gt=0, le=100)

    @model_validator(mode="after")
    def _order(self):
        if self.z_max <= self.z_min:
            raise ValueError(f"z_max ({self.z_max}) must exceed z_min ({self.z_min})")
        if (self.z_max - self.z_min) / self.width_m > 2000:
            raise ValueError("at most 2000 bins")
        return self


Overrides = dict[str, dict[str, float]]
#: a preset: the two written in liftcore.physics.params and the lift types shipped as datasheets
if TYPE_CHECKING:  # a checker sees a name; pydantic the choices, read from the shipped files once at import
    PresetName = str
else:
    PresetName = Literal[tuple(preset_names())]

TWIN_VERSION_FIELD = ("the number of the installation's active twin version (GET .../twins), as text. Read-only "
                      "in effect: a new installation starts at \"1\" (its preset and overrides); a PATCH may "
                      "only name an existing version, which activates it as POST .../twins/{version}/activate "
                      "does. Changing preset or overrides makes and activates a new version.")


class CalibrationConfig(Strict):
    """What an uploaded commissioning trip (one with f_rope_cabin, a_cabin, z_cabin and its load) does:
    with ``auto``, a calibration job starts once ``min_trips`` commissioning trips have arrived since
    the last calibration; without, the upload's answer offers one (``calibration_url``)."""

    auto: bool = False
    min_trips: int = Field(2, ge=1, le=50)


class InstallationBase(Strict):
    name: str = Field(min_length=1, max_length=200)
    preset: PresetName = "test-bench"
    overrides: Overrides = Field(default_factory=dict, description='per-group parameter overrides, '
                                 'e.g. {"motor": {"resistance": 0.6}}')
    twin_version: str = Field("1", min_length=1, max_length=64, description=TWIN_VERSION_FIELD)
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig)
    alarms: AlarmConfig = Field(default_factory=AlarmConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)


class InstallationCreate(InstallationBase):
    bins: BinConfig | None = None
    lift_type: int | None = Field(None, description="id of one of the tenant's lift types (POST /api/v1/lift-types): "
                                  "the installation's parameters are derived from its datasheet, stored as "
                                  "overrides of the preset (default mid-rise), with any overrides given applied on "
                                  "top")


class InstallationUpdate(Strict):
    name: str | None = Field(None, min_length=1, max_length=200)
    preset: PresetName | None = None
    overrides: Overrides | None = None
    twin_version: str | None = Field(None, min_length=1, max_length=64, description=TWIN_VERSION_FIELD)
    estimator: EstimatorConfig | None = None
    alarms: AlarmConfig | None = None
    bins: BinConfig | None = None
    calibration: CalibrationConfig | None = None


class LearningStatus(BaseModel):
    """Whether an installation's alarms rest on a learned baseline yet (``liftcore.monitoring.baseline``)."""

    learning: bool = Field(description="still learning its deviation baseline: alarms cannot fire where a bin "
                                       "has not learned (always false under the absolute rule, which learns nothing)")
    trips_learned: int = Field(description="trips folded into the baseline, the fewer of the two directions")
    trips_needed: int = Field(description="trips per direction a bin learns from before it can alarm (learn_trips)")


class LiftTypeRef(BaseModel):
    id: int
    name: str


class InstallationPublic(InstallationBase):
    model_config = ConfigDict(extra="forbid", from_attributes=True)
    id: int
    lift_type: LiftTypeRef | None = Field(None, description="the tenant's lift type it was created from, if any")
    bins: BinConfig
    baseline: LearningStatus
    created_at: dt.datetime
    updated_at: dt.datetime


class InstallationList(BaseModel):
    items: list[InstallationPublic]
    next_cursor: str | None = None


class UploadAccepted(BaseModel):
    trip_id: int
    job_id: int
    trip_uid: str
    sha256: str
    created: bool = Field(description="false when this was an identical re-upload of a stored trip")
    commissioning: bool = Field(False, description="the trip has the commissioning channels (f_rope_cabin, "
                                "a_cabin, z_cabin) and its load: it can calibrate the installation's twin")
    calibration_url: str | None = Field(None, description="commissioning trips: where to POST a calibration "
                                        "({\"trip_ids\": [...]})")
    calibration_job_id: int | None = Field(None, description="the calibration job this upload started "
                                           "(installation setting calibration.auto)")


class Problem(BaseModel):
    channel: str | None
    row: int | None
    message: str


class ErrorBody(BaseModel):
    detail: str
    problems: list[Problem] | None = None


class JobPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int
    trip_id: int | None = Field(description="the analysed trip (trip_analysis); null for a calibration or "
                                "reanalysis of the installation, or a study")
    installation_id: int | None = None
    kind: Literal["trip_analysis", "calibration", "reanalysis", "study", "twin_fmu_check"]
    status: JobStatus
    attempts: int
    max_attempts: int
    error: str | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    duration_s: float | None
    progress: dict[str, Any] | None = Field(None, description="where a running job stands: a trip analysis's long "
                                            "stage (stage, done, total: the estimator's tuning on the first trip "
                                            "of a new lift type), a study's pairs, a twin FMU check's verdict")


STUDY_NAME = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$"


class StudyCreate(BaseModel):
    """A model-sensor selection study (the paper's Figure 6) to run as a background job; the same
    study as ``liftmon study --preset P --models M --sensors S --trips N`` (exact parameters)."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=STUDY_NAME, description="the study's name: its page is /study/NAME")
    preset: Literal["test-bench", "mid-rise"] = "test-bench"
    models: list[ModelName] | None = Field(None, min_length=1, description="catalogue models (default: all)")
    sensors: list[SensorSet] | None = Field(None, min_length=1, description="sensor sets (default: y1..y18)")
    trips: int = Field(4, ge=1, le=8, description="synthetic trips per pair")


class StudyProgress(BaseModel):
    done: int
    total: int
    note: str = ""


class StudyJobPublic(BaseModel):
    """A study job: its status, its progress while it runs, and where its results are when done."""

    job_id: int
    name: str
    status: JobStatus
    params: dict
    progress: StudyProgress | None
    error: str | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    duration_s: float | None
    result: dict | None = Field(description="when done: pairs, the first recommendation, the page's URL")


class KpiPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    trip_id: int
    direction: Direction
    started_at: dt.datetime
    n_samples: int
    rms_deviation: float | None
    max_abs_deviation: float | None
    max_deviation_height: float | None
    mean_f_estimated: float | None
    mean_f_twin: float | None
    mean_f_measured: float | None
    twin_version_id: int | None = Field(None, description="the twin version (GET .../twins) the row was "
                                        "computed against")


class TwinEventPublic(BaseModel):
    """A calibration event of an installation: a twin version made, activated or rolled back."""

    at: dt.datetime
    kind: Literal["created", "activated", "rolled_back"] = Field(
        description="created: a version was made (by a calibration, a twin file or a configuration change); "
        "activated: it became the active twin; rolled_back: an admin rolled back to it")
    version: int
    twin_version_id: int
    source: str
    activatable: bool
    actor_key_id: str | None = None


class KpiPage(BaseModel):
    items: list[KpiPublic]
    next_cursor: str | None = None
    twin_events: list[TwinEventPublic] = Field(default_factory=list, description=(
        "the installation's calibration events within since/until (all of them without), oldest first"))


class DefectPublic(BaseModel):
    """A defect found on one trip's rail-height profile (``liftcore.monitoring.rail_defects.Defect``)."""

    height: float = Field(description="where it is on the rail, m")
    height_lo: float
    height_hi: float
    peak_bin: int
    size_n: float = Field(description="change of the friction resisting the motion one shoe level feels there, "
                          "N (positive: more friction)")
    joint: float | None = Field(description="height of the nearest rail joint, m")
    segment: int = Field(description="rail segment at the defect's height, 1 = the bottom one")
    directions: list[Direction]
    rail_side: str | None = Field(None, description="cabin rail, when the fit can tell the two apart")
    misalignment_mm: float | None = Field(None, description="joint misalignment whose twin response fits the "
                                          "deviation; None when not measurable (see fit_note)")
    misalignment_sd_mm: float | None = None
    peak_height: float | None = None
    fit_note: str | None = None


class CoveragePublic(BaseModel):
    """What one direction of a trip covered (``liftcore.monitoring.coverage.summary``)."""

    judged_bins: int = Field(description="bins the alarm rules judge (travelled, not a start or stop bin)")
    by_motion: dict[str, int] = Field(description="judged bins per way the car passed them: cruise, accelerating, "
                                      "decelerating, slow")
    start_stop_bins: int = Field(description="bins the trip started or stopped in: part of a bin, in the estimator's "
                                 "start or stop transient; not judged")
    car_range_m: list[float] | None = Field(description="the car heights travelled in this direction")
    too_short_to_judge: bool = Field(description="the direction covers too little to say anything about the rail "
                                     "(a re-levelling move): stored, not judged")


class ProfilePublic(BaseModel):
    direction: Direction
    height_basis: HeightBasis = Field(description="car: binned on the cabin's guide reference height (friction "
                                      "levels and deviation); rail: the deviation mapped onto rail height through "
                                      "the cabin's shoe levels (estimated/twin/measured are null)")
    bin_edges: list[float]
    counts: list[int] = Field(description="car: samples per bin; rail: shoe-level passes that informed the bin")
    estimated: list[float | None] | None
    twin: list[float | None] | None
    deviation: list[float | None]
    measured: list[float | None] | None
    defects: list[DefectPublic] | None = Field(None, description="rail profiles: the trip's defects")
    cw_twin: list[float | None] | None = Field(None, description="car profiles: the twin's counterweight guide "
                                               "friction (N) on the same car-height bins")
    speed: list[float | None] | None = Field(None, description="car profiles: the car's mean speed through each bin, "
                                             "m/s")
    acceleration: list[float | None] | None = Field(None, description="car profiles: the car's mean acceleration "
                                                    "along the travel through each bin, m/s² (> 0 speeding up)")
    coverage: CoveragePublic | None = Field(None, description="car profiles: what the trip covered in this "
                                            "direction and how, the bins the alarm rules judge")


class SignalPublic(BaseModel):
    """A commissioning channel against the estimator's prediction of it (the paper's Figure 8)."""

    model_config = ConfigDict(from_attributes=True)
    channel: str = Field(description="f_rope_cabin (rope tension at the cabin) or a_cabin (cabin acceleration)")
    unit: str
    t: list[float] = Field(description="s since departure (downsampled)")
    measured: list[float | None]
    estimated: list[float | None] = Field(description="the model's output equation on the smoothed state")
    rms_error: float = Field(description="RMS of estimated - measured over every sample, in the channel's unit")
    error_pct: float | None = Field(description="rms_error as % of the measured signal's RMS")
    n_samples: int


class TripPublic(BaseModel):
    id: int
    installation_id: int
    trip_uid: str
    started_at: dt.datetime
    load_kg: float | None
    mode: str
    fmt: str
    sha256: str
    size_bytes: int
    n_samples: int
    duration_s: float
    created_at: dt.datetime
    commissioning: bool = Field(False, description="the trip has the commissioning channels and its load")
    calibration_url: str | None = Field(None, description="commissioning trips: where to POST a calibration")
    raw_state: Literal["present", "expiring", "expired"] = Field("present", description=(
        "the raw file: present; expiring or expired: deleted by retention (its KPIs, profiles and alarms stay)"))
    raw_expired_at: dt.datetime | None = None
    job: JobPublic | None
    kpis: list[KpiPublic]
    profiles: list[ProfilePublic]
    signals: list[SignalPublic] = Field(default_factory=list, description="commissioning trips: rope tension "
                                        "and cabin acceleration, estimated against measured")


class TripSummary(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int
    trip_uid: str
    started_at: dt.datetime
    mode: str
    commissioning: bool = False
    n_samples: int
    duration_s: float
    created_at: dt.datetime


class TripPage(BaseModel):
    items: list[TripSummary]
    next_cursor: str | None = None


class JobPage(BaseModel):
    items: list[JobPublic]
    next_cursor: str | None = None


class AlarmPublic(BaseModel):
    """One alarm per rail defect (``both`` directions when up and down trips agree on it)."""

    model_config = ConfigDict(from_attributes=True)
    id: int
    installation_id: int
    direction: AlarmDirection
    rule: str
    bin_index: int = Field(description="the defect's peak bin on its height basis")
    height_basis: HeightBasis = Field(description="rail: heights on the rail; car: raised on the car's height "
                                      "bins before defects were located on the rail")
    height_m: float
    height_lo_m: float
    height_hi_m: float
    deviation_n: float = Field(description="the defect's size: change of the resisting friction per shoe level, N")
    joint_m: float | None = Field(None, description="nearest rail joint, m")
    segment: int | None = Field(None, description="rail segment at the defect, 1 = the bottom one")
    rail_side: str | None = None
    misalignment_mm: float | None = Field(None, description="estimated joint misalignment, mm")
    misalignment_sd_mm: float | None = Field(None, description="its standard uncertainty, mm")
    deviation_spreads: float | None = Field(None, description="the change in the installation's own baseline "
                                            "spreads (baseline mode)")
    trip_ids: list[int] | None = Field(None, description="the recent trips that showed the change")
    raised_by_trip_id: int | None = None
    last_trip_id: int | None = None
    status: AlarmStatus
    message: str
    raised_at: dt.datetime
    acknowledged_at: dt.datetime | None
    resolved_at: dt.datetime | None
    growth_model: Literal["none", "linear", "accelerating"] | None = Field(None, description=(
        "the growth model chosen on the defect's sizes per trip (none: it stays as it is)"))
    growth_mm_per_day: float | None = Field(None, description="its growth rate now, mm per day")
    maintenance_limit_mm: float | None = Field(None, description="the installation's limit the due date is for")
    due_at: dt.datetime | None = Field(None, description=(
        "when the defect reaches the maintenance limit (in the past: it has); null: not forecast to"))
    due_lo_at: dt.datetime | None = Field(None, description="the due date's 90 % interval, earliest")
    due_hi_at: dt.datetime | None = Field(None, description="the due date's 90 % interval, latest (null: open, "
                                          "it may never be due)")
    forecast_note: str | None = None


class DefectSize(BaseModel):
    """One trip's own size of an alarm's defect: a point of its growth series."""

    model_config = ConfigDict(from_attributes=True)
    trip_id: int
    observed_at: dt.datetime
    misalignment_mm: float
    misalignment_sd_mm: float | None
    load_fraction: float | None


class PlanDefect(BaseModel):
    alarm_id: int
    height_m: float
    joint_m: float | None
    rail: str = Field(description="the rail side, or undetermined")
    misalignment_mm: float | None
    misalignment_sd_mm: float | None
    growth_model: str | None
    growth_mm_per_day: float | None
    due_at: dt.datetime
    due_lo_at: dt.datetime | None
    due_hi_at: dt.datetime | None
    overdue: bool
    counterweight_height_m: float | None = Field(None, description=(
        "the counterweight rail's height the same change could come from: where the counterweight is while "
        "the car passes the defect (the drive signals carry both bodies' guide friction as one sum, so a "
        "cabin-rail defect here and a counterweight-rail one there look the same)"))
    action: str = Field(description="what to do there, in the technician's words")
    whatif_action: str = Field(description="the action as POST /installations/{id}/whatif takes it, for the "
                               "friction expected after it")


class PlanVisit(BaseModel):
    installation_id: int
    installation: str
    due_at: dt.datetime = Field(description="the earliest due date of its defects")
    defects: list[PlanDefect]


class Plan(BaseModel):
    generated_at: dt.datetime
    horizon_days: float
    visits: list[PlanVisit] = Field(description="installations to visit, earliest due first")


MaintenanceKind = Literal["realign", "lubricate", "replace_liners"]
CabinRail = Literal["cabin-left", "cabin-right"]


class MaintenanceActionCreate(Strict):
    """A maintenance action as a technician records it. ``realign`` needs the height (or an alarm
    whose defect it was); ``lubricate`` and ``replace_liners`` act on the whole rail."""

    kind: MaintenanceKind
    height_m: float | None = Field(None, ge=-1e3, le=1e3, description="realign: the joint's height on the rail, m")
    rail: CabinRail | None = Field(None, description="realign: the rail, when known")
    alarm_id: int | None = Field(None, ge=1, le=2**31 - 1, description=(
        "the alarm the action answers; default for realign: the active alarm at that height"))
    performed_at: AwareDatetime | None = Field(None, description="when it was done; default now. Trips that "
                                               "started after it judge it")
    note: str | None = Field(None, max_length=2000)

    @model_validator(mode="after")
    def _where(self):
        if self.kind == "realign" and self.height_m is None and self.alarm_id is None:
            raise ValueError("realign: give height_m (the joint's height) or alarm_id (its alarm)")
        if self.kind != "realign" and (self.height_m is not None or self.rail is not None):
            raise ValueError(f"{self.kind} acts on the whole rail: height_m and rail are for realign")
        return self


class MaintenanceActionPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int
    installation_id: int
    alarm_id: int | None
    kind: str
    height_m: float | None
    rail: str | None
    note: str | None
    performed_at: dt.datetime
    recorded_at: dt.datetime
    status: Literal["verifying", "confirmed", "not_effective", "recorded"] = Field(description=(
        "verifying: the trips after it are being judged; confirmed: they agree with the repair (the alarm "
        "resolved); not_effective: the change persists (the alarm stays open); recorded: it answered no alarm"))
    verdict: str | None
    trips_judged: int
    decided_at: dt.datetime | None


class StorageUsage(BaseModel):
    """A tenant's raw trip files: what is stored, what expired, how long they are kept."""

    raw_bytes: int = Field(description="bytes of raw trip files stored (present or being expired)")
    raw_files: int
    expired_files: int = Field(description="trips whose raw file was deleted by retention (their results stay)")
    raw_retention_days: int = Field(description="days a raw file is kept after its upload")
    retention_is_default: bool = Field(description="true: the service's default (LIFTMON_RAW_RETENTION_DAYS)")
    store: Literal["local", "s3"]


class RetentionUpdate(Strict):
    raw_retention_days: int | None = Field(ge=1, le=36500, description=(
        "days a raw trip file is kept after its upload; null: the service's default. Commissioning trips and "
        "the trips a calibration or an active alarm rests on are kept whatever their age"))


class FleetEntry(BaseModel):
    installation: InstallationPublic
    condition: float | None = Field(description="ranking score, higher is worse: the latest max |deviation| "
                                    "over directions divided by the alarm threshold, plus one per open alarm")
    latest: list[KpiPublic]
    open_alarms: list[AlarmPublic]


class Fleet(BaseModel):
    items: list[FleetEntry]


class Figure(BaseModel):
    """A Plotly figure (``data`` traces and ``layout``), ready for ``Plotly.newPlot``."""

    data: list[dict[str, Any]]
    layout: dict[str, Any]


WebhookEvent = Literal["alarm.raised", "alarm.updated", "alarm.resolved", "alarm.due"]
DeliveryStatus = Literal["pending", "sending", "delivered", "failed"]


class WebhookCreate(Strict):
    url: str = Field(max_length=2000, description="http(s) URL that receives signed POSTs of alarm events")
    installation_id: int | None = Field(None, ge=1, le=2**31 - 1,
                                        description="only this installation's events; default: the whole tenant")
    events: list[WebhookEvent] | None = Field(None, min_length=1, description="default: every alarm event")
    description: str | None = Field(None, max_length=200)


class WebhookPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int
    url: str
    installation_id: int | None
    events: list[str]
    description: str | None
    created_at: dt.datetime


class WebhookCreated(WebhookPublic):
    secret: str = Field(description="HMAC-SHA256 key of the X-Liftmon-Signature header; shown only now")


class DeliveryPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int = Field(description="the delivery id (X-Liftmon-Delivery); the same on every retry")
    webhook_id: int
    event_id: int
    status: DeliveryStatus
    attempts: int
    next_attempt_at: dt.datetime
    last_status_code: int | None
    last_error: str | None
    delivered_at: dt.datetime | None
    created_at: dt.datetime


class BaselineCells(BaseModel):
    centre: list[float | None] = Field(description="normal deviation per bin, N (None: not learned)")
    spread: list[float | None] = Field(description="normal trip-to-trip spread per bin, N")
    learned_bins: int


class BaselineDirection(BaseModel):
    direction: Direction
    learning: bool = Field(description="some bin the trips travel has not learned its baseline yet")
    learned_bins: int
    travelled_bins: int
    trips: int = Field(description="trips folded into this baseline")
    learn_trips: int
    bin_edges: list[float]
    centre: list[float | None] = Field(description="normal deviation per bin, N, of the trips that pass it at speed")
    spread: list[float | None] = Field(description="normal trip-to-trip spread per bin, N, of the trips that pass it "
                                                   "at speed")
    by_motion: dict[str, BaselineCells] = Field(default_factory=dict, description=(
        "each way a trip passes a bin (cruise, accelerating, decelerating, slow) is learned on its own: a trip is "
        "judged against the trips that passed the bin the same way"))
    updated_at: dt.datetime | None


class BaselinePublic(BaseModel):
    installation_id: int
    mode: Literal["baseline", "absolute"]
    learning: bool = Field(description="the installation is still learning its baseline (alarms cannot fire yet "
                                       "where a bin has not learned)")
    directions: list[BaselineDirection]


class RelearnRequest(Strict):
    trips: int | None = Field(None, ge=3, le=1000, description="the latest this many trips per direction; "
                                                              "default: the rule's learn_trips")


# -- twins, calibrations, reanalyses, what-if ------------------------------------------------------

class TwinVersionSummary(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int
    version: int
    source: Literal["preset", "configuration", "calibration", "file"]
    label: str | None = Field(None, description="the free-text twin version of before versioned twins (version 1)")
    preset: str
    activatable: bool = Field(description="false when the calibration's verdict refused the fit (see refusal)")
    refusal: list[str] = Field(description="why the fit may not be activated (ill-conditioned: one direction "
                               "only, loads all alike, too little travel, ...)")
    source_trip_ids: list[int]
    job_id: int | None
    created_by_key_id: str | None = Field(None, description="the public id of the key that made it")
    created_by_role: str | None = None
    created_at: dt.datetime
    activated_at: dt.datetime | None
    rolled_back_at: dt.datetime | None
    active: bool = False


class TwinVersionPublic(TwinVersionSummary):
    overrides: dict[str, dict[str, float]] = Field(description="parameter overrides of the preset (drive, "
                                                   "masses, losses from a calibration)")
    mu: dict[str, list[float]] = Field(description="mu_eq per rail and segment (empty: the preset's)")
    channel_gains: dict[str, float]
    faults: list[str]
    calibration: dict[str, Any] | None = Field(description="the fit: mu_eq and drive estimates with their "
                                               "uncertainties, fit quality and verdict")


class TwinVersionList(BaseModel):
    items: list[TwinVersionSummary]
    active_version: int


class CalibrationCreate(Strict):
    trip_ids: list[int] = Field(min_length=1, max_length=20, description="the installation's commissioning "
                                "trips (ids as returned by the upload)")


class CalibrationPublic(BaseModel):
    """A calibration job and, when done, the twin version it made."""

    id: int = Field(description="the calibration's job id")
    installation_id: int
    trip_ids: list[int]
    job: JobPublic
    twin_version: TwinVersionSummary | None = None


class CalibrationList(BaseModel):
    items: list[CalibrationPublic]


class ReanalysisCreate(Strict):
    version: int | None = Field(None, ge=1, description="the twin version to analyse against (default: the active one)")
    trip_ids: list[int] | None = Field(None, max_length=100000, description="default: every trip of the installation")


class ReanalysisPublic(BaseModel):
    id: int = Field(description="the reanalysis' job id")
    installation_id: int
    version: int
    twin_version_id: int
    total: int
    done: int
    failed: dict[str, str] = Field(description="trip id -> why it kept its previous results")
    skipped: dict[str, str] = Field(default_factory=dict, description=(
        "trip id -> why it was not analysed again (its raw file expired by retention); its results are kept"))
    job: JobPublic


class ReanalysisList(BaseModel):
    items: list[ReanalysisPublic]


class WhatIfRequest(Strict):
    actions: list[str] = Field(min_length=1, max_length=50, description="realign:HEIGHT[:RAIL] (remove that "
                               "joint's misalignment) or mu:RAIL:SEGMENT:VALUE (a segment's new mu_eq), as for "
                               "liftmon whatif --action")
    faults: list[str] = Field(default_factory=list, max_length=50, description="faults the twin does not hold yet "
                              "(e.g. the KPI's diagnosis: joint:HEIGHT:MM[:RAIL])")
    load_kg: float = Field(0.0, ge=0, le=1e5)
    version: int | None = Field(None, ge=1, description="the twin version (default: the active one)")


class WhatIfPublic(BaseModel):
    version: int
    prediction: dict[str, Any] = Field(description="liftcore.calibration.whatif: per direction, predicted friction "
                                       "per height bin before and after the actions and the change")
    current: dict[str, Any] = Field(description="per direction, the installation's latest stored trip profile "
                                    "(estimated and twin friction on its bins), null without trips")


# --- lift types (issue 24) ------------------------------------------------------------------------------

class LiftTypeCreate(BaseModel):
    """A lift type from its datasheet: the TOML file as text (``toml``) or its tables as JSON
    (``datasheet``), one of the two (the format: ``liftcore.physics.datasheet``, ``liftmon lift check``)."""

    model_config = ConfigDict(extra="forbid")
    toml: str | None = Field(None, max_length=200_000, description="the datasheet file's text (TOML)")
    datasheet: dict[str, Any] | None = Field(None, description="the datasheet's tables as JSON")


class LiftTypeParameter(BaseModel):
    parameter: str = Field(description="group.field of the parameter set (liftcore.physics.params)")
    value: float
    unit: str
    source: Literal["datasheet", "derived", "typical", "override"]
    how: str = Field(description="the datasheet field, the formula, or the typical value's reason")


class LiftTypePublic(BaseModel):
    id: int
    name: str
    description: str | None = None
    landings_m: list[float]
    parameters: list[LiftTypeParameter] = Field(description="every parameter the twin needs, with its source")
    problem: str | None = Field(None, description="why the stored datasheet no longer derives (then no parameters)")
    datasheet: dict[str, Any] = Field(description="the datasheet as stored")
    created_at: dt.datetime
