"""What-if: a maintenance action (realign a joint, set a segment's mu) on the installation's twin,
and the cabin friction predicted before and after it."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from liftcore.calibration.commissioning import CalibrationError
from liftcore.calibration.preparation import V_MIN_FRACTION
from liftcore.calibration.twin_file import Twin
from liftcore.physics import twin as _twin
from liftcore.physics.rails import RAILS, Fault, RailSet

# --- what-if: a maintenance action on the installation's twin ------------------------------------------------

@dataclass(frozen=True)
class Realign:
    """Re-align the joint at ``height``: remove the twin's misalignments there (on ``rail``, or on
    every rail)."""

    height: float
    rail: str | None = None


@dataclass(frozen=True)
class SetMu:
    """Give one rail segment (0: the bottom one) a new mu_eq (re-lubrication, cleaning, new shoes)."""

    rail: str
    segment: int
    value: float


def parse_action(spec: str) -> Realign | SetMu:
    """``realign:HEIGHT[:RAIL]`` or ``mu:RAIL:SEGMENT:VALUE``."""
    from liftcore.physics.rails import rail_index
    parts = spec.split(":")
    try:
        if parts[0] == "realign" and len(parts) in (2, 3):
            if len(parts) == 3:
                rail_index(parts[2])
            h = float(parts[1])
            if not math.isfinite(h):
                raise ValueError("the height must be finite")
            return Realign(h, parts[2] if len(parts) == 3 else None)
        if parts[0] == "mu" and len(parts) == 4:
            rail_index(parts[1])
            value = float(parts[3])
            if not (0.0 <= value < 2.0):
                raise ValueError(f"mu_eq must be in [0, 2), got {value}")
            return SetMu(parts[1], int(parts[2]), value)
    except ValueError as exc:
        raise ValueError(f"bad action {spec!r}: {exc}") from None
    raise ValueError(f"bad action {spec!r}: expected realign:HEIGHT[:RAIL] or mu:RAIL:SEGMENT:VALUE")


def apply_actions(twin: Twin, actions: Sequence[Realign | SetMu], extra_faults: Sequence[Fault] = ()
                  ) -> tuple[list[Fault], list[Fault], dict[str, tuple[float, ...]]]:
    """(faults before, faults after, mu table after) of the actions on the twin and ``extra_faults``."""
    from liftcore.physics.rails import JointMisalignment
    before = [*twin.fault_list(), *extra_faults]
    after = list(before)
    rails = twin.rails(extra_faults)
    mu = {rail: list(rails.segment_mu(rail)) for rail in RAILS}
    for action in actions:
        if isinstance(action, Realign):
            tol = 0.5 * rails.cabin.segment_length
            hit = [f for f in after if isinstance(f, JointMisalignment) and abs(f.height - action.height) <= tol
                   and (action.rail is None or f.rail == action.rail)]
            if not hit:
                where = f" on {action.rail}" if action.rail else ""
                known = ", ".join(f"{f.rail} at {f.height:g} m" for f in after if isinstance(f, JointMisalignment))
                raise CalibrationError(f"realign: the twin has no misaligned joint near {action.height:g} m{where} "
                                       f"(known misalignments: {known or 'none'}; add one with --fault)")
            after = [f for f in after if f not in hit]
        else:
            n = len(mu[action.rail])
            if not 0 <= action.segment < n:
                raise CalibrationError(f"mu: rail {action.rail} has segments 0..{n - 1}, not {action.segment}")
            mu[action.rail][action.segment] = action.value
    return before, after, {k: tuple(v) for k, v in mu.items()}


def whatif(twin: Twin, actions: Sequence[Realign | SetMu], *, extra_faults: Sequence[Fault] = (),
           load_kg: float = 0.0, rate_hz: float = 500.0, bin_width: float | None = None) -> dict[str, Any]:
    """Predicted cabin friction against height, per direction, before and after the actions.

    The twin runs a full-travel ride up and one down at ``load_kg`` with the twin as it is (its
    faults and ``extra_faults``: what the KPI shows now) and with the actions applied; the result
    has per-bin means of both and their difference, and the largest change with its height.
    """
    from liftcore.monitoring import binning
    params = twin.params()
    before, after, mu_after = apply_actions(twin, actions, extra_faults)
    lo, hi = params.motion.lowest, params.motion.highest
    width = bin_width or (0.1 if hi - lo < 5 else 0.5)
    edges = binning.height_bins(lo, hi, width)
    centres = binning.bin_centres(edges)
    out: dict[str, Any] = {"preset": twin.preset, "load_kg": load_kg, "bin_edges_m": edges.tolist(),
                           "actions": [dataclasses.asdict(a) | {"kind": type(a).__name__} for a in actions],
                           "directions": {}}
    current = {k: tuple(v) for k, v in twin.rails(extra_faults).mu.items()}
    for direction, (h0, h1) in (("up", (lo, hi)), ("down", (hi, lo))):
        w = _twin.speed_reference(params, h0, h1, rate_hz)
        profiles = {}
        for label, faults, mu in (("before", before, current), ("after", after, mu_after)):
            res = _twin.run(params, w, rate_hz, h0, load_kg=load_kg,
                            rails=RailSet.for_lift(params, faults, mu))
            z, v, f = res.outputs["z_cabin"], res.outputs["v_cabin"], res.outputs["f_fric_cabin"]
            mask = np.abs(v) > V_MIN_FRACTION * params.motion.rated_speed
            idx = binning.bin_index(z[mask], edges)
            ok = idx >= 0
            sums = np.bincount(idx[ok], f[mask][ok], minlength=centres.size)
            counts = np.bincount(idx[ok], minlength=centres.size)
            profiles[label] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
        change = profiles["after"] - profiles["before"]
        k = int(np.nanargmax(np.abs(change))) if np.any(np.isfinite(change)) else 0
        out["directions"][direction] = {
            "before_N": [None if not np.isfinite(x) else float(x) for x in profiles["before"]],
            "after_N": [None if not np.isfinite(x) else float(x) for x in profiles["after"]],
            "change_N": [None if not np.isfinite(x) else float(x) for x in change],
            "max_change_N": float(change[k]) if np.isfinite(change[k]) else None,
            "max_change_height_m": float(centres[k]),
            "rms_change_N": float(np.sqrt(np.nanmean(change ** 2))),
        }
    return out
