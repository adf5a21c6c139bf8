"""The deviation against rail height: from the car's height bins to the rail's, through the shoe
levels (the derivation below). Pure numpy; the solver's loop is compiled in
:mod:`liftcore.monitoring.kernels`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from liftcore.monitoring.binning import as_1d, bin_centres, nan_to_none, none_to_nan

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
    d = as_1d("deviation", deviation)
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


def check_offsets(shoe_offsets) -> np.ndarray:
    o = np.asarray(shoe_offsets, dtype=float).reshape(-1)
    if o.size == 0 or not np.all(np.isfinite(o)):
        raise ValueError(f"shoe_offsets must be one or more finite heights (m), got {shoe_offsets!r}")
    return o


def rail_bin_edges(car_edges, shoe_offsets) -> np.ndarray:
    """Rail-height bins of the car bins' width covering every rail height a shoe level sees.

    The car bins are extended by whole bins below (the lowest shoe below the lowest car height) and
    above, so a rail bin and a car bin at the same index offset share their edges.
    """
    e = as_1d("car_edges", car_edges)
    if e.size < 2 or np.any(np.diff(e) <= 0):
        raise ValueError("car_edges must be increasing, at least 2")
    w = _uniform_width(e, "rail_bin_edges")
    o = check_offsets(shoe_offsets)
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
    z = as_1d("car_heights", car_heights)
    o = check_offsets(shoe_offsets)
    edges = as_1d("rail_edges", rail_edges)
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
                "deviation": nan_to_none(self.deviation), "coverage": [float(c) for c in self.coverage],
                "shoe_offsets": list(self.shoe_offsets), "fit_rms": self.fit_rms}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RailProfile:
        try:
            edges = np.asarray(d["bin_edges"], dtype=float)
            dev = none_to_nan(d["deviation"])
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
    car_edges = as_1d("car_edges", car_edges)
    dev = as_1d("deviation", deviation, car_edges.size - 1)
    if l1 is None:
        l1 = max(RAIL_L1_N, RAIL_NOISE_FACTOR * deviation_noise(dev))
    if not (l1 >= 0 and l2 > 0 and math.isfinite(l1) and math.isfinite(l2)):
        raise ValueError(f"map_to_rail: need l1 >= 0 and l2 > 0, got l1={l1}, l2={l2}")
    offsets = check_offsets(shoe_offsets)
    edges = rail_bin_edges(car_edges, offsets) if rail_edges is None else as_1d("rail_edges", rail_edges)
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
        from liftcore.monitoring.kernels import fista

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
