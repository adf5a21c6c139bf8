"""A learned baseline per installation, height bin and direction: what this lift's deviation normally is.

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

from dataclasses import dataclass
from typing import Any

import numpy as np

from liftcore.monitoring.alarm_rules import cusum_update

MAD_TO_SIGMA = 1.4826  # the MAD of a normal distribution is 0.6745 sigma
LEVEL_BIWEIGHT = 4.685  # Tukey's constant for a trip's level against the baseline, in spreads (95 % efficient)
LEVEL_MIN_BINS = 5  # fewer learned bins travelled than this: no level is taken out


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
        return out


@dataclass(frozen=True)
class Baseline:
    """Centre, load slope and spread per bin (N) of one installation and direction.

    The normal deviation of a bin depends on the load: the friction is a small residual of the drive
    force that carries the load imbalance, so a drive parameter that differs from the model by a
    little shows up in proportion to the imbalance. Each bin therefore learns ``centre + slope * (x -
    0.5)`` with x the trip's load as a fraction of the rated load (when the learning trips' loads vary
    enough to tell; else the slope is 0). A trip of unknown load is judged at x = 0.5.

    Each bin learns on its own: trips cover different parts of the shaft, so a bin is learned once
    ``learn_trips`` trips have travelled it (``count``); until then its centre and spread are NaN (no
    alarm there yet) and its values wait in ``history`` (one row per trip since learning began, with
    the trip's load in ``history_load``)."""

    edges: np.ndarray
    centre: np.ndarray
    spread: np.ndarray
    count: np.ndarray
    history: np.ndarray  # (trips, bins) of the trips not yet absorbed by every travelled bin
    slope: np.ndarray | None = None
    history_load: np.ndarray | None = None
    # the two-sided CUSUM of z per bin over the trips so far (recursive, so no history is re-read)
    cusum_pos: np.ndarray | None = None
    cusum_neg: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = self.edges.size - 1
        for name in ("slope", "cusum_pos", "cusum_neg"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros(n))
        if self.history_load is None:
            object.__setattr__(self, "history_load", np.full(len(self.history), 0.5))

    @property
    def learned(self) -> np.ndarray:
        return np.isfinite(self.centre)

    @property
    def learning(self) -> bool:
        """Some bin that trips have travelled has not been learned yet (or nothing was travelled)."""
        travelled = self.count > 0
        return not travelled.any() or bool(np.any(travelled & ~self.learned))

    def expected(self, load_fraction=None) -> np.ndarray:
        """The normal deviation per bin at this load (a fraction of rated; one value, or one per row)."""
        x = np.asarray(0.5 if load_fraction is None else load_fraction, dtype=float)
        x = np.where(np.isfinite(x), x, 0.5)
        return self.centre + self.slope * (x[..., None] - 0.5) if x.ndim else self.centre + self.slope * (x - 0.5)

    def standardize(self, deviation, load_fraction=None) -> np.ndarray:
        """z per bin (rows: trips when ``deviation`` is 2-D); NaN where the trip or the baseline has no value."""
        d = np.asarray(deviation, dtype=float)
        with np.errstate(invalid="ignore", divide="ignore"):
            return (d - self.expected(load_fraction)) / self.spread

    def level(self, deviation, load_fraction=None) -> np.ndarray:
        """Each trip's (row's) uniform offset (N) from the expected deviation: a robust mean of
        ``deviation - expected`` over the learned bins it travelled, Tukey's biweight in units of
        each bin's spread (``LEVEL_BIWEIGHT``), from the median; 0 with fewer than
        ``LEVEL_MIN_BINS`` bins. A 1-D deviation gives a 0-d array."""
        from liftcore.monitoring.kernels import biweight_levels

        d = np.asarray(deviation, dtype=float)
        r = np.ascontiguousarray(np.atleast_2d(d - self.expected(load_fraction)))
        out = biweight_levels(r, np.ascontiguousarray(self.spread, dtype=float), LEVEL_BIWEIGHT, LEVEL_MIN_BINS, 50)
        return out if d.ndim > 1 else out.reshape(())

    def z(self, deviation, load_fraction=None) -> np.ndarray:
        """What the alarm rules read: :meth:`standardize` after the trip's :meth:`level` is taken out."""
        d = np.asarray(deviation, dtype=float)
        level = self.level(d, load_fraction)
        with np.errstate(invalid="ignore", divide="ignore"):
            return (d - self.expected(load_fraction) - (level[:, None] if d.ndim > 1 else level)) / self.spread

    def to_dict(self) -> dict[str, Any]:
        def clean(a):  # JSON has no NaN: None (tolist, then a comparison per element: x != x is NaN)
            return [None if x != x or x in (np.inf, -np.inf) else x for x in np.asarray(a, dtype=float).tolist()]

        return {"edges": clean(self.edges), "centre": clean(self.centre), "slope": clean(self.slope),
                "cusum_pos": clean(self.cusum_pos), "cusum_neg": clean(self.cusum_neg),
                "spread": clean(self.spread), "count": [int(c) for c in self.count],
                "history": [clean(h) for h in self.history], "history_load": clean(self.history_load),
                "learning": self.learning, "learned_bins": int(self.learned.sum()),
                "travelled_bins": int((self.count > 0).sum())}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Baseline":
        def arr(a):
            return np.array(a, dtype=float)  # None -> NaN

        n = len(d["edges"]) - 1
        history = np.array(d.get("history") or [], dtype=float).reshape(-1, n)
        slope = arr(d["slope"]) if "slope" in d else np.zeros(n)
        hl = arr(d["history_load"]) if "history_load" in d else np.full(len(history), 0.5)
        cp = np.nan_to_num(arr(d["cusum_pos"])) if "cusum_pos" in d else np.zeros(n)
        cn = np.nan_to_num(arr(d["cusum_neg"])) if "cusum_neg" in d else np.zeros(n)
        return cls(arr(d["edges"]), arr(d["centre"]), arr(d["spread"]), np.asarray(d["count"], dtype=int), history,
                   np.nan_to_num(slope), hl, cp, cn)


def empty(edges) -> Baseline:
    edges = np.asarray(edges, dtype=float)
    n = edges.size - 1
    return Baseline(edges, np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, dtype=int), np.empty((0, n)),
                    np.zeros(n), np.empty(0), np.zeros(n), np.zeros(n))


MIN_LOAD_SPREAD = 0.15  # std of the learning trips' load fractions below which no slope is fitted


def fit_bin(y, x, floor: float) -> tuple[float, float, float]:
    """Centre (at x = 0.5), slope and spread of one bin from its values ``y`` at load fractions ``x``.

    Least squares in two passes: values beyond 4 robust spreads of the first fit (a bad log) are
    dropped before the second; the spread is 1.4826 x the residuals' MAD, scaled up for the degrees of
    freedom the fit used (a spread from ten trips is itself uncertain), and floored."""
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
        sd = MAD_TO_SIGMA * float(np.median(np.abs(r[keep] - np.median(r[keep]))))
        keep = np.abs(r) <= 4 * max(sd, floor)
    p = 2 if with_slope else 1
    n = int(keep.sum())
    sd *= np.sqrt(n / max(n - p, 1))
    return float(c), float(m), max(sd, floor)


def learn(deviations, edges, rule: BaselineRule, load_fractions=None) -> Baseline:
    """A baseline from healthy trips' deviations at once (rows: trips, columns: bins; NaN where not
    travelled): the same as feeding them one by one to :func:`update`."""
    rows = np.atleast_2d(np.asarray(deviations, dtype=float))
    loads = [None] * len(rows) if load_fractions is None else list(load_fractions)
    b = empty(edges)
    for row, x in zip(rows, loads):
        b = update(b, row, rule, x)
    return b


def update(baseline: Baseline, deviation, rule: BaselineRule, load_fraction: float | None = None) -> Baseline:
    """The baseline after one more trip that raised no alarm.

    A bin still learning collects the value and, at ``learn_trips`` values, fits its centre, load
    slope and spread to them (:func:`fit_bin`). A learned bin adapts its centre and spread slowly
    (weight ``adapt_weight``), and only when the trip is within ``adapt_limit`` spreads of it, so a
    growing defect is not absorbed."""
    d = np.asarray(deviation, dtype=float)
    b = baseline
    if d.size != b.edges.size - 1:
        raise ValueError(f"update: deviation has {d.size} bins, the baseline {b.edges.size - 1}")
    x = 0.5 if load_fraction is None or not np.isfinite(load_fraction) else float(load_fraction)
    seen = np.isfinite(d)
    learned = b.learned
    history = np.vstack([b.history, d[None, :]])
    history_load = np.r_[b.history_load, x]
    count = b.count + seen
    ready = ~learned & (count >= rule.learn_trips)
    # __post_init__ has filled the fields a caller may leave None
    assert b.slope is not None and b.cusum_pos is not None and b.cusum_neg is not None
    centre, spread, slope = b.centre.copy(), b.spread.copy(), b.slope.copy()
    for i in np.flatnonzero(ready):
        centre[i], slope[i], spread[i] = fit_bin(history[:, i], history_load, rule.spread_floor_n)
    z = b.standardize(d, x)
    adapt = learned & seen & (np.abs(z) <= rule.adapt_limit)
    w = rule.adapt_weight
    resid = d - b.expected(x)
    centre[adapt] = b.centre[adapt] + w * resid[adapt]
    spread[adapt] = np.maximum(np.sqrt((1 - w) * b.spread[adapt] ** 2 + w * resid[adapt] ** 2),
                               rule.spread_floor_n)
    # keep only the rows some still-learning bin needs (bounded: the oldest go first)
    if not np.any(~np.isfinite(centre)):
        history, history_load = history[:0], history_load[:0]
    else:
        keep = rule.learn_trips * MAX_HISTORY_FACTOR
        history, history_load = history[-keep:], history_load[-keep:]
    if rule.cusum_slack is not None:
        pos, neg = cusum_step(b, b.z(d, x), rule.cusum_slack)  # as the rules read it: the level out
    else:
        pos, neg = b.cusum_pos, b.cusum_neg
    return Baseline(b.edges, centre, spread, count, history, slope, history_load, pos, neg)


def cusum_step(b: Baseline, z, slack: float) -> tuple[np.ndarray, np.ndarray]:
    """The CUSUM after one more trip's z: S+ = max(0, S+ + z - slack), S- = max(0, S- - z - slack);
    bins the trip did not travel (or not learned yet) keep theirs."""
    return cusum_update(b.cusum_pos, b.cusum_neg, z, slack)


MAX_HISTORY_FACTOR = 5  # a bin travelled by fewer than 1 in 5 trips learns from the latest of them


@dataclass(frozen=True)
class Finding:
    """One defect the baseline rule finds in one direction: where on the rail (a
    :class:`liftcore.monitoring.rail_defects.Defect` without a mm fit), the rules that fired there, the change in
    baseline spreads, and which of the recent trips (rows) showed it over the rule's level."""

    defect: Any
    rules: tuple[str, ...]
    spreads: float
    shown: np.ndarray


def find_changes(base: Baseline, deviations, load_fractions, rule: BaselineRule, shoe_offsets, layout,
                 direction: str, cusum: tuple[np.ndarray, np.ndarray] | None = None) -> list[Finding]:
    """The baseline rule over one direction's recent trips: the defects whose car bins fire.

    ``deviations`` are the last ``rule.n`` trips' car-height deviations (rows, oldest first) with
    their load fractions; ``cusum`` the CUSUM after the newest trip (default: the baseline's own).
    The rules run per car bin on z = (deviation - expected - the trip's level) / spread
    (:meth:`Baseline.z`): k of the last n over ``z_threshold``, or the CUSUM over ``cusum_limit``.
    Only the *change*, the recent trips' mean of (deviation - expected - level), is mapped onto the rail to find where it is (the rail mapping assumes a
    rail healthy almost everywhere: true of a change, not of a real lift's whole normal profile), and
    a rail bin counts where it reaches half the smallest change that fired a car bin (one joint's
    change splits over the two shoe levels' car heights and comes back whole). This is the service's
    rule (``app.services.alarms``) without its database."""
    from liftcore.monitoring import alarm_rules, binning, rail_defects

    edges = base.edges
    d = np.atleast_2d(np.asarray(deviations, dtype=float))
    if not base.learned.any() or d.size == 0:
        return []
    x = np.asarray(load_fractions, dtype=float)
    stat = base.z(d, x)
    active = alarm_rules.evaluate_alarms(stat, edges, threshold=rule.z_threshold, k=rule.k, n=rule.n)
    if rule.cusum_limit is not None:
        assert base.cusum_pos is not None and base.cusum_neg is not None  # __post_init__ has filled them
        pos, neg = cusum if cusum is not None else (base.cusum_pos, base.cusum_neg)
        centres = binning.bin_centres(edges)
        for i in np.flatnonzero(np.maximum(pos, neg) > rule.cusum_limit):
            active.append(alarm_rules.BinAlarm("cusum", int(i), float(centres[i]), float(edges[i]), float(edges[i + 1]),
                                       float(d[-1, i]), float(max(pos[i], neg[i]))))
    if not active:
        return []
    firing = np.zeros(edges.size - 1, dtype=bool)
    for a in active:
        firing[a.bin_index] = True
    recent = slice(-rule.n, None)
    with _quiet():  # a bin no recent trip visited: NaN
        change = np.nan_to_num(np.nanmean((stat * base.spread)[recent], axis=0))
    fired_change = np.abs(change[firing])
    threshold = max(0.5 * float(np.min(fired_change)) if fired_change.size else rule.spread_floor_n,
                    rule.spread_floor_n)
    _, found = rail_defects.locate_on_rail(edges, np.where(base.learned, change, 0.0), shoe_offsets, layout, direction,
                                  threshold)
    # one joint's lobes are one defect
    found = rail_defects.merge_nearby(found, rail_defects.mapping_resolution(shoe_offsets, edges), layout)
    centres = binning.bin_centres(edges)
    half = 0.5 * np.diff(edges)
    out = []
    for defect in found:
        seen = np.zeros(edges.size - 1, dtype=bool)  # the car bins whose shoe levels see this part of the rail
        for off in shoe_offsets:
            seen |= (centres + off >= defect.height_lo - half) & (centres + off <= defect.height_hi + half)
        span = seen & firing
        if not span.any():
            continue
        with np.errstate(invalid="ignore"), _quiet():
            spreads = float(np.nanmax(np.abs(np.nanmean(stat[recent][:, span], axis=0)), initial=0.0))
            shown = np.nanmax(np.abs(stat[recent][:, span]), axis=1, initial=0.0) > rule.z_threshold
        rules = tuple(sorted({a.rule for a in active if span[a.bin_index]} or {a.rule for a in active}))
        out.append(Finding(defect, rules, spreads, shown))
    return out


class _quiet:
    """np.nanmedian warns on all-NaN columns (bins no trip travelled): they are expected."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)
