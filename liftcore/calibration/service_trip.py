"""A service trip against the installation's twin: the drive-side friction at cruise, and the
twin of this trip (the load, the magnet's temperature from its own back-EMF)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from liftcore.calibration.commissioning import CalibrationError
from liftcore.calibration.load_estimate import estimate_load, load_needs_estimate, with_estimated_load
from liftcore.calibration.twin_file import Twin
from liftcore.physics import twin as _twin
from liftcore.physics.params import G
from liftcore.trip.triplog import TripLog

# --- the drive-side friction at cruise: absolute torque or referenced to the holding torque ---------------

def cruise_friction(log: TripLog, twin: Twin, reference: str = "absolute") -> dict[str, float]:
    """The cabin's friction over the constant-speed phase from the drive alone (no EKF), the
    quantity both of the issue's physics designs are about. Per sample of the cruise,

        F_c = (m_c + L)(g + a) - T_c,  r T_c = tau - J alpha - b omega - r F_cw + r m_cw (g + a_cw)

    with ``tau = k_tau i`` (``absolute``) or ``tau = k_tau (i - i_hold) + r (m_c + L - m_cw) g``
    (``holding``): the torque measured against the same trip's standstill holding torque, which at
    rest carries exactly the load imbalance if the car is held without static friction. Then a
    torque-scale error (the magnet's temperature, the current gain) multiplies only
    ``i - i_hold`` (friction, inertia and losses) instead of the whole imbalance, and the load enters
    only through the inertia, which is zero at cruise: neither the torque scale nor the load need
    be known well. The price: the static friction holding the car before the ride (indeterminate,
    anywhere within +- the sliding friction of both bodies) enters the estimate one to one; the
    twin holds its car with none, so synthetic trips do not show it.
    Returns the mean over the cruise samples (N, signed along +z) and their count.
    """
    if reference not in ("absolute", "holding"):
        raise ValueError(f"reference must be 'absolute' or 'holding', got {reference!r}")
    from liftcore.estimation.ekf import start_height
    log = twin.corrected(log)
    params = twin.params()
    r = params.rope.car_radius
    kt = 1.5 * params.motor.pole_pairs * params.motor.flux_linkage
    m_c, m_cw = params.cabin.mass + (log.meta.load_kg or 0.0), params.counterweight.mass
    J, b = params.machine.rotor_inertia, params.machine.bearing_damping
    t = np.asarray(log["t"], float)
    w_ref = np.asarray(log["w_ref"], float)
    i_q = np.asarray(log["i_q"], float)
    omega = np.gradient(np.asarray(log["phi"], float), t)
    alpha = np.asarray(log["alpha"], float)
    res = _twin.run(params, w_ref, log.meta.rate_hz, start_height(log), load_kg=log.meta.load_kg or 0.0,
                    rails=twin.rails())
    cruise = np.abs(res.outputs["v_cabin"]) > 0.9 * params.motion.rated_speed
    if cruise.sum() < 10:
        raise CalibrationError(f"trip {log.meta.trip_id!r} has no constant-speed phase")
    if reference == "absolute":
        tau = kt * i_q
    else:
        moving = np.abs(w_ref) > 0
        n_hold = int(np.argmax(moving)) if moving.any() else 0
        if n_hold < 10:
            raise CalibrationError(f"trip {log.meta.trip_id!r}: no standstill before the ride")
        tau = kt * (i_q - float(np.mean(i_q[:n_hold]))) + r * (m_c - m_cw) * G
    a = r * alpha
    tension = (tau - J * alpha - b * omega - r * res.outputs["f_fric_cw"] + r * m_cw * (G - a)) / r
    f = m_c * (G + a) - tension
    return {"friction_N": float(np.mean(f[cruise])), "samples": int(cruise.sum())}


# --- in service: the magnet's temperature from the trip's own back-EMF ------------------------------------

def trip_twin(log: TripLog, twin: Twin) -> tuple[Twin, dict[str, float]]:
    """The twin for one service trip with its flux linkage scaled to the trip's back-EMF.

    The magnet's flux linkage drifts with its temperature (NdFeB about -0.1 %/K); it is both the
    torque per ampere and the back-EMF constant. At cruise the q-axis voltage is mostly back-EMF,
    ``v_q = R i_q + L_q di_q/dt + p omega (L_d i_d + psi)``, which gives psi for this trip from the
    (scaled) logged voltage, the encoder and the calibrated R and L, with neither the load nor the
    friction entering: unlike the holding torque, no static friction, no load error. The twin's
    flux linkage is multiplied by the ratio of this trip's psi to the calibrated one (the copper
    resistance's own drift is left: R i_q is a few per cent of v_q at cruise).
    """
    for ch in ("v_q", "i_q", "phi"):
        if not log.has(ch):
            raise CalibrationError(f"trip {log.meta.trip_id!r}: tracking the flux linkage needs channel {ch}")
    corrected = twin.corrected(log)
    params = twin.params()
    mo = params.motor
    t = np.asarray(corrected["t"], float)
    omega = np.gradient(np.asarray(corrected["phi"], float), t)
    cruise = np.abs(omega * params.rope.car_radius) > 0.9 * params.motion.rated_speed
    if cruise.sum() < 10:
        raise CalibrationError(f"trip {log.meta.trip_id!r} has no constant-speed phase")
    iq = np.asarray(corrected["i_q"], float)
    id_ = np.asarray(corrected["i_d"], float) if corrected.has("i_d") else np.zeros_like(iq)
    vq = np.asarray(corrected["v_q"], float)
    we = mo.pole_pairs * omega
    emf = vq - mo.resistance * iq - mo.inductance_q * np.gradient(iq, t) - we * mo.inductance_d * id_
    psi_trip = float(np.sum(emf[cruise] * we[cruise]) / np.sum(we[cruise] ** 2))
    ratio = psi_trip / mo.flux_linkage
    overrides = {g: dict(v) for g, v in twin.overrides.items()}
    overrides.setdefault("motor", {})["flux_linkage"] = mo.flux_linkage * ratio
    return (dataclasses.replace(twin, overrides=overrides),
            {"flux_ratio": ratio, "cruise_samples": int(cruise.sum())})


def prepare_service_trip(log: TripLog, twin: Twin, *, track_flux: bool = True) -> tuple[TripLog, Twin, dict[str, Any]]:
    """A service trip and the twin to analyse it against, with what changes from trip to trip that a
    commissioning calibration cannot know: the magnet's temperature (the flux linkage from this
    trip's back-EMF, :func:`trip_twin`) and, when the load is missing or from the weighing device,
    the load (:func:`estimate_load`, on the trip's twin, stored in ``extra.load_estimate``).

    The load estimate is still uncertain by the static friction holding the car (kg, not grams), so
    ``liftcore.analysis.analyse_trip`` then takes the trip's load level out of the deviation (its
    module docstring, step 4): the load is needed for the twin's normal forces and the inertia, not
    for the KPI's level. Returns (log, twin, info) with the flux ratio and the load estimate."""
    info: dict[str, Any] = {}
    tw = twin
    if track_flux and all(log.has(ch) for ch in ("v_q", "i_q", "phi")):
        tw, info["flux"] = trip_twin(log, twin)
    if load_needs_estimate(log):
        est = estimate_load(tw.corrected(log), tw)
        log = with_estimated_load(log, est)
        info["load_estimate"] = est.to_dict()
    return log, tw, info


def for_this_trip(log: TripLog, twin: Twin) -> tuple[TripLog, Twin, dict[str, Any]]:
    """The trip and the twin to analyse it against as the service does for every trip (and ``liftmon
    estimate --twin`` for its rail defects): against a calibrated twin, the magnet's flux linkage from
    this trip's own back-EMF (:func:`trip_twin`; a trip that cannot tell it, with no cruise or no
    voltages, keeps the calibrated flux and says why) and a load that is missing or from the weighing
    device estimated from the holding torque on that twin (:func:`estimate_load`). A twin that is not
    calibrated (a preset's version) is used as it is. Returns (log, twin, what was done)."""
    info: dict[str, Any] = {}
    if twin.calibration is None:
        return log, twin, info
    try:
        twin, flux = trip_twin(log, twin)
        info["flux_ratio"] = flux["flux_ratio"]
    except CalibrationError as exc:
        info["flux_ratio_not_tracked"] = str(exc)
    if load_needs_estimate(log):
        estimate = estimate_load(twin.corrected(log), twin)
        log = with_estimated_load(log, estimate)
        info["load_estimate"] = estimate.to_dict()
    return log, twin, info
