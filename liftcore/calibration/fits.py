"""The fits of the calibration: mu_eq per rail segment and the drive, by linear least squares over
the twin's own shoe forces (the method, below; the flow is :mod:`liftcore.calibration.calibrate`).

The paper keeps its twin true by calibrating it (section 4.3, its ref. [16]): with the commissioning
sensors (cabin rope tension, cabin acceleration and position) the equivalent friction coefficient
of every rail segment is estimated and written into the twin. This module does that, and
calibrates the drive the friction estimate rests on, by linear least squares over the twin's own
shoe forces.

The regressors come from the twin, not from a second copy of its equations
----------------------------------------------------------------------------
In the twin, a shoe's Coulomb force is ``-mu_eq(h_shoe) N_shoe tanh(v_shoe / v_s)``: linear in
the mu_eq table. The twin is run once per trip with the trip's inputs (the prior twin); at each
fitted sample its compiled output function is evaluated on the recorded state with *indicator* mu
tables (1 on one rail segment, 0 elsewhere). Its ``f_coulomb_cabin`` output is then the friction
that segment would give per unit mu_eq, ``phi_j(t)``, with exactly the twin's normal forces, shoe
heights, sliding velocities and blends. The normal forces depend on mu only through the small
moments friction puts on the bodies, so the fit is repeated once with the twin re-run on the
fitted table (a fixed-point iteration; the second pass moves mu by well under 0.1 %).

Cabin: the force balance with the tension sensor (``fit_cabin``)
----------------------------------------------------------------
``T_meas = g_T [(m_c + L)(g + a) - F_fric] + o_T``: a tension cell of gain g_T and offset o_T,
the cabin's own mass m_c (known to +-1 %), the commissioning load L (test weights: known) and the
guide force ``F_fric = sum_j mu_j phi_j + F_nc`` (F_nc: the twin's non-Coulomb guide forces, the
shoe springs' vertical components on a bent rail). Written for least squares:

    T_meas = g_T (g L - F_nc) + c0 + d_i a - sum_j (g_T mu_j) phi_j

with ``c0 = g_T m_c g + o_T`` and one ``d_i`` per trip absorbing the inertia ``g_T g_a (m_c + L)``
(g_a: the accelerometer's gain; its bias is the mean reading at standstill, removed first). The
gain g_T is taken from the weight of the loads only, not from the acceleration phases, where it
would be confounded with the accelerometer's gain (+-1 %). Why each unknown is identifiable, and
when it is not:

* ``mu_j`` against ``c0``: friction changes sign with the travel direction, ``c0`` does not. On
  trips in *one direction only* the sum of the phi_j is nearly the constant sliding friction and is
  confounded with c0 (and with the +-1 % cabin mass: 70 N on the mid-rise lift, as large as its
  friction). Standstill samples are not used to pin c0: a held car's static friction is
  indeterminate (anything within +-mu N), so only sliding samples enter the fit.
* ``g_T`` against ``c0`` and the friction: only the load changes ``g L``, and a change of load
  between an up and a down ride is confounded with the friction's change of sign, so some
  direction must be travelled at two loads. With *loads all alike* (in every direction) the gain
  of the tension cell is not separable from the cabin mass; it scales the friction by g_T (+-1 %)
  and it is the reference of the torque scale below, where 1 % of the load imbalance is as large as
  the friction. A commissioning trip is therefore best a round trip (bottom to top and back) at a
  known load, two of them at different loads.
* one segment's mu against the others': the shoes must slide over the segment. With *too little
  travel* a segment's column is (nearly) zero and its mu is not identified; it keeps the prior
  twin's value and is reported as not passed.
* left against right rail of the same segment: with both pads of a shoe pair in contact, a
  lateral displacement compresses one rail's pad as much as it relieves the other's, so the two
  rails' normal forces stay nearly equal and only their sum (the segment's mu, mean of the two)
  shows in the cabin's friction. Commissioning loads are therefore centred on the car floor: an
  eccentric load makes the normal forces depend on the left-right difference through the moments
  of the friction itself (measured on the bench: 0.15 m off centre, friction 25 -> 70-87 N, the
  prior's regressors 8.6 N rms off where the true mu_eq table gives 0.35 N), which this linear
  fit does not resolve; such a fit comes out ill-conditioned and is not activated. The difference is fitted too (column phi_left - phi_right) and kept
  only where the data determine it (an eccentric load, shoes on different segments); otherwise both
  rails get the segment's mean, reported as ``separable: false``. The friction the twin predicts
  depends on the difference only through ``N_left - N_right``, which is what the data lacked.

Drive: the sheave's torque balance with the same tension sensor (``fit_drive``)
------------------------------------------------------------------------------
``k_tau i_meas = r T_c - r m_cw (g - r alpha) + J_r alpha + b omega + r F_cw + tau_0`` (i_d = 0
under field orientation, so the reluctance torque vanishes). As least squares in the tension
corrected by the g_T found above:

    r T_meas / g_T = k_tau i_meas + C - J_tot alpha - b omega - r sum_j mu_cw,j phi_cw,j

* ``k_tau`` is the torque per *logged* ampere, 1.5 p psi / g_i: the flux linkage psi and the
  current-sensor gain g_i only ever appear as this product in the torque, and the friction estimate
  needs nothing else (the current is measured, so the EKF never has to predict it from the
  voltages, where psi and g_i would enter apart). It is separated from C by the load: *loads all
  alike* leave it confounded with the constant torque.
* ``C = r m_cw g - k_tau o_i`` is one constant torque: the counterweight's weight and the
  current-sensor offset o_i (and the tension cell's offset) can only be told apart with the drive
  disabled (zero current), which a ride's log does not contain; the friction estimate needs only C,
  which goes into the twin as the counterweight's effective mass.
* ``J_tot = J_r + m_cw r²`` from the acceleration phases; ``b`` (bearing and seal losses) against
  the counterweight's Coulomb friction from the speed ramps: both change sign with direction, only
  b follows the speed; ``mu_cw,j`` (mean of the two counterweight rails) from the height
  dependence at cruise. The counterweight rails' left/right split is never identifiable here.

Everything is relative to the tension cell, whose gain is fitted from the known loads; the sheave
radius (+-0.2 %) is a systematic scale of every torque that the model shares, added to the
reported uncertainties.

Uncertainty and verdict
-----------------------
Standard errors are least-squares ones with the residual variance, inflated by the residuals'
correlation time (the fit's samples are not independent: rope oscillations, joint bumps),
``tau_c = 1 + 2 sum rho_k`` up to the first negative autocorrelation. A calibration is *activated*
only if every check of :func:`verdict` passes (two or more trips, both directions, different loads,
enough travel, every identified mu to 5 %, the torque scale to a quarter of its tolerance);
otherwise the fit is reported with its reasons and not activated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence, cast

import numpy as np

from liftcore.calibration.preparation import TripData, load_spread
from liftcore.physics.params import G, LiftParams

#: a segment is passed when its shoes slide over this fraction of its length (per all trips)
MIN_SEGMENT_COVER = 0.25
#: a left-right difference of a segment's mu is kept when known to this fraction of its mean
SPLIT_STD_MAX = 0.05
#: a difference column below this fraction of its mean column's norm is not fitted
SPLIT_MIN_COLUMN = 0.02
#: singular values of the scaled design matrix below this fraction of the largest are unresolved
RANK_TOLERANCE = 1e-7
UNRESOLVED_VARIANCE = 1e300  # finite, so that zero sensitivities propagate as zeros
#: relative uncertainty of every fitted mu_eq from the twin's normal forces, added in quadrature to
#: the statistical one: the normal forces come from the model lift (masses, inertias and rope within
#: their tolerances), not the real one. Measured on drawn mid-rise and bench lifts (nominal
#: tolerances): errors up to 0.3 % where the statistical std was 0.1-0.15 %.
MU_MODEL_REL_STD = 0.005
#: the tension cell's zero (+-0.5 N, uniform) is confounded with the cabin's weight
TENSION_OFFSET_TOLERANCE_N = 0.5
SHEAVE_RADIUS_TOLERANCE = 0.002
BEARING_PRIOR_TOLERANCE = 0.3  # liftcore.physics.mismatch: bearing and seal losses +-30 %
MU_PRIOR_TOLERANCE = 0.25  # an installation's own mu_eq within +-25 % of the preset's  # liftcore.physics.mismatch, uniform: std = tol / sqrt(3)


# --- least squares --------------------------------------------------------------------------------------

def _correlation_time(e: np.ndarray, max_lag: int = 400) -> float:
    """1 + 2 sum of the residuals' autocorrelation up to its first negative value."""
    e = e - e.mean()
    var = float(e @ e)
    if var <= 0 or e.size < 4:
        return 1.0
    tau = 1.0
    for k in range(1, min(max_lag, e.size // 2)):
        rho = float(e[:-k] @ e[k:]) / var
        if rho <= 0:
            break
        tau += 2.0 * rho
    return tau


@dataclass
class _LSQ:
    theta: np.ndarray
    cov: np.ndarray
    rms: float
    r2: float
    tau_c: float
    residuals: list[np.ndarray]
    condition: float


def _lstsq(blocks: list[tuple[np.ndarray, np.ndarray]],
           priors: Sequence[tuple[int, float, float]] = ()) -> _LSQ:
    """Least squares over stacked (A_i, y_i) blocks (one per trip), correlated-residual covariance.

    ``priors``: (column, value, std) pseudo-observations of single parameters (what the data sheet
    says), weighted against the data by the first pass's effective residual variance.
    """
    if priors:
        first = _lstsq(blocks)
        n_rows = sum(a.shape[0] for a, _ in blocks)
        p = blocks[0][0].shape[1]
        sigma_eff = math.sqrt(first.rms ** 2 * n_rows / max(1, n_rows - p) * first.tau_c)
        rows = np.zeros((len(priors), p))
        ys = np.zeros(len(priors))
        for i, (col, value, std) in enumerate(priors):
            w = sigma_eff / std
            rows[i, col], ys[i] = w, w * value
        # the prior rows scale with the effective (correlation-inflated) residual, so the plain
        # residual variance of the augmented fit must not be inflated a second time
        out = _lstsq_core(blocks + [(rows, ys)], n_prior=len(priors), tau_fixed=first.tau_c)
        return out
    return _lstsq_core(blocks)


def _lstsq_core(blocks: list[tuple[np.ndarray, np.ndarray]], n_prior: int = 0,
                tau_fixed: float | None = None) -> _LSQ:
    A = np.vstack([a for a, _ in blocks])
    y = np.concatenate([b for _, b in blocks])
    scale = np.sqrt((A * A).sum(axis=0))
    scale[scale == 0] = 1.0
    As = A / scale
    U, sv, Vt = np.linalg.svd(As, full_matrices=False)
    keep = sv > RANK_TOLERANCE * sv[0]
    theta_s = Vt[keep].T @ ((U[:, keep].T @ y) / sv[keep])
    theta = theta_s / scale
    e = y - A @ theta
    residuals, k = [], 0
    for a, _ in blocks[:len(blocks) - (1 if n_prior else 0)]:
        residuals.append(e[k:k + a.shape[0]])
        k += a.shape[0]
    n, p = A.shape
    n -= n_prior
    e_data = e[:n]
    sigma2 = float(e_data @ e_data) / max(1, n - p)
    tau = tau_fixed if tau_fixed is not None else (
        max(_correlation_time(r) for r in residuals if r.size) if residuals else 1.0)
    inv = (Vt[keep].T / sv[keep] ** 2) @ Vt[keep]
    cov = sigma2 * tau * inv / np.outer(scale, scale)
    # a parameter with a component along an unresolved direction is not identified: infinite std
    if not keep.all():
        unresolved = np.any(np.abs(Vt[~keep]) > 1e-6, axis=0)
        cov[unresolved, :] = 0.0
        cov[:, unresolved] = 0.0
        cov[np.flatnonzero(unresolved), np.flatnonzero(unresolved)] = UNRESOLVED_VARIANCE
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    yd = y[:n]
    ss = float(((yd - yd.mean()) ** 2).sum())
    return _LSQ(theta, cov, math.sqrt(float(e_data @ e_data) / n),
                1.0 - float(e_data @ e_data) / ss if ss > 0 else 1.0, tau, residuals, cond)


def _est(value: float, std: float | None) -> dict[str, Any]:
    """A value with its standard deviation; ``std`` None: not identified by the data."""
    if std is not None and math.isfinite(std) and std < 1e100:
        return {"value": float(value), "std": float(std)}
    return {"value": float(value), "std": None}


def precise(est: Mapping[str, Any] | None, rel: float) -> bool:
    if not est:
        return False
    return est.get("std") is not None and est["std"] <= rel * abs(est["value"])


# --- the fits ---------------------------------------------------------------------------------------------

def fit_cabin(trips: Sequence[TripData], n_seg: int, prior_mu: dict[str, tuple[float, ...]],
              segment_length: float) -> dict[str, Any]:
    """mu_eq per cabin rail segment, the tension cell's gain and the cabin's mass (module docstring)."""
    cover = cast(np.ndarray, sum(t.cover_c for t in trips))  # trips is not empty: an array, not sum()'s 0
    cover_seg = 0.5 * (cover[:n_seg] + cover[n_seg:])
    passed = [j for j in range(n_seg) if cover_seg[j] >= MIN_SEGMENT_COVER * segment_length]
    fit_gain = load_spread(trips) > 0
    # a left-right difference column that is (nearly) zero carries no information: with a centred
    # load the two rails' normal forces are equal and only the segment's mean is seen
    split = []
    for j in passed:
        mean_norm = math.sqrt(sum(float(np.sum((t.phi_c[:, j] + t.phi_c[:, n_seg + j]) ** 2)) for t in trips))
        diff_norm = math.sqrt(sum(float(np.sum((t.phi_c[:, j] - t.phi_c[:, n_seg + j]) ** 2)) for t in trips))
        if diff_norm > SPLIT_MIN_COLUMN * mean_norm:
            split.append(j)

    def design(split_segs):
        blocks = []
        for t in trips:
            cols = []
            if fit_gain:
                cols.append(G * t.load - t.fnc_c)
            cols.append(np.ones_like(t.accel))
            for other in trips:  # one inertia coefficient per trip
                cols.append(t.accel if other is t else np.zeros_like(t.accel))
            for j in passed:
                cols.append(-(t.phi_c[:, j] + t.phi_c[:, n_seg + j]))
            for j in split_segs:
                cols.append(-(t.phi_c[:, j] - t.phi_c[:, n_seg + j]))
            y = t.tension - (0.0 if fit_gain else G * t.load - t.fnc_c)
            blocks.append((np.column_stack(cols), y))
        return blocks

    if not passed:
        return {"passed": [], "fit": None}
    for _ in range(n_seg + 1):
        lsq = _lstsq(design(split))
        off = (1 if fit_gain else 0) + 1 + len(trips)
        g_t = lsq.theta[0] if fit_gain else 1.0
        mean = lsq.theta[off:off + len(passed)] / g_t
        dstd = np.sqrt(np.maximum(np.diag(lsq.cov)[off + len(passed):], 0.0)) / g_t
        bad = [j for j, s in zip(split, dstd) if s > SPLIT_STD_MAX * max(mean[passed.index(j)], 1e-9)]
        if not bad:
            break
        split = [j for j in split if j not in bad]
    p = lsq.theta.size
    # mu = nu / g_T: first-order propagation of the joint covariance
    J = np.zeros((len(passed) + len(split), p))
    for i in range(len(passed) + len(split)):
        J[i, off + i] = 1.0 / g_t
        if fit_gain:
            J[i, 0] = -lsq.theta[off + i] / g_t ** 2
    cov_mu = J @ lsq.cov @ J.T
    n_mean = len(passed)
    values = np.r_[mean, np.zeros(len(split))]
    mean_of = np.r_[mean, [mean[passed.index(j)] for j in split]]
    # the model floor acts on each rail's mu alike: on the mean fully, not on the difference
    cov_mu = cov_mu + np.diag((MU_MODEL_REL_STD * np.where(np.arange(values.size) < n_mean, mean_of, 0.0)) ** 2)
    std = np.sqrt(np.maximum(np.diag(cov_mu), 0.0))
    segments = []
    mu_out = {rail: list(prior_mu[rail]) for rail in ("cabin-left", "cabin-right")}
    std_out: dict[str, list[float | None]] = {rail: [None] * n_seg for rail in ("cabin-left", "cabin-right")}
    for j in range(n_seg):
        row: dict[str, Any] = {"segment": j, "cover_m": float(cover_seg[j]), "passed": j in passed}
        if j in passed:
            i = passed.index(j)
            m, s = float(mean[i]), float(std[i])
            row["mean"] = _est(m, s)
            if j in split:
                k = len(passed) + split.index(j)
                d, ds = float(lsq.theta[off + k] / g_t), float(std[k])
                c = float(cov_mu[i, k])
                sl, sr = math.sqrt(max(s * s + ds * ds + 2 * c, 0)), math.sqrt(max(s * s + ds * ds - 2 * c, 0))
                vals = {"cabin-left": (m + d, sl), "cabin-right": (m - d, sr)}
                row["separable"] = True
            else:
                vals = {"cabin-left": (m, s), "cabin-right": (m, s)}
                row["separable"] = False
            for rail, (vv, ss) in vals.items():
                if _est(vv, ss)["std"] is not None:  # an unidentified value keeps the prior
                    mu_out[rail][j] = vv
                std_out[rail][j] = ss
                row[rail] = _est(vv, ss)
        segments.append(row)
    c0 = lsq.theta[1 if fit_gain else 0]
    g_std = math.sqrt(lsq.cov[0, 0]) if fit_gain else None
    mass = c0 / (g_t * G)
    i_c0 = 1 if fit_gain else 0
    mass_std = math.sqrt((mass * math.sqrt(lsq.cov[i_c0, i_c0]) / abs(c0)) ** 2
                         + (mass * (g_std or 0.0) / g_t) ** 2
                         + (TENSION_OFFSET_TOLERANCE_N / math.sqrt(3) / G) ** 2)
    return {"passed": passed, "segments": segments, "mu": mu_out, "mu_std": std_out,
            "tension_gain": _est(g_t, g_std) if fit_gain else None,
            "cabin_mass": _est(mass, mass_std) if fit_gain else None,
            "fit": {"rms_N": lsq.rms, "r2": lsq.r2, "correlation_time_blocks": lsq.tau_c,
                    "condition": lsq.condition, "samples": int(sum(r.size for r in lsq.residuals)),
                    "rms_per_trip_N": [float(np.sqrt(np.mean(r * r))) if r.size else None
                                       for r in lsq.residuals]}}


def fit_drive(trips: Sequence[TripData], params: LiftParams, tension_gain: float, tension_gain_std: float,
              n_seg: int, segment_length: float) -> dict[str, Any]:
    """Torque per logged ampere, constant torque, inertia, bearing losses, counterweight mu_eq."""
    r = params.rope.car_radius
    cover = cast(np.ndarray, sum(t.cover_cw for t in trips))  # trips is not empty: an array, not sum()'s 0
    cover_seg = 0.5 * (cover[:n_seg] + cover[n_seg:])
    passed = [j for j in range(n_seg) if cover_seg[j] >= MIN_SEGMENT_COVER * segment_length]
    fit_scale = load_spread(trips) > 0
    kt_prior = 1.5 * params.motor.pole_pairs * params.motor.flux_linkage
    blocks = []
    for t in trips:
        y = r * t.tension / tension_gain + r * t.fnc_cw - t.torque_model_error
        cols = [np.ones_like(y), -t.alpha, -t.omega] + [-r * (t.phi_cw[:, j] + t.phi_cw[:, n_seg + j])
                                                        for j in passed]
        if fit_scale:
            cols.insert(0, t.current)
        else:  # the torque scale cannot be told from the constant: keep the prior's, flag it
            y = y - kt_prior * t.current
        blocks.append((np.column_stack(cols), y))
    # what is known before the data: the bearing losses to +-30 % and the counterweight rails'
    # mu_eq to +-25 % (uniform); the counterweight's friction has no sensor of its own, and
    # unmodelled bumps on its rails (joints out of line) leak into b and mu_cw through the torque
    # residual, so the data sheet keeps them in bounds when the data cannot
    k0 = 1 if fit_scale else 0
    b_nom = params.machine.bearing_damping
    mu_nom = params.counterweight_rails.mu_nominal
    priors = [(k0 + 2, b_nom, BEARING_PRIOR_TOLERANCE * b_nom / math.sqrt(3))]
    priors += [(k0 + 3 + i, mu_nom, MU_PRIOR_TOLERANCE * mu_nom / math.sqrt(3)) for i in range(len(passed))]
    lsq = _lstsq(blocks, priors)
    theta, cov = lsq.theta.copy(), lsq.cov.copy()
    # every identified torque is in units of the tension cell times the nominal radius: the gain's
    # uncertainty scales them all, the radius tolerance is a systematic scale of the same kind
    rel_sys = (tension_gain_std / tension_gain) ** 2 + (SHEAVE_RADIUS_TOLERANCE / math.sqrt(3)) ** 2
    cov_total = cov + rel_sys * np.outer(theta, theta)
    sd = np.sqrt(np.diag(cov_total))
    k = 0
    out: dict[str, Any] = {}
    if fit_scale:
        out["torque_per_logged_ampere"] = _est(theta[0], sd[0])
        k = 1
    else:
        out["torque_per_logged_ampere"] = {"value": kt_prior, "std": None}
    C, Jt, b = theta[k], theta[k + 1], theta[k + 2]
    m_cw = C / (r * G)
    out["constant_torque"] = _est(C, sd[k])
    out["counterweight_effective_mass"] = _est(m_cw, sd[k] / (r * G))
    out["total_inertia"] = _est(Jt, sd[k + 1])
    out["rotor_inertia"] = _est(Jt - m_cw * r * r, sd[k + 1])
    out["bearing_damping"] = _est(b, sd[k + 2])
    mu_cw = []
    for i, j in enumerate(passed):
        mu_cw.append({"segment": j, "mean": _est(theta[k + 3 + i], sd[k + 3 + i]), "separable": False})
    out["cw_segments"] = mu_cw
    out["cw_passed"] = passed
    out["fit"] = {"rms_Nm": lsq.rms, "r2": lsq.r2, "correlation_time_blocks": lsq.tau_c,
                  "condition": lsq.condition}
    return out


def fit_voltage(trips: Sequence[TripData], params: LiftParams,
                torque_per_ampere: Mapping[str, Any] | None) -> dict[str, Any]:
    """The machine's resistance and inductances, and the scale of the logged voltages.

    In logged units (``i_log = g_i i``, ``v_log = g_v v``) the dq voltage equations are those of a
    PMSM with ``R' = g_v R / g_i``, ``L' = g_v L / g_i`` and back-EMF constant ``psi' = g_v psi``:

        v_q = R' i_q + L_q' di_q/dt + p omega (L_d' i_d + psi'),   v_d = R' i_d + L_d' di_d/dt - p omega L_q' i_q

    linear in (R', psi', L_q', L_d'), fitted jointly; R' is seen at standstill (the holding current)
    and in the load changes, psi' in the speed. The torque balance gives the torque per logged ampere,
    ``1.5 p psi_T`` with ``psi_T = psi / g_i``: one flux linkage cannot be both (they differ by
    ``g_v g_i``, +-3 % within the tolerances). Scaling the logged voltages by ``s_v = psi_T / psi'`` (=
    ``1 / (g_v g_i)``) makes the machine in (logged amperes, scaled volts) an exact PMSM with flux
    linkage psi_T, resistance ``s_v R'`` and inductances ``s_v L'``, with the power of the real
    one: that is what the twin and the estimator get (the voltage scale as a channel gain).
    """
    rows_q = [t.volt_rows_q for t in trips if t.volt_rows_q is not None]
    rows_d = [t.volt_rows_d for t in trips if t.volt_rows_d is not None]
    if not rows_q:
        return {}
    blocks = []
    for q, d in zip(rows_q, rows_d):
        zeros = np.zeros(d.shape[0])
        A = np.vstack([np.column_stack([q[:, 0], q[:, 1], q[:, 2], q[:, 3]]),
                       np.column_stack([d[:, 0], zeros, -d[:, 1], d[:, 2]])])
        # columns: R', psi', L_q', L_d' (the q rows' di_q/dt and the d rows' omega*i_q carry L_q')
        A = np.column_stack([A[:, 0], A[:, 1], np.r_[q[:, 2], -d[:, 1]], np.r_[q[:, 3], d[:, 2]]])
        blocks.append((A, np.r_[q[:, 4], d[:, 3]]))
    lsq = _lstsq(blocks)
    sd = np.sqrt(np.maximum(np.diag(lsq.cov), 0.0))
    R_, psi_, Lq_, Ld_ = lsq.theta
    out: dict[str, Any] = {"resistance_logged": _est(R_, sd[0]), "emf_flux_logged": _est(psi_, sd[1]),
                           "inductance_q_logged": _est(Lq_, sd[2]), "inductance_d_logged": _est(Ld_, sd[3]),
                           "fit": {"rms_V": lsq.rms, "r2": lsq.r2}}
    if torque_per_ampere and torque_per_ampere.get("std") is not None and psi_ > 0:
        psi_t = torque_per_ampere["value"] / (1.5 * params.motor.pole_pairs)
        s_v = psi_t / psi_
        rel = float(np.hypot(sd[1] / psi_, torque_per_ampere["std"] / torque_per_ampere["value"]))
        out["voltage_scale"] = _est(s_v, s_v * rel)
        # the scale's uncertainty (the torque scale's, mostly) carries into every scaled value
        out["resistance"] = _est(s_v * R_, s_v * math.hypot(sd[0], rel * R_))
        out["inductance_q"] = _est(s_v * Lq_, s_v * math.hypot(sd[2], rel * Lq_))
        out["inductance_d"] = _est(s_v * Ld_, s_v * math.hypot(sd[3], rel * Ld_))
    return out
