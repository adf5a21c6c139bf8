"""Synthetic commissioning trips: a drawn or preset lift's round trips at known loads, simulated by
the twin and its sensors (what a calibration is tested on, and what a drawn lift commissions with)."""

from __future__ import annotations

import numpy as np

from liftcore.physics import twin as _twin
from liftcore.physics.params import LiftParams
from liftcore.physics.rails import RailSet
from liftcore.trip.triplog import TripLog

# --- synthetic commissioning trips ------------------------------------------------------------------------

def round_trip_reference(params: LiftParams, rate_hz: float, low: float | None = None,
                         high: float | None = None, pause_s: float = 1.0, t_before: float = 0.5,
                         t_after: float = 0.5) -> np.ndarray:
    """Sheave speed reference of a commissioning round trip: ``low`` to ``high``, a stop of
    ``pause_s``, and back (both directions in one log, at one load)."""
    lo = params.motion.lowest if low is None else low
    hi = params.motion.highest if high is None else high
    up = _twin.speed_reference(params, lo, hi, rate_hz, t_before, pause_s / 2)
    down = _twin.speed_reference(params, hi, lo, rate_hz, pause_s / 2, t_after)
    return np.concatenate([up, down[1:]])


def simulate_commissioning(real: LiftParams, rails: RailSet, load_kg: float, *, trip_id: str,
                           rate_hz: float = 1000.0, w_ref: np.ndarray | None = None,
                           start_height: float | None = None, mismatch=None, seed: int = 0,
                           installation: str | None = None) -> TripLog:
    """A synthetic commissioning trip of the lift ``real`` on ``rails`` (default: a round trip),
    logged through the miscalibrated sensors of ``mismatch`` (a :class:`~liftcore.physics.mismatch.Mismatch`),
    with the preset's sensor noise."""
    from liftcore.physics.sensors import trip_log

    if w_ref is None:
        w_ref = round_trip_reference(real, rate_hz)
        start_height = real.motion.lowest
    h0 = real.motion.lowest if start_height is None else start_height
    res = _twin.run(real, w_ref, rate_hz, h0, load_kg=load_kg, rails=rails)
    log = trip_log(res, trip_id=trip_id, mode="commissioning", seed=seed, faults=rails.faults,
                   installation=installation)
    return mismatch.apply_to_log(log) if mismatch is not None else log
