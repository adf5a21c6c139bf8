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

    @property
    def deviation(self) -> np.ndarray:
        return self.estimated - self.twin

    def to_dict(self) -> dict[str, Any]:
        return {
            "count": [int(c) for c in self.count],
            "estimated": _nan_to_none(self.estimated),
            "twin": _nan_to_none(self.twin),
            "deviation": _nan_to_none(self.deviation),
            "measured": None if self.measured is None else _nan_to_none(self.measured),
            "kpis": self.kpis.to_dict(),
        }


@dataclass(frozen=True)
class TripAnalysis:
    """What a trip job stores: profiles per direction on ``bin_edges`` plus scalar KPIs.

    ``to_dict()`` is the JSON-able structure ``liftcore.analysis.analyse_trip`` returns (either this
    object or that dict is accepted by the service)::

        {"bin_edges": [...],
         "directions": {"up": {"count": [...], "estimated": [...], "twin": [...], "deviation": [...],
                               "measured": [...] | None, "kpis": {ScalarKpis fields}},
                        "down": {...}},          # a direction without samples is absent
         "meta": {...}}                          # free-form: model, sensors, runtimes, versions
    """

    bin_edges: np.ndarray
    directions: dict[str, DirectionProfiles]
    meta: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"bin_edges": [float(e) for e in self.bin_edges],
                "directions": {d: p.to_dict() for d, p in self.directions.items()},
                "meta": dict(self.meta)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TripAnalysis":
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
            count = arrays["count"].astype(np.int64)
            k = scalar_kpis(edges, count, arrays["estimated"], arrays["twin"], meas_a)
            out[name] = DirectionProfiles(name, count, arrays["estimated"], arrays["twin"], meas_a, k)
        return cls(edges, out, dict(d.get("meta") or {}))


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
                     meta: dict[str, Any] | None = None) -> TripAnalysis:
    """Profiles and KPIs of one trip from per-sample cabin height ``z``, velocity ``v`` and frictions.

    ``f_estimated`` is the EKF's cabin friction, ``f_twin`` the twin's prediction and ``f_measured``
    (commissioning trips) the one measured from rope tension, all in the same sign convention.
    """
    z = _as_1d("z", z)
    n = z.shape[0]
    v = _as_1d("v", v, n)
    fe = _as_1d("f_estimated", f_estimated, n)
    ft = _as_1d("f_twin", f_twin, n)
    fm = None if f_measured is None else _as_1d("f_measured", f_measured, n)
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
        out[name] = DirectionProfiles(name, count, est, tw, meas, scalar_kpis(edges, count, est, tw, meas))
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
