"""Virtual sensors on the twin: the sensor groups of the paper's Table 3, with noise, and ground truth.

A :class:`~liftcore.physics.twin.TwinResult` holds the noise-free outputs; :func:`measure` turns them into
sensor readings with configurable noise from a seeded generator, and :func:`trip_log` packs them
with the ground truth (``true_*`` columns) into a :class:`~liftcore.trip.triplog.TripLog`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from liftcore.physics.rails import Fault
from liftcore.physics.twin import TwinResult
from liftcore.trip.triplog import TripLog, TripMeta

if TYPE_CHECKING:
    from liftcore.physics.params import LiftParams

#: Table 3: sensor groups and the log channels they provide.
SENSOR_GROUPS: dict[str, tuple[str, ...]] = {
    "A": ("f_support",),  # force in the machine support
    "B": ("f_rope_cabin",),  # cabin-side rope tension
    "C": ("a_cabin", "z_cabin"),  # cabin acceleration and position
    "D": ("a_cabin",),
    "E": ("z_cabin",),
    "F": ("alpha", "phi"),  # encoder: rotor acceleration and angle
    "G": ("i_q", "i_d", "v_q", "v_d"),  # machine currents and voltages, both axes
    "H": ("i_q", "v_q"),  # quadrature axis only
}

#: Table 3: sensor sets y1-y18 as groups.
SENSOR_SETS: dict[str, tuple[str, ...]] = {
    "y1": ("A", "C", "F", "G"), "y2": ("B", "C", "F", "G"), "y3": ("C", "F", "G"),
    "y4": ("D", "F", "G"), "y5": ("E", "F", "G"), "y6": ("F", "G"), "y7": ("C", "G"),
    "y8": ("A", "C", "F", "H"), "y9": ("B", "C", "F", "H"), "y10": ("C", "F", "H"),
    "y11": ("D", "F", "H"), "y12": ("E", "F", "H"), "y13": ("F", "H"), "y14": ("C", "H"),
    "y15": ("C", "F"), "y16": ("D", "F"), "y17": ("E", "F"), "y18": ("F",),
}

SERVICE_CHANNELS = ("phi", "alpha", "i_q", "i_d", "v_q", "v_d")
COMMISSIONING_CHANNELS = ("a_cabin", "z_cabin", "f_rope_cabin", "f_support")
#: ground truth written by synthetic logs: column -> twin output
TRUTH = {
    "true_f_fric_cabin": "f_fric_cabin",
    "true_f_fric_cw": "f_fric_cw",
    "true_f_rope_cabin": "f_rope_cabin",
    "true_f_rope_cw": "f_rope_cw",
    "true_z_cabin": "z_cabin",
    "true_v_cabin": "v_cabin",
    "true_z_cw": "z_cw",
}


def channels_of(sensor_set: str) -> tuple[str, ...]:
    """Log channels a sensor set (``y1`` .. ``y18``) reads, in group order, without repeats."""
    try:
        groups = SENSOR_SETS[sensor_set]
    except KeyError:
        raise KeyError(f"unknown sensor set {sensor_set!r}; choose y1..y18") from None
    out: list[str] = []
    for g in groups:
        out += [c for c in SENSOR_GROUPS[g] if c not in out]
    return tuple(out)


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviation of white Gaussian noise per channel (SI units), and encoder resolution.

    The defaults are those of the test bench's instruments: a 2048-line encoder read in
    quadrature, a drive's current and voltage measurements (12-bit over +-40 A and +-50 V), a MEMS
    accelerometer, a draw-wire position sensor and a strain-gauge rope-tension cell.
    """

    phi: float = 0.0  # the encoder is quantised instead (counts_per_rev)
    alpha: float = 0.2
    i_q: float = 0.02
    i_d: float = 0.02
    v_q: float = 0.03
    v_d: float = 0.03
    a_cabin: float = 0.01
    z_cabin: float = 5e-4
    f_rope_cabin: float = 0.5
    f_support: float = 1.0
    counts_per_rev: int = 8192  # 0: no quantisation

    def scaled(self, factor: float) -> "SensorNoise":
        """All noise levels times ``factor`` (0 gives a noise-free log); resolution unchanged."""
        if factor < 0 or not math.isfinite(factor):
            raise ValueError(f"noise scale must be >= 0, got {factor!r}")
        changes = {f.name: getattr(self, f.name) * factor for f in dataclasses.fields(self)
                   if f.name != "counts_per_rev"}
        return dataclasses.replace(self, **changes)


#: Full-size installations have larger forces and currents; noise scales with the instruments.
DEFAULT_NOISE = {
    "test-bench": SensorNoise(),
    "mid-rise": SensorNoise(alpha=0.05, i_q=0.1, i_d=0.1, v_q=0.3, v_d=0.3, a_cabin=0.01,
                            z_cabin=1e-3, f_rope_cabin=10.0, f_support=20.0, counts_per_rev=16384),
}


FULL_SIZE_LOAD_KG = 100.0


def default_noise(lift: "LiftParams | str") -> SensorNoise:
    """The instruments of a lift (its parameters, or a preset's name): a full-size lift's (the
    mid-rise's) above 100 kg of rated load, else the bench's. A name resolves through its preset."""
    if isinstance(lift, str):
        if lift in DEFAULT_NOISE:
            return DEFAULT_NOISE[lift]
        from liftcore.physics.params import preset

        try:
            lift = preset(lift)
        except KeyError:
            return SensorNoise()
    return DEFAULT_NOISE["mid-rise"] if lift.motion.rated_load > FULL_SIZE_LOAD_KG else DEFAULT_NOISE["test-bench"]


def measure(result: TwinResult, channels: Sequence[str], noise: SensorNoise, seed: int | None) -> dict[str, np.ndarray]:
    """Sensor readings of ``channels`` from a twin result, with noise from ``default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for name in channels:
        clean = result.outputs[name]
        if name == "phi" and noise.counts_per_rev:
            q = 2.0 * math.pi / noise.counts_per_rev
            out[name] = np.floor(clean / q) * q
            continue
        std = getattr(noise, name)
        out[name] = clean + (rng.normal(0.0, std, clean.size) if std > 0 else 0.0)
    return out


def trip_log(result: TwinResult, *, trip_id: str, mode: str = "commissioning",
             noise: SensorNoise | None = None, seed: int | None = 0,
             start_time: datetime | None = None, faults: Sequence[Fault] = (),
             installation: str | None = None, truth: bool = True) -> TripLog:
    """A trip log of a simulated trip: the inputs, every sensor of ``mode`` and the ground truth."""
    if mode not in ("service", "commissioning"):
        raise ValueError(f"mode must be 'service' or 'commissioning', got {mode!r}")
    noise = noise if noise is not None else default_noise(result.params)
    channels = SERVICE_CHANNELS + (COMMISSIONING_CHANNELS if mode == "commissioning" else ())
    columns: dict[str, np.ndarray] = {"t": result.t, "w_ref": result.w_ref}
    columns.update(measure(result, channels, noise, seed))
    if truth:
        columns.update({col: result.outputs[out] for col, out in TRUTH.items()})
    extra: dict[str, Any] = {
        "start_height_m": float(result.outputs["z_cabin"][0]),
        "load_offset": list(result.load_offset),
        "faults": [{"kind": type(f).__name__, **dataclasses.asdict(f)} for f in faults],
        "seed": seed,
        "noise": dataclasses.asdict(noise),
        "internal_rate_hz": result.internal_rate_hz,
    }
    meta = TripMeta(trip_id=trip_id, start_time=start_time or datetime.now(timezone.utc),
                    rate_hz=result.rate_hz, mode=mode, load_kg=result.load_kg,
                    installation=installation, preset=result.params.name, source="synthetic",
                    extra=extra)
    return TripLog(meta, columns)
