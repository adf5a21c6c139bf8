"""A learned baseline per installation, direction and cell (a height bin passed in one way, at speed,
accelerating, decelerating or slowly: :mod:`liftcore.monitoring.coverage`): what this lift's deviation
normally is there.

Why. The deviation (estimated minus twin-predicted friction) of a real lift is never zero: its own
friction, its joints and whatever calibration leaves give every bin a normal value and a normal
trip-to-trip spread, different on every lift. An absolute newton threshold is therefore either too
tight for one lift or too loose for another. Instead each bin learns its centre and spread from the
installation's first healthy trips, and alarms fire on the *standardized* deviation
``z = (deviation - centre) / spread``: a change relative to what this lift does.

* Learning is robust: the centre is the median and the spread 1.4826 x the median absolute deviation
  (the standard deviation for Gaussian scatter, insensitive to a few outlier trips), floored at
  ``spread_floor_n`` so that a bin that happened to be very steady does not alarm on noise.
* After learning, the baseline follows slow changes (seasons, rope stretch) by an exponentially
  weighted update with a small weight, and only from bins that are within ``adapt_limit`` spreads:
  a developing defect is not learned away, since its bins stop adapting as soon as they stand out.
* The alarm rules then run on z, with the thresholds in spreads (:func:`liftcore.monitoring.alarm_rules.evaluate_alarms`:
  k of the last n trips over ``z_threshold`` and a CUSUM for slow growth), after the trip's own
  uniform offset from the baseline is taken out (:meth:`Baseline.level`). The analysis already
  takes each trip's load level out of its profile (``liftcore.analysis.load_level``), but on its
  own: against zero, with a lift's normal profile (a few N of structure) as the scatter, so a wide
  defect still pulls it (a bench joint's response spans a third of the travel: -3.4 N on every
  other bin of one drawn lift, 7 spreads there). Against the baseline the healthy bins scatter by
  their spreads only, and a defect's bins get no weight: the offset is the level's error alone,
  and what remains is local, which is what an alarm is about. (A uniform change of the friction
  is a KPI's business, not a rail defect's: the fleet ranks by it.)
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from liftcore.monitoring import coverage
from liftcore.monitoring.alarm_rules import cusum_update

MAD_TO_SIGMA = 1.4826  # the MAD of a normal distribution is 0.6745 sigma
LEVEL_BIWEIGHT = 4.685  # Tukey's constant for a trip's level against the baseline, in spreads (95 % efficient)
#: fewer learned bins travelled than this: no level is taken out. A trip's level is a robust mean over
#: its bins, and a short trip's bins are mostly within one joint's reach: a level taken from them takes
#: the joint's change in, and the trip's other bins then show the opposite change (a ghost alarm of
#: the other sign beside the joint, seen on a drawn test bench from one-floor trips, whose seven judged
#: bins lie within a joint's 0.31 m reach). Twenty bins: the bench's 1 m, the mid-rise's 5 m of travel.
LEVEL_MIN_BINS = 20
#: a cell is judged against at least this share of the median learned spread of its motion class
#: (:attr:`Baseline.judged_spread`), once that many cells of the class have learned
POOLED_SPREAD_FRACTION = 0.5
POOLED_MIN_CELLS = 10


@dataclass(frozen=True)
class BaselineRule:
    """How a baseline is learned and kept, and when its standardized deviation alarms."""

    learn_trips: int = 10
    spread_floor_n: float = 0.5
    adapt_weight: float = 0.02
    adapt_limit: float = 3.0
    z_threshold: float = 7.0
    k: int = 3
    n: int = 5
    cusum_slack: float | None = 2.0
    cusum_limit: float | None = 30.0
    #: z beyond this (spreads) counts as this much in the CUSUM: one wild trip alone never fires it
    cusum_clip: float | None = 18.0
    #: the smallest change on the rail (N per shoe level) an alarm is raised for: below what a moved joint
    #: a technician could act on gives (0.1 mm: about 7 N on the mid-rise, 2.5 N on the bench), above
    #: the slow drifts a CUSUM of a steady bin can gather (a baseline that lags a season: about 1 N)
    min_change_n: float = 2.0

    def problems(self) -> list[dict[str, str]]:
        """What makes this rule unusable (it could never fire, or fires on anything); empty when fine."""
        out = []

        def bad(name: str, message: str) -> None:
            out.append({"field": name, "message": message})

        if self.learn_trips < 3:
            bad("learn_trips", "learning needs at least 3 trips to estimate a spread")
        if not self.spread_floor_n > 0:
            bad("spread_floor_n", "a spread floor of 0 N makes any noise an infinite deviation")
        if not 0 <= self.adapt_weight < 1:
            bad("adapt_weight", "must be in [0, 1)")
        if not self.adapt_limit > 0:
            bad("adapt_limit", "must be > 0 spreads")
        if not self.z_threshold > 0:
            bad("z_threshold", "must be > 0 spreads")
        if not 1 <= self.k <= self.n:
            bad("k", f"k = {self.k} of n = {self.n} trips can never fire (need 1 <= k <= n)")
        if (self.cusum_slack is None) != (self.cusum_limit is None):
            bad("cusum_limit", "give both cusum_slack and cusum_limit, or neither")
        elif (self.cusum_limit is not None and self.cusum_slack is not None
              and not (self.cusum_limit > 0 and self.cusum_slack >= 0)):
            bad("cusum_limit", "the CUSUM needs slack >= 0 and limit > 0 (in spreads)")
        if self.cusum_clip is not None and self.cusum_slack is not None and not self.cusum_clip > self.cusum_slack:
            bad("cusum_clip", "a CUSUM clipped at or below its slack can never grow")
        if not self.min_change_n >= 0:
            bad("min_change_n", "must be >= 0 N")
        return out


@dataclass(frozen=True)
class Baseline:
    """Centre, load slope and spread (N) per *cell* of one installation and direction: a car-height bin
    passed in one way (:mod:`liftcore.monitoring.coverage`: at speed, accelerating, decelerating or
    slowly). Cell ``c * n_bins + i`` is bin i in motion class c; a baseline of one class is one cell
    per bin. A trip's deviation is laid out on the cells by ``coverage.cell_row``.

    The normal deviation of a cell depends on the load: the friction is a small residual of the drive
    force that carries the load imbalance, so a drive parameter that differs from the model by a
    little shows up in proportion to the imbalance. Each cell therefore learns ``centre + slope * (x -
    0.5)`` with x the trip's load as a fraction of the rated load (when the learning trips' loads vary
    enough to tell; else the slope is 0). A trip of unknown load is judged at x = 0.5.

    Each cell learns on its own: trips cover different parts of the shaft in different ways, so a
    cell is learned once ``learn_trips`` trips have passed it (``count``); until then its centre and
    spread are NaN (no alarm there yet: a cell few trips have passed is never judged with another's
    spread) and its values wait in ``pending`` (cell -> ((value, load), ...)).

    What the rules read is kept per *bin*, whatever cell a trip passed it in: a trip's z there is
    already relative to its own cell, so every visit of a bin is evidence of the same kind. The
    two-sided CUSUM of z (``cusum_pos``, ``cusum_neg``), and the bin's last visits: their z
    (``recent``, oldest first, NaN where fewer), their change in N (``recent_change``: deviation -
    expected - level) and the trips they came from (``recent_trips``, -1: none). The k-of-n rule
    counts a bin's own last n visits, so a place that few trips pass is judged on the trips that
    passed it, not on the direction's last n trips, most of which went elsewhere."""

    edges: np.ndarray
    centre: np.ndarray
    spread: np.ndarray
    count: np.ndarray
    slope: np.ndarray | None = None
    # per bin: the two-sided CUSUM of z over the trips so far (recursive, so no history is re-read)
    cusum_pos: np.ndarray | None = None
    cusum_neg: np.ndarray | None = None
    pending: dict[int, tuple[tuple[float, float], ...]] = field(default_factory=dict)
    recent: np.ndarray | None = None
    recent_change: np.ndarray | None = None
    recent_trips: np.ndarray | None = None

    def __post_init__(self) -> None:
        nb = self.edges.size - 1
        n = self.centre.size
        if nb < 1 or n % nb or not n:
            raise ValueError(f"baseline: {n} cells do not tile {nb} bins")
        if self.slope is None:
            object.__setattr__(self, "slope", np.zeros(n))
        for name in ("cusum_pos", "cusum_neg"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros(nb))
        recent = np.full((0, nb), np.nan) if self.recent is None else self.recent
        object.__setattr__(self, "recent", recent)
        if self.recent_change is None:
            object.__setattr__(self, "recent_change", np.full(recent.shape, np.nan))
        if self.recent_trips is None:
            object.__setattr__(self, "recent_trips", np.full(recent.shape, -1, dtype=np.int64))

    @property
    def n_bins(self) -> int:
        return self.edges.size - 1

    @property
    def n_classes(self) -> int:
        return self.centre.size // self.n_bins

    @property
    def learned(self) -> np.ndarray:
        """Per cell: learned (it has a centre and a spread)."""
        return np.isfinite(self.centre)

    def per_bin(self, cells) -> np.ndarray:
        """Per bin, whether any of its cells is true."""
        return np.asarray(np.asarray(cells, dtype=bool).reshape(self.n_classes, self.n_bins).any(axis=0))

    @property
    def learning(self) -> bool:
        """Some bin that trips have travelled has no learned cell yet (or nothing was travelled)."""
        travelled = self.per_bin(self.count > 0)
        return not travelled.any() or bool(np.any(travelled & ~self.per_bin(self.learned)))

    @functools.cached_property
    def judged_spread(self) -> np.ndarray:
        """The spread a trip is judged against, per cell: the learned one, raised to
        ``POOLED_SPREAD_FRACTION`` of the median learned spread of the cells passed the same way
        (the motion class) once at least ``POOLED_MIN_CELLS`` of them have learned.

        Why. A cell learns its spread from ``learn_trips`` values (ten by default); a robust spread
        from ten values is itself uncertain by about a third (the MAD's efficiency), so among a lift's
        hundreds of cells some learn a spread well below what the trip-to-trip scatter there is, and a
        deviation of a few true spreads then reads as seven of the learned ones. The floor
        ``spread_floor_n`` is one number for every lift, set on the bench's forces; the pooled floor is
        this lift's own (its cells' typical scatter, whatever its forces and sensors), and only lifts a
        spread that is implausibly small for the lift it belongs to. Computed once per baseline (a
        trip's z, level and update read it several times; a baseline is never changed in place)."""
        spread = self.spread
        nb = self.n_bins
        out = spread.copy()
        for c in range(self.n_classes):
            cells = spread[c * nb:(c + 1) * nb]
            learned = cells[np.isfinite(cells)]
            if learned.size >= POOLED_MIN_CELLS:
                floor = POOLED_SPREAD_FRACTION * float(np.median(learned))
                out[c * nb:(c + 1) * nb] = np.where(np.isfinite(cells), np.maximum(cells, floor), cells)
        return out

    def expected(self, load_fraction=None) -> np.ndarray:
        """The normal deviation per cell at this load (a fraction of rated; one value, or one per row)."""
        assert self.slope is not None  # __post_init__ has filled it
        x = np.asarray(0.5 if load_fraction is None else load_fraction, dtype=float)
        x = np.where(np.isfinite(x), x, 0.5)
        return self.centre + self.slope * (x[..., None] - 0.5) if x.ndim else self.centre + self.slope * (x - 0.5)

    def standardize(self, deviation, load_fraction=None) -> np.ndarray:
        """z per cell (rows: trips when ``deviation`` is 2-D); NaN where the trip or the baseline has no value."""
        d = np.asarray(deviation, dtype=float)
        with np.errstate(invalid="ignore", divide="ignore"):
            return (d - self.expected(load_fraction)) / self.judged_spread

    def level(self, deviation, load_fraction=None) -> np.ndarray:
        """Each trip's (row's) uniform offset (N) from the expected deviation: a robust mean of
        ``deviation - expected`` over the learned cells it passed, Tukey's biweight in units of
        each cell's spread (``LEVEL_BIWEIGHT``), from the median; 0 with fewer than
        ``LEVEL_MIN_BINS`` cells. A 1-D deviation gives a 0-d array."""
        from liftcore.monitoring.kernels import biweight_levels

        d = np.asarray(deviation, dtype=float)
        r = np.ascontiguousarray(np.atleast_2d(d - self.expected(load_fraction)))
        out = biweight_levels(r, np.ascontiguousarray(self.judged_spread, dtype=float), LEVEL_BIWEIGHT,
                              LEVEL_MIN_BINS, 50)
        return out if d.ndim > 1 else out.reshape(())

    def z(self, deviation, load_fraction=None) -> np.ndarray:
        """What the alarm rules read: :meth:`standardize` after the trip's :meth:`level` is taken out."""
        d = np.asarray(deviation, dtype=float)
        level = self.level(d, load_fraction)
        with np.errstate(invalid="ignore", divide="ignore"):
            return (d - self.expected(load_fraction) - (level[:, None] if d.ndim > 1 else level)) / self.judged_spread

    def bin_z(self, deviation, load_fraction=None) -> tuple[np.ndarray, np.ndarray]:
        """One trip's z (:meth:`z`) and change in N (deviation - expected - level) per *bin*: a trip
        passes a bin in one way, so each bin has at most one cell's value (NaN: none, or its cell
        is not learned)."""
        d = np.asarray(deviation, dtype=float)
        level = self.level(d, load_fraction)
        with np.errstate(invalid="ignore"):
            change = d - self.expected(load_fraction) - level
            z = change / self.judged_spread
        return coverage.bin_values(z, self.n_bins), coverage.bin_values(change, self.n_bins)

    def recent_window(self, n: int, z=None, change=None, trip: int | None = None) -> tuple[np.ndarray, ...]:
        """Per bin, the z, the change (N) and the trips of its last ``n`` visits (rows oldest first),
        with one more trip's (NaN where it did not pass) as the newest visit when given."""
        assert self.recent is not None and self.recent_change is not None and self.recent_trips is not None
        rows = (_fit_rows(self.recent, n, np.nan), _fit_rows(self.recent_change, n, np.nan),
                _fit_rows(self.recent_trips, n, -1))
        if z is None:
            return rows
        return _push(rows, np.asarray(z, dtype=float), (z, change, -1 if trip is None else int(trip)))

    def to_dict(self) -> dict[str, Any]:
        assert self.recent is not None and self.recent_change is not None and self.recent_trips is not None

        def clean(a):  # JSON has no NaN: None (tolist, then a comparison per element: x != x is NaN)
            return [None if x != x or x in (np.inf, -np.inf) else x for x in np.asarray(a, dtype=float).tolist()]

        return {"edges": clean(self.edges), "classes": self.n_classes,
                "centre": clean(self.centre), "slope": clean(self.slope),
                "cusum_pos": clean(self.cusum_pos), "cusum_neg": clean(self.cusum_neg),
                "spread": clean(self.spread), "count": [int(c) for c in self.count],
                "pending": [[int(c), [[float(v), float(x)] for v, x in vals]] for c, vals in sorted(self.pending.items())],
                "recent": [clean(r) for r in self.recent], "recent_change": [clean(r) for r in self.recent_change],
                "recent_trips": self.recent_trips.astype(int).tolist(),
                "learning": self.learning, "learned_bins": int(self.per_bin(self.learned).sum()),
                "travelled_bins": int(self.per_bin(self.count > 0).sum()),
                "learned_cells": int(self.learned.sum()), "travelled_cells": int((self.count > 0).sum())}

    @classmethod
    def from_dict(cls, d: dict[str, Any], n_classes: int | None = None) -> "Baseline":
        """The stored form back; with ``n_classes``, laid out on that many motion classes (a baseline
        stored before it knew how a bin was passed, one cell per bin, becomes the ``cruise`` cells:
        what most of its trips were, learned as it was; the other classes learn anew)."""
        def arr(a):
            return np.array(a, dtype=float)  # None -> NaN

        nb = len(d["edges"]) - 1
        centre = arr(d["centre"])
        n = centre.size
        slope = np.nan_to_num(arr(d["slope"])) if "slope" in d else np.zeros(n)
        cp = np.nan_to_num(arr(d["cusum_pos"])) if "cusum_pos" in d else np.zeros(nb)
        cn = np.nan_to_num(arr(d["cusum_neg"])) if "cusum_neg" in d else np.zeros(nb)
        count = np.asarray(d["count"], dtype=int)
        if "pending" in d:
            pending = {int(c): tuple((float(v), float(x)) for v, x in vals) for c, vals in d["pending"]}
        else:  # the stored form before cells: a history of rows until every travelled bin was learned
            history = np.array(d.get("history") or [], dtype=float).reshape(-1, n)
            loads = arr(d["history_load"]) if "history_load" in d else np.full(len(history), 0.5)
            pending = {}
            for c in np.flatnonzero(~np.isfinite(centre) & (count > 0)):
                ok = np.isfinite(history[:, c])
                if ok.any():
                    pending[int(c)] = tuple(zip(history[ok, c].tolist(), loads[ok].tolist()))
        recent = np.array(d["recent"], dtype=float).reshape(-1, nb) if d.get("recent") else None
        change = np.array(d["recent_change"], dtype=float).reshape(-1, nb) if d.get("recent_change") else None
        trips = np.array(d["recent_trips"], dtype=np.int64).reshape(-1, nb) if d.get("recent_trips") else None
        b = cls(arr(d["edges"]), centre, arr(d["spread"]), count, slope, cp, cn, pending, recent, change, trips)
        return b if n_classes is None else with_classes(b, n_classes)


def _fit_rows(a: np.ndarray, n: int, fill) -> np.ndarray:
    """The last ``n`` rows of ``a`` (padded with ``fill`` at the top when it has fewer)."""
    if len(a) >= n:
        return a[len(a) - n:].copy()
    pad = np.full((n - len(a), a.shape[1]), fill, dtype=a.dtype)
    return np.vstack([pad, a])


def _push(rows: tuple[np.ndarray, ...], visited: np.ndarray, new: tuple) -> tuple[np.ndarray, ...]:
    """Each bin the trip passed (finite ``visited``) shifts its column of every array in ``rows`` up
    by one visit and takes the trip's value (``new``: one per array, per bin or one number) last."""
    out = tuple(a.copy() for a in rows)
    if not len(out[0]):
        return out
    idx = np.flatnonzero(np.isfinite(visited))
    for a, value in zip(out, new):
        a[:-1, idx] = a[1:, idx]
        a[-1, idx] = np.asarray(value)[idx] if np.ndim(value) else value
    return out


def with_classes(b: Baseline, n_classes: int) -> Baseline:
    """``b`` laid out on ``n_classes`` motion classes: a one-class baseline's cells become class 0
    (``cruise``), the others empty. Raises ValueError for any other mismatch."""
    if b.n_classes == n_classes:
        return b
    if b.n_classes != 1:
        raise ValueError(f"baseline: stored with {b.n_classes} motion classes, {n_classes} asked for")
    assert b.slope is not None
    extra = (n_classes - 1) * b.n_bins

    def grow(a, fill):
        return np.r_[a, np.full(extra, fill, dtype=np.asarray(a).dtype)]

    return Baseline(b.edges, grow(b.centre, np.nan), grow(b.spread, np.nan), grow(b.count, 0), grow(b.slope, 0.0),
                    b.cusum_pos, b.cusum_neg, dict(b.pending), b.recent, b.recent_change, b.recent_trips)


def empty(edges, n_classes: int = 1) -> Baseline:
    edges = np.asarray(edges, dtype=float)
    n = (edges.size - 1) * int(n_classes)
    return Baseline(edges, np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, dtype=int), np.zeros(n))


MIN_LOAD_SPREAD = 0.15  # std of the learning trips' load fractions below which no slope is fitted


#: the share of a cell's learning values its spread may ignore (a bad log in ten), and the RMS of a
#: normal variable within that share's quantile of |u| (1.645), which makes the trimmed RMS a sigma
TRIM_SHARE = 0.1
TRIMMED_RMS = 0.7893


def robust_spread(r) -> float:
    """The trip-to-trip spread of residuals ``r``: the larger of 1.4826 x their MAD and their RMS with
    the largest ``TRIM_SHARE`` left out (scaled to a sigma). The MAD alone is robust to a few bad
    logs but also to a real sub-population: where six of ten trips agree within 0.5 N and four sit
    4 N above (trips that pass a bin in the same way but differ in something else), it learns the
    six and the four stand out by 8 spreads on every later trip; the trimmed RMS sees them, and
    still ignores one wild value in ten."""
    r = np.asarray(r, dtype=float)
    if r.size == 0:
        return 0.0
    mad = MAD_TO_SIGMA * float(np.median(np.abs(r - np.median(r))))
    d2 = np.sort((r - np.median(r)) ** 2)
    kept = d2[:max(1, r.size - math.ceil(TRIM_SHARE * r.size))]
    return max(mad, float(np.sqrt(np.mean(kept))) / TRIMMED_RMS)


def fit_bin(y, x, floor: float) -> tuple[float, float, float]:
    """Centre (at x = 0.5), slope and spread of one cell from its values ``y`` at load fractions ``x``.

    Least squares in two passes: values beyond 4 robust spreads of the first fit (a bad log) are
    dropped before the second; the spread is :func:`robust_spread` of the residuals, scaled up for the
    degrees of freedom the fit used (a spread from ten trips is itself uncertain), and floored."""
    ok = np.isfinite(y) & np.isfinite(x)
    y, x = y[ok], x[ok]
    with_slope = y.size >= 5 and np.std(x) >= MIN_LOAD_SPREAD
    keep = np.ones(y.size, dtype=bool)
    for _ in range(2):
        if with_slope:
            A = np.c_[np.ones(keep.sum()), x[keep] - 0.5]
            (c, m), *_ = np.linalg.lstsq(A, y[keep], rcond=None)
        else:
            c, m = float(np.median(y[keep])), 0.0
        r = y - (c + m * (x - 0.5))
        sd = robust_spread(r[keep])
        keep = np.abs(r) <= 4 * max(sd, floor)
    p = 2 if with_slope else 1
    n = int(keep.sum())
    sd *= np.sqrt(n / max(n - p, 1))
    return float(c), float(m), max(sd, floor)


def learn(deviations, edges, rule: BaselineRule, load_fractions=None) -> Baseline:
    """A baseline from healthy trips' deviations at once (rows: trips, columns: cells, a multiple of
    the bins; NaN where not passed): the same as feeding them one by one to :func:`update`."""
    rows = np.atleast_2d(np.asarray(deviations, dtype=float))
    loads = [None] * len(rows) if load_fractions is None else list(load_fractions)
    nb = np.asarray(edges).size - 1
    b = empty(edges, rows.shape[1] // nb if nb else 1)
    for row, x in zip(rows, loads):
        b = update(b, row, rule, x)
    return b


def forget_bins(b: Baseline, bins) -> Baseline:
    """``b`` with the bins of the per-bin mask ``bins`` unlearned in every motion class (no centre,
    spread, slope, pending values, CUSUM or recent visits): they learn again from the next trips, as
    after a repair there, while every other bin keeps what it has learned."""
    mask = np.asarray(bins, dtype=bool)
    if mask.shape != (b.n_bins,):
        raise ValueError(f"forget_bins: a mask of {mask.shape} for {b.n_bins} bins")
    assert b.slope is not None and b.cusum_pos is not None and b.cusum_neg is not None
    assert b.recent is not None and b.recent_change is not None and b.recent_trips is not None
    cells = np.tile(mask, b.n_classes)
    centre, spread, slope, count = b.centre.copy(), b.spread.copy(), b.slope.copy(), b.count.copy()
    centre[cells], spread[cells], slope[cells], count[cells] = np.nan, np.nan, 0.0, 0
    cp, cn = b.cusum_pos.copy(), b.cusum_neg.copy()
    cp[mask] = cn[mask] = 0.0
    recent, change, trips = b.recent.copy(), b.recent_change.copy(), b.recent_trips.copy()
    recent[:, mask], change[:, mask], trips[:, mask] = np.nan, np.nan, -1
    pending = {c: v for c, v in b.pending.items() if not cells[c]}
    return Baseline(b.edges, centre, spread, count, slope, cp, cn, pending, recent, change, trips)


def update(baseline: Baseline, deviation, rule: BaselineRule, load_fraction: float | None = None,
           trip: int | None = None) -> Baseline:
    """The baseline after one more trip (``deviation`` on the cells: ``coverage.cell_row``).

    A cell still learning collects the value and, at ``learn_trips`` values, fits its centre, load
    slope and spread to them (:func:`fit_bin`). A learned cell adapts its centre and spread slowly
    (weight ``adapt_weight``), and only when the trip is within ``adapt_limit`` spreads of it, so a
    growing defect is not absorbed. The trip's z (as the rules read it, against the baseline before
    this trip) joins each passed cell's recent visits (``trip`` names it there) and its CUSUM."""
    d = np.asarray(deviation, dtype=float)
    b = baseline
    if d.size != b.centre.size:
        raise ValueError(f"update: deviation has {d.size} cells, the baseline {b.centre.size}")
    x = 0.5 if load_fraction is None or not np.isfinite(load_fraction) else float(load_fraction)
    seen = np.isfinite(d)
    learned = b.learned
    count = b.count + seen
    # __post_init__ has filled the fields a caller may leave None
    assert b.slope is not None and b.cusum_pos is not None and b.cusum_neg is not None
    centre, spread, slope = b.centre.copy(), b.spread.copy(), b.slope.copy()
    pending = dict(b.pending)
    for i in np.flatnonzero(seen & ~learned):
        values = (pending.get(int(i), ()) + ((float(d[i]), x),))[-rule.learn_trips:]
        if len(values) >= rule.learn_trips:
            y, loads = np.array(values, dtype=float).T
            centre[i], slope[i], spread[i] = fit_bin(y, loads, rule.spread_floor_n)
            pending.pop(int(i), None)
        else:
            pending[int(i)] = values
    z_bins, change = b.bin_z(d, x)  # as the rules read it: the level out
    adapt = learned & seen & (np.abs(b.standardize(d, x)) <= rule.adapt_limit)
    w = rule.adapt_weight
    resid = d - b.expected(x)
    centre[adapt] = b.centre[adapt] + w * resid[adapt]
    spread[adapt] = np.maximum(np.sqrt((1 - w) * b.spread[adapt] ** 2 + w * resid[adapt] ** 2),
                               rule.spread_floor_n)
    if rule.cusum_slack is not None:
        pos, neg = cusum_step(b, z_bins, rule.cusum_slack, rule.cusum_clip)
    else:
        pos, neg = b.cusum_pos, b.cusum_neg
    recent, recent_change, trips = b.recent_window(rule.n, z_bins, change, trip)
    return Baseline(b.edges, centre, spread, count, slope, pos, neg, pending, recent, recent_change, trips)


def _seen_bins(centres, half, shoe_offsets, lo: float, hi: float) -> np.ndarray:
    """The car bins whose shoe levels see some of the rail between ``lo`` and ``hi``."""
    seen = np.zeros(centres.size, dtype=bool)
    for off in shoe_offsets:
        seen |= (centres + off >= lo - half) & (centres + off <= hi + half)
    return seen


def departing_bins(base: Baseline, deviation, motion, load_fraction, z: float, min_change_n: float) -> np.ndarray:
    """Per car bin of one trip's direction (``deviation`` and ``motion`` per bin, as the trip's profile
    and ``coverage.motion_of`` give them): judged, and departing from ``base``'s normal by more than
    ``z`` judged spreads and ``min_change_n`` (N) once the trip's level is out (the z and the change the
    alarm rules read, :meth:`Baseline.bin_z`), or passed in a cell that is not learned, where nothing
    vouches for the value. The bins where a defect may be a change rather than the lift's normal."""
    d = np.asarray(deviation, dtype=float)
    m = np.asarray(motion)
    z_bins, change = base.bin_z(coverage.cell_row(d, m, base.n_classes), load_fraction)
    with np.errstate(invalid="ignore"):
        normal = (np.abs(z_bins) <= z) | (np.abs(change) < min_change_n)  # NaN (not learned): not normal
    return coverage.judged(m) & np.isfinite(d) & ~normal


def departs(defect, departing: np.ndarray, edges, shoe_offsets) -> bool:
    """Whether a rail ``defect`` (``rail_defects.Defect``) rests on some ``departing`` car bin: one whose
    shoe levels saw the rail between its ``height_lo`` and ``height_hi``."""
    e = np.asarray(edges, dtype=float)
    seen = _seen_bins(0.5 * (e[:-1] + e[1:]), 0.5 * float(e[1] - e[0]), shoe_offsets, defect.height_lo, defect.height_hi)
    return bool(np.any(seen & np.asarray(departing, dtype=bool)))


#: relearning from stored trips reads this many times ``learn_trips`` of the latest: the cells that
#: few trips pass (a landing's accelerating cells, inspection travel) need many trips to be learned
RELEARN_TRIPS_FACTOR = 20


def cusum_step(b: Baseline, z, slack: float, clip: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The CUSUM after one more trip's z per bin (:meth:`Baseline.bin_z`): S+ = max(0, S+ + z - slack),
    S- = max(0, S- - z - slack); bins the trip did not pass (or not in a learned cell) keep theirs. With ``clip``, z is limited to
    +-clip first (:attr:`BaselineRule.cusum_clip`): one wild trip alone cannot fire it."""
    z = np.asarray(z, dtype=float)
    if clip is not None:
        z = np.clip(z, -clip, clip)
    return cusum_update(b.cusum_pos, b.cusum_neg, z, slack)


@dataclass(frozen=True)
class Finding:
    """One defect the baseline rule finds in one direction: where on the rail (a
    :class:`liftcore.monitoring.rail_defects.Defect` without a mm fit), the rules that fired there, the change in
    baseline spreads, the trips (keys, as given to :func:`update`) whose visits there were over the
    rule's level, and how many recent visits of its cells the change rests on."""

    defect: Any
    rules: tuple[str, ...]
    spreads: float
    trips: tuple[int, ...]
    visits: int


@dataclass(frozen=True)
class Evidence:
    """What the rules read of one direction's bins after one more trip (:func:`evidence`): the bins'
    last n visits (z, change in N, trip keys: rows oldest first), which visits are over the level,
    which bins fire a rule on their own (``k_fired``, ``c_fired``), and ``halfway``: per bin, the
    sign of the resisting friction's change where a rule is at least half-way to firing (k - 1 of n
    visits over the level, or a CUSUM at half its limit), else 0. A joint changes the rail both
    directions pass: half-way evidence at the same rail height in both is one change seen twice."""

    window: np.ndarray
    changes: np.ndarray
    trips: np.ndarray
    over: np.ndarray
    k_fired: np.ndarray
    c_fired: np.ndarray
    halfway: np.ndarray


def evidence(base: Baseline, deviation, load_fraction, rule: BaselineRule, direction: str,
             trip: int | None = None) -> Evidence:
    """The rules' reading of ``base``'s bins with one more trip's ``deviation`` on its cells (None: the
    visits so far), as :func:`find_changes` describes."""
    from liftcore.monitoring.rail_defects import RESISTANCE_SIGN

    nb = base.n_bins
    assert base.cusum_pos is not None and base.cusum_neg is not None  # __post_init__ has filled them
    z_now = change_now = None
    if deviation is not None:
        z_now, change_now = base.bin_z(np.asarray(deviation, dtype=float), load_fraction)
    window, changes, trips = base.recent_window(rule.n, z_now, change_now, trip)
    with np.errstate(invalid="ignore"):
        over = np.abs(window) > rule.z_threshold
    n_over = over.sum(axis=0)
    k_fired = n_over >= rule.k
    c_fired = np.zeros(nb, dtype=bool)
    sign = np.zeros(nb)
    if rule.k > 1:
        with np.errstate(invalid="ignore"):
            sign = np.where(n_over >= rule.k - 1, np.sign(np.where(over, window, 0.0).sum(axis=0)), 0.0)
    if rule.cusum_limit is not None and rule.cusum_slack is not None:
        pos, neg = (cusum_step(base, z_now, rule.cusum_slack, rule.cusum_clip) if z_now is not None
                    else (base.cusum_pos, base.cusum_neg))
        c_fired = np.maximum(pos, neg) > rule.cusum_limit
        half = 0.5 * rule.cusum_limit
        sign = np.where(sign != 0, sign, np.where(np.maximum(pos, neg) >= half, np.where(pos >= neg, 1.0, -1.0), 0.0))
    return Evidence(window, changes, trips, over, k_fired, c_fired, (RESISTANCE_SIGN[direction] * sign).astype(np.int8))


def seen_twice(this: Evidence, other: Evidence, edges, shoe_offsets, reach: float) -> np.ndarray:
    """Per bin of ``this`` direction: half-way evidence (:attr:`Evidence.halfway`) that the ``other``
    direction also has, of the same sign, at a rail height within ``reach`` (m: what one moved joint
    changes either side of it) plus half a bin of one that this bin's shoe levels see."""
    from liftcore.monitoring import binning

    centres = binning.bin_centres(edges)
    half = 0.5 * float(np.max(np.diff(edges)))
    out = np.zeros(centres.size, dtype=bool)
    offsets = np.asarray(shoe_offsets, dtype=float)
    for sign in (-1, 1):
        mine, theirs = np.flatnonzero(this.halfway == sign), np.flatnonzero(other.halfway == sign)
        if not mine.size or not theirs.size:
            continue
        rail_mine = (centres[mine][:, None] + offsets[None, :]).reshape(mine.size, -1)
        rail_theirs = (centres[theirs][:, None] + offsets[None, :]).ravel()
        gap = np.abs(rail_mine[:, :, None] - rail_theirs[None, None, :]).min(axis=(1, 2))
        out[mine[gap <= reach + half]] = True
    return out


def find_changes(base: Baseline, deviation, load_fraction, rule: BaselineRule, shoe_offsets, layout,
                 direction: str, trip: int | None = None, other: Evidence | None = None) -> list[Finding]:
    """The baseline rule after one more trip, in one direction: the defects whose cells fire.

    ``deviation`` is the newest trip's deviation on the cells (``coverage.cell_row``; None when it did
    not travel this direction: the rules then read the visits so far), ``load_fraction`` its load,
    ``trip`` its key (keys increase in the order trips are judged: :func:`update`'s).
    The rules run per bin on z = (deviation - expected - the trip's level) / spread, each visit
    against its own cell (:meth:`Baseline.bin_z`): k of the bin's last n visits over ``z_threshold``,
    or its CUSUM (z clipped at ``cusum_clip``) over ``cusum_limit``, or, with ``other`` (the other
    direction's :func:`evidence` after the same trip), half-way to either where the other direction is
    half-way too at the same rail height (:func:`seen_twice`, rule ``both_directions``): trips split
    between the two directions, and a joint that each has seen twice has been seen four times.
    Only the *change*, per bin the mean of its recent visits' (deviation - expected - level), is mapped onto the rail to find where it is (the rail mapping
    assumes a rail healthy almost everywhere: true of a change, not of a real lift's whole normal
    profile), and a rail bin counts where it reaches half the smallest change that fired a bin (one
    joint's change splits over the two shoe levels' car heights and comes back whole).

    A defect whose change is below ``rule.min_change_n`` is not reported. One change, one defect: the
    defects are taken largest first, and each must have firing car bins
    of its own, that its shoe levels see and no larger defect's do (a defect's are those that see its
    rail heights and ``layout.reach`` either side: what a moved joint changes). A ghost the mapping leaves (a
    lobe a shoe spacing away, where one shoe level alone saw the change) sees only the firing bins of
    the change it comes from, and is dropped. This is the service's rule (``app.services.alarms``)
    without its database."""
    from liftcore.monitoring import binning, rail_defects

    edges = base.edges
    nb = base.n_bins
    if not base.learned.any():
        return []
    ev = evidence(base, deviation, load_fraction, rule, direction, trip)
    window, changes, trips, over, k_fired, c_fired = ev.window, ev.changes, ev.trips, ev.over, ev.k_fired, ev.c_fired
    both = seen_twice(ev, other, edges, shoe_offsets, layout.reach) if other is not None else np.zeros(nb, dtype=bool)
    firing = k_fired | c_fired | both
    if not firing.any():
        return []
    # The change is what the bins showed since it was first seen over the level (trip keys increase
    # with the order trips are judged in); a bin with no visit since, or none in a learned cell, is
    # unknown (NaN), not unchanged: where a trip's coverage ends, the zero of an older visit would
    # tell the mapping that the other shoe level saw nothing there, and put the change on the wrong one.
    first = trips[over & firing[None, :] & (trips >= 0)]
    if first.size:
        changes = np.where(trips >= int(first.min()), changes, np.nan)
    with _quiet():
        change = np.nanmean(changes, axis=0)
    fired_change = np.abs(change[firing])
    fired_change = fired_change[np.isfinite(fired_change)]
    threshold = max(0.5 * float(np.min(fired_change)) if fired_change.size else rule.spread_floor_n,
                    rule.spread_floor_n)
    _, found = rail_defects.locate_on_rail(edges, change, shoe_offsets, layout, direction, threshold)
    # one joint's lobes are one defect
    found = rail_defects.merge_nearby(found, rail_defects.mapping_resolution(shoe_offsets, edges), layout)
    centres = binning.bin_centres(edges)
    half = 0.5 * np.diff(edges)
    claimed = np.zeros(nb, dtype=bool)
    out = []
    observed = _observed_rail(edges, change, base.per_bin(base.learned), shoe_offsets)
    for defect in sorted(found, key=lambda d: -abs(d.size_n)):
        if abs(defect.size_n) < rule.min_change_n:
            break  # this and every smaller one: not a change anyone could act on
        seen = _seen_bins(centres, half, shoe_offsets, defect.height_lo, defect.height_hi)
        own = seen & firing & ~claimed
        if not own.any():
            continue  # what fired here is a larger defect's: a ghost of its mapping
        # a moved joint changes the friction over its reach either side: all of that is this defect's
        claimed |= _seen_bins(centres, half, shoe_offsets, defect.height_lo - layout.reach,
                              defect.height_hi + layout.reach) & firing
        if not _interior(defect, observed, layout.reach):
            continue  # not placed yet (the visits since it was seen end beside it), its ghosts with it
        span = seen & firing
        with np.errstate(invalid="ignore"), _quiet():
            spreads = float(np.nanmax(np.abs(np.nanmean(window[:, span], axis=0)), initial=0.0))
        showed = {int(t) for t in trips[:, span][over[:, span]] if t >= 0}
        rules = tuple(sorted(({"k_of_n"} if (k_fired & span).any() else set())
                             | ({"cusum"} if (c_fired & span).any() else set())
                             | ({"both_directions"} if (both & span & ~k_fired & ~c_fired).any() else set())))
        out.append(Finding(defect, rules, spreads, tuple(sorted(showed)), int(np.isfinite(window[:, seen]).sum())))
    return sorted(out, key=lambda f: f.defect.height)


def _observed_rail(edges, change, judgeable, shoe_offsets) -> tuple[float, float, float, float]:
    """The rail the change rests on, and the rail the rules can judge: (lowest, highest) rail height
    that the car bins with a change see through their shoe levels, and the same for the bins with a
    learned cell (``judgeable``; the travel's end bins, where trips start and stop, never are).

    Where the visits since a change was first seen end beside it (trips that stop just short of a
    joint see the start of its change with one shoe level and nothing beyond), the mapping puts the
    change at the end of what they covered: an alarm a bracket's reach from the joint, and a second
    one at the joint once a trip passes it. A defect is placed once the rail a moved joint changes
    (``layout.reach`` either side) is covered, or the coverage ends where what can be judged does."""
    e = np.asarray(edges, dtype=float)
    centres = 0.5 * (e[:-1] + e[1:])
    half = 0.5 * float(np.max(np.diff(e)))
    lo_off, hi_off = float(np.min(shoe_offsets)), float(np.max(shoe_offsets))

    def extent(mask) -> tuple[float, float]:
        c = centres[mask]
        return (float(c.min() + lo_off - half), float(c.max() + hi_off + half)) if c.size else (np.inf, -np.inf)

    return extent(np.isfinite(change)) + extent(np.asarray(judgeable, dtype=bool))


def _interior(defect, observed: tuple[float, float, float, float], reach: float) -> bool:
    """The defect's reach is covered on each side, or the coverage there reaches the travel's end
    (:func:`_observed_rail`)."""
    lo, hi, end_lo, end_hi = observed
    return ((defect.height_lo - reach >= lo or lo <= end_lo)
            and (defect.height_hi + reach <= hi or hi >= end_hi))


class _quiet:
    """np.nanmedian warns on all-NaN columns (bins no trip travelled): they are expected."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)
