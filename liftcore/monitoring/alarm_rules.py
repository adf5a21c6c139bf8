"""The alarm rules over an installation's recent trips, per height bin: k of the last n trips over a
threshold, and a CUSUM for slow growth. Pure numpy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from liftcore.monitoring.binning import bin_centres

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
        sp, sn = cusum_update(sp, sn, x, slack)
    return sp, sn, np.maximum(sp, sn) > limit


def cusum_update(pos, neg, x, slack: float) -> tuple[np.ndarray, np.ndarray]:
    """One trip more of the two-sided CUSUM: S+ = max(0, S+ + x - slack), S- = max(0, S- - x - slack)
    per bin; a bin the trip has no value for (NaN) keeps its sums. (The recursion of :func:`cusum`,
    and of the learned baseline's CUSUM, which carries S+ and S- from trip to trip.)"""
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x)
    xs = np.where(ok, x, 0.0)
    return (np.where(ok, np.maximum(0.0, pos + xs - slack), pos),
            np.where(ok, np.maximum(0.0, neg - xs - slack), neg))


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

    def latest(i: int | np.integer) -> float:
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
