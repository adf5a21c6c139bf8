"""The calibration: commissioning trips -> an installation's own twin, with every fit's uncertainty,
the checks of the verdict, and whether it may be activated (:func:`calibrate`)."""

from __future__ import annotations

import math
from datetime import datetime, timezone
from typing import Any, Mapping, Sequence, TypeGuard

import numpy as np

from liftcore.calibration.commissioning import CalibrationError, check_commissioning
from liftcore.calibration.fits import (
    BEARING_PRIOR_TOLERANCE,
    MIN_SEGMENT_COVER,
    fit_cabin,
    fit_drive,
    fit_voltage,
    precise,
)
from liftcore.calibration.preparation import FIT_RATE_HZ, MIN_SLIDING_S, TripData, fmt_std, load_spread, prepare_trip
from liftcore.calibration.twin_file import Twin, nominal_twin
from liftcore.physics.params import LiftParams, preset
from liftcore.physics.rails import RAILS, RailSet
from liftcore.trip.triplog import TripLog

MIN_TRIPS = 2
#: the loads must span this fraction of the rated load to separate gains from constants
MIN_LOAD_SPREAD = 0.25
MU_REL_STD_MAX = 0.05
#: the torque scale must be known to this fraction of its tolerance (flux linkage +-3 %, current
#: gain +-1 %: liftcore.physics.mismatch)
TORQUE_SCALE_TOLERANCE = math.hypot(0.03, 0.01)
TORQUE_SCALE_STD_MAX = TORQUE_SCALE_TOLERANCE / 4
TENSION_GAIN_TOLERANCE = 0.01


# --- verdict ------------------------------------------------------------------------------------------------

def verdict(trips: Sequence[TripData], params: LiftParams, cabin: dict, drive: dict) -> dict[str, Any]:
    """Whether the fit may be activated, with the reasons it may not (module docstring)."""
    reasons: list[str] = []
    if len(trips) < MIN_TRIPS:
        reasons.append(f"too few trips: {len(trips)} (at least {MIN_TRIPS}, in both directions)")
    dur = {+1: 0.0, -1: 0.0}
    for t in trips:
        dt = 1.0 / FIT_RATE_HZ
        dur[+1] += float(np.sum(t.v > 0)) * dt
        dur[-1] += float(np.sum(t.v < 0)) * dt
    for d, name in ((+1, "up"), (-1, "down")):
        if dur[d] < MIN_SLIDING_S:
            reasons.append(f"one direction only: {dur[d]:.1f} s sliding {name} (at least {MIN_SLIDING_S:g} s "
                           "needed: friction is told from constant forces by its change of sign)")
    loads = [t.load for t in trips]
    rated = params.motion.rated_load
    if load_spread(trips) < MIN_LOAD_SPREAD * rated:
        reasons.append(f"loads all alike: {min(loads):g}..{max(loads):g} kg, at most "
                       f"{load_spread(trips):g} kg apart in one direction (a spread of at least "
                       f"{MIN_LOAD_SPREAD * rated:g} kg, {MIN_LOAD_SPREAD:.0%} of rated, in the same "
                       "direction separates the tension cell's gain and the torque scale from constant "
                       "forces and from friction)")
    if not cabin.get("passed"):
        seg = params.cabin_rails.segment_length
        reasons.append(f"too little travel: no cabin rail segment slid over for "
                       f"{MIN_SEGMENT_COVER * seg:g} m ({MIN_SEGMENT_COVER:.0%} of a segment); travel per "
                       f"trip {', '.join(f'{t.travel:.2f}' for t in trips)} m")
    for row in cabin.get("segments") or []:
        if row.get("passed") and row.get("identified", True):
            m = row["mean"]
            if not precise(m, MU_REL_STD_MAX):
                reasons.append(f"ill-conditioned: cabin segment {row['segment']} mu_eq {m['value']:.4f} "
                               f"+- {fmt_std(m)} (more than {MU_REL_STD_MAX:.0%})")
    kt = drive.get("torque_per_logged_ampere")
    if kt and not precise(kt, TORQUE_SCALE_STD_MAX):
        reasons.append(f"ill-conditioned: torque per logged ampere {kt['value']:.5g} +- {fmt_std(kt)} "
                       f"(more than a quarter of its {TORQUE_SCALE_TOLERANCE:.1%} tolerance)")
    b = drive.get("bearing_damping")
    if b and not (b["value"] > 0 and precise(b, BEARING_PRIOR_TOLERANCE / math.sqrt(3))):
        reasons.append(f"ill-conditioned: bearing damping {b['value']:.4g} +- {fmt_std(b)} N m s/rad "
                       "(not better known than from the data sheet)")
    return {"activate": not reasons, "reasons": reasons}


def _keep_prior_where_the_travel_ends(cabin: dict, params: LiftParams, prior_mu: Mapping[str, Sequence[float]]) -> None:
    """An end section of the travel (the lowest or highest rail section the shoes reach, and only part of
    it: the landings end within it) is crossed whole by no trip and slid over by few samples at one end
    of the trips that reach it; where its fit is not precise it is left at the prior, said in its row,
    instead of refusing the whole calibration (an alarm rests on the learned baseline, which learns
    what the prior leaves there). A section the shoes cross end to end must be precise (``verdict``)."""
    geo, m, half = params.cabin_rails, params.motion, params.cabin.shoe_half_spacing
    reach = (m.lowest - half, m.highest + half)
    rows = cabin.get("segments") or []

    def reached(j: int) -> float:
        lo, hi = geo.bottom + j * geo.segment_length, geo.bottom + (j + 1) * geo.segment_length
        return max(0.0, min(hi, reach[1]) - max(lo, reach[0]))

    touched = [r["segment"] for r in rows if reached(r["segment"]) > 0]
    ends = {min(touched), max(touched)} if touched else set()
    for row in rows:
        j = row["segment"]
        part = reached(j)
        if (not row.get("passed") or j not in ends or part >= geo.segment_length - 1e-9
                or precise(row.get("mean"), MU_REL_STD_MAX)):
            continue
        row["identified"] = False
        row["note"] = (f"an end of the travel: its shoes reach {part:.2f} m of its {geo.segment_length:g} m; "
                       f"mu_eq +- {fmt_std(row['mean'])} is not precise, so the prior is kept")
        for rail in ("cabin-left", "cabin-right"):
            cabin["mu"][rail][j] = prior_mu[rail][j]
            cabin["mu_std"][rail][j] = None


# --- the calibration ---------------------------------------------------------------------------------------

def calibrate(logs: Sequence[TripLog], preset_name: str | None = None, prior: Twin | None = None,
              iterations: int = 2) -> Twin:
    """The installation's twin from its commissioning trips; its ``calibration`` holds the fit.

    ``prior`` (default: the preset) supplies the normal forces of the first pass and every value
    the trips do not identify. The returned twin carries the verdict; an inactive one must not
    replace the installation's twin.
    """
    if not logs:
        raise CalibrationError("no trips to calibrate from")
    for log in logs:
        check_commissioning(log)
    if prior is None:
        name = preset_name or logs[0].meta.preset
        if not name:
            raise CalibrationError("no preset: pass one (--preset) or a prior twin")
        prior = nominal_twin(name)
    elif preset_name and preset_name != prior.preset:
        raise CalibrationError(f"the prior twin is of preset {prior.preset!r}, not {preset_name!r}")
    base = prior.params()
    rails0 = prior.rails()
    geo_c, geo_cw = base.cabin_rails, base.counterweight_rails
    n_c, n_cw = int(geo_c.n_segments), int(geo_cw.n_segments)
    prior_mu = {rail: rails0.segment_mu(rail) for rail in RAILS}
    params, mu = base, dict(prior_mu)
    overrides = {g: dict(v) for g, v in prior.overrides.items()}
    history = []
    for it in range(max(1, iterations)):
        rails = RailSet.for_lift(params, prior.fault_list(), mu)
        trips = [prepare_trip(log, prior, params, rails) for log in logs]
        cabin = fit_cabin(trips, n_c, prior_mu, geo_c.segment_length)
        _keep_prior_where_the_travel_ends(cabin, base, prior_mu)
        if cabin.get("fit") is None:
            drive = {}
            break
        g_t = cabin["tension_gain"]
        if not g_t or g_t["std"] is None:  # not identified: the cell's own tolerance (+-1 %)
            g_t = {"value": 1.0, "std": TENSION_GAIN_TOLERANCE / math.sqrt(3)}
        drive = fit_drive(trips, params, g_t["value"], g_t["std"], n_cw, geo_cw.segment_length)
        kt = drive.get("torque_per_logged_ampere") or {}
        drive["voltage"] = fit_voltage(trips, params, kt)
        mu = {**mu, "cabin-left": tuple(cabin["mu"]["cabin-left"]),
              "cabin-right": tuple(cabin["mu"]["cabin-right"])}
        cw_mu = list(prior_mu["cw-left"])
        for row in drive["cw_segments"]:
            if row["mean"]["std"] is not None:
                cw_mu[row["segment"]] = min(max(row["mean"]["value"], 0.0), 1.99)
        mu["cw-left"] = mu["cw-right"] = tuple(cw_mu)
        new = _drive_overrides(base, cabin, drive)
        for g, vals in new.items():
            overrides.setdefault(g, {}).update(vals)
        params = preset(prior.preset).with_overrides(overrides)
        history.append({"iteration": it, "mu_cabin_mean": [row.get("mean", {}).get("value")
                                                           for row in cabin["segments"]]})
    ver = verdict(trips, base, cabin, drive)
    mu_std = dict(cabin.get("mu_std") or {})
    cw_std: list[float | None] = [None] * n_cw
    for row in drive.get("cw_segments", []):
        cw_std[row["segment"]] = row["mean"]["std"]
    mu_std["cw-left"] = mu_std["cw-right"] = cw_std
    record = {
        "created": datetime.now(timezone.utc).isoformat(),
        "source_trips": [{"trip_id": t.trip_id, "load_kg": t.load, "travel_m": t.travel,
                          "directions": t.directions} for t in trips],
        "cabin": {k: v for k, v in cabin.items() if k not in ("mu", "mu_std")},
        "drive": drive, "mu_std": mu_std, "iterations": history, "verdict": ver,
    }
    for rail in RAILS:
        mu[rail] = tuple(min(max(float(m), 0.0), 1.99) for m in mu[rail])
    gains = dict(prior.channel_gains)
    scale = (drive.get("voltage") or {}).get("voltage_scale")
    if scale and scale.get("std") is not None:
        gains.update({"v_q": scale["value"], "v_d": scale["value"]})
    return Twin(prior.preset, overrides, {k: tuple(v) for k, v in mu.items()}, record, prior.faults, gains)


def _drive_overrides(base: LiftParams, cabin: dict, drive: dict) -> dict[str, dict[str, float]]:
    """Parameter overrides of the identified quantities (see the module docstring for what each
    absorbs: flux linkage per logged ampere, counterweight mass with the constant torque)."""
    out: dict[str, dict[str, float]] = {}
    def identified(est: Any) -> TypeGuard[Mapping[str, Any]]:
        return bool(est) and est.get("std") is not None and est["value"] > 0

    kt = drive.get("torque_per_logged_ampere")
    if identified(kt):
        out.setdefault("motor", {})["flux_linkage"] = kt["value"] / (1.5 * base.motor.pole_pairs)
    if identified(drive.get("counterweight_effective_mass")):
        out.setdefault("counterweight", {})["mass"] = drive["counterweight_effective_mass"]["value"]
    if identified(drive.get("rotor_inertia")):
        out.setdefault("machine", {})["rotor_inertia"] = drive["rotor_inertia"]["value"]
    if identified(drive.get("bearing_damping")):
        out.setdefault("machine", {})["bearing_damping"] = drive["bearing_damping"]["value"]
    if identified(cabin.get("cabin_mass")):
        out.setdefault("cabin", {})["mass"] = cabin["cabin_mass"]["value"]
    volt = drive.get("voltage") or {}
    if identified(volt.get("voltage_scale")):
        for key, name in (("resistance", "resistance"), ("inductance_q", "inductance_q"),
                          ("inductance_d", "inductance_d")):
            # i_d stays near zero under field orientation, so L_d is seen barely or not at all; a
            # value not known to 5 % would make the twin's current loop arbitrarily stiff
            if identified(volt.get(key)) and precise(volt.get(key), 0.05):
                out.setdefault("motor", {})[name] = volt[key]["value"]
    return out
