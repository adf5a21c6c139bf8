"""The load of a service trip from the holding torque, where the trip gives none (or only a
load-weighing device's figure): :func:`estimate_load`, with its uncertainty."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from liftcore.calibration.commissioning import CalibrationError
from liftcore.calibration.preparation import V_MIN_FRACTION
from liftcore.calibration.twin_file import Twin
from liftcore.physics import twin as _twin
from liftcore.physics.params import G
from liftcore.trip.triplog import LOAD_SOURCE_DEVICE, LOAD_SOURCE_KEY, LOAD_TOLERANCE_KEY, TripLog

# --- the load from the holding torque -----------------------------------------------------------------------



@dataclass(frozen=True)
class LoadEstimate:
    """A trip's load (kg) with its standard deviation and where it came from."""

    value: float
    std: float
    source: str  # "holding-torque", "holding-torque+device"
    holding: dict[str, Any]  # value and std, the static friction bounds (a dict) and the holding current
    cruise: dict[str, float] | None
    device: dict[str, float] | None
    consistent: bool  # holding and cruise estimates agree within 3 combined std

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _std_of(twin: Twin, *path: str) -> float:
    node: Any = twin.calibration or {}
    for key in path:
        node = node.get(key) if isinstance(node, Mapping) else None
    if isinstance(node, Mapping) and node.get("std") is not None:
        return float(node["std"])
    return 0.0


def _mu_rel_std(twin: Twin) -> float:
    """The largest relative std of the twin's mu_eq; an uncalibrated twin: the +-25 % (uniform)
    by which an installation's own mu_eq differs from the preset's."""
    table = (twin.calibration or {}).get("mu_std") or {}
    rel = [s / m for rail, stds in table.items() for s, m in zip(stds, twin.mu.get(rail, ()))
           if s is not None and m > 0]
    return max(rel) if rel else 0.25 / math.sqrt(3)


def load_needs_estimate(log: TripLog) -> bool:
    """True when a trip's load is missing or comes from the load-weighing device."""
    return log.meta.load_kg is None or log.meta.extra.get(LOAD_SOURCE_KEY) == LOAD_SOURCE_DEVICE


def estimate_load(log: TripLog, twin: Twin) -> LoadEstimate:
    """The car's load from the drive's holding torque before the ride, checked at constant speed.

    Held still with the brake open, the sheave's balance is ``k_tau i_hold = r (T_c - T_cw)`` with
    ``T_c = (m_c + L) g - F_c,static`` and ``T_cw = m_cw g - F_cw,static``: the load follows from
    the calibrated torque per logged ampere, the counterweight's effective mass (which carries the
    current offset) and the cabin's mass. The static frictions are indeterminate, anywhere within
    +- the sliding friction of each body; that bound (uniform) is the dominant uncertainty. The
    constant-speed phase gives a second value with the twin's sliding friction; it is a *check*
    only, never used for the load: it assumes the friction is the twin's, and a load taken from it
    would absorb exactly the friction change the KPI is there to show.
    A load-weighing device's reading (metadata ``load_source: weighing-device`` with
    ``load_tolerance_kg``) is combined with the holding-torque value by inverse variance.
    """
    for ch in ("w_ref", "i_q", "phi"):
        if not log.has(ch):
            raise CalibrationError(f"trip {log.meta.trip_id!r}: estimating the load needs channel {ch}")
    params = twin.params()
    r, kt = params.rope.car_radius, 1.5 * params.motor.pole_pairs * params.motor.flux_linkage
    w_ref = np.asarray(log["w_ref"], float)
    i_q = np.asarray(log["i_q"], float)
    moving = np.abs(w_ref) > 0
    n_hold = int(np.argmax(moving)) if moving.any() else w_ref.size
    if n_hold < 10:
        raise CalibrationError(f"trip {log.meta.trip_id!r}: no standstill before the ride ({n_hold} samples "
                               "with zero speed reference) to read the holding torque from")
    i_hold = float(np.mean(i_q[:n_hold]))
    m_c, m_cw = params.cabin.mass, params.counterweight.mass
    holding = (kt * i_hold / r + m_cw * G) / G - m_c
    # the twin's sliding frictions bound the static ones
    from liftcore.estimation.ekf import start_height
    device = None
    if log.meta.load_kg is not None and log.meta.extra.get(LOAD_SOURCE_KEY) == LOAD_SOURCE_DEVICE:
        tol = log.meta.extra.get(LOAD_TOLERANCE_KEY)
        if not isinstance(tol, (int, float)) or not tol > 0:
            raise CalibrationError(f"trip {log.meta.trip_id!r}: a load from the weighing device needs "
                                   f"extra.{LOAD_TOLERANCE_KEY} (its tolerance in kg, > 0)")
        device = {"value": float(log.meta.load_kg), "std": float(tol) / math.sqrt(3)}
    guess = max(holding, 0.0)
    res = _twin.run(params, w_ref, log.meta.rate_hz, start_height(log), load_kg=guess, rails=twin.rails())
    o = res.outputs
    v = o["v_cabin"]
    cruise_mask = np.abs(v) > 0.9 * params.motion.rated_speed
    slide = np.abs(v) > V_MIN_FRACTION * params.motion.rated_speed
    f_c = float(np.mean(np.abs(o["f_fric_cabin"][slide]))) if slide.any() else 0.0
    f_cw = float(np.mean(np.abs(o["f_fric_cw"][slide]))) if slide.any() else 0.0
    rel_kt = _std_of(twin, "drive", "torque_per_logged_ampere") / kt
    var = ((f_c ** 2 + f_cw ** 2) / 3.0 / G ** 2
           + (rel_kt * kt * i_hold / (r * G)) ** 2
           + _std_of(twin, "drive", "counterweight_effective_mass") ** 2
           + _std_of(twin, "cabin", "cabin_mass") ** 2
           + (kt / (r * G)) ** 2 * float(np.var(i_q[:n_hold])) / n_hold)
    hold: dict[str, Any] = {"value": float(holding), "std": math.sqrt(var),
                            "static_friction_bound_N": {"cabin": f_c, "counterweight": f_cw},
                            "holding_current_A": i_hold}
    cruise = None
    consistent = True
    if cruise_mask.sum() > 10:
        t = np.asarray(log["t"], float)
        omega = np.gradient(np.asarray(log["phi"], float), t)
        alpha = np.asarray(log["alpha"], float) if log.has("alpha") else np.gradient(omega, t)
        J, b = params.machine.rotor_inertia + m_cw * r * r, params.machine.bearing_damping
        k = cruise_mask
        tension = (kt * i_q[k] + r * m_cw * G - J * alpha[k] - b * omega[k]) / r - o["f_fric_cw"][k]
        per_sample = (tension + o["f_fric_cabin"][k]) / (G + r * alpha[k]) - m_c
        mu_rel = _mu_rel_std(twin)
        c_var = ((rel_kt * kt * float(np.mean(np.abs(i_q[k]))) / (r * G)) ** 2
                 + _std_of(twin, "drive", "counterweight_effective_mass") ** 2
                 + _std_of(twin, "cabin", "cabin_mass") ** 2
                 + (mu_rel * (f_c + f_cw) / G) ** 2
                 # samples averaged at 20 Hz count as independent (the rope modes are faster)
                 + float(np.var(per_sample)) / max(1, k.sum() // max(1, int(log.meta.rate_hz / 20))))
        cruise = {"value": float(np.mean(per_sample)), "std": math.sqrt(c_var)}
        consistent = abs(cruise["value"] - hold["value"]) <= 3 * math.hypot(cruise["std"], hold["std"])
    if device is not None:
        w_h, w_d = 1 / hold["std"] ** 2, 1 / device["std"] ** 2
        value = (w_h * hold["value"] + w_d * device["value"]) / (w_h + w_d)
        std, source = 1 / math.sqrt(w_h + w_d), "holding-torque+device"
    else:
        value, std, source = hold["value"], hold["std"], "holding-torque"
    return LoadEstimate(float(max(value, 0.0)), float(std), source, hold, cruise, device, bool(consistent))


def with_estimated_load(log: TripLog, estimate: LoadEstimate) -> TripLog:
    """The trip with ``load_kg`` replaced by the estimate, which is kept in ``extra.load_estimate``
    (with the device's reading, if any, in ``extra.load_reported_kg``)."""
    extra = {**log.meta.extra, "load_estimate": estimate.to_dict()}
    if log.meta.load_kg is not None:
        extra["load_reported_kg"] = log.meta.load_kg
    meta = log.meta.model_copy(update={"load_kg": estimate.value, "extra": extra})
    return TripLog(meta, dict(log.columns))
