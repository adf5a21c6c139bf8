"""Friction-vs-height profiles, per-trip KPIs and alarm rules. Pure numpy: no web, no database.

The KPI of rail condition is the *deviation profile*: the EKF's estimated cabin friction minus the
digital twin's predicted friction, averaged on fixed height bins, per travel direction. A misaligned
joint shows as a local peak of the deviation at the joint's height.

Conventions
-----------
* Heights in m (cabin guide reference point), forces in N, bins ``[e_i, e_{i+1})``.
* Samples are assigned to ``up`` when the cabin velocity exceeds ``v_min`` and to ``down`` below
  ``-v_min``; the start/stop phases near standstill are left out (friction there is sticking, not
  sliding, and would dominate the bins of the landings).
* Bin means are plain sample means; a bin with no sample is NaN (``None`` in :meth:`to_dict`).
* Scalar KPIs over a profile: RMS and max of the deviation weight every *populated bin* equally (every
  height counts the same, however fast the cabin passed it); the mean frictions weight bins by their
  sample counts (they are the trip's mean friction over the binned samples).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

DIRECTIONS = ("up", "down")


def height_bins(z_min: float, z_max: float, width: float) -> np.ndarray:
    """Edges of fixed bins of ``width`` from ``z_min``, covering ``z_max`` (the last bin may overhang)."""
    if not (math.isfinite(z_min) and math.isfinite(z_max) and math.isfinite(width)):
        raise ValueError("height_bins: z_min, z_max and width must be finite")
    if width <= 0:
        raise ValueError(f"height_bins: width must be positive, got {width}")
    if z_max <= z_min:
        raise ValueError(f"height_bins: z_max ({z_max}) must exceed z_min ({z_min})")
    n = max(1, math.ceil((z_max - z_min) / width - 1e-9))
    return z_min + width * np.arange(n + 1, dtype=float)


def bin_centres(edges: np.ndarray) -> np.ndarray:
    edges = np.asarray(edges, dtype=float)
    return 0.5 * (edges[:-1] + edges[1:])


def _as_1d(name: str, x, n: int | None = None) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{name} has {a.shape[0]} samples, expected {n}")
    return a


def bin_index(z: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin of each height; -1 outside ``[edges[0], edges[-1])``."""
    idx = np.searchsorted(edges, z, side="right") - 1
    idx[(z < edges[0]) | (z >= edges[-1]) | ~np.isfinite(z)] = -1
    return idx


def binned_mean(z, f, edges, mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-bin mean of ``f`` over samples at heights ``z`` (where ``mask``), and the sample counts.

    Samples with a non-finite ``f`` or ``z`` are ignored. Empty bins give NaN.
    """
    edges = _as_1d("edges", edges)
    z = _as_1d("z", z)
    f = _as_1d("f", f, z.shape[0])
    nb = edges.shape[0] - 1
    idx = bin_index(z, edges)
    ok = (idx >= 0) & np.isfinite(f)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    count = np.bincount(idx[ok], minlength=nb)
    total = np.bincount(idx[ok], weights=f[ok], minlength=nb)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return mean, count.astype(np.int64)


@dataclass(frozen=True)
class ScalarKpis:
    """Per-trip, per-direction scalar KPIs (N, m). None when no bin is populated."""

    n_samples: int
    rms_deviation: float | None
    max_abs_deviation: float | None
    max_deviation_height: float | None
    mean_f_estimated: float | None
    mean_f_twin: float | None
    mean_f_measured: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _weighted_mean(values: np.ndarray, count: np.ndarray) -> float | None:
    ok = np.isfinite(values) & (count > 0)
    if not ok.any():
        return None
    return float(np.sum(values[ok] * count[ok]) / np.sum(count[ok]))


def scalar_kpis(edges, count, estimated, twin, measured=None) -> ScalarKpis:
    """RMS and max |estimated − twin| over populated bins (and the max's bin centre), mean frictions."""
    edges = np.asarray(edges, dtype=float)
    count = np.asarray(count)
    est, tw = np.asarray(estimated, dtype=float), np.asarray(twin, dtype=float)
    dev = est - tw
    ok = np.isfinite(dev) & (count > 0)
    if ok.any():
        d = dev[ok]
        rms = float(np.sqrt(np.mean(d * d)))
        i = int(np.flatnonzero(ok)[np.argmax(np.abs(d))])
        mx, h = float(abs(dev[i])), float(bin_centres(edges)[i])
    else:
        rms = mx = h = None
    meas = None if measured is None else _weighted_mean(np.asarray(measured, dtype=float), count)
    return ScalarKpis(int(count.sum()), rms, mx, h, _weighted_mean(est, count), _weighted_mean(tw, count), meas)


def _nan_to_none(a) -> list[float | None]:
    return [None if not math.isfinite(x) else float(x) for x in np.asarray(a, dtype=float)]


def _none_to_nan(a) -> np.ndarray:
    return np.array([np.nan if x is None else x for x in a], dtype=float)


@dataclass(frozen=True)
class DirectionProfiles:
    """The friction-vs-height profiles of one travel direction of one trip."""

    direction: str
    count: np.ndarray
    estimated: np.ndarray
    twin: np.ndarray
    measured: np.ndarray | None
    kpis: ScalarKpis
    rail: RailProfile | None = None  # the deviation against rail height (None: not mapped)
    defects: tuple[Defect, ...] = ()  # this trip's defects in this direction (on rail height)
    #: the twin's counterweight guide friction (N) binned on the same car-height bins (None: not computed)
    cw_twin: np.ndarray | None = None

    @property
    def deviation(self) -> np.ndarray:
        return self.estimated - self.twin

    def to_dict(self) -> dict[str, Any]:
        return {
            "height_basis": "car",
            "count": [int(c) for c in self.count],
            "estimated": _nan_to_none(self.estimated),
            "twin": _nan_to_none(self.twin),
            "deviation": _nan_to_none(self.deviation),
            "measured": None if self.measured is None else _nan_to_none(self.measured),
            "cw_twin": None if self.cw_twin is None else _nan_to_none(self.cw_twin),
            "kpis": self.kpis.to_dict(),
            "rail": None if self.rail is None else self.rail.to_dict(),
            "defects": [d.to_dict() for d in self.defects],
        }


@dataclass(frozen=True)
class TripAnalysis:
    """What a trip job stores: profiles per direction on ``bin_edges`` (car height) plus scalar KPIs,
    and per direction the deviation on rail height with the trip's defects.

    ``to_dict()`` is the JSON-able structure ``liftcore.analysis.analyse_trip`` returns (either this
    object or that dict is accepted by the service)::

        {"bin_edges": [...],                     # car height (the cabin's guide reference point)
         "directions": {"up": {"height_basis": "car", "count": [...], "estimated": [...], "twin": [...],
                               "deviation": [...], "measured": [...] | None, "kpis": {ScalarKpis fields},
                               "cw_twin": [...] | None,               # optional: twin counterweight friction
                               "rail": {RailProfile.to_dict()} | None,   # optional
                               "defects": [{Defect.to_dict()}, ...]},    # optional
                        "down": {...}},          # a direction without samples is absent
         "signals": {"f_rope_cabin": {SignalComparison.to_dict()}, ...},  # optional (commissioning)
         "meta": {...}}                          # free-form: model, sensors, runtimes, versions
    """

    bin_edges: np.ndarray
    directions: dict[str, DirectionProfiles]
    meta: dict[str, Any] = field(default_factory=dict)
    #: commissioning channels: the estimator's prediction against the measurement (the paper's Figure 8)
    signals: dict[str, SignalComparison] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"bin_edges": [float(e) for e in self.bin_edges],
                "directions": {d: p.to_dict() for d, p in self.directions.items()},
                "signals": {c: sc.to_dict() for c, sc in self.signals.items()},
                "meta": dict(self.meta)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TripAnalysis:
        """Parse and check the structure (raises ValueError naming the offending key)."""
        try:
            edges = np.asarray(d["bin_edges"], dtype=float)
            dirs = d["directions"]
        except (KeyError, TypeError) as exc:
            raise ValueError(f"trip analysis: missing {exc}") from None
        if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
            raise ValueError("trip analysis: bin_edges must be increasing, at least 2")
        nb = edges.size - 1
        out = {}
        for name, p in dirs.items():
            if name not in DIRECTIONS:
                raise ValueError(f"trip analysis: unknown direction {name!r}")
            arrays = {}
            for key in ("count", "estimated", "twin"):
                if key not in p:
                    raise ValueError(f"trip analysis: directions.{name}.{key} missing")
                arrays[key] = _none_to_nan(p[key])
                if arrays[key].shape != (nb,):
                    raise ValueError(f"trip analysis: directions.{name}.{key} has {arrays[key].size} "
                                     f"values for {nb} bins")
            meas = p.get("measured")
            meas_a = None if meas is None else _none_to_nan(meas)
            if meas_a is not None and meas_a.shape != (nb,):
                raise ValueError(f"trip analysis: directions.{name}.measured has {meas_a.size} values for {nb} bins")
            if p.get("height_basis", "car") != "car":
                raise ValueError(f"trip analysis: directions.{name} must be binned on car height")
            cw = p.get("cw_twin")
            cw_a = None if cw is None else _none_to_nan(cw)
            if cw_a is not None and cw_a.shape != (nb,):
                raise ValueError(f"trip analysis: directions.{name}.cw_twin has {cw_a.size} values for {nb} bins")
            count = arrays["count"].astype(np.int64)
            k = scalar_kpis(edges, count, arrays["estimated"], arrays["twin"], meas_a)
            rail = None if p.get("rail") is None else RailProfile.from_dict(p["rail"])
            defects = tuple(Defect.from_dict(x) for x in p.get("defects") or ())
            out[name] = DirectionProfiles(name, count, arrays["estimated"], arrays["twin"], meas_a, k, rail, defects,
                                          cw_a)
        signals = {c: SignalComparison.from_dict(c, x) for c, x in (d.get("signals") or {}).items()}
        return cls(edges, out, dict(d.get("meta") or {}), signals)


#: the commissioning channels the trip page compares with the estimator's prediction, and their units
SIGNAL_UNITS = {"f_rope_cabin": "N", "a_cabin": "m/s²"}


@dataclass(frozen=True)
class SignalComparison:
    """One commissioning channel against the estimator's prediction of it over the trip.

    ``rms_error`` is the RMS of (estimated - measured) over every sample and ``error_pct`` that as a
    percentage of the measured signal's RMS (the paper's Figure 8 error); ``t``/``measured``/
    ``estimated`` are a downsampled copy for plotting (:func:`compare_signal`).
    """

    channel: str
    unit: str
    t: np.ndarray
    measured: np.ndarray
    estimated: np.ndarray
    rms_error: float
    error_pct: float | None
    n_samples: int

    def to_dict(self) -> dict[str, Any]:
        return {"unit": self.unit, "t": [round(float(x), 4) for x in self.t],
                "measured": _nan_to_none(self.measured), "estimated": _nan_to_none(self.estimated),
                "rms_error": float(self.rms_error), "error_pct": self.error_pct, "n_samples": int(self.n_samples)}

    @classmethod
    def from_dict(cls, channel: str, d: dict[str, Any]) -> SignalComparison:
        try:
            t, meas, est = (_none_to_nan(d[k]) for k in ("t", "measured", "estimated"))
            if not (t.shape == meas.shape == est.shape) or t.ndim != 1:
                raise ValueError(f"trip analysis: signals.{channel}: t, measured and estimated differ in length")
            pct = d.get("error_pct")
            return cls(channel, str(d.get("unit") or SIGNAL_UNITS.get(channel, "")), t, meas, est,
                       float(d["rms_error"]), None if pct is None else float(pct), int(d.get("n_samples", t.size)))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"trip analysis: signals.{channel}: missing or malformed {exc}") from None


def compare_signal(channel: str, t, measured, estimated, max_points: int = 400) -> SignalComparison:
    """Error of ``estimated`` against ``measured`` over all samples, and both decimated to at most
    ``max_points`` samples for plotting (every k-th sample: the plot shows the measurement's noise
    as it is, not a smoothed version of it)."""
    t = _as_1d("t", t)
    m = _as_1d(channel, measured, t.shape[0])
    e = _as_1d(f"estimated {channel}", estimated, t.shape[0])
    ok = np.isfinite(m) & np.isfinite(e)
    if not ok.any():
        raise ValueError(f"compare_signal: {channel} has no finite sample")
    rms_err = float(np.sqrt(np.mean((e[ok] - m[ok]) ** 2)))
    rms_meas = float(np.sqrt(np.mean(m[ok] ** 2)))
    pct = 100.0 * rms_err / rms_meas if rms_meas > 0 else None
    step = max(1, math.ceil(t.size / max_points))
    return SignalComparison(channel, SIGNAL_UNITS.get(channel, ""), t[::step], m[::step], e[::step], rms_err, pct,
                            int(ok.sum()))


G = 9.80665  # m/s², standard gravity (as liftcore.physics.params.G)


def measured_friction(f_rope_cabin, a_cabin, mass_kg: float, g: float = G) -> np.ndarray:
    """Cabin guide friction measured on a commissioning trip: rope tension minus inertia and weight.

    The cabin's vertical balance ``m a = F_rope − m g + F_fric`` gives ``F_fric = m (a + g) − F_rope``,
    with ``m`` the cabin mass plus its load and ``F_fric`` signed along +z (negative while the cabin
    moves up), the sign convention of the twin's ``true_f_fric_cabin``.
    """
    f = _as_1d("f_rope_cabin", f_rope_cabin)
    a = _as_1d("a_cabin", a_cabin, f.shape[0])
    if not (math.isfinite(mass_kg) and mass_kg > 0):
        raise ValueError(f"measured_friction: mass_kg must be positive, got {mass_kg}")
    return mass_kg * (a + g) - f


def direction_masks(v, v_min: float = 0.02) -> dict[str, np.ndarray]:
    """Samples moving up (v > v_min) and down (v < -v_min)."""
    v = _as_1d("v", v)
    return {"up": v > v_min, "down": v < -v_min}


def analyse_profiles(z, v, f_estimated, f_twin, edges, f_measured=None, *, v_min: float = 0.02,
                     meta: dict[str, Any] | None = None, f_cw_twin=None) -> TripAnalysis:
    """Profiles and KPIs of one trip from per-sample cabin height ``z``, velocity ``v`` and frictions.

    ``f_estimated`` is the EKF's cabin friction, ``f_twin`` the twin's prediction and ``f_measured``
    (commissioning trips) the one measured from rope tension, all in the same sign convention;
    ``f_cw_twin``, the twin's counterweight friction, is binned on the same (car-height) bins.
    """
    z = _as_1d("z", z)
    n = z.shape[0]
    v = _as_1d("v", v, n)
    fe = _as_1d("f_estimated", f_estimated, n)
    ft = _as_1d("f_twin", f_twin, n)
    fm = None if f_measured is None else _as_1d("f_measured", f_measured, n)
    fcw = None if f_cw_twin is None else _as_1d("f_cw_twin", f_cw_twin, n)
    edges = _as_1d("edges", edges)
    if edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError("edges must be increasing, at least 2")
    out = {}
    for name, mask in direction_masks(v, v_min).items():
        est, count = binned_mean(z, fe, edges, mask)
        if count.sum() == 0:
            continue
        tw, _ = binned_mean(z, ft, edges, mask)
        meas = None if fm is None else binned_mean(z, fm, edges, mask)[0]
        cw = None if fcw is None else binned_mean(z, fcw, edges, mask)[0]
        out[name] = DirectionProfiles(name, count, est, tw, meas, scalar_kpis(edges, count, est, tw, meas),
                                      cw_twin=cw)
    return TripAnalysis(edges, out, dict(meta or {}))


# ---------------------------------------------------------------------------------------------------
# Alarms over the recent trips of one installation and direction.
# ``deviations`` is a (trips, bins) array, oldest trip first; NaN = bin not visited on that trip.


def k_of_n(deviations, threshold: float, k: int, n: int) -> np.ndarray:
    """Bins whose |deviation| exceeded ``threshold`` in at least ``k`` of the last ``n`` trips.

    A NaN (bin not visited) counts as not exceeding. Fewer than ``n`` trips: the ones there are.
    """
    d = np.atleast_2d(np.asarray(deviations, dtype=float))
    if not 1 <= k <= n:
        raise ValueError(f"k_of_n: need 1 <= k <= n, got k={k}, n={n}")
    if threshold <= 0:
        raise ValueError(f"k_of_n: threshold must be positive, got {threshold}")
    recent = d[-n:]
    with np.errstate(invalid="ignore"):
        hits = np.sum(np.abs(recent) > threshold, axis=0)
    return hits >= k


def cusum(deviations, slack: float, limit: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two-sided tabular CUSUM per bin over the trips.

    S⁺ₜ = max(0, S⁺ₜ₋₁ + xₜ − slack), S⁻ₜ = max(0, S⁻ₜ₋₁ − xₜ − slack), starting at 0; a NaN sample
    leaves the sums unchanged. Returns the final S⁺, S⁻ and ``max(S⁺, S⁻) > limit``.
    """
    d = np.atleast_2d(np.asarray(deviations, dtype=float))
    if slack < 0 or limit <= 0:
        raise ValueError(f"cusum: need slack >= 0 and limit > 0, got slack={slack}, limit={limit}")
    sp = np.zeros(d.shape[1])
    sn = np.zeros(d.shape[1])
    for x in d:
        ok = np.isfinite(x)
        sp[ok] = np.maximum(0.0, sp[ok] + x[ok] - slack)
        sn[ok] = np.maximum(0.0, sn[ok] - x[ok] - slack)
    return sp, sn, np.maximum(sp, sn) > limit


@dataclass(frozen=True)
class BinAlarm:
    """One alarming height bin: which rule fired, where, and the latest deviation there (N)."""

    rule: str
    bin_index: int
    height: float
    height_lo: float
    height_hi: float
    deviation: float
    statistic: float


def evaluate_alarms(deviations, edges, *, threshold: float, k: int, n: int,
                    cusum_slack: float | None = None, cusum_limit: float | None = None) -> list[BinAlarm]:
    """All (rule, bin) alarms currently active for one installation and direction.

    ``k_of_n`` reports the count of exceedances as its statistic; ``cusum`` the larger of S⁺ and S⁻.
    """
    d = np.atleast_2d(np.asarray(deviations, dtype=float))
    edges = np.asarray(edges, dtype=float)
    if d.shape[1] != edges.size - 1:
        raise ValueError(f"evaluate_alarms: deviations have {d.shape[1]} bins, edges give {edges.size - 1}")
    if d.shape[0] == 0:
        return []
    centres = bin_centres(edges)

    def latest(i: int) -> float:
        col = d[:, i][np.isfinite(d[:, i])]
        return float(col[-1]) if col.size else float("nan")

    out = []
    with np.errstate(invalid="ignore"):
        hits = np.sum(np.abs(d[-n:]) > threshold, axis=0)
    for i in np.flatnonzero(k_of_n(d, threshold, k, n)):
        out.append(BinAlarm("k_of_n", int(i), float(centres[i]), float(edges[i]), float(edges[i + 1]),
                            latest(i), float(hits[i])))
    if cusum_slack is not None and cusum_limit is not None:
        sp, sn, fired = cusum(d, cusum_slack, cusum_limit)
        for i in np.flatnonzero(fired):
            out.append(BinAlarm("cusum", int(i), float(centres[i]), float(edges[i]), float(edges[i + 1]),
                                latest(i), float(max(sp[i], sn[i]))))
    return out


# ---------------------------------------------------------------------------------------------------
# The deviation against rail height.
#
# The friction a car feels is the sum over its shoe levels (top and bottom shoes, at offsets ±s from
# the guide reference point) of what each level's pads see of the rail where they are: a level at
# car height z rides on the rail at z + o_l. A rail defect at height h therefore shows in the
# deviation-vs-car-height profile once per level, at z = h - o_l: on the mid-rise lift (s = 1.4 m,
# a joint's kink ±1.25 m) a joint at 10 m gives two humps, at 8.6 m and 11.4 m, and nothing at 10 m.
#
# Why the levels add, each with the same gain (the physics the mapping rests on): at one shoe level
# the two rails' head pads hold the car between them. A rail head standing in by d at that level
# moves the car by d/2 at that level (the car's lateral translation and rotation are two unknowns,
# set by the two levels' balances), so both pads there are compressed by d/2 and the level's total
# normal force grows by k_head d, whatever the other level does; friction mu_eq sum(N) follows. The
# levels are identical shoes, so the deviation over car height z is
#
#     dev(z) = sum_l r(z + o_l),
#
# with r(h) the friction change one shoe level feels at rail height h (N): the rail's own profile.
# (The twin confirms it: a 2 mm joint on mid-rise gives 150 N at each of the two humps, 75 N/mm =
# mu_eq k_head, linear in size for a rail standing in; a rail standing away saturates at pad
# lift-off, 2 mu_eq N0, which the misalignment fit checks for.)
#
# Mapping dev back to r is a deconvolution with two shifted deltas, and it is not unique: a pattern
# +a at h, -a at h + (o_top - o_bottom), +a at h + 2 (o_top - o_bottom), ... reaching past both ends
# of the travel gives no deviation anywhere the car goes (each car height sees one +a and one -a).
# The rail bins form such chains every 2 s apart, one more unknown than equations per chain. Plain
# least squares picks the minimum-norm member of that family, which smears a joint into "ghosts" of
# about 1/(chain length) of its size at every 2 s along the rail, of alternating sign. What selects
# the physical answer is that a rail is healthy almost everywhere: of all rail profiles that explain
# the deviation, the one with the least total |r| (an L1 penalty) puts one joint at one height, with
# no ghosts. So r solves
#
#     min_r  1/2 |A r - dev|^2 + l1 |r|_1 + 1/2 l2 |r|^2
#
# over the rail bins the shoes passed, with A the shifted-shoe design matrix (each populated car bin a
# row, linear interpolation onto rail-bin centres, one term per level), every car bin weighted alike
# (as the scalar KPIs do). ``l1`` (N) is small: it shrinks an isolated bin by about l1/2 N and is there
# to choose among the exact fits, not to denoise; ``l2`` keeps the problem strictly convex.

HEIGHT_BASES = ("car", "rail")
RAIL_L1_N = 0.5  # N: the least L1 weight of the rail-height mapping (see above)
RAIL_L2 = 1e-3  # the ridge weight, relative to a car bin's weight of 1
# With more rail bins than car bins the exact fits include ones that explain the estimator's noise
# by spikes on the rail (each near-null chain can absorb it). The L1 weight is therefore raised to
# this many times the deviation's noise level (robustly from its second differences), which is the
# level below which a lone rail bin's value is set to zero: noise stays off the rail, a defect's
# peak loses about that much (its size in mm comes from the twin fit on car height, not from here).
RAIL_NOISE_FACTOR = 3.0


def deviation_noise(deviation) -> float:
    """Robust noise level (N) of a binned profile: the MAD of its second differences over runs of
    three visited bins, scaled to a standard deviation (white noise: std(d2) = sqrt(6) sigma). A
    smooth defect barely moves it; 0.0 when there are no three neighbouring visited bins."""
    d = _as_1d("deviation", deviation)
    d2 = d[2:] - 2.0 * d[1:-1] + d[:-2]
    d2 = d2[np.isfinite(d2)]
    if d2.size == 0:
        return 0.0
    return float(np.median(np.abs(d2 - np.median(d2))) / 0.6745 / math.sqrt(6.0))


def _uniform_width(edges: np.ndarray, what: str) -> float:
    w = np.diff(edges)
    if not np.allclose(w, w[0], rtol=1e-6, atol=1e-12):
        raise ValueError(f"{what}: the rail-height mapping needs bins of one width")
    return float(w[0])


def _check_offsets(shoe_offsets) -> np.ndarray:
    o = np.asarray(shoe_offsets, dtype=float).reshape(-1)
    if o.size == 0 or not np.all(np.isfinite(o)):
        raise ValueError(f"shoe_offsets must be one or more finite heights (m), got {shoe_offsets!r}")
    return o


def rail_bin_edges(car_edges, shoe_offsets) -> np.ndarray:
    """Rail-height bins of the car bins' width covering every rail height a shoe level sees.

    The car bins are extended by whole bins below (the lowest shoe below the lowest car height) and
    above, so a rail bin and a car bin at the same index offset share their edges.
    """
    e = _as_1d("car_edges", car_edges)
    if e.size < 2 or np.any(np.diff(e) <= 0):
        raise ValueError("car_edges must be increasing, at least 2")
    w = _uniform_width(e, "rail_bin_edges")
    o = _check_offsets(shoe_offsets)
    below = math.ceil(max(0.0, -float(o.min())) / w - 1e-9)
    above = math.ceil(max(0.0, float(o.max())) / w - 1e-9)
    n = e.size - 1 + below + above
    return e[0] - below * w + w * np.arange(n + 1, dtype=float)


def shoe_design_matrix(car_heights, shoe_offsets, rail_edges):
    """Sparse (car heights x rail bins) matrix: row k interpolates, for each shoe level, the rail
    profile at ``car_heights[k] + offset`` linearly between rail-bin centres, and sums the levels.

    A rail height beyond the outermost centre (but inside the edges) goes wholly to the outer bin;
    one outside the edges contributes nothing.
    """
    from scipy import sparse

    (rows, cols, vals), shape = _shoe_weights(car_heights, shoe_offsets, rail_edges)
    return sparse.csr_matrix((vals, (rows, cols)), shape=shape)


def _shoe_weights(car_heights, shoe_offsets, rail_edges):
    """:func:`shoe_design_matrix`'s entries (rows, columns, values; duplicates add) and its shape."""
    z = _as_1d("car_heights", car_heights)
    o = _check_offsets(shoe_offsets)
    edges = _as_1d("rail_edges", rail_edges)
    w = _uniform_width(edges, "shoe_design_matrix")
    nb = edges.size - 1
    c0 = edges[0] + 0.5 * w
    rows, cols, vals = [], [], []
    k = np.arange(z.size)
    for off in o:
        h = z + off
        inside = (h >= edges[0]) & (h <= edges[-1])
        u = np.clip((h - c0) / w, 0.0, nb - 1.0)
        j = np.minimum(np.floor(u).astype(np.int64), max(nb - 2, 0))
        frac = u - j if nb > 1 else np.zeros_like(u)
        for col, val in ((j, 1.0 - frac), (np.minimum(j + 1, nb - 1), frac)):
            keep = inside & (val > 0)
            rows.append(k[keep])
            cols.append(col[keep])
            vals.append(val[keep])
    return (np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)), (z.size, nb)


@dataclass(frozen=True)
class RailProfile:
    """One direction's deviation mapped onto rail height (N per shoe level; NaN where no shoe passed).

    ``coverage`` is, per rail bin, the summed design weight of the car bins that informed it (about 1
    per shoe level that passed it; 0 = not seen). ``fit_rms`` is the RMS of ``A r - dev`` over the
    populated car bins: how well the shifted-shoe model explains the car-height deviation.
    """

    bin_edges: np.ndarray
    deviation: np.ndarray
    coverage: np.ndarray
    shoe_offsets: tuple[float, ...]
    fit_rms: float | None

    def to_dict(self) -> dict[str, Any]:
        return {"height_basis": "rail", "bin_edges": [float(e) for e in self.bin_edges],
                "deviation": _nan_to_none(self.deviation), "coverage": [float(c) for c in self.coverage],
                "shoe_offsets": list(self.shoe_offsets), "fit_rms": self.fit_rms}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RailProfile:
        try:
            edges = np.asarray(d["bin_edges"], dtype=float)
            dev = _none_to_nan(d["deviation"])
            cov = np.asarray(d["coverage"], dtype=float)
            offsets = tuple(float(o) for o in d["shoe_offsets"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"rail profile: missing {exc}") from None
        if d.get("height_basis", "rail") != "rail":
            raise ValueError(f"rail profile: height_basis must be 'rail', got {d.get('height_basis')!r}")
        if edges.ndim != 1 or edges.size < 2 or dev.shape != (edges.size - 1,) or cov.shape != dev.shape:
            raise ValueError("rail profile: bin_edges, deviation and coverage do not match")
        return cls(edges, dev, cov, offsets, d.get("fit_rms"))


DENSE_RAIL_BINS = 1000  # up to this many rail bins FISTA iterates on a dense A^T A (8 MB at most)


def _soft(x: np.ndarray, t: float) -> np.ndarray:
    return np.sign(x) * np.maximum(np.abs(x) - t, 0.0)


def map_to_rail(car_edges, deviation, shoe_offsets, rail_edges=None, *, l1: float | None = None,
                l2: float = RAIL_L2, max_iter: int = 20000, tol: float = 1e-6) -> RailProfile:
    """The rail-height profile r of a car-height deviation profile (see the section comment above).

    ``deviation`` is per car bin (NaN = not visited). ``l1`` (N) defaults to the larger of
    ``RAIL_L1_N`` and ``RAIL_NOISE_FACTOR`` times :func:`deviation_noise`. Solved by FISTA
    (accelerated proximal gradient, with the adaptive restart of O'Donoghue and Candès) on the rail
    bins some shoe passed, until no bin moves by more
    than ``tol`` times the largest |r| (or ``max_iter``); a rail bin no shoe passed is NaN.
    """
    car_edges = _as_1d("car_edges", car_edges)
    dev = _as_1d("deviation", deviation, car_edges.size - 1)
    if l1 is None:
        l1 = max(RAIL_L1_N, RAIL_NOISE_FACTOR * deviation_noise(dev))
    if not (l1 >= 0 and l2 > 0 and math.isfinite(l1) and math.isfinite(l2)):
        raise ValueError(f"map_to_rail: need l1 >= 0 and l2 > 0, got l1={l1}, l2={l2}")
    offsets = _check_offsets(shoe_offsets)
    edges = rail_bin_edges(car_edges, offsets) if rail_edges is None else _as_1d("rail_edges", rail_edges)
    nb = edges.size - 1
    ok = np.isfinite(dev)
    out = np.full(nb, np.nan)
    if not ok.any():
        return RailProfile(edges, out, np.zeros(nb), tuple(map(float, offsets)), None)
    y = dev[ok]
    if nb <= DENSE_RAIL_BINS:  # a few hundred bins: dense products cost less than sparse bookkeeping
        (rows, cols, vals), shape = _shoe_weights(bin_centres(car_edges)[ok], offsets, edges)
        A = np.zeros(shape)
        np.add.at(A, (rows, cols), vals)
        coverage = A.sum(axis=0)
        seen = coverage > 0.25  # a bin only grazed by an interpolation tail is left out
        A = A[:, seen]
        At = A.T
        AtA = At @ A
    else:
        A = shoe_design_matrix(bin_centres(car_edges)[ok], offsets, edges)
        coverage = np.asarray(A.sum(axis=0)).ravel()
        seen = coverage > 0.25
        A = A[:, seen].tocsr()
        At = A.T.tocsr()
        AtA = (At @ A).tocsr()
    # Lipschitz constant of the gradient: |A^T A|_2 <= max row sum of |A^T A| (Gershgorin)
    L = float(np.max(np.abs(AtA).sum(axis=1))) + l2
    Aty = At @ y
    if isinstance(AtA, np.ndarray):
        from liftcore.kpi_kernels import fista

        r = fista(np.ascontiguousarray(AtA, dtype=float), np.asarray(Aty, dtype=float), L, float(l1), float(l2),
                  int(max_iter), float(tol))
        out[seen] = r
        fit = float(np.sqrt(np.mean((A @ r - y) ** 2)))
        return RailProfile(edges, out, coverage, tuple(map(float, offsets)), fit)
    r = np.zeros(A.shape[1])
    x, t = r.copy(), 1.0
    for _ in range(max_iter):
        grad = AtA @ x - Aty + l2 * x
        r_new = _soft(x - grad / L, l1 / L)
        if float(np.dot(x - r_new, r_new - r)) > 0.0:  # momentum against the descent: restart it
            t = 1.0
        t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
        x = r_new + ((t - 1.0) / t_new) * (r_new - r)
        step = float(np.max(np.abs(r_new - r)))
        r, t = r_new, t_new
        if step <= tol * max(1.0, float(np.max(np.abs(r)))):
            break
    out[seen] = r
    fit = float(np.sqrt(np.mean((A @ r - y) ** 2)))
    return RailProfile(edges, out, coverage, tuple(map(float, offsets)), fit)


# ---------------------------------------------------------------------------------------------------
# Defects: contiguous alarming rail bins, one defect per peak.

#: multiply a deviation (estimated - twin, along +z) by this to get the change of the friction that
#: resists the motion: positive = more friction, in either direction of travel
RESISTANCE_SIGN = {"up": -1.0, "down": 1.0}
#: a run of alarming bins is split between two peaks where |r| falls below this fraction of the
#: smaller peak: two joints' kinks may touch (bench: joints 0.625 m apart, kinks ±0.31 m)
VALLEY_FRACTION = 0.5


@dataclass(frozen=True)
class RailLayout:
    """Where a rail's joints are: segments of ``segment_length`` from ``bottom`` (as RailGeometry)."""

    bottom: float
    segment_length: float
    n_segments: int

    @property
    def joints(self) -> tuple[float, ...]:
        return tuple(self.bottom + self.segment_length * k for k in range(1, self.n_segments))

    def segment(self, h: float) -> int:
        """1-based index of the segment at height h, counted from the bottom (clamped to the rail)."""
        return int(min(max(math.floor((h - self.bottom) / self.segment_length), 0), self.n_segments - 1)) + 1

    def nearest_joint(self, h: float) -> float | None:
        j = self.joints
        return None if not j else float(min(j, key=lambda x: abs(x - h)))


@dataclass(frozen=True)
class Defect:
    """One place on the rail where the deviation persists or exceeds the threshold.

    ``height`` is the best estimate of where it is on the rail (the peak of the rail-height profile,
    refined between bins; or the twin fit's height when a fit was made); ``size_n`` the change of the
    resisting friction one shoe level feels there (N, positive = more friction); ``misalignment_mm``
    (with ``misalignment_sd_mm``) the joint misalignment whose twin response fits the deviation, None
    when not fitted or not measurable (``fit_note`` says why); ``rail_side`` the rail when the fit can
    tell the two cabin rails apart, else None.
    """

    height: float
    height_lo: float
    height_hi: float
    peak_bin: int
    size_n: float
    joint: float | None
    segment: int
    directions: tuple[str, ...]
    rail_side: str | None = None
    misalignment_mm: float | None = None
    misalignment_sd_mm: float | None = None
    peak_height: float | None = None
    fit_note: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["directions"] = list(self.directions)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Defect:
        try:
            kw = {k: d[k] for k in ("height", "height_lo", "height_hi", "peak_bin", "size_n", "joint", "segment")}
            kw["directions"] = tuple(d["directions"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"defect: missing {exc}") from None
        for k in ("rail_side", "misalignment_mm", "misalignment_sd_mm", "peak_height", "fit_note"):
            kw[k] = d.get(k)
        return cls(**kw)


def _peak_height(centres: np.ndarray, mag: np.ndarray, i: int) -> float:
    """Peak position between bins: the vertex of the parabola through bins i-1, i, i+1."""
    if i - 1 < 0 or i + 1 >= mag.size or not np.all(np.isfinite(mag[i - 1:i + 2])):
        return float(centres[i])
    a, b, c = mag[i - 1], mag[i], mag[i + 1]
    den = a - 2.0 * b + c
    if den >= 0:
        return float(centres[i])
    w = centres[1] - centres[0]
    return float(centres[i] + 0.5 * (a - c) / den * w)


def _split_runs(mag: np.ndarray, alarming: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive index ranges of contiguous alarming bins, split at deep valleys between peaks."""
    runs, i, n = [], 0, mag.size
    while i < n:
        if not alarming[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and alarming[j + 1]:
            j += 1
        runs.append((i, j))
        i = j + 1
    out = []
    for lo, hi in runs:
        start = lo
        k = lo + 1
        while k < hi:
            left, right = np.nanmax(mag[start:k + 1]), np.nanmax(mag[k:hi + 1])
            is_min = mag[k] <= mag[k - 1] and mag[k] <= mag[k + 1]
            if is_min and mag[k] < VALLEY_FRACTION * min(left, right):
                out.append((start, k - 1 if mag[k - 1] >= mag[k + 1] else k))
                start = out[-1][1] + 1
            k += 1
        out.append((start, hi))
    return out


def find_defects(rail_edges, deviation, alarming, layout: RailLayout, direction: str) -> list[Defect]:
    """Group alarming rail bins into defects (one per peak) of one direction's rail profile.

    ``deviation`` is the rail-height profile (N, estimated - twin along +z), ``alarming`` a bool per
    bin (the threshold exceeded on this trip, or an alarm rule fired over recent trips).
    """
    if direction not in RESISTANCE_SIGN:
        raise ValueError(f"find_defects: unknown direction {direction!r}")
    edges = _as_1d("rail_edges", rail_edges)
    dev = _as_1d("deviation", deviation, edges.size - 1)
    alarm = np.asarray(alarming, dtype=bool)
    if alarm.shape != dev.shape:
        raise ValueError(f"find_defects: alarming has {alarm.size} bins, deviation {dev.size}")
    resist = RESISTANCE_SIGN[direction] * dev
    mag = np.abs(np.nan_to_num(resist))
    centres = bin_centres(edges)
    out = []
    for lo, hi in _split_runs(mag, alarm & np.isfinite(dev)):
        i = lo + int(np.argmax(mag[lo:hi + 1]))
        h = _peak_height(centres, mag, i)
        out.append(Defect(height=h, height_lo=float(edges[lo]), height_hi=float(edges[hi + 1]), peak_bin=i,
                          size_n=float(resist[i]), joint=layout.nearest_joint(h), segment=layout.segment(h),
                          directions=(direction,), peak_height=h))
    return out


def _combine(values: list[float | None], sds: list[float | None]) -> tuple[float | None, float | None]:
    """Inverse-variance mean of the estimates that have an uncertainty (else the plain mean)."""
    pairs = [(v, s) for v, s in zip(values, sds) if v is not None]
    if not pairs:
        return None, None
    if all(s is not None and s > 0 for _, s in pairs):
        w = np.array([1.0 / s ** 2 for _, s in pairs])
        v = np.array([v for v, _ in pairs])
        return float(np.sum(w * v) / np.sum(w)), float(1.0 / math.sqrt(np.sum(w)))
    return float(np.mean([v for v, _ in pairs])), None


def _same_sign(a: Defect, b: Defect) -> bool:
    return math.copysign(1.0, a.size_n) == math.copysign(1.0, b.size_n)


def near(a: Defect, b: Defect, resolution: float) -> bool:
    """Height ranges that overlap, or peaks closer than ``resolution`` (m)."""
    return (a.height_lo < b.height_hi and b.height_lo < a.height_hi) or abs(a.height - b.height) < resolution


def _absorb(main: Defect, other: Defect, layout: RailLayout) -> Defect:
    """``main`` (the larger change) with ``other``'s directions: ``other`` is part of the same
    defect. The height range stays main's: where the change is, not where its ghost fell."""
    directions = tuple(d for d in DIRECTIONS if d in main.directions or d in other.directions)
    return dataclasses.replace(main, directions=directions, joint=layout.nearest_joint(main.height),
                               segment=layout.segment(main.height))


def mapping_resolution(shoe_offsets, bins) -> float:
    """How close two changes on the rail can be and still be told apart by the rail mapping (m):
    the spacing of the shoe levels plus one car bin (``bins``: the car bins' edges, or their width).
    A change the mapping puts on the wrong shoe level lands one spacing away, give or take the bin
    its peak is read on (see :func:`merge_nearby`)."""
    b = np.atleast_1d(np.asarray(bins, dtype=float))
    width = float(b[1] - b[0]) if b.size > 1 else float(b[0])
    o = _check_offsets(shoe_offsets)
    return float(np.max(o) - np.min(o)) + width


def merge_nearby(defects: list[Defect], resolution: float, layout: RailLayout) -> list[Defect]:
    """One defect per place within one list: defects whose ranges overlap or whose peaks are closer
    than ``resolution`` (m) are one, at the larger one's height and size, whatever their signs.

    The resolution to use is :func:`mapping_resolution`: the spacing of the shoe levels and a bin.
    Each rail height is seen by both shoe levels, at two car heights one spacing apart, and mapping
    the car-height profile back onto the rail splits it between them; where the estimate lags (a
    change ends up a little later in the trip than the joint) that split is not exact and leaves a
    smaller lobe of the same sign within a spacing of the real one, and near an end of the travel,
    where one shoe level alone sees the joint, the lobe can be a whole spacing away (the other shoe
    level's reading of the same car heights): the "ghost" of the same joint, of either sign (the
    mapping fits the car-height profile's shape, overshoot included: mid-rise, a +62 N joint at 20 m
    and a -33 N ghost at 22.9 m, the top rail bin, seen only from the last car bin of the travel).
    Two real defects that close (joints are a rail segment apart, several resolutions) cannot be
    told apart by the mapping anyway."""
    out: list[Defect] = []
    for d in sorted(defects, key=lambda d: -abs(d.size_n)):  # the largest first: it names the place
        for k, kept in enumerate(out):
            if near(kept, d, resolution):
                out[k] = _absorb(kept, d, layout)
                break
        else:
            out.append(d)
    return sorted(out, key=lambda d: d.height)


def merge_directions(up: list[Defect], down: list[Defect], layout: RailLayout,
                     resolution: float = 0.0) -> list[Defect]:
    """One defect per place: an up and a down defect whose height ranges overlap (or whose peaks are
    closer than ``resolution``, m: see :func:`merge_nearby`) and whose resisting friction changes
    have the same sign are one defect (``directions == ("up", "down")``), its height, size and
    misalignment the mean of both (the misalignment inverse-variance weighted); what is left within
    ``resolution`` of a larger defect is part of it. Ordered by height."""
    if resolution > 0:
        up, down = merge_nearby(up, resolution, layout), merge_nearby(down, resolution, layout)
    used, out = set(), []
    for a in up:
        match = None
        for k, b in enumerate(down):
            if k in used or not _same_sign(a, b):
                continue
            if near(a, b, resolution):
                if match is None or abs(b.height - a.height) < abs(down[match].height - a.height):
                    match = k
        if match is None:
            out.append(a)
            continue
        used.add(match)
        b = down[match]
        h = 0.5 * (a.height + b.height)
        mm, sd = _combine([a.misalignment_mm, b.misalignment_mm], [a.misalignment_sd_mm, b.misalignment_sd_mm])
        sides = {a.rail_side, b.rail_side} - {None}
        notes = "; ".join(sorted({n for n in (a.fit_note, b.fit_note) if n}))
        out.append(Defect(height=h, height_lo=min(a.height_lo, b.height_lo), height_hi=max(a.height_hi, b.height_hi),
                          peak_bin=a.peak_bin if abs(a.size_n) >= abs(b.size_n) else b.peak_bin,
                          size_n=0.5 * (a.size_n + b.size_n), joint=layout.nearest_joint(h), segment=layout.segment(h),
                          directions=("up", "down"), rail_side=sides.pop() if len(sides) == 1 else None,
                          misalignment_mm=mm, misalignment_sd_mm=sd,
                          peak_height=0.5 * ((a.peak_height or a.height) + (b.peak_height or b.height)),
                          fit_note=notes or None))
    out += [b for k, b in enumerate(down) if k not in used]
    if resolution > 0:
        out = merge_nearby(out, resolution, layout)
    return sorted(out, key=lambda d: d.height)


def describe_defect(d: Defect) -> str:
    """One line for people: where, which joint, how big (N and mm)."""
    where = f"rail defect at {d.height:.2f} m"
    if d.joint is not None:
        where += f" (joint at {d.joint:.2f} m, {d.height - d.joint:+.2f} m; segment {d.segment})"
    else:
        where += f" (segment {d.segment})"
    if d.rail_side:
        where += f" on {d.rail_side}"
    size = f"{d.size_n:+.1f} N of friction per shoe level"
    if d.misalignment_mm is not None:
        sd = f" ± {d.misalignment_sd_mm:.2f}" if d.misalignment_sd_mm is not None else ""
        size += f", ≈ {d.misalignment_mm:.2f}{sd} mm joint misalignment"
    elif d.fit_note:
        size += f" ({d.fit_note})"
    return f"{where}: {size}; {'/'.join(d.directions)}"


def locate_on_rail(car_edges, deviation, shoe_offsets, layout: RailLayout, direction: str,
                   threshold_n: float) -> tuple[RailProfile, list[Defect]]:
    """One direction's car-height deviation mapped onto rail height, and its defects: the rail bins
    whose |deviation| exceeds ``threshold_n`` (N), one defect per peak. Sizes in mm are not fitted
    here (that needs the twin: :func:`liftcore.defects.fit_defects`)."""
    if not (threshold_n > 0 and math.isfinite(threshold_n)):
        raise ValueError(f"locate_on_rail: threshold_n must be a positive number of N, got {threshold_n!r}")
    rail = map_to_rail(car_edges, deviation, shoe_offsets)
    alarming = np.abs(np.nan_to_num(rail.deviation)) > threshold_n
    return rail, find_defects(rail.bin_edges, rail.deviation, alarming, layout, direction)
