"""The rail mapping's solver loop (:func:`liftcore.kpi.map_to_rail`) compiled: FISTA on a dense
A^T A of at most a few hundred rail bins.

In numpy each iteration is a dozen array calls of a microsecond or two each on ~40-100 numbers, and
a trip's change needs 30-300 iterations: about 1-3 ms per direction, twice per trip job while an
alarm rule fires (issue 12's cost budget is 5 ms per trip job in all). Compiled, the same loop takes
a few microseconds per iteration. Kept out of :mod:`liftcore.kpi` so that importing the KPI
definitions (the API does) does not import numba.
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


def warmup() -> None:
    """Compile the kernel (numba caches it on disk for later processes)."""
    fista(np.eye(2), np.ones(2), 2.0, 0.1, 0.1, 5, 1e-6)
