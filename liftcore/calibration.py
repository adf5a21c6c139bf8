"""Each installation's own twin: mu_eq per rail segment and the drive, from commissioning trips.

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

import dataclasses
import json
import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

# what a commissioning trip must carry, and its check: in a module of its own that a service can
# import without the twin (re-exported here)
from liftcore.commissioning import COMMISSIONING_NEEDED, SERVICE_NEEDED, CalibrationError, check_commissioning  # noqa: F401
from liftcore.trip.triplog import TripLog
from liftcore.physics import twin as _twin
from liftcore.physics.params import G, LiftParams, preset
from liftcore.physics.rails import RAILS, Fault, RailSet

TWIN_FORMAT = "liftmon-twin"
TWIN_FORMAT_VERSION = 1

MIN_TRIPS = 2
MIN_SLIDING_S = 1.0  # per direction
#: the loads must span this fraction of the rated load to separate gains from constants
MIN_LOAD_SPREAD = 0.25
#: a segment is passed when its shoes slide over this fraction of its length (per all trips)
MIN_SEGMENT_COVER = 0.25
MU_REL_STD_MAX = 0.05
#: the torque scale must be known to this fraction of its tolerance (flux linkage +-3 %, current
#: gain +-1 %: liftcore.physics.mismatch)
TORQUE_SCALE_TOLERANCE = math.hypot(0.03, 0.01)
TORQUE_SCALE_STD_MAX = TORQUE_SCALE_TOLERANCE / 4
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
TENSION_GAIN_TOLERANCE = 0.01
BEARING_PRIOR_TOLERANCE = 0.3  # liftcore.physics.mismatch: bearing and seal losses +-30 %
MU_PRIOR_TOLERANCE = 0.25  # an installation's own mu_eq within +-25 % of the preset's  # liftcore.physics.mismatch, uniform: std = tol / sqrt(3)
#: sliding samples: |v| above this fraction of the rated speed (the tanh of the twin's Coulomb
#: friction is saturated there, and the car is sliding, not sticking)
V_MIN_FRACTION = 0.1
FIT_RATE_HZ = 200.0  # samples are averaged into blocks at this rate before fitting


# --- the installation's twin ------------------------------------------------------------------------

@dataclass(frozen=True)
class Twin:
    """An installation's twin: a preset, parameter overrides and mu_eq per rail segment.

    ``calibration`` is the record of the fit that produced it (``None`` for the plain preset).
    """

    preset: str
    overrides: dict[str, dict[str, float]] = field(default_factory=dict)
    mu: dict[str, tuple[float, ...]] = field(default_factory=dict)
    calibration: dict[str, Any] | None = None
    #: known rail faults of the installation (``liftcore.physics.rails.parse_fault`` specs), e.g. a
    #: diagnosed misalignment a what-if may realign
    faults: tuple[str, ...] = ()
    #: logged channel -> gain to apply before the twin and the estimator use it (the voltage scale
    #: of :func:`fit_voltage`)
    channel_gains: dict[str, float] = field(default_factory=dict)

    def corrected(self, log: TripLog) -> TripLog:
        """The log with the twin's channel gains applied (unchanged without any)."""
        return apply_channel_gains(log, self.channel_gains)

    def params(self) -> LiftParams:
        return preset(self.preset).with_overrides(self.overrides)

    def fault_list(self) -> list[Fault]:
        from liftcore.physics.rails import parse_fault
        return [parse_fault(f) for f in self.faults]

    def rails(self, faults: Iterable[Fault] = ()) -> RailSet:
        """The twin's rails: its mu_eq tables, its known faults and ``faults``."""
        return RailSet.for_lift(self.params(), [*self.fault_list(), *faults],
                                {k: tuple(v) for k, v in self.mu.items()})

    def installation_config(self, **config: Any) -> dict[str, Any]:
        """The keys of ``liftcore.analysis.analyse_trip``'s configuration this twin sets (preset,
        overrides, mu), merged into ``config``."""
        return {**config, "preset": self.preset, "overrides": self.overrides,
                "mu": {k: list(v) for k, v in self.mu.items()}, "channel_gains": dict(self.channel_gains)}

    @property
    def active(self) -> bool:
        return self.calibration is None or bool(self.calibration.get("verdict", {}).get("activate"))

    def to_dict(self) -> dict[str, Any]:
        return {"format": TWIN_FORMAT, "version": TWIN_FORMAT_VERSION, "preset": self.preset,
                "overrides": self.overrides, "mu": {k: list(v) for k, v in self.mu.items()},
                "faults": list(self.faults), "channel_gains": dict(self.channel_gains),
                "calibration": self.calibration}

    @classmethod
    def from_dict(cls, obj: Mapping[str, Any], where: str = "twin") -> "Twin":
        if not isinstance(obj, Mapping) or obj.get("format") != TWIN_FORMAT:
            raise CalibrationError(f"{where}: not a liftmon twin file (expected \"format\": \"{TWIN_FORMAT}\")")
        if obj.get("version") != TWIN_FORMAT_VERSION:
            raise CalibrationError(f"{where}: twin file version {obj.get('version')!r} is not "
                                   f"{TWIN_FORMAT_VERSION}")
        try:
            twin = cls(preset=str(obj["preset"]), overrides=dict(obj.get("overrides") or {}),
                       mu={str(k): tuple(float(m) for m in v) for k, v in (obj.get("mu") or {}).items()},
                       calibration=obj.get("calibration"),
                       faults=tuple(str(f) for f in (obj.get("faults") or ())),
                       channel_gains={str(k): float(v) for k, v in (obj.get("channel_gains") or {}).items()})
            twin.rails()  # validates preset, overrides and the mu tables
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{where}: {exc}") from None
        return twin

    def save(self, path: str) -> None:
        import os
        import tempfile
        directory = os.path.dirname(os.path.abspath(path))
        fd, tmp = tempfile.mkstemp(dir=directory, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(self.to_dict(), fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str) -> "Twin":
        try:
            with open(path) as fh:
                obj = json.load(fh)
        except (OSError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"cannot read twin file {path!r}: {exc}") from None
        return cls.from_dict(obj, where=path)


def apply_channel_gains(log: TripLog, gains: Mapping[str, float]) -> TripLog:
    """``log`` with each named channel multiplied by its gain (channels it lacks are skipped)."""
    cols = {ch: float(g) * np.asarray(log[ch], float) for ch, g in gains.items() if log.has(ch)}
    return log.with_columns(cols) if cols else log


def nominal_twin(preset_name: str) -> Twin:
    preset(preset_name)  # unknown names raise here
    return Twin(preset_name)


# --- per-trip preparation -----------------------------------------------------------------------------

def _indicator_tables(MT: np.ndarray, rails: Sequence[int]) -> list[tuple[int, int, np.ndarray]]:
    out = []
    for k in rails:
        n = int(MT[k, 2])
        for j in range(n):
            t = MT.copy()
            t[:, 4:] = 0.0
            t[k, 4 + j] = 1.0
            out.append((k, j, t))
    return out


@dataclass
class _TripData:
    trip_id: str
    load: float
    # block means over sliding samples
    tension: np.ndarray
    accel: np.ndarray  # cabin acceleration, bias removed
    current: np.ndarray
    alpha: np.ndarray
    omega: np.ndarray
    v: np.ndarray
    z: np.ndarray
    phi_c: np.ndarray  # (n, 2 * n_seg_c): cabin-left segments, then cabin-right
    phi_cw: np.ndarray  # (n, 2 * n_seg_cw)
    fnc_c: np.ndarray
    fnc_cw: np.ndarray
    torque_model_error: np.ndarray  # the twin's own torque balance residual (see _prepare_trip)
    cover_c: np.ndarray  # sliding distance of shoes per (rail, segment), m (sum over shoes / 2)
    cover_cw: np.ndarray
    hold_current: float
    hold_samples: int
    travel: float  # sliding distance, m
    directions: str
    # the machine's dq voltage equations: block means over sliding and standstill samples
    volt_rows_q: np.ndarray | None = None  # columns i_q, p*omega, di_q/dt, p*omega*i_d, v_q
    volt_rows_d: np.ndarray | None = None  # columns i_d, p*omega*i_q, di_d/dt, v_d


def _block_mean(x: np.ndarray, block: int) -> np.ndarray:
    n = (x.shape[0] // block) * block
    return x[:n].reshape(n // block, block, *x.shape[1:]).mean(axis=1)


def _prepare_trip(log: TripLog, twin: Twin, params: LiftParams, rails: RailSet) -> _TripData:
    check_commissioning(log)
    from liftcore.estimation.ekf import start_height

    rate = log.meta.rate_hz
    load = float(log.meta.load_kg)
    offset = tuple(log.meta.extra.get("load_offset") or (0.0, 0.0))
    res = _twin.run(params, np.asarray(log["w_ref"], float), rate, start_height(log), load_kg=load,
                    load_offset=(float(offset[0]), float(offset[1])), rails=rails)
    r = params.rope.sheave_radius
    t = np.asarray(log["t"], float)
    phi = np.asarray(log["phi"], float)
    omega = np.gradient(phi, t)
    v = r * omega
    a_meas = np.asarray(log["a_cabin"], float)
    w_ref = np.asarray(log["w_ref"], float)
    moving_ref = np.abs(w_ref) > 0
    first_move = int(np.argmax(moving_ref)) if moving_ref.any() else w_ref.size
    # at standstill before the ride the car is held still: the accelerometer reads its bias
    still = np.zeros(w_ref.size, bool)
    still[:first_move] = True
    if still.sum() >= 10:
        bias = float(np.mean(a_meas[still]))
        hold_current = float(np.mean(np.asarray(log["i_q"], float)[still]))
    else:
        bias, hold_current = 0.0, float("nan")
    v_min = V_MIN_FRACTION * params.motion.rated_speed
    sliding = (np.abs(v) > v_min) & (np.abs(res.outputs["v_cabin"]) > v_min)
    block = max(1, int(round(rate / FIT_RATE_HZ)))
    # runs of sliding samples, cut into whole blocks
    idx = np.flatnonzero(sliding)
    if idx.size:
        starts = np.r_[0, np.flatnonzero(np.diff(idx) > 1) + 1]
        ends = np.r_[starts[1:], idx.size]
        keep = np.concatenate([idx[s:s + ((e - s) // block) * block] for s, e in zip(starts, ends)])
    else:
        keep = idx
    module = _twin.compiled_twin()
    values = _twin.parameter_values(params, load, res.load_offset)
    q = module.sim_params(_twin.parameter_vector(module, values))
    FT, MT = rails.tables()
    ind_c = _indicator_tables(MT, (0, 1))
    ind_cw = _indicator_tables(MT, (2, 3))
    names = module.OUTPUT_NAMES
    i_cc, i_ccw = names.index("f_coulomb_cabin"), names.index("f_coulomb_cw")
    # regressors at each block's middle sample (they vary slowly: normal forces, segment heights)
    mids = keep.reshape(-1, block)[:, block // 2] if keep.size else keep
    phi_c = np.empty((mids.size, len(ind_c)))
    phi_cw = np.empty((mids.size, len(ind_cw)))
    dx = np.empty(len(module.STATE_NAMES))
    y = np.empty(len(names))
    u = np.zeros(1)
    X = res.states
    for row, s in enumerate(mids):
        u[0] = w_ref[s]
        xs = X[s]
        for col, (_, _, tab) in enumerate(ind_c):
            module.sim_rhs_outputs(0.0, xs, u, q, FT, tab, dx, y)
            phi_c[row, col] = y[i_cc]
        for col, (_, _, tab) in enumerate(ind_cw):
            module.sim_rhs_outputs(0.0, xs, u, q, FT, tab, dx, y)
            phi_cw[row, col] = y[i_ccw]
    o = res.outputs
    fnc_c = o["f_fric_cabin"] - o["f_coulomb_cabin"]
    fnc_cw = o["f_fric_cw"] - o["f_coulomb_cw"]
    # the sheave balance of fit_drive is exact only for rigid supports and a cw moving as -r*phi;
    # the twin has the rope's stretch and the machine set's rocking. Its own residual of that
    # balance, with its own parameters, is the structure error; subtracted from the measured one it
    # leaves the parameter errors (on the exact mid-rise lift: torque scale -0.07 % -> see tests)
    pm, mw = params.motor, params.counterweight.mass
    om_tw = np.gradient(o["phi"], t)
    torque_model_error = (r * o["f_rope_cabin"]
                          - (1.5 * pm.pole_pairs * pm.flux_linkage * o["i_q"] + r * mw * G
                             - (params.machine.rotor_inertia + mw * r * r) * o["alpha"]
                             - params.machine.bearing_damping * om_tw - r * o["f_fric_cw"]))

    def bm(x):
        return _block_mean(np.asarray(x, float)[keep], block)

    vb = bm(v)
    dt_block = block / rate
    # sliding distance per segment column: |phi| / (normal force) is the share of the shoes on it
    def cover(phi_cols):
        tot = np.abs(phi_cols).sum(axis=1, keepdims=True)
        share = np.divide(np.abs(phi_cols), tot, out=np.zeros_like(phi_cols), where=tot > 0)
        # share sums to 1 over columns: times 2 rails -> distance a rail's shoes slid on the segment
        return 2.0 * (share * (np.abs(vb) * dt_block)[:, None]).sum(axis=0)

    volt_q = volt_d = None
    if all(log.has(c) for c in ("v_q", "v_d", "i_d")):
        pw = params.motor.pole_pairs * omega
        iq, id_ = np.asarray(log["i_q"], float), np.asarray(log["i_d"], float)
        vq, vd = np.asarray(log["v_q"], float), np.asarray(log["v_d"], float)
        diq, did = np.gradient(iq, t), np.gradient(id_, t)
        rows = np.flatnonzero(sliding | still)
        rows = rows[: (rows.size // block) * block]

        def vb_(x):
            return _block_mean(x[rows], block)
        volt_q = np.column_stack([vb_(iq), vb_(pw), vb_(diq), vb_(pw * id_), vb_(vq)])
        volt_d = np.column_stack([vb_(id_), vb_(pw * iq), vb_(did), vb_(vd)])
    z_meas = np.asarray(log["z_cabin"], float)
    directions = "+".join(d for d, sign in (("up", 1), ("down", -1)) if np.any(np.sign(vb) == sign))
    return _TripData(
        trip_id=log.meta.trip_id, load=load, tension=bm(log["f_rope_cabin"]), accel=bm(a_meas) - bias,
        current=bm(log["i_q"]), alpha=bm(log["alpha"]), omega=bm(omega), v=vb, z=bm(z_meas),
        phi_c=phi_c, phi_cw=phi_cw, fnc_c=bm(fnc_c), fnc_cw=bm(fnc_cw),
        torque_model_error=bm(torque_model_error),
        cover_c=cover(phi_c), cover_cw=cover(phi_cw),
        hold_current=hold_current, hold_samples=int(still.sum()), volt_rows_q=volt_q, volt_rows_d=volt_d,
        travel=float(np.sum(np.abs(vb)) * dt_block), directions=directions or "none")


def _fmt_std(est: Mapping[str, Any]) -> str:
    return "(not identified)" if est.get("std") is None else f"{est['std']:.2g}"


def _load_spread(trips: Sequence[_TripData]) -> float:
    """The largest load difference among trips sliding in the same direction (kg)."""
    spread = 0.0
    for sign in (+1, -1):
        loads = [t.load for t in trips if np.sum(np.sign(t.v) == sign) * (1.0 / FIT_RATE_HZ) >= MIN_SLIDING_S]
        if len(loads) > 1:
            spread = max(spread, max(loads) - min(loads))
    return spread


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
    ok = std is not None and math.isfinite(std) and std < 1e100
    return {"value": float(value), "std": float(std) if ok else None}


def _precise(est: Mapping[str, Any] | None, rel: float) -> bool:
    return bool(est) and est.get("std") is not None and est["std"] <= rel * abs(est["value"])


# --- the fits ---------------------------------------------------------------------------------------------

def fit_cabin(trips: Sequence[_TripData], n_seg: int, prior_mu: dict[str, tuple[float, ...]],
              segment_length: float) -> dict[str, Any]:
    """mu_eq per cabin rail segment, the tension cell's gain and the cabin's mass (module docstring)."""
    cover = sum(t.cover_c for t in trips)
    cover_seg = 0.5 * (cover[:n_seg] + cover[n_seg:])
    passed = [j for j in range(n_seg) if cover_seg[j] >= MIN_SEGMENT_COVER * segment_length]
    fit_gain = _load_spread(trips) > 0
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
        diff = lsq.theta[off + len(passed):] / g_t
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
    std_out = {rail: [None] * n_seg for rail in ("cabin-left", "cabin-right")}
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


def fit_drive(trips: Sequence[_TripData], params: LiftParams, tension_gain: float, tension_gain_std: float,
              n_seg: int, segment_length: float) -> dict[str, Any]:
    """Torque per logged ampere, constant torque, inertia, bearing losses, counterweight mu_eq."""
    r = params.rope.sheave_radius
    cover = sum(t.cover_cw for t in trips)
    cover_seg = 0.5 * (cover[:n_seg] + cover[n_seg:])
    passed = [j for j in range(n_seg) if cover_seg[j] >= MIN_SEGMENT_COVER * segment_length]
    fit_scale = _load_spread(trips) > 0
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


def fit_voltage(trips: Sequence[_TripData], params: LiftParams,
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


# --- verdict ------------------------------------------------------------------------------------------------

def verdict(trips: Sequence[_TripData], params: LiftParams, cabin: dict, drive: dict) -> dict[str, Any]:
    """Whether the fit may be activated, with the reasons it may not (module docstring)."""
    reasons: list[str] = []
    if len(trips) < MIN_TRIPS:
        reasons.append(f"too few trips: {len(trips)} (at least {MIN_TRIPS}, in both directions)")
    dur = {+1: 0.0, -1: 0.0}
    for t in trips:
        dt = 1.0 / FIT_RATE_HZ
        dur[+1] += float(np.sum(t.v > 0)) * dt
        dur[-1] += float(np.sum(t.v < 0)) * dt
    for d, name in ((+1, "up"), (-1, "down")):
        if dur[d] < MIN_SLIDING_S:
            reasons.append(f"one direction only: {dur[d]:.1f} s sliding {name} (at least {MIN_SLIDING_S:g} s "
                           "needed: friction is told from constant forces by its change of sign)")
    loads = [t.load for t in trips]
    rated = params.motion.rated_load
    if _load_spread(trips) < MIN_LOAD_SPREAD * rated:
        reasons.append(f"loads all alike: {min(loads):g}..{max(loads):g} kg, at most "
                       f"{_load_spread(trips):g} kg apart in one direction (a spread of at least "
                       f"{MIN_LOAD_SPREAD * rated:g} kg, {MIN_LOAD_SPREAD:.0%} of rated, in the same "
                       "direction separates the tension cell's gain and the torque scale from constant "
                       "forces and from friction)")
    if not cabin.get("passed"):
        seg = params.cabin_rails.segment_length
        reasons.append(f"too little travel: no cabin rail segment slid over for "
                       f"{MIN_SEGMENT_COVER * seg:g} m ({MIN_SEGMENT_COVER:.0%} of a segment); travel per "
                       f"trip {', '.join(f'{t.travel:.2f}' for t in trips)} m")
    for row in cabin.get("segments") or []:
        if row.get("passed"):
            m = row["mean"]
            if not _precise(m, MU_REL_STD_MAX):
                reasons.append(f"ill-conditioned: cabin segment {row['segment']} mu_eq {m['value']:.4f} "
                               f"+- {_fmt_std(m)} (more than {MU_REL_STD_MAX:.0%})")
    kt = drive.get("torque_per_logged_ampere")
    if kt and not _precise(kt, TORQUE_SCALE_STD_MAX):
        reasons.append(f"ill-conditioned: torque per logged ampere {kt['value']:.5g} +- {_fmt_std(kt)} "
                       f"(more than a quarter of its {TORQUE_SCALE_TOLERANCE:.1%} tolerance)")
    b = drive.get("bearing_damping")
    if b and not (b["value"] > 0 and _precise(b, BEARING_PRIOR_TOLERANCE / math.sqrt(3))):
        reasons.append(f"ill-conditioned: bearing damping {b['value']:.4g} +- {_fmt_std(b)} N m s/rad "
                       "(not better known than from the data sheet)")
    return {"activate": not reasons, "reasons": reasons}


# --- the calibration ---------------------------------------------------------------------------------------

def calibrate(logs: Sequence[TripLog], preset_name: str | None = None, prior: Twin | None = None,
              iterations: int = 2) -> Twin:
    """The installation's twin from its commissioning trips; its ``calibration`` holds the fit.

    ``prior`` (default: the preset) supplies the normal forces of the first pass and every value
    the trips do not identify. The returned twin carries the verdict; an inactive one must not
    replace the installation's twin.
    """
    if not logs:
        raise CalibrationError("no trips to calibrate from")
    for log in logs:
        check_commissioning(log)
    if prior is None:
        name = preset_name or logs[0].meta.preset
        if not name:
            raise CalibrationError("no preset: pass one (--preset) or a prior twin")
        prior = nominal_twin(name)
    elif preset_name and preset_name != prior.preset:
        raise CalibrationError(f"the prior twin is of preset {prior.preset!r}, not {preset_name!r}")
    base = prior.params()
    rails0 = prior.rails()
    geo_c, geo_cw = base.cabin_rails, base.counterweight_rails
    n_c, n_cw = int(geo_c.n_segments), int(geo_cw.n_segments)
    prior_mu = {rail: rails0.segment_mu(rail) for rail in RAILS}
    params, mu = base, dict(prior_mu)
    overrides = {g: dict(v) for g, v in prior.overrides.items()}
    history = []
    for it in range(max(1, iterations)):
        rails = RailSet.for_lift(params, prior.fault_list(), mu)
        trips = [_prepare_trip(log, prior, params, rails) for log in logs]
        cabin = fit_cabin(trips, n_c, prior_mu, geo_c.segment_length)
        if cabin.get("fit") is None:
            drive = {}
            break
        g_t = cabin["tension_gain"]
        if not g_t or g_t["std"] is None:  # not identified: the cell's own tolerance (+-1 %)
            g_t = {"value": 1.0, "std": TENSION_GAIN_TOLERANCE / math.sqrt(3)}
        drive = fit_drive(trips, params, g_t["value"], g_t["std"], n_cw, geo_cw.segment_length)
        kt = drive.get("torque_per_logged_ampere") or {}
        drive["voltage"] = fit_voltage(trips, params, kt)
        mu = {**mu, "cabin-left": tuple(cabin["mu"]["cabin-left"]),
              "cabin-right": tuple(cabin["mu"]["cabin-right"])}
        cw_mu = list(prior_mu["cw-left"])
        for row in drive["cw_segments"]:
            if row["mean"]["std"] is not None:
                cw_mu[row["segment"]] = min(max(row["mean"]["value"], 0.0), 1.99)
        mu["cw-left"] = mu["cw-right"] = tuple(cw_mu)
        new = _drive_overrides(base, cabin, drive)
        for g, vals in new.items():
            overrides.setdefault(g, {}).update(vals)
        params = preset(prior.preset).with_overrides(overrides)
        history.append({"iteration": it, "mu_cabin_mean": [row.get("mean", {}).get("value")
                                                           for row in cabin["segments"]]})
    ver = verdict(trips, base, cabin, drive)
    mu_std = dict(cabin.get("mu_std") or {})
    cw_std: list[float | None] = [None] * n_cw
    for row in drive.get("cw_segments", []):
        cw_std[row["segment"]] = row["mean"]["std"]
    mu_std["cw-left"] = mu_std["cw-right"] = cw_std
    record = {
        "created": datetime.now(timezone.utc).isoformat(),
        "source_trips": [{"trip_id": t.trip_id, "load_kg": t.load, "travel_m": t.travel,
                          "directions": t.directions} for t in trips],
        "cabin": {k: v for k, v in cabin.items() if k not in ("mu", "mu_std")},
        "drive": drive, "mu_std": mu_std, "iterations": history, "verdict": ver,
    }
    for rail in RAILS:
        mu[rail] = tuple(min(max(float(m), 0.0), 1.99) for m in mu[rail])
    gains = dict(prior.channel_gains)
    scale = (drive.get("voltage") or {}).get("voltage_scale")
    if scale and scale.get("std") is not None:
        gains.update({"v_q": scale["value"], "v_d": scale["value"]})
    return Twin(prior.preset, overrides, {k: tuple(v) for k, v in mu.items()}, record, prior.faults, gains)


def _drive_overrides(base: LiftParams, cabin: dict, drive: dict) -> dict[str, dict[str, float]]:
    """Parameter overrides of the identified quantities (see the module docstring for what each
    absorbs: flux linkage per logged ampere, counterweight mass with the constant torque)."""
    out: dict[str, dict[str, float]] = {}
    def identified(est):
        return bool(est) and est.get("std") is not None and est["value"] > 0

    kt = drive.get("torque_per_logged_ampere")
    if identified(kt):
        out.setdefault("motor", {})["flux_linkage"] = kt["value"] / (1.5 * base.motor.pole_pairs)
    if identified(drive.get("counterweight_effective_mass")):
        out.setdefault("counterweight", {})["mass"] = drive["counterweight_effective_mass"]["value"]
    if identified(drive.get("rotor_inertia")):
        out.setdefault("machine", {})["rotor_inertia"] = drive["rotor_inertia"]["value"]
    if identified(drive.get("bearing_damping")):
        out.setdefault("machine", {})["bearing_damping"] = drive["bearing_damping"]["value"]
    if identified(cabin.get("cabin_mass")):
        out.setdefault("cabin", {})["mass"] = cabin["cabin_mass"]["value"]
    volt = drive.get("voltage") or {}
    if identified(volt.get("voltage_scale")):
        for key, name in (("resistance", "resistance"), ("inductance_q", "inductance_q"),
                          ("inductance_d", "inductance_d")):
            # i_d stays near zero under field orientation, so L_d is seen barely or not at all; a
            # value not known to 5 % would make the twin's current loop arbitrarily stiff
            if identified(volt.get(key)) and _precise(volt.get(key), 0.05):
                out.setdefault("motor", {})[name] = volt[key]["value"]
    return out


# --- synthetic commissioning trips ------------------------------------------------------------------------

def round_trip_reference(params: LiftParams, rate_hz: float, low: float | None = None,
                         high: float | None = None, pause_s: float = 1.0, t_before: float = 0.5,
                         t_after: float = 0.5) -> np.ndarray:
    """Sheave speed reference of a commissioning round trip: ``low`` to ``high``, a stop of
    ``pause_s``, and back (both directions in one log, at one load)."""
    lo = params.motion.lowest if low is None else low
    hi = params.motion.highest if high is None else high
    up = _twin.speed_reference(params, lo, hi, rate_hz, t_before, pause_s / 2)
    down = _twin.speed_reference(params, hi, lo, rate_hz, pause_s / 2, t_after)
    return np.concatenate([up, down[1:]])


def simulate_commissioning(real: LiftParams, rails: RailSet, load_kg: float, *, trip_id: str,
                           rate_hz: float = 1000.0, w_ref: np.ndarray | None = None,
                           start_height: float | None = None, mismatch=None, seed: int = 0,
                           installation: str | None = None) -> TripLog:
    """A synthetic commissioning trip of the lift ``real`` on ``rails`` (default: a round trip),
    logged through the miscalibrated sensors of ``mismatch`` (a :class:`~liftcore.physics.mismatch.Mismatch`),
    with the preset's sensor noise."""
    from liftcore.physics.sensors import trip_log

    if w_ref is None:
        w_ref = round_trip_reference(real, rate_hz)
        start_height = real.motion.lowest
    h0 = real.motion.lowest if start_height is None else start_height
    res = _twin.run(real, w_ref, rate_hz, h0, load_kg=load_kg, rails=rails)
    log = trip_log(res, trip_id=trip_id, mode="commissioning", seed=seed, faults=rails.faults,
                   installation=installation)
    return mismatch.apply_to_log(log) if mismatch is not None else log


# --- the load from the holding torque -----------------------------------------------------------------------

#: metadata (``extra``) marking a trip's load_kg as read from the load-weighing device
LOAD_SOURCE_KEY = "load_source"
LOAD_SOURCE_DEVICE = "weighing-device"
LOAD_TOLERANCE_KEY = "load_tolerance_kg"  # the device's tolerance, a half-width in kg


@dataclass(frozen=True)
class LoadEstimate:
    """A trip's load (kg) with its standard deviation and where it came from."""

    value: float
    std: float
    source: str  # "holding-torque", "holding-torque+device"
    holding: dict[str, float]
    cruise: dict[str, float] | None
    device: dict[str, float] | None
    consistent: bool  # holding and cruise estimates agree within 3 combined std

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _std_of(twin: Twin, *path: str) -> float:
    node: Any = twin.calibration or {}
    for key in path:
        node = node.get(key) if isinstance(node, Mapping) else None
    if isinstance(node, Mapping) and node.get("std") is not None:
        return float(node["std"])
    return 0.0


def _mu_rel_std(twin: Twin) -> float:
    """The largest relative std of the twin's mu_eq; an uncalibrated twin: the +-25 % (uniform)
    by which an installation's own mu_eq differs from the preset's."""
    table = (twin.calibration or {}).get("mu_std") or {}
    rel = [s / m for rail, stds in table.items() for s, m in zip(stds, twin.mu.get(rail, ()))
           if s is not None and m > 0]
    return max(rel) if rel else 0.25 / math.sqrt(3)


def load_needs_estimate(log: TripLog) -> bool:
    """True when a trip's load is missing or comes from the load-weighing device."""
    return log.meta.load_kg is None or log.meta.extra.get(LOAD_SOURCE_KEY) == LOAD_SOURCE_DEVICE


def estimate_load(log: TripLog, twin: Twin) -> LoadEstimate:
    """The car's load from the drive's holding torque before the ride, checked at constant speed.

    Held still with the brake open, the sheave's balance is ``k_tau i_hold = r (T_c - T_cw)`` with
    ``T_c = (m_c + L) g - F_c,static`` and ``T_cw = m_cw g - F_cw,static``: the load follows from
    the calibrated torque per logged ampere, the counterweight's effective mass (which carries the
    current offset) and the cabin's mass. The static frictions are indeterminate, anywhere within
    +- the sliding friction of each body; that bound (uniform) is the dominant uncertainty. The
    constant-speed phase gives a second value with the twin's sliding friction; it is a *check*
    only, never used for the load: it assumes the friction is the twin's, and a load taken from it
    would absorb exactly the friction change the KPI is there to show.
    A load-weighing device's reading (metadata ``load_source: weighing-device`` with
    ``load_tolerance_kg``) is combined with the holding-torque value by inverse variance.
    """
    for ch in ("w_ref", "i_q", "phi"):
        if not log.has(ch):
            raise CalibrationError(f"trip {log.meta.trip_id!r}: estimating the load needs channel {ch}")
    params = twin.params()
    r, kt = params.rope.sheave_radius, 1.5 * params.motor.pole_pairs * params.motor.flux_linkage
    w_ref = np.asarray(log["w_ref"], float)
    i_q = np.asarray(log["i_q"], float)
    moving = np.abs(w_ref) > 0
    n_hold = int(np.argmax(moving)) if moving.any() else w_ref.size
    if n_hold < 10:
        raise CalibrationError(f"trip {log.meta.trip_id!r}: no standstill before the ride ({n_hold} samples "
                               "with zero speed reference) to read the holding torque from")
    i_hold = float(np.mean(i_q[:n_hold]))
    m_c, m_cw = params.cabin.mass, params.counterweight.mass
    holding = (kt * i_hold / r + m_cw * G) / G - m_c
    # the twin's sliding frictions bound the static ones
    from liftcore.estimation.ekf import start_height
    device = None
    if log.meta.load_kg is not None and log.meta.extra.get(LOAD_SOURCE_KEY) == LOAD_SOURCE_DEVICE:
        tol = log.meta.extra.get(LOAD_TOLERANCE_KEY)
        if not isinstance(tol, (int, float)) or not tol > 0:
            raise CalibrationError(f"trip {log.meta.trip_id!r}: a load from the weighing device needs "
                                   f"extra.{LOAD_TOLERANCE_KEY} (its tolerance in kg, > 0)")
        device = {"value": float(log.meta.load_kg), "std": float(tol) / math.sqrt(3)}
    guess = max(holding, 0.0)
    res = _twin.run(params, w_ref, log.meta.rate_hz, start_height(log), load_kg=guess, rails=twin.rails())
    o = res.outputs
    v = o["v_cabin"]
    cruise_mask = np.abs(v) > 0.9 * params.motion.rated_speed
    slide = np.abs(v) > V_MIN_FRACTION * params.motion.rated_speed
    f_c = float(np.mean(np.abs(o["f_fric_cabin"][slide]))) if slide.any() else 0.0
    f_cw = float(np.mean(np.abs(o["f_fric_cw"][slide]))) if slide.any() else 0.0
    rel_kt = _std_of(twin, "drive", "torque_per_logged_ampere") / kt
    var = ((f_c ** 2 + f_cw ** 2) / 3.0 / G ** 2
           + (rel_kt * kt * i_hold / (r * G)) ** 2
           + _std_of(twin, "drive", "counterweight_effective_mass") ** 2
           + _std_of(twin, "cabin", "cabin_mass") ** 2
           + (kt / (r * G)) ** 2 * float(np.var(i_q[:n_hold])) / n_hold)
    hold = {"value": float(holding), "std": math.sqrt(var), "static_friction_bound_N": {"cabin": f_c, "counterweight": f_cw},
            "holding_current_A": i_hold}
    cruise = None
    consistent = True
    if cruise_mask.sum() > 10:
        t = np.asarray(log["t"], float)
        omega = np.gradient(np.asarray(log["phi"], float), t)
        alpha = np.asarray(log["alpha"], float) if log.has("alpha") else np.gradient(omega, t)
        J, b = params.machine.rotor_inertia + m_cw * r * r, params.machine.bearing_damping
        k = cruise_mask
        tension = (kt * i_q[k] + r * m_cw * G - J * alpha[k] - b * omega[k]) / r - o["f_fric_cw"][k]
        per_sample = (tension + o["f_fric_cabin"][k]) / (G + r * alpha[k]) - m_c
        mu_rel = _mu_rel_std(twin)
        c_var = ((rel_kt * kt * float(np.mean(np.abs(i_q[k]))) / (r * G)) ** 2
                 + _std_of(twin, "drive", "counterweight_effective_mass") ** 2
                 + _std_of(twin, "cabin", "cabin_mass") ** 2
                 + (mu_rel * (f_c + f_cw) / G) ** 2
                 # samples averaged at 20 Hz count as independent (the rope modes are faster)
                 + float(np.var(per_sample)) / max(1, k.sum() // max(1, int(log.meta.rate_hz / 20))))
        cruise = {"value": float(np.mean(per_sample)), "std": math.sqrt(c_var)}
        consistent = abs(cruise["value"] - hold["value"]) <= 3 * math.hypot(cruise["std"], hold["std"])
    if device is not None:
        w_h, w_d = 1 / hold["std"] ** 2, 1 / device["std"] ** 2
        value = (w_h * hold["value"] + w_d * device["value"]) / (w_h + w_d)
        std, source = 1 / math.sqrt(w_h + w_d), "holding-torque+device"
    else:
        value, std, source = hold["value"], hold["std"], "holding-torque"
    return LoadEstimate(float(max(value, 0.0)), float(std), source, hold, cruise, device, bool(consistent))


def with_estimated_load(log: TripLog, estimate: LoadEstimate) -> TripLog:
    """The trip with ``load_kg`` replaced by the estimate, which is kept in ``extra.load_estimate``
    (with the device's reading, if any, in ``extra.load_reported_kg``)."""
    extra = {**log.meta.extra, "load_estimate": estimate.to_dict()}
    if log.meta.load_kg is not None:
        extra["load_reported_kg"] = log.meta.load_kg
    meta = log.meta.model_copy(update={"load_kg": estimate.value, "extra": extra})
    return TripLog(meta, dict(log.columns))


# --- what-if: a maintenance action on the installation's twin ------------------------------------------------

@dataclass(frozen=True)
class Realign:
    """Re-align the joint at ``height``: remove the twin's misalignments there (on ``rail``, or on
    every rail)."""

    height: float
    rail: str | None = None


@dataclass(frozen=True)
class SetMu:
    """Give one rail segment (0: the bottom one) a new mu_eq (re-lubrication, cleaning, new shoes)."""

    rail: str
    segment: int
    value: float


def parse_action(spec: str) -> Realign | SetMu:
    """``realign:HEIGHT[:RAIL]`` or ``mu:RAIL:SEGMENT:VALUE``."""
    from liftcore.physics.rails import rail_index
    parts = spec.split(":")
    try:
        if parts[0] == "realign" and len(parts) in (2, 3):
            if len(parts) == 3:
                rail_index(parts[2])
            h = float(parts[1])
            if not math.isfinite(h):
                raise ValueError("the height must be finite")
            return Realign(h, parts[2] if len(parts) == 3 else None)
        if parts[0] == "mu" and len(parts) == 4:
            rail_index(parts[1])
            value = float(parts[3])
            if not (0.0 <= value < 2.0):
                raise ValueError(f"mu_eq must be in [0, 2), got {value}")
            return SetMu(parts[1], int(parts[2]), value)
    except ValueError as exc:
        raise ValueError(f"bad action {spec!r}: {exc}") from None
    raise ValueError(f"bad action {spec!r}: expected realign:HEIGHT[:RAIL] or mu:RAIL:SEGMENT:VALUE")


def apply_actions(twin: Twin, actions: Sequence[Realign | SetMu], extra_faults: Sequence[Fault] = ()
                  ) -> tuple[list[Fault], list[Fault], dict[str, tuple[float, ...]]]:
    """(faults before, faults after, mu table after) of the actions on the twin and ``extra_faults``."""
    from liftcore.physics.rails import JointMisalignment
    before = [*twin.fault_list(), *extra_faults]
    after = list(before)
    rails = twin.rails(extra_faults)
    mu = {rail: list(rails.segment_mu(rail)) for rail in RAILS}
    for action in actions:
        if isinstance(action, Realign):
            tol = 0.5 * rails.cabin.segment_length
            hit = [f for f in after if isinstance(f, JointMisalignment) and abs(f.height - action.height) <= tol
                   and (action.rail is None or f.rail == action.rail)]
            if not hit:
                where = f" on {action.rail}" if action.rail else ""
                known = ", ".join(f"{f.rail} at {f.height:g} m" for f in after if isinstance(f, JointMisalignment))
                raise CalibrationError(f"realign: the twin has no misaligned joint near {action.height:g} m{where} "
                                       f"(known misalignments: {known or 'none'}; add one with --fault)")
            after = [f for f in after if f not in hit]
        else:
            n = len(mu[action.rail])
            if not 0 <= action.segment < n:
                raise CalibrationError(f"mu: rail {action.rail} has segments 0..{n - 1}, not {action.segment}")
            mu[action.rail][action.segment] = action.value
    return before, after, {k: tuple(v) for k, v in mu.items()}


def whatif(twin: Twin, actions: Sequence[Realign | SetMu], *, extra_faults: Sequence[Fault] = (),
           load_kg: float = 0.0, rate_hz: float = 500.0, bin_width: float | None = None) -> dict[str, Any]:
    """Predicted cabin friction against height, per direction, before and after the actions.

    The twin runs a full-travel ride up and one down at ``load_kg`` with the twin as it is (its
    faults and ``extra_faults``: what the KPI shows now) and with the actions applied; the result
    has per-bin means of both and their difference, and the largest change with its height.
    """
    from liftcore.monitoring import binning
    params = twin.params()
    before, after, mu_after = apply_actions(twin, actions, extra_faults)
    lo, hi = params.motion.lowest, params.motion.highest
    width = bin_width or (0.1 if hi - lo < 5 else 0.5)
    edges = binning.height_bins(lo, hi, width)
    centres = binning.bin_centres(edges)
    out: dict[str, Any] = {"preset": twin.preset, "load_kg": load_kg, "bin_edges_m": edges.tolist(),
                           "actions": [dataclasses.asdict(a) | {"kind": type(a).__name__} for a in actions],
                           "directions": {}}
    current = {k: tuple(v) for k, v in twin.rails(extra_faults).mu.items()}
    for direction, (h0, h1) in (("up", (lo, hi)), ("down", (hi, lo))):
        w = _twin.speed_reference(params, h0, h1, rate_hz)
        profiles = {}
        for label, faults, mu in (("before", before, current), ("after", after, mu_after)):
            res = _twin.run(params, w, rate_hz, h0, load_kg=load_kg,
                            rails=RailSet.for_lift(params, faults, mu))
            z, v, f = res.outputs["z_cabin"], res.outputs["v_cabin"], res.outputs["f_fric_cabin"]
            mask = np.abs(v) > V_MIN_FRACTION * params.motion.rated_speed
            idx = binning.bin_index(z[mask], edges)
            ok = idx >= 0
            sums = np.bincount(idx[ok], f[mask][ok], minlength=centres.size)
            counts = np.bincount(idx[ok], minlength=centres.size)
            profiles[label] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
        change = profiles["after"] - profiles["before"]
        k = int(np.nanargmax(np.abs(change))) if np.any(np.isfinite(change)) else 0
        out["directions"][direction] = {
            "before_N": [None if not np.isfinite(x) else float(x) for x in profiles["before"]],
            "after_N": [None if not np.isfinite(x) else float(x) for x in profiles["after"]],
            "change_N": [None if not np.isfinite(x) else float(x) for x in change],
            "max_change_N": float(change[k]) if np.isfinite(change[k]) else None,
            "max_change_height_m": float(centres[k]),
            "rms_change_N": float(np.sqrt(np.nanmean(change ** 2))),
        }
    return out


# --- the drive-side friction at cruise: absolute torque or referenced to the holding torque ---------------

def cruise_friction(log: TripLog, twin: Twin, reference: str = "absolute") -> dict[str, float]:
    """The cabin's friction over the constant-speed phase from the drive alone (no EKF), the
    quantity both of the issue's physics designs are about. Per sample of the cruise,

        F_c = (m_c + L)(g + a) - T_c,  r T_c = tau - J alpha - b omega - r F_cw + r m_cw (g + a_cw)

    with ``tau = k_tau i`` (``absolute``) or ``tau = k_tau (i - i_hold) + r (m_c + L - m_cw) g``
    (``holding``): the torque measured against the same trip's standstill holding torque, which at
    rest carries exactly the load imbalance if the car is held without static friction. Then a
    torque-scale error (the magnet's temperature, the current gain) multiplies only
    ``i - i_hold`` (friction, inertia and losses) instead of the whole imbalance, and the load enters
    only through the inertia, which is zero at cruise: neither the torque scale nor the load need
    be known well. The price: the static friction holding the car before the ride (indeterminate,
    anywhere within +- the sliding friction of both bodies) enters the estimate one to one; the
    twin holds its car with none, so synthetic trips do not show it.
    Returns the mean over the cruise samples (N, signed along +z) and their count.
    """
    if reference not in ("absolute", "holding"):
        raise ValueError(f"reference must be 'absolute' or 'holding', got {reference!r}")
    from liftcore.estimation.ekf import start_height
    log = twin.corrected(log)
    params = twin.params()
    r = params.rope.sheave_radius
    kt = 1.5 * params.motor.pole_pairs * params.motor.flux_linkage
    m_c, m_cw = params.cabin.mass + (log.meta.load_kg or 0.0), params.counterweight.mass
    J, b = params.machine.rotor_inertia, params.machine.bearing_damping
    t = np.asarray(log["t"], float)
    w_ref = np.asarray(log["w_ref"], float)
    i_q = np.asarray(log["i_q"], float)
    omega = np.gradient(np.asarray(log["phi"], float), t)
    alpha = np.asarray(log["alpha"], float)
    res = _twin.run(params, w_ref, log.meta.rate_hz, start_height(log), load_kg=log.meta.load_kg or 0.0,
                    rails=twin.rails())
    cruise = np.abs(res.outputs["v_cabin"]) > 0.9 * params.motion.rated_speed
    if cruise.sum() < 10:
        raise CalibrationError(f"trip {log.meta.trip_id!r} has no constant-speed phase")
    if reference == "absolute":
        tau = kt * i_q
    else:
        moving = np.abs(w_ref) > 0
        n_hold = int(np.argmax(moving)) if moving.any() else 0
        if n_hold < 10:
            raise CalibrationError(f"trip {log.meta.trip_id!r}: no standstill before the ride")
        tau = kt * (i_q - float(np.mean(i_q[:n_hold]))) + r * (m_c - m_cw) * G
    a = r * alpha
    tension = (tau - J * alpha - b * omega - r * res.outputs["f_fric_cw"] + r * m_cw * (G - a)) / r
    f = m_c * (G + a) - tension
    return {"friction_N": float(np.mean(f[cruise])), "samples": int(cruise.sum())}


# --- in service: the magnet's temperature from the trip's own back-EMF ------------------------------------

def trip_twin(log: TripLog, twin: Twin) -> tuple[Twin, dict[str, float]]:
    """The twin for one service trip with its flux linkage scaled to the trip's back-EMF.

    The magnet's flux linkage drifts with its temperature (NdFeB about -0.1 %/K); it is both the
    torque per ampere and the back-EMF constant. At cruise the q-axis voltage is mostly back-EMF,
    ``v_q = R i_q + L_q di_q/dt + p omega (L_d i_d + psi)``, which gives psi for this trip from the
    (scaled) logged voltage, the encoder and the calibrated R and L, with neither the load nor the
    friction entering: unlike the holding torque, no static friction, no load error. The twin's
    flux linkage is multiplied by the ratio of this trip's psi to the calibrated one (the copper
    resistance's own drift is left: R i_q is a few per cent of v_q at cruise).
    """
    for ch in ("v_q", "i_q", "phi"):
        if not log.has(ch):
            raise CalibrationError(f"trip {log.meta.trip_id!r}: tracking the flux linkage needs channel {ch}")
    corrected = twin.corrected(log)
    params = twin.params()
    mo = params.motor
    t = np.asarray(corrected["t"], float)
    omega = np.gradient(np.asarray(corrected["phi"], float), t)
    cruise = np.abs(omega * params.rope.sheave_radius) > 0.9 * params.motion.rated_speed
    if cruise.sum() < 10:
        raise CalibrationError(f"trip {log.meta.trip_id!r} has no constant-speed phase")
    iq = np.asarray(corrected["i_q"], float)
    id_ = np.asarray(corrected["i_d"], float) if corrected.has("i_d") else np.zeros_like(iq)
    vq = np.asarray(corrected["v_q"], float)
    we = mo.pole_pairs * omega
    emf = vq - mo.resistance * iq - mo.inductance_q * np.gradient(iq, t) - we * mo.inductance_d * id_
    psi_trip = float(np.sum(emf[cruise] * we[cruise]) / np.sum(we[cruise] ** 2))
    ratio = psi_trip / mo.flux_linkage
    overrides = {g: dict(v) for g, v in twin.overrides.items()}
    overrides.setdefault("motor", {})["flux_linkage"] = mo.flux_linkage * ratio
    return (dataclasses.replace(twin, overrides=overrides),
            {"flux_ratio": ratio, "cruise_samples": int(cruise.sum())})


def prepare_service_trip(log: TripLog, twin: Twin, *, track_flux: bool = True) -> tuple[TripLog, Twin, dict[str, Any]]:
    """A service trip and the twin to analyse it against, with what changes from trip to trip that a
    commissioning calibration cannot know: the magnet's temperature (the flux linkage from this
    trip's back-EMF, :func:`trip_twin`) and, when the load is missing or from the weighing device,
    the load (:func:`estimate_load`, on the trip's twin, stored in ``extra.load_estimate``).

    The load estimate is still uncertain by the static friction holding the car (kg, not grams), so
    ``liftcore.analysis.analyse_trip`` then takes the trip's load level out of the deviation (its
    module docstring, step 4): the load is needed for the twin's normal forces and the inertia, not
    for the KPI's level. Returns (log, twin, info) with the flux ratio and the load estimate."""
    info: dict[str, Any] = {}
    tw = twin
    if track_flux and all(log.has(ch) for ch in ("v_q", "i_q", "phi")):
        tw, info["flux"] = trip_twin(log, twin)
    if load_needs_estimate(log):
        est = estimate_load(tw.corrected(log), tw)
        log = with_estimated_load(log, est)
        info["load_estimate"] = est.to_dict()
    return log, tw, info
