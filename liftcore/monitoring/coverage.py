"""What a trip covered, bin by bin, and how: the unit the alarm rules judge.

Why. A bin's normal deviation (estimated minus twin friction) depends on how the car moved through
it, not only on where it is: where the car accelerates or slows down the estimate carries what the
model has wrong about the lift's inertia and drive (a few N on a real lift, the same on every trip
that starts at that landing), where it creeps it carries the low-speed friction, and the bin a trip
starts or stops in holds a fraction of a bin's samples, all of them in the estimator's start or stop
transient. A lift running floor-to-floor trips passes every landing's bins in each of these ways, so a
baseline learned per bin over all of them learns the mixture: its spread is the spread of the most
frequent way (the median absolute deviation is robust to the others) and a trip of a rarer way stands
out by several spreads where nothing changed: the false alarms at the ends of a trip's coverage.

So each trip's bins are classified by the car's motion through them (:data:`MOTION_CLASSES`, from the
bin's mean speed and acceleration, which the analysis records), and the baseline learns each (bin,
motion class) pair, a *cell*, on its own (:mod:`liftcore.monitoring.baseline`): a trip is compared
with the trips that passed the bin the same way. A cell that few trips have passed is not learned and
raises nothing (a refusal to decide, never a guess with another cell's spread). The bins a trip
started or stopped in are not judged at all (:data:`PARTIAL`), and a direction with fewer than
:data:`MIN_JUDGED_BINS` judged bins says nothing about the rail (a re-levelling move, a start's
roll-back): it is stored and labelled "too short to judge", never an error.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: how the car passed a bin: at speed, speeding up, slowing down, or slowly (inspection travel, a
#: re-levelling move, the ends of a short trip's ramps). Speeding up and slowing down are also told
#: apart by the length of the run they belong to (:data:`RAMP_RUNS`): "accelerating" and
#: "decelerating" in a long run, "..._run_1", "_run_2", "_run_4" in a run shorter than 1, 2 or 4 ramp
#: lengths.
MOTION_CLASSES = ("cruise", "accelerating", "decelerating", "slow",
                  "accelerating_run_1", "accelerating_run_2", "accelerating_run_4",
                  "decelerating_run_1", "decelerating_run_2", "decelerating_run_4")
(CRUISE, ACCELERATING, DECELERATING, SLOW, ACCELERATING_1, ACCELERATING_2, ACCELERATING_4,
 DECELERATING_1, DECELERATING_2, DECELERATING_4) = range(len(MOTION_CLASSES))
#: each class in words, for pages and messages
MOTION_LABELS = {"cruise": "at speed", "accelerating": "speeding up", "decelerating": "slowing down", "slow": "slowly",
                 **{f"{kind}_run_{n}": f"{words}, run under {n} ramp length{'s' if n > 1 else ''}"
                    for kind, words in (("accelerating", "speeding up"), ("decelerating", "slowing down"))
                    for n in (1, 2, 4)}}
#: Where the car speeds up or slows down, the estimate carries the rest of the trip: on a lift that
#: differs from its model (one on its preset, a drive not yet calibrated) the bins after a landing
#: deviate by a few N more or less depending on the landing the trip goes to, and those before a
#: landing on the one it came from (on a drawn test bench, +4.4 N at the last bins of trips from one
#: floor away and 0.0 +- 0.2 N from two or more; -3.1, -0.8 and +1.3 N before one landing from
#: three, two and one floors away; -2.7 N after a landing for trips of one floor, +2.4 N for two), each
#: within a few tenths of a N. Judged in one cell, the rarer trips stand out by several spreads where
#: nothing changed (the false alarms at the landings of floor-to-floor trips), and the mixture's
#: spread hides a real change. So a ramp bin's cell is also chosen by the length of its run: the
#: distance from the bin to the far end of the run of bins the trip travelled (for a bin the car slows
#: down in, back to where it started; for one it speeds up in, on to where it stops), in multiples of
#: the lift's ramp length (rated speed^2 / rated acceleration: the run that just reaches rated speed and
#: stops again): under 1, 2 or 4, or more. Bands that double keep the nearest landings (one floor
#: apart) in different cells, where the effect is largest; far ones, where it has faded, share one.
RAMP_RUNS = {ACCELERATING: ((1.0, ACCELERATING_1), (2.0, ACCELERATING_2), (4.0, ACCELERATING_4)),
             DECELERATING: ((1.0, DECELERATING_1), (2.0, DECELERATING_2), (4.0, DECELERATING_4))}
#: a bin the trip did not travel in this direction
NOT_TRAVELLED = -1
#: a bin the trip started or stopped in (the end bins of each travelled run): part of a bin, all of it
#: in the estimator's start or stop transient
PARTIAL = -2
#: a bin's mean acceleration along the travel beyond this fraction of the rated acceleration: accelerating
#: (or decelerating); the ramps of a lift's speed profile reach the rated value, a stop's jerk phases less
ACCELERATION_FRACTION = 0.25
#: a bin passed at less than this fraction of the rated speed (and not accelerating): slow
CRUISE_SPEED_FRACTION = 0.75
#: fewer judged bins than this in a direction: the direction says nothing about the rail
MIN_JUDGED_BINS = 2


@dataclass(frozen=True)
class MotionLimits:
    """The lift's rated speed (m/s) and acceleration (m/s^2): what a bin's motion is measured against."""

    rated_speed: float
    rated_acceleration: float

    @classmethod
    def of(cls, params) -> MotionLimits:
        """From a lift's parameters (``liftcore.physics.params.LiftParams``)."""
        return cls(float(params.motion.rated_speed), float(params.motion.acceleration))


def _run_ends(travelled: np.ndarray) -> np.ndarray:
    """The first and last bin of each run of travelled bins."""
    t = np.asarray(travelled, dtype=bool)
    before = np.r_[False, t[:-1]]
    after = np.r_[t[1:], False]
    return t & (~before | ~after)


def bin_motion(count, speed, acceleration, limits: MotionLimits, edges=None) -> np.ndarray:
    """Per bin, how the trip passed it in one direction: an index into :data:`MOTION_CLASSES`,
    :data:`PARTIAL` for the bins it started or stopped in, :data:`NOT_TRAVELLED` where it did not go.

    ``speed`` and ``acceleration`` are the bins' mean speed and acceleration along the travel
    (``DirectionProfiles.speed``, ``.acceleration``); None (an analysis that did not record them):
    every interior bin counts as passed at speed, as the baseline learned before it knew how.
    ``edges`` (the bins' edges, m) gives each ramp bin's run (:data:`RAMP_RUNS`); None: every ramp
    bin is "accelerating" or "decelerating", as in a long run."""
    c = np.asarray(count, dtype=float)
    travelled = np.isfinite(c) & (c > 0)
    out = np.full(c.shape, NOT_TRAVELLED, dtype=np.int64)
    out[travelled] = CRUISE
    if speed is not None and acceleration is not None:
        v = np.asarray(speed, dtype=float)
        a = np.asarray(acceleration, dtype=float)
        if v.shape != c.shape or a.shape != c.shape:
            raise ValueError(f"bin_motion: speed {v.shape} and acceleration {a.shape} must match count {c.shape}")
        a_lim = ACCELERATION_FRACTION * limits.rated_acceleration
        with np.errstate(invalid="ignore"):
            slow = travelled & ~(v >= CRUISE_SPEED_FRACTION * limits.rated_speed)
            out[slow] = SLOW
            out[travelled & (a > a_lim)] = ACCELERATING
            out[travelled & (a < -a_lim)] = DECELERATING
        if edges is not None:
            _band_ramps(out, travelled, np.asarray(edges, dtype=float), limits)
    out[_run_ends(travelled)] = PARTIAL
    return out


def _band_ramps(out: np.ndarray, travelled: np.ndarray, edges: np.ndarray, limits: MotionLimits) -> None:
    """Give each ramp bin its :data:`RAMP_RUNS` class, in place. A bin's run is the distance from its
    centre to the far end of its run of travelled bins: a trip speeds up near where it starts and
    slows down near where it stops, so the far end is where it stops or started."""
    if edges.size != out.size + 1:
        raise ValueError(f"bin_motion: {edges.size} edges for {out.size} bins")
    ramp = limits.rated_speed ** 2 / limits.rated_acceleration
    centres = 0.5 * (edges[:-1] + edges[1:])
    t = np.r_[False, travelled, False]
    starts = np.flatnonzero(t[1:-1] & ~t[:-2])
    stops = np.flatnonzero(t[1:-1] & ~t[2:])
    for a, b in zip(starts, stops):
        for ramp_class, bands in RAMP_RUNS.items():
            i = a + np.flatnonzero(out[a:b + 1] == ramp_class)
            if not i.size:
                continue
            run = np.maximum(centres[i] - edges[a], edges[b + 1] - centres[i]) / ramp
            for limit, cls in reversed(bands):
                out[i[run < limit]] = cls


def judged(motion) -> np.ndarray:
    """The bins whose deviation the alarm rules judge (travelled, not a start or stop bin)."""
    return np.asarray(motion) >= 0


def says_nothing(motion) -> bool:
    """The direction covers too little to say anything about the rail (fewer than
    :data:`MIN_JUDGED_BINS` judged bins)."""
    return int(judged(motion).sum()) < MIN_JUDGED_BINS


def cell_row(deviation, motion, n_classes: int = len(MOTION_CLASSES)) -> np.ndarray:
    """A trip's per-bin ``deviation`` laid out on the baseline's cells: cell ``c * n_bins + i`` holds
    bin i's value when the trip passed it in motion class c, NaN elsewhere (and for the bins it did
    not judge)."""
    d = np.asarray(deviation, dtype=float)
    m = np.asarray(motion)
    if d.shape != m.shape:
        raise ValueError(f"cell_row: deviation has {d.size} bins, motion {m.size}")
    nb = d.size
    out = np.full(n_classes * nb, np.nan)
    ok = judged(m) & np.isfinite(d) & (m < n_classes)
    idx = np.flatnonzero(ok)
    out[m[idx] * nb + idx] = d[idx]
    return out


def cells_to_judge(deviation, motion, n_classes: int = len(MOTION_CLASSES)) -> np.ndarray:
    """:func:`cell_row` of a direction the rules judge; all NaN when it :func:`says_nothing`."""
    row = cell_row(deviation, motion, n_classes)
    return np.full_like(row, np.nan) if says_nothing(motion) else row


def motion_of(profile, limits: MotionLimits, edges=None) -> np.ndarray:
    """:func:`bin_motion` of one direction's profiles (``DirectionProfiles``, or anything with ``count``,
    ``speed`` and ``acceleration``) on bins ``edges``."""
    return bin_motion(profile.count, getattr(profile, "speed", None), getattr(profile, "acceleration", None), limits,
                      edges)


def bin_values(cells, n_bins: int) -> np.ndarray:
    """Per bin, the mean over its cells' finite values (NaN where none): one value per car height."""
    c = np.asarray(cells, dtype=float).reshape(-1, n_bins)
    ok = np.isfinite(c)
    total = np.where(ok, c, 0.0).sum(axis=0)
    n = ok.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def summary(motion, edges) -> dict[str, Any]:
    """What a direction of a trip covered (for its stored meta and its page): the car heights it
    travelled, the bins judged per motion class, the start/stop bins left out, and whether it covers
    too little to say anything."""
    m = np.asarray(motion)
    e = np.asarray(edges, dtype=float)
    travelled = np.flatnonzero(m != NOT_TRAVELLED)
    out: dict[str, Any] = {"judged_bins": int(judged(m).sum()),
                           "by_motion": {name: int((m == k).sum()) for k, name in enumerate(MOTION_CLASSES)},
                           "start_stop_bins": int((m == PARTIAL).sum())}
    out["car_range_m"] = None if travelled.size == 0 else [float(e[travelled[0]]), float(e[travelled[-1] + 1])]
    out["too_short_to_judge"] = says_nothing(m)
    return out
