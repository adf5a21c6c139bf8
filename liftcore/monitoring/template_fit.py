"""Least squares of a rail defect's twin template, apart from the twin: what sizing a defect needs
once its template is known (the trip job's fit in ``liftcore.monitoring.defect_size`` made it). The
service sizes a defect again on a trip's deviation with the lift's own load dependence taken out
(``app.services.maintenance``) with these, in processes that never load the twin or its compiler.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

TEMPLATE_MM = 1.0  # size of the template fault (small: the response is linear there)


def lstsq_ar1(T: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Sizes, their covariance and the residual sum of squares of y ~ T a.

    Neighbouring bins' residuals are correlated (the estimator's error is smooth over many bins), so
    the covariance is that of independent residuals inflated by (1 + rho) / (1 - rho), rho the
    residuals' lag-one autocorrelation: the usual effective-sample-size correction of an AR(1) error.
    """
    a, *_ = np.linalg.lstsq(T, y, rcond=None)
    res = y - T @ a
    rss = float(res @ res)
    dof = max(1, y.size - T.shape[1])
    rho = 0.0
    if res.size > 2 and rss > 0:
        rho = float(np.clip(np.dot(res[1:], res[:-1]) / rss, 0.0, 0.95))
    cov = (rss / dof) * (1.0 + rho) / (1.0 - rho) * np.linalg.pinv(T.T @ T)
    return a, cov, rss


MIN_SIZING_BINS = 3


def size_on(template_bin: int | None, template: Sequence[float] | None, change) -> tuple[float, float] | None:
    """A defect's misalignment (mm, sd) refitted on ``change`` (N per car-height bin of the trip's own
    bins and direction, NaN: no value), with the template its trip's fit stored (``Defect.template``
    from bin ``Defect.template_bin``: the response to ``TEMPLATE_MM``): least squares of the one template, the uncertainty as :func:`lstsq_ar1`'s. None without a template or with fewer than
    ``MIN_SIZING_BINS`` of its bins valued. The change a baseline leaves (the trip's deviation less the
    lift's learned normal at its load) holds the defect without the lift's own profile, which the raw
    deviation's fit takes partly for the defect (a load-dependent part of it most: a drawn bench's sizes
    of one joint scattered by 0.3 mm with the load, its fits on the change by a few hundredths)."""
    if template is None or template_bin is None:
        return None
    c = np.asarray(change, dtype=float)
    lo = int(template_bin)
    T = np.asarray(template, dtype=float)
    if lo < 0 or lo + T.size > c.size:
        return None
    y = c[lo:lo + T.size]
    ok = np.isfinite(y)
    if ok.sum() < MIN_SIZING_BINS:
        return None
    a, cov, _ = lstsq_ar1(T[ok, None], y[ok])
    return float(a[0] * TEMPLATE_MM), float(math.sqrt(max(cov[0, 0], 0.0)) * TEMPLATE_MM)
