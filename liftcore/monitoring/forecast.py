"""How fast a rail defect grows, and when it reaches the maintenance limit.

Each trip that shows a defect sizes it (``liftcore.monitoring.defect_size``: a joint misalignment in mm
with its uncertainty). A joint working loose grows over weeks; one knocked out of line jumps and stays.
This module turns a defect's series of sizes into a growth model and a due date: the time at which the
model reaches the installation's maintenance limit, with an interval.

Models, nested, linear in their coefficients (``t`` centred on the series' mean time):

* ``none``: a constant size (a joint that moved once and stays);
* ``linear``: a + b t (a joint working loose at a steady rate);
* ``accelerating``: a + b t + c t^2 with c > 0 (a loose joint loosening faster).

Robust to outliers: the largest model is fitted by iteratively reweighted least squares with Huber's
weights on the residuals in units of a robust scale (the median absolute deviation), so one trip sized
wrongly (a bad log, a passenger jumping) counts as a mild residual, not a squared one. Every model is then
fitted with those same weights and a higher order is chosen only when it lowers the Bayesian information
criterion by more than ``EVIDENCE_BIC`` (strong evidence on Kass and Raftery's scale): a higher order
must earn its parameter, so a steady defect measured with scatter is ``none``, not a slow trend (with
the criterion's minimum alone, one steady series in ten of 30 sizes read as growth). A trip's own uncertainty weighs it relative to the others (clipped to a factor
of four, so one overconfident fit cannot carry the series).

Robust to a change of load mix: the size fitted from one trip depends a little on its load (the twin's
template and the real lift differ most at the load imbalance). When the series' loads vary, every model
carries a load term, so a week of heavier trips is not read as growth.

The due date's interval comes from the chosen model's coefficient uncertainty: coefficients drawn from
their (Student-t) distribution, each draw's crossing time, and the draws' quantiles. A draw that never
reaches the limit makes the upper end open (``due_hi`` None: it may never be due).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MODELS = ("none", "linear", "accelerating")
HUBER_K = 1.345  # 95 % efficiency at the normal, in robust scales
MAD_TO_SIGMA = 1.4826
#: a trip's weight from its own uncertainty is clipped to this factor of the series' median weight either way
WEIGHT_CLIP = 4.0
#: below this standard deviation of the load fractions no load term is fitted (it could not be told from time)
MIN_LOAD_SPREAD = 0.1
#: the smallest residual scale (mm): sizes identical to round-off would make every model's criterion infinite
MIN_SCALE_MM = 1e-3
#: how much lower (BIC) a higher-order model must be to be chosen over a lower one
EVIDENCE_BIC = 6.0
INTERVAL = 0.9  # the due date's interval: the central 90 % of the draws
DRAWS = 4000


@dataclass(frozen=True)
class GrowthFit:
    """One model fitted to a defect's sizes: ``coef`` on the powers of ``t - t_ref`` (then the load
    term when ``load_ref`` is set), their covariance, the robust residual scale (mm)."""

    model: str
    coef: np.ndarray
    cov: np.ndarray
    t_ref: float
    load_ref: float | None
    scale: float
    n: int
    bic: float

    @property
    def order(self) -> int:
        return MODELS.index(self.model)

    def size_at(self, t) -> np.ndarray:
        """The model's size (mm) at time(s) ``t``, at the series' mean load."""
        x = np.asarray(t, dtype=float) - self.t_ref
        return np.asarray(sum(self.coef[k] * x ** k for k in range(self.order + 1)))

    def rate_at(self, t: float) -> float:
        """Growth rate (mm per unit of t) at ``t``."""
        x = float(t) - self.t_ref
        return float(sum(k * self.coef[k] * x ** (k - 1) for k in range(1, self.order + 1)))

    def size_sd_at(self, t: float) -> float:
        x = float(t) - self.t_ref
        g = np.zeros(self.coef.size)
        g[:self.order + 1] = [x ** k for k in range(self.order + 1)]
        return float(math.sqrt(max(g @ self.cov @ g, 0.0)))


@dataclass(frozen=True)
class Forecast:
    """When a defect reaches ``limit_mm``: ``due`` in the series' time unit (None: the model does not
    reach it; at or before ``now``: already there), its interval (``due_hi`` None: open above), the
    chosen model, and the size and growth rate now."""

    model: str
    limit_mm: float
    now: float
    size_mm: float
    size_sd_mm: float
    rate_mm: float
    due: float | None
    due_lo: float | None
    due_hi: float | None
    n_observations: int
    note: str

    @property
    def reached(self) -> bool:
        return self.due is not None and self.due <= self.now


def _design(t: np.ndarray, order: int, t_ref: float, load: np.ndarray | None, load_ref: float | None) -> np.ndarray:
    x = t - t_ref
    cols = [x ** k for k in range(order + 1)]
    if load is not None and load_ref is not None:
        cols.append(load - load_ref)
    return np.column_stack(cols)


def _wls(X: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Weighted least squares: coefficients, (X'WX)^-1 and the weighted residual sum of squares."""
    sw = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(X * sw[:, None], y * sw, rcond=None)
    r = y - X @ coef
    xtwx_inv = np.linalg.pinv((X * w[:, None]).T @ X)
    return coef, xtwx_inv, float(np.sum(w * r * r))


def _robust_weights(X: np.ndarray, y: np.ndarray, prior: np.ndarray, iterations: int = 30) -> tuple[np.ndarray, float]:
    """Huber IRLS on ``X``: the final weights (prior x Huber) and the robust scale of the residuals."""
    w = prior.copy()
    scale = MIN_SCALE_MM
    for _ in range(iterations):
        coef, _, _ = _wls(X, y, w)
        r = (y - X @ coef) * np.sqrt(prior)
        scale = max(MAD_TO_SIGMA * float(np.median(np.abs(r - np.median(r)))), MIN_SCALE_MM)
        u = np.abs(r) / (HUBER_K * scale)
        new = prior * np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-12))
        if np.allclose(new, w, rtol=1e-6, atol=0):
            break
        w = new
    return w, scale


def fit_growth(t, size_mm, sd_mm=None, load=None) -> list[GrowthFit]:
    """Every model the series supports (``none`` always; ``linear`` from 3 sizes at different times,
    ``accelerating`` from 5), fitted with the same robust weights; the chosen one first (the lowest
    order no higher one beats by ``EVIDENCE_BIC``), the others by order. An
    ``accelerating`` fit whose curvature is not positive is dropped (that is a slowing growth, which
    ``linear`` describes without promising a deceleration nobody measured)."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(size_mm, dtype=float)
    ok = np.isfinite(t) & np.isfinite(y)
    t, y = t[ok], y[ok]
    n = t.size
    if n == 0:
        raise ValueError("fit_growth: no finite sizes")
    prior = np.ones(n)
    if sd_mm is not None:
        sd = np.asarray(sd_mm, dtype=float)[ok]
        good = np.isfinite(sd) & (sd > 0)
        if good.any():
            v = np.where(good, 1.0 / np.where(good, sd, 1.0) ** 2, np.nan)
            mid = float(np.nanmedian(v))
            prior = np.clip(np.where(good, v, mid) / mid, 1.0 / WEIGHT_CLIP, WEIGHT_CLIP)
    x_load = None
    load_ref = None
    if load is not None:
        lo = np.asarray(load, dtype=float)[ok]
        if np.all(np.isfinite(lo)) and n >= 4 and float(np.std(lo)) >= MIN_LOAD_SPREAD:
            x_load, load_ref = lo, float(np.mean(lo))
    t_ref = float(np.mean(t))
    distinct = np.unique(t).size
    orders = [0] + ([1] if distinct >= 3 else []) + ([2] if distinct >= 5 else [])
    orders = [k for k in orders if n >= k + 2 + (x_load is not None)] or [0]
    top = max(orders)
    w, scale = _robust_weights(_design(t, top, t_ref, x_load, load_ref), y, prior)
    fits = []
    for k in orders:
        X = _design(t, k, t_ref, x_load, load_ref)
        coef, xtwx_inv, rss = _wls(X, y, w)
        p = X.shape[1]
        sigma2 = max(rss / max(n - p, 1), (MIN_SCALE_MM ** 2) * float(np.mean(w)))
        bic = n * math.log(max(rss / n, (MIN_SCALE_MM ** 2) * float(np.mean(w)))) + p * math.log(n)
        fit = GrowthFit(MODELS[k], coef, sigma2 * xtwx_inv, t_ref, load_ref, max(scale, math.sqrt(sigma2)), n, bic)
        if k == 2 and not coef[2] > 0:
            continue
        fits.append(fit)
    chosen = fits[0]
    for fit in fits[1:]:
        if fit.bic < chosen.bic - EVIDENCE_BIC:
            chosen = fit
    return [chosen] + [f for f in fits if f is not chosen]


def _crossing(fit: GrowthFit, coef: np.ndarray, limit: float, start: float) -> np.ndarray:
    """Per row of ``coef``: the earliest t >= ``start`` at which the model reaches ``limit`` (inf: never)."""
    c = np.atleast_2d(coef)
    x0 = start - fit.t_ref
    a = c[:, 0] - limit
    b = c[:, 1] if fit.order >= 1 else np.zeros(len(c))
    q = c[:, 2] if fit.order >= 2 else np.zeros(len(c))
    at_start = a + b * x0 + q * x0 ** 2 >= 0
    out = np.full(len(c), np.inf)
    out[at_start] = start
    with np.errstate(invalid="ignore", divide="ignore"):
        # linear rows (q == 0): a + b x = 0
        lin = ~at_start & (q == 0) & (b > 0)
        out[lin] = fit.t_ref + (-a[lin] / b[lin])
        # quadratic rows: the larger root of q x^2 + b x + a (q > 0: above the limit beyond it)
        quad = ~at_start & (q != 0)
        disc = b * b - 4 * q * a
        real = quad & (disc >= 0)
        r_hi = (-b + np.sqrt(np.where(real, disc, 0.0))) / (2 * np.where(q != 0, q, 1.0))
        r_lo = (-b - np.sqrt(np.where(real, disc, 0.0))) / (2 * np.where(q != 0, q, 1.0))
        root = np.where(q > 0, r_hi, r_lo)  # q < 0 (a drawn curvature of the other sign): the first crossing
        hit = real & (root >= x0)
        out[hit] = fit.t_ref + root[hit]
    return np.maximum(out, start)


def forecast(t, size_mm, limit_mm: float, now: float | None = None, sd_mm=None, load=None,
             seed: int = 0) -> Forecast:
    """The defect's growth model and the time it reaches ``limit_mm`` (see the module's text), from its
    sizes at times ``t`` (any unit: the due date is in the same); ``now`` defaults to the last time."""
    if not limit_mm > 0:
        raise ValueError(f"forecast: the maintenance limit must be > 0 mm, got {limit_mm}")
    t = np.asarray(t, dtype=float)
    fits = fit_growth(t, size_mm, sd_mm, load)
    best = fits[0]
    start = float(np.nanmin(t))
    now = float(np.nanmax(t)) if now is None else float(now)
    due = float(_crossing(best, best.coef, limit_mm, start)[0])
    rng = np.random.default_rng(seed)
    dof = max(best.n - best.coef.size, 1)
    try:
        chol = np.linalg.cholesky(best.cov + 1e-15 * np.eye(best.coef.size))
    except np.linalg.LinAlgError:
        chol = np.diag(np.sqrt(np.clip(np.diag(best.cov), 0, None)))
    z = rng.standard_normal((DRAWS, best.coef.size)) * np.sqrt(dof / rng.chisquare(dof, DRAWS))[:, None]
    draws = _crossing(best, best.coef + z @ chol.T, limit_mm, start)
    tail = (1 - INTERVAL) / 2
    ordered = np.sort(draws)  # inf (never) sorts last: an order statistic, not an interpolation of inf
    lo, hi = (float(ordered[min(int(q * (DRAWS - 1)), DRAWS - 1)]) for q in (tail, 1 - tail))
    size = float(best.size_at(now))
    rate = best.rate_at(now)
    growth = "no growth" if best.model == "none" else f"{best.model} growth"
    if math.isfinite(due):
        note = f"{growth}: {'at or over' if due <= now else 'reaches'} the {limit_mm:g} mm limit"
    elif best.model == "none":
        note = f"no growth: {size:.2f} mm stays below the {limit_mm:g} mm limit"
    else:
        note = f"{growth}: does not reach the {limit_mm:g} mm limit"
    return Forecast(model=best.model, limit_mm=float(limit_mm), now=now, size_mm=size,
                    size_sd_mm=best.size_sd_at(now), rate_mm=rate,
                    due=due if math.isfinite(due) else None,
                    due_lo=float(lo) if math.isfinite(lo) else None,
                    due_hi=float(hi) if math.isfinite(hi) else None,
                    n_observations=best.n, note=note)
