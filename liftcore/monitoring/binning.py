"""Height bins, binned means and the scalar KPIs of a profile: the units everything in
:mod:`liftcore.monitoring` is counted in. Pure numpy: no web, no database.

The KPI of rail condition is the *deviation profile*: the EKF's estimated cabin friction minus the
digital twin's predicted friction, averaged on fixed height bins, per travel direction. A misaligned
joint shows as a local peak of the deviation at the joint's height.

Conventions
-----------
* Heights in m (cabin guide reference point), forces in N, bins ``[e_i, e_{i+1})``.
* Samples are assigned to ``up`` when the cabin velocity exceeds ``v_min`` and to ``down`` below
  ``-v_min``; the start/stop phases near standstill are left out (friction there is sticking, not
  sliding, and would dominate the bins of the landings).
* Bin means are plain sample means; a bin with no sample is NaN (``None`` in the JSON forms).
* Scalar KPIs over a profile: RMS and max of the deviation weight every *populated bin* equally (every
  height counts the same, however fast the cabin passed it); the mean frictions weight bins by their
  sample counts (they are the trip's mean friction over the binned samples).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

DIRECTIONS = ("up", "down")

#: the car-height bin width (m) of a lift no preset names (``liftmon estimate`` on an unknown one)
OTHER_BIN_WIDTH_M = 0.1


def bin_width(params) -> float:
    """The car-height bin width (m) a lift is analysed on by default (an installation that configures
    none, the service's default bins, ``liftmon estimate``): a fifth of the rails' bracket half-span,
    rounded to 5 cm, at least 5 cm. A misaligned joint's kink spans +- that, so its peak covers ten
    bins: the bench's 0.3125 m gives 5 cm, the mid-rise's 1.25 m 25 cm."""
    return max(0.05, round(params.cabin_rails.bracket_half_span / 5 / 0.05) * 0.05)


def default_bin_width(preset: str) -> float:
    """:func:`bin_width` of the named preset (any shipped lift type), :data:`OTHER_BIN_WIDTH_M` for
    a name that is none."""
    from liftcore.physics.params import preset as preset_params

    try:
        return bin_width(preset_params(preset))
    except KeyError:
        return OTHER_BIN_WIDTH_M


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


def as_1d(name: str, x, n: int | None = None) -> np.ndarray:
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
    edges = as_1d("edges", edges)
    z = as_1d("z", z)
    f = as_1d("f", f, z.shape[0])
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
    rms: float | None
    mx: float | None
    h: float | None
    if ok.any():
        d = dev[ok]
        rms = float(np.sqrt(np.mean(d * d)))
        i = int(np.flatnonzero(ok)[np.argmax(np.abs(d))])
        mx, h = float(abs(dev[i])), float(bin_centres(edges)[i])
    else:
        rms = mx = h = None
    meas = None if measured is None else _weighted_mean(np.asarray(measured, dtype=float), count)
    return ScalarKpis(int(count.sum()), rms, mx, h, _weighted_mean(est, count), _weighted_mean(tw, count), meas)


def nan_to_none(a) -> list[float | None]:
    return [None if not math.isfinite(x) else float(x) for x in np.asarray(a, dtype=float)]


def none_to_nan(a) -> np.ndarray:
    return np.array([np.nan if x is None else x for x in a], dtype=float)


G = 9.80665  # m/s², standard gravity (as liftcore.physics.params.G)


def measured_friction(f_rope_cabin, a_cabin, mass_kg: float, g: float = G) -> np.ndarray:
    """Cabin guide friction measured on a commissioning trip: rope tension minus inertia and weight.

    The cabin's vertical balance ``m a = F_rope − m g + F_fric`` gives ``F_fric = m (a + g) − F_rope``,
    with ``m`` the cabin mass plus its load and ``F_fric`` signed along +z (negative while the cabin
    moves up), the sign convention of the twin's ``true_f_fric_cabin``.
    """
    f = as_1d("f_rope_cabin", f_rope_cabin)
    a = as_1d("a_cabin", a_cabin, f.shape[0])
    if not (math.isfinite(mass_kg) and mass_kg > 0):
        raise ValueError(f"measured_friction: mass_kg must be positive, got {mass_kg}")
    return mass_kg * (a + g) - f


def direction_masks(v, v_min: float = 0.02) -> dict[str, np.ndarray]:
    """Samples moving up (v > v_min) and down (v < -v_min)."""
    v = as_1d("v", v)
    return {"up": v > v_min, "down": v < -v_min}
