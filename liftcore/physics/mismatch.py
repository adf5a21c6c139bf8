"""Model mismatch: a lift never matches its model exactly.

The selection study's synthetic trips normally come from a twin whose parameters are exactly those
the estimator uses. A real lift differs from its model by manufacturing tolerances, temperature,
wear and sensor calibration. :class:`Mismatch` draws such a lift: every parameter of
:data:`TOLERANCES` is multiplied by ``1 + u * tol * scale`` (offsets: ``u * tol * scale`` added),
with ``u`` uniform on [-1, 1] from ``numpy.random.default_rng(seed)``. The draws are made in a
fixed order for every tolerance, active or not, so the same seed is the same lift whichever groups
are switched on (an ablation changes one group and keeps the others' draws).

The perturbed parameters are the *real lift* (the twin that makes the synthetic trips); the
estimator and the digital twin that supplies the virtual inputs keep the nominal model. Sensor
gain and offset errors are applied to the logged channels.

Left exact on purpose: the guide shoes and rail friction (the friction is what is estimated, and
the paper's DT is calibrated for it, ref. [16]), the geometry of the shaft (heights, rope lengths),
the cabin load (weights on the bench) and the encoder (it counts lines).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
from dataclasses import dataclass

import numpy as np

from liftcore.physics.params import LiftParams
from liftcore.trip.triplog import TripLog

#: Groups of tolerances, for ablations (``Mismatch(groups=...)``).
GROUPS = ("masses", "rope", "support", "drive", "controller", "sensors")


@dataclass(frozen=True)
class Tolerance:
    """One uncertain quantity: ``target`` is ``subsystem.field`` of :class:`LiftParams`, or
    ``sensor:CHANNELS.gain`` / ``sensor:CHANNELS.offset`` (channels joined by ``+`` share one draw)."""

    group: str
    target: str
    tol: float  # relative half-width (parameters, gains) or absolute half-width in SI (offsets)
    reason: str

    @property
    def is_sensor(self) -> bool:
        return self.target.startswith("sensor:")


#: Half-widths of the uniform tolerance bands at ``scale = 1`` ("nominal"), with the reason for each.
TOLERANCES: tuple[Tolerance, ...] = (
    # masses and inertias
    Tolerance("masses", "cabin.mass", 0.01, "car and frame weighed (or from drawings plus a balance test): +-1 %"),
    Tolerance("masses", "counterweight.mass", 0.01, "filler plates weighed, balance checked by a current test: +-1 %"),
    Tolerance("masses", "machine.mass", 0.05, "machine set from the data sheet and the bedplate drawing: +-5 %"),
    Tolerance("masses", "machine.rotor_inertia", 0.05, "rotor from the data sheet, sheave from CAD, ropes referred: +-5 %"),
    Tolerance("masses", "machine.rocking_inertia", 0.10, "machine set about its rocking axis, estimated: +-10 %"),
    # rope
    Tolerance("rope", "rope.axial_stiffness", 0.10, "stranded-rope modulus depends on construction, load range and bedding-in: +-10 %"),
    Tolerance("rope", "rope.hitch_stiffness", 0.20, "rope-termination springs, catalogue tolerance and preload: +-20 %"),
    Tolerance("rope", "rope.damping_ratio_time", 0.30, "rope damping is never known well: +-30 %"),
    Tolerance("rope", "rope.sheave_radius", 0.002, "rope-centre radius: rope diameter tolerance and groove wear: +-0.2 %"),
    # machine-set supports (the model group d)
    Tolerance("support", "machine.support_stiffness", 0.20, "elastomer pads: hardness tolerance (+-5 Shore A) and temperature: +-20 %"),
    Tolerance("support", "machine.support_damping", 0.30, "elastomer loss factor: +-30 %"),
    Tolerance("support", "machine.rocking_stiffness", 0.20, "as the vertical pad stiffness: +-20 %"),
    Tolerance("support", "machine.rocking_damping", 0.30, "as the vertical pad damping: +-30 %"),
    Tolerance("support", "machine.sheave_offset", 0.05, "sheave centre to support centre, from drawings: +-3 mm"),
    # drive: motor and bearings
    Tolerance("drive", "motor.resistance", 0.10, "copper at +-25 K from the data sheet's temperature: +-10 %"),
    Tolerance("drive", "motor.inductance_d", 0.10, "saturation and data-sheet tolerance: +-10 %"),
    Tolerance("drive", "motor.inductance_q", 0.10, "saturation and data-sheet tolerance: +-10 %"),
    Tolerance("drive", "motor.flux_linkage", 0.03, "magnet tolerance and temperature (NdFeB -0.1 %/K, +-20 K): +-3 %"),
    Tolerance("drive", "machine.bearing_damping", 0.30, "bearing and seal losses vary with grease temperature: +-30 %"),
    # the drive's speed and current controllers as implemented (discrete time, filters, per-unit scaling)
    Tolerance("controller", "controller.speed_kp", 0.10, "effective speed-loop gain: inertia estimate and speed filter of the drive: +-10 %"),
    Tolerance("controller", "controller.speed_ki", 0.10, "effective speed-loop integral gain: +-10 %"),
    Tolerance("controller", "controller.current_kp", 0.10, "effective current-loop gain (sampling delay, DC-link scaling): +-10 %"),
    Tolerance("controller", "controller.current_ki", 0.10, "effective current-loop integral gain: +-10 %"),
    # sensor calibration (the encoder counts lines and is exact)
    Tolerance("sensors", "sensor:i_q+i_d.gain", 0.01, "the drive's phase-current sensors (Hall): +-1 % gain"),
    Tolerance("sensors", "sensor:v_q+v_d.gain", 0.02, "logged voltage = command; DC-link measurement error: +-2 %"),
    Tolerance("sensors", "sensor:f_support.gain", 0.005, "machine-support load cell: +-0.5 % of reading"),
    Tolerance("sensors", "sensor:f_support.offset", 2.0, "machine-support load cell zero drift: +-2 N (0.2 % of ~1 kN)"),
    Tolerance("sensors", "sensor:f_rope_cabin.gain", 0.01, "clamp-on rope-tension cell: +-1 % of reading"),
    Tolerance("sensors", "sensor:f_rope_cabin.offset", 0.5, "rope-tension cell zero: +-0.5 N"),
    Tolerance("sensors", "sensor:a_cabin.gain", 0.01, "MEMS accelerometer scale factor: +-1 %"),
    Tolerance("sensors", "sensor:a_cabin.offset", 0.02, "MEMS accelerometer bias (and mounting tilt): +-0.02 m/s²"),
    Tolerance("sensors", "sensor:z_cabin.gain", 0.001, "draw-wire position sensor scale: +-0.1 %"),
    Tolerance("sensors", "sensor:z_cabin.offset", 1e-3, "draw-wire zero against the landing: +-1 mm"),
)

PRESETS = {"none": 0.0, "nominal": 1.0}


@dataclass(frozen=True)
class Mismatch:
    """A seeded draw of a real lift around its model. ``scale = 0`` is the exact model ("none")."""

    scale: float = 0.0
    seed: int = 1
    groups: tuple[str, ...] = GROUPS

    def __post_init__(self) -> None:
        if not (self.scale >= 0 and np.isfinite(self.scale)):
            raise ValueError(f"mismatch scale must be a finite number >= 0, got {self.scale!r}")
        unknown = set(self.groups) - set(GROUPS)
        if unknown:
            raise ValueError(f"unknown mismatch group(s) {sorted(unknown)}; groups are {', '.join(GROUPS)}")
        object.__setattr__(self, "groups", tuple(g for g in GROUPS if g in self.groups))

    @classmethod
    def parse(cls, text: str, seed: int = 1, groups: str | None = None) -> "Mismatch":
        """``none``, ``nominal`` or a tolerance scale (``0.5``: half the nominal tolerances)."""
        try:
            scale = PRESETS[text] if text in PRESETS else float(text)
        except ValueError:
            raise ValueError(f"mismatch must be none, nominal or a tolerance scale, got {text!r}") from None
        gs = tuple(g.strip() for g in groups.split(",") if g.strip()) if groups else GROUPS
        return cls(scale=scale, seed=seed, groups=gs)

    @property
    def active(self) -> bool:
        return self.scale > 0 and bool(self.groups)

    @property
    def label(self) -> str:
        if not self.active:
            return "none"
        name = "nominal" if self.scale == 1.0 else f"{self.scale:g}x nominal"
        part = "" if self.groups == GROUPS else f" ({'+'.join(self.groups)} only)"
        return f"{name} tolerances{part}, seed {self.seed}"

    def draws(self) -> list[tuple[Tolerance, float]]:
        """Each tolerance with its drawn deviation (relative, or absolute for offsets); 0 if inactive."""
        u = np.random.default_rng(self.seed).uniform(-1.0, 1.0, len(TOLERANCES))
        return [(t, float(x) * t.tol * self.scale if self.active and t.group in self.groups else 0.0)
                for t, x in zip(TOLERANCES, u)]

    def lift(self, model: LiftParams) -> LiftParams:
        """The real lift: ``model`` with the drawn parameter deviations."""
        overrides: dict[str, dict[str, float]] = {}
        for t, d in self.draws():
            if t.is_sensor or d == 0.0:
                continue
            sub, name = t.target.split(".")
            overrides.setdefault(sub, {})[name] = getattr(getattr(model, sub), name) * (1.0 + d)
        return model.with_overrides(overrides) if overrides else model

    def sensor_errors(self) -> dict[str, tuple[float, float]]:
        """Channel -> (gain, offset) of the logged reading: ``reading = gain * value + offset``."""
        out: dict[str, list[float]] = {}
        for t, d in self.draws():
            if not t.is_sensor:
                continue
            channels, kind = t.target[len("sensor:"):].rsplit(".", 1)
            for ch in channels.split("+"):
                g = out.setdefault(ch, [1.0, 0.0])
                if kind == "gain":
                    g[0] = 1.0 + d
                else:
                    g[1] = d
        return {ch: (g, o) for ch, (g, o) in out.items() if (g, o) != (1.0, 0.0)}

    def apply_to_log(self, log: TripLog) -> TripLog:
        """The log as the real lift's miscalibrated sensors would record it (truth columns kept)."""
        errors = self.sensor_errors()
        if not errors:
            return log
        cols = {name: (errors[name][0] * np.asarray(v) + errors[name][1]) if name in errors else v
                for name, v in log.columns.items()}
        meta = log.meta.model_copy(update={"extra": {**log.meta.extra, "sensor_errors": {
            ch: {"gain": g, "offset": o} for ch, (g, o) in errors.items() if ch in log.columns}}})
        return TripLog(meta, cols)

    def describe(self, model: LiftParams | None = None) -> dict:
        """JSON-ready record: the spec and every drawn value (with the nominal where ``model`` given)."""
        rows = []
        for t, d in self.draws():
            row = {"group": t.group, "target": t.target, "tolerance": t.tol * self.scale,
                   "deviation": d, "reason": t.reason}
            if model is not None and not t.is_sensor:
                sub, name = t.target.split(".")
                nominal = getattr(getattr(model, sub), name)
                row.update(nominal=nominal, lift=nominal * (1.0 + d))
            rows.append(row)
        return {"label": self.label, "scale": self.scale, "seed": self.seed, "groups": list(self.groups),
                "draws": rows if self.active else []}


def stiff_frame(params: LiftParams, factor: float = 20.0) -> LiftParams:
    """The lift with its machine set on a ``factor`` times stiffer frame (vertical and rocking).

    Damping is scaled by sqrt(factor) so the supports' damping ratios stay those of the preset.
    """
    m = params.machine
    root = float(np.sqrt(factor))
    return params.replace(machine=dataclasses.replace(
        m, support_stiffness=m.support_stiffness * factor, rocking_stiffness=m.rocking_stiffness * factor,
        support_damping=m.support_damping * root, rocking_damping=m.rocking_damping * root))


FRAMES = {"as-built": None, "stiff": stiff_frame}


#: when a drawn lift's first service trip starts (trip k an hour after trip k-1)
SERVICE_START = dt.datetime(2026, 3, 1, tzinfo=dt.timezone.utc)

FLUX_PER_KELVIN = -1e-3  # NdFeB remanence: the flux linkage falls about 0.1 % per K


@dataclass
class DrawnLift:
    """A real lift drawn around its preset the way no lift matches its model (issues 11 and 12):
    parameters and sensors within :data:`TOLERANCES` (:class:`Mismatch` at nominal scale), its own
    mu_eq on every segment of every rail (+-25 %), a background misalignment of up to 0.2 mm at
    every joint, loads from empty to rated reported with a +-2 % error, and a magnet temperature
    that drifts by +-10 K over the trips. Every draw is seeded."""

    preset: str
    seed: int
    params: LiftParams
    mismatch: Mismatch
    mu: dict[str, tuple[float, ...]]
    background: tuple  # liftcore.physics.rails.JointMisalignment, one per joint and rail
    rng: np.random.Generator

    @classmethod
    def draw(cls, preset: str, seed: int) -> "DrawnLift":
        from liftcore.physics import params as lift_params
        from liftcore.physics.rails import RAILS, JointMisalignment

        model = lift_params.preset(preset)
        mismatch = Mismatch(scale=1.0, seed=seed)
        real = mismatch.lift(model)
        rng = np.random.default_rng(10_000 + seed)
        mu, background = {}, []
        for rail in RAILS:
            geo = real.cabin_rails if rail.startswith("cabin") else real.counterweight_rails
            n = int(geo.n_segments)
            mu[rail] = tuple(float(m) for m in geo.mu_nominal * (1 + rng.uniform(-0.25, 0.25, n)))
            background += [JointMisalignment(h, float(rng.uniform(-0.2, 0.2)), rail) for h in geo.joints]
        return cls(preset, seed, real, mismatch, mu, tuple(background), rng)

    def rails(self, faults=()):
        from liftcore.physics.rails import RailSet
        return RailSet.for_lift(self.params, (*self.background, *faults), self.mu)

    def commissioning(self, loads=None, rate_hz: float = 1000.0) -> list[TripLog]:
        """Round trips (bottom-top-bottom) at known test loads (default: empty and rated), logged
        through the lift's sensors, commissioning channels included; dated the day before the first
        service trip (:meth:`trip`), as commissioning precedes service (the service orders a lift's
        trips by their start time)."""
        from liftcore.physics.commissioning_trips import simulate_commissioning
        rated = self.params.motion.rated_load
        logs = [simulate_commissioning(self.params, self.rails(), float(load), trip_id=f"{self.preset}-{self.seed}-c{k}",
                                       rate_hz=rate_hz, mismatch=self.mismatch, seed=900_000 + 10 * self.seed + k)
                for k, load in enumerate((0.0, rated) if loads is None else loads)]
        return [type(log)(log.meta.model_copy(update={"start_time": SERVICE_START - dt.timedelta(days=1, hours=-k)}),
                          dict(log.columns)) for k, log in enumerate(logs)]

    def trip(self, k: int, *, up: bool, faults=(), rate_hz: float = 500.0) -> tuple[TripLog, dict]:
        """Service trip ``k``: the full travel up or down with a random load; the log as the lift
        records it and the upload query (load as a weighing device reports it, +-2 %)."""
        from liftcore.physics import sensors, twin

        m = self.params.motion
        load = float(self.rng.uniform(0.0, m.rated_load))
        kelvin = 10.0 * np.sin(2 * np.pi * k / 37.0)  # seasons of the machine room, +-10 K
        p = self.params.with_overrides({"motor": {"flux_linkage": self.params.motor.flux_linkage
                                                  * (1 + FLUX_PER_KELVIN * kelvin)}})
        h0, h1 = (m.lowest, m.highest) if up else (m.highest, m.lowest)
        rails = self.rails(faults)
        res = twin.simulate_trip(p, h0, h1, load_kg=load, rate_hz=rate_hz, rails=rails)
        start = SERVICE_START + dt.timedelta(hours=k)
        log = sensors.trip_log(res, trip_id=f"{self.preset}-{self.seed}-{k:04d}", seed=1000 * self.seed + k,
                               faults=tuple(faults), start_time=start)
        log = self.mismatch.apply_to_log(log)
        reported = load * (1 + float(self.rng.uniform(-0.02, 0.02)))
        return log, {"load_kg": round(reported, 3)}

    def service_trip(self, k: int, *, up: bool, faults=(), device_tolerance: float = 0.02) -> TripLog:
        """Service trip ``k`` as a real lift's controller reports it: :meth:`trip`, with the load
        in the log's metadata marked as read from the load-weighing device and its tolerance
        (``device_tolerance`` of rated, a half-width), so the analysis knows the load is uncertain."""
        from liftcore.trip.triplog import LOAD_SOURCE_DEVICE, LOAD_SOURCE_KEY, LOAD_TOLERANCE_KEY

        log, query = self.trip(k, up=up, faults=faults)
        extra = {**log.meta.extra, LOAD_SOURCE_KEY: LOAD_SOURCE_DEVICE,
                 LOAD_TOLERANCE_KEY: device_tolerance * self.params.motion.rated_load}
        return type(log)(log.meta.model_copy(update={"load_kg": query["load_kg"], "extra": extra}), dict(log.columns))
