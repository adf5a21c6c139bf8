"""The KPI and alarm code's iterative loops, compiled: the rail mapping's solver
(:func:`liftcore.monitoring.rail_mapping.map_to_rail`, FISTA on a dense A^T A of at most a few hundred rail bins) and
a trip's level against its baseline (:meth:`liftcore.monitoring.baseline.Baseline.level`, Tukey's biweight).

In numpy each iteration is a dozen array calls of a microsecond or two each on ~40-100 numbers, and
these loops take 10-300 iterations, several times per trip job (issue 12's cost budget for the
baseline and the alarms is 5 ms per trip job in all): milliseconds. Compiled, microseconds. Kept
out of :mod:`liftcore.monitoring` and :mod:`liftcore.monitoring.baseline` (imported lazily) so that importing the
KPI definitions and the rule (the API does) does not import numba.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True)
def fista(AtA: np.ndarray, Aty: np.ndarray, L: float, l1: float, l2: float, max_iter: int, tol: float) -> np.ndarray:
    """argmin_r 0.5 |A r - y|^2 + 0.5 l2 |r|^2 + l1 |r|_1 given A^T A and A^T y (L: a Lipschitz
    constant of the gradient), by FISTA with the adaptive restart of O'Donoghue and Candès; stops
    when no component moves by more than ``tol`` times max(1, max |r|). As the numpy loop it
    replaces, operation for operation."""
    m = Aty.size
    r = np.zeros(m)
    x = np.zeros(m)
    r_new = np.empty(m)
    t = 1.0
    thresh = l1 / L
    for _ in range(max_iter):
        restart = 0.0
        step = 0.0
        big = 0.0
        for i in range(m):
            g = -Aty[i] + l2 * x[i]
            for j in range(m):
                g += AtA[i, j] * x[j]
            u = x[i] - g / L
            a = abs(u) - thresh
            r_new[i] = math.copysign(a, u) if a > 0.0 else 0.0
        for i in range(m):
            restart += (x[i] - r_new[i]) * (r_new[i] - r[i])
        if restart > 0.0:  # momentum against the descent: restart it
            t = 1.0
        t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
        c = (t - 1.0) / t_new
        for i in range(m):
            d = abs(r_new[i] - r[i])
            if d > step:
                step = d
            x[i] = r_new[i] + c * (r_new[i] - r[i])
            r[i] = r_new[i]
            if abs(r[i]) > big:
                big = abs(r[i])
        t = t_new
        if step <= tol * max(1.0, big):
            break
    return r


@nb.njit(cache=True)
def biweight_levels(r: np.ndarray, spread: np.ndarray, k: float, min_bins: int, max_iter: int) -> np.ndarray:
    """Per row of ``r`` (trips x bins, NaN = no value), Tukey's biweight location with each bin's
    scale ``k x spread`` (weights ``(1 - u^2)^2 / spread^2``, u = (r - c) / (k spread)), started at
    the row's median; 0 for a row with fewer than ``min_bins`` values."""
    rows, n = r.shape
    out = np.zeros(rows)
    y = np.empty(n)
    s = np.empty(n)
    for i in range(rows):
        m = 0
        for j in range(n):
            if np.isfinite(r[i, j]) and np.isfinite(spread[j]) and spread[j] > 0.0:
                y[m] = r[i, j]
                s[m] = spread[j]
                m += 1
        if m < min_bins:
            continue
        c: float = np.median(y[:m])
        for _ in range(max_iter):
            num = 0.0
            den = 0.0
            for j in range(m):
                u = (y[j] - c) / (k * s[j])
                if abs(u) < 1.0:
                    w = (1.0 - u * u) ** 2 / (s[j] * s[j])
                    num += w * y[j]
                    den += w
            if den <= 0.0:
                break
            new = num / den
            if abs(new - c) < 1e-9:
                c = new
                break
            c = new
        out[i] = c
    return out


def warmup() -> None:
    """Compile the kernels (numba caches them on disk for later processes)."""
    fista(np.eye(2), np.ones(2), 2.0, 0.1, 0.1, 5, 1e-6)
    biweight_levels(np.zeros((1, 6)), np.ones(6), 4.685, 5, 5)
