"""Extended Kalman filtering and smoothing of trips with an estimation model (the paper's Algorithm 1).

The filter itself is the compiled whole-trip kernel ``ekf_filter`` (``ekf_run`` without its options)
generated for each model from the template ``ekf_kernel.py.in`` (:mod:`liftcore.estimation.kernels`,
:mod:`liftcore.codegen.numba_code`): one call runs a trip; ``rts_smooth`` (``rts_kernel.py.in``) is the
fixed-interval RTS smoother over its records. This module prepares what they need from a trip
log: the model inputs (speed reference, virtual inputs from the twin, drive voltages or torque where
the model takes them), the measurements of the chosen sensor set, the initial state (the model's
static equilibrium at the trip's start height) and the tuning (Q, R, P0), and wraps the result.

The filter knows nothing of lifts: a model is data (its compiled functions and names), and the
unknown-input augmentation is a transformation of the model (:func:`liftcore.estimation.family.augment`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, cast

import numpy as np

from liftcore.estimation.family import Model, ModelError, SensorRows, build_model
from liftcore.physics import twin as _twin
from liftcore.physics.params import LiftParams
from liftcore.physics.sensors import SensorNoise, default_noise
from liftcore.physics.twin import TwinResult, parameter_values
from liftcore.trip.triplog import TripLog

#: Default process noise per step (variance), by state name; unknown inputs are random walks.
DEFAULT_Q: dict[str, float] = {
    "phi": 1e-12, "omega": 1e-6, "z_c": 1e-10, "dz_c": 1e-6, "z_cw": 1e-10, "dz_cw": 1e-6,
    "z_m": 1e-14, "dz_m": 1e-8, "i_d": 1e-4, "i_q": 1e-4, "x_s": 1e-8, "x_q": 1e-8, "x_d": 1e-8,
    "f_fric_c": 1.0, "f_fric_cw": 1.0, "tau": 1e-2,
}
#: Default initial variance by state name.
DEFAULT_P0: dict[str, float] = {
    "phi": 1e-6, "omega": 1e-6, "z_c": 1e-6, "dz_c": 1e-6, "z_cw": 1e-6, "dz_cw": 1e-6,
    "z_m": 1e-10, "dz_m": 1e-8, "i_d": 1e-2, "i_q": 1e-2, "x_s": 1e-4, "x_q": 1e-4, "x_d": 1e-4,
    "f_fric_c": 400.0, "f_fric_cw": 400.0, "tau": 1.0,
}


def measurement_variance(channel: str, noise: SensorNoise) -> float:
    """R entry of a channel from its sensor's noise (an encoder: quantisation q²/12)."""
    if channel == "phi":
        q = 2 * math.pi / noise.counts_per_rev if noise.counts_per_rev else 0.0
        return max(noise.phi ** 2 + q * q / 12.0, 1e-14)
    return max(getattr(noise, channel) ** 2, 1e-14)


@dataclass(frozen=True)
class Tuning:
    """Q (per-step process variances), R (measurement variances) and P0, by name.

    ``q_scale`` multiplies Q (the epsilon of the paper's automatic tuning, section 3.2).
    """

    q: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_Q))
    p0: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_P0))
    r: Mapping[str, float] | None = None  # None: from the preset's sensor noise
    q_scale: float = 1.0
    p0_from_twin: bool = True  # prior="twin": the unknown inputs' P0 is the twin's uncertainty

    def matrices(self, model: Model, channels: tuple[str, ...], noise: SensorNoise):
        try:
            Q = np.diag([self.q[s] * self.q_scale for s in model.state_names])
            P0 = np.diag([self.p0[s] for s in model.state_names])
        except KeyError as exc:
            raise ModelError(f"tuning has no Q/P0 entry for state {exc.args[0]!r}") from None
        r = self.r or {}
        R = np.diag([r.get(c, measurement_variance(c, noise)) for c in channels])
        return Q, R, P0


#: The twin's output that is the virtual sensor of each unknown input (its prior, ``prior="twin"``).
TWIN_PRIOR = {"f_fric_c": "f_fric_cabin", "f_fric_cw": "f_fric_cw", "tau": "torque"}

#: Relative uncertainty of the twin's friction prediction on a lift in service, a standard deviation:
#: the rail's lubrication and the shoes' preload drift between calibrations (the mismatch study leaves
#: them exact, liftcore.physics.mismatch); 25 % of the predicted friction while moving. It sets the
#: initial variance of an unknown friction that starts at the twin's prediction.
TWIN_FRICTION_UNCERTAINTY = 0.25
#: The same for the drive torque (group i): the torque follows the measured currents closely.
TWIN_TORQUE_UNCERTAINTY = 0.05

SMOOTHERS = ("none", "states", "covariances")


@dataclass(frozen=True)
class EKFResult:
    """Estimates of one trip: posterior states and variances, innovations and NIS per sample; with a
    smoother, also the smoothed states (and variances, ``smoother="covariances"``)."""

    t: np.ndarray
    states: np.ndarray
    variances: np.ndarray
    innovations: np.ndarray
    nis: np.ndarray
    model: Model
    sensor_set: str
    channels: tuple[str, ...]
    inputs: dict[str, np.ndarray]
    smoothed_states: np.ndarray | None = None
    smoothed_variances: np.ndarray | None = None
    prior: str = "zero"
    smoother_bytes: int = 0  # the records the backward pass read (gains, covariance parts, predictions)

    def estimate(self, state: str) -> np.ndarray:
        return self.states[:, self.model.index(state)]

    def variance(self, state: str) -> np.ndarray:
        return self.variances[:, self.model.index(state)]

    def smoothed(self, state: str) -> np.ndarray:
        """The smoothed estimate of ``state`` at the sample times.

        An unknown input is held over each sample interval (the prediction from k to k+1 uses its
        value at k), so its smoothed value at k is its mean over [k, k+1], centred half a sample
        later; at the sample time it is the mean of the intervals on either side,
        (x[k-1] + x[k]) / 2. Measured (mid-rise and test-bench, noise-free x5np + y6): the
        least-squares shift against the true friction is -0.46..-0.51 samples raw, |0.08| this way.
        """
        if self.smoothed_states is None:
            raise ModelError("this EKF run has no smoother (run_ekf(..., smoother='states'))")
        x = self.smoothed_states[:, self.model.index(state)]
        if state not in self.model.unknown_inputs:
            return x
        out = x.copy()
        out[1:] = 0.5 * (x[1:] + x[:-1])
        return out

    def smoothed_variance(self, state: str) -> np.ndarray:
        if self.smoothed_variances is None:
            raise ModelError("this EKF run has no smoothed variances (run_ekf(..., smoother='covariances'))")
        return self.smoothed_variances[:, self.model.index(state)]

    @property
    def height(self) -> np.ndarray:
        """Estimated cabin height (z_c, or r*phi for rigid models is not available here)."""
        if "z_c" in self.model.state_names:
            return self.estimate("z_c")
        raise ModelError(f"model {self.model.name} has no cabin height state (group e)")


def start_height(log: TripLog) -> float:
    """The cabin height at the start of a trip: metadata ``extra.start_height_m`` or ``z_cabin[0]``."""
    h = log.meta.extra.get("start_height_m")
    if h is not None:
        return float(cast(float, h))  # a number by the metadata's convention (float() raises on anything else)
    if log.has("z_cabin"):
        return float(log["z_cabin"][0])
    raise ModelError("the trip log has no start height: set metadata extra.start_height_m "
                     "(the lift controller's position at departure) or include a z_cabin channel")


def twin_for_log(log: TripLog, params: LiftParams) -> TwinResult:
    """Run the twin with a trip's own inputs: its speed reference and load (load centred)."""
    return _twin.run(params, np.asarray(log["w_ref"]), log.meta.rate_hz, start_height(log),
                     load_kg=log.meta.load_kg or 0.0)


def model_inputs(model: Model, log: TripLog, params: LiftParams, twin_result: TwinResult | None,
                 cw_friction: str = "twin") -> dict[str, np.ndarray]:
    """The model's input signals for a trip (each an array over the log's samples)."""
    n = log.n_rows
    out: dict[str, np.ndarray] = {}
    for name in model.input_names:
        if name == "w_ref":
            out[name] = np.asarray(log["w_ref"], float)
        elif name in ("v_q", "v_d"):
            _need_channel(log, name, model)
            out[name] = np.asarray(log[name], float)
        elif name == "tau":  # no machine model: torque from the measured currents
            _need_channel(log, "i_q", model)
            mo = params.motor
            i_d = np.asarray(log["i_d"], float) if log.has("i_d") else np.zeros(n)
            i_q = np.asarray(log["i_q"], float)
            out[name] = 1.5 * mo.pole_pairs * (mo.flux_linkage * i_q
                                               + (mo.inductance_d - mo.inductance_q) * i_d * i_q)
        elif name == "f_fric_cw":
            if cw_friction == "zero":
                out[name] = np.zeros(n)
            elif cw_friction == "twin":
                if twin_result is None:
                    raise ModelError("counterweight friction 'twin' needs the twin's run of this trip")
                out[name] = twin_result.outputs["f_fric_cw"]
            else:
                raise ModelError(f"cw_friction must be 'twin' or 'zero' for a virtual input, got {cw_friction!r}")
        elif name == "f_fric_c":
            if twin_result is None:
                raise ModelError("cabin friction as a virtual input needs the twin's run of this trip")
            out[name] = twin_result.outputs["f_fric_cabin"]
        else:
            raise ModelError(f"no source for model input {name!r}")
    return out


def _need_channel(log: TripLog, channel: str, model: Model) -> None:
    if not log.has(channel):
        raise ModelError(f"the trip log lacks channel {channel!r}, which model {model.name} needs")


def initial_state(model: Model, p: np.ndarray, height: float, u0: np.ndarray,
                  guess: Mapping[str, float] | None = None) -> np.ndarray:
    """The model's static equilibrium at ``height`` (least-squares Newton, exact Jacobian).

    Held fixed: the height (z_c, or phi = height/r for rigid models) and the friction unknowns
    (zero at rest). Free directions the equations leave undetermined keep the ``guess`` values.
    """
    names = list(model.state_names)
    n = len(names)
    x = np.zeros(n)
    for k, v in (guess or {}).items():
        if k in names:
            x[names.index(k)] = v
    fixed = {i for i, s in enumerate(names) if s in ("f_fric_c", "f_fric_cw")}
    r = p[model.param_names.index("r")]
    if "z_c" in names:
        anchor = names.index("z_c")
        x[anchor] = height
        x[names.index("phi")] = height / r
        if "z_cw" in names:
            x[names.index("z_cw")] = p[model.param_names.index("H_sum")] - height
    else:
        anchor = names.index("phi")
        x[anchor] = height / r
    fixed.add(anchor)
    free = [i for i in range(n) if i not in fixed]
    rows = [i for i in range(n) if i not in fixed or i == anchor]
    for _ in range(30):
        f = model.f(x, u0, p)
        if np.max(np.abs(f[rows])) < 1e-9:
            break
        J = model.A(x, u0, p)
        step, *_ = np.linalg.lstsq(J[np.ix_(rows, free)], -f[rows], rcond=None)
        x[free] += step
    return x


def twin_prior(model: Model, twin_result: TwinResult) -> dict[str, np.ndarray]:
    """The twin's prediction of each of the model's unknown inputs, over the trip."""
    return {s: np.asarray(twin_result.outputs[TWIN_PRIOR[s]], float) for s in model.unknown_inputs}


def twin_prior_variance(state: str, prediction: np.ndarray) -> float:
    """Initial variance of an unknown input that starts at the twin's ``prediction``: the twin's
    uncertainty (:data:`TWIN_FRICTION_UNCERTAINTY` of the largest predicted magnitude over the
    trip; the friction at rest is zero whatever the rail, the uncertainty is the moving one's)."""
    rel = TWIN_TORQUE_UNCERTAINTY if state == "tau" else TWIN_FRICTION_UNCERTAINTY
    return float(max(rel * np.max(np.abs(prediction)), 1.0) ** 2)


@dataclass(frozen=True)
class KernelArguments:
    """What ``ekf_filter`` is called with for one trip (:func:`kernel_arguments`), and the model and
    inputs they were made from."""

    model: Model
    rows: SensorRows  # the channels it reads and their output rows
    inputs: dict[str, np.ndarray]
    x0: np.ndarray
    P0: np.ndarray
    U: np.ndarray
    Z: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    dt: float
    n_sub: int
    p: np.ndarray
    DI: np.ndarray
    DR: np.ndarray


def kernel_arguments(model: Model | str, sensor_set: str, log: TripLog, params: LiftParams, *,
                     twin_result: TwinResult | None = None, cw_friction: str = "twin",
                     tuning: Tuning | None = None, noise: SensorNoise | None = None,
                     n_sub: int | None = None, prior: str = "zero") -> KernelArguments:
    """The EKF kernel's arguments for a trip, as :func:`run_ekf` runs it (its options mean the same):
    the inputs and measured channels, the parameters at the trip's load, Q, R and P0, the initial
    state (static equilibrium at the start height), the twin prior's drift and the substeps."""
    if isinstance(model, str):
        model = build_model(model)
    if cw_friction == "estimate" and "h" not in model.groups:
        model = build_model(model.groups | {"h"}, name=f"{model.name}+h")
    rows = model.sensor_rows(sensor_set)
    for ch in rows.channels + rows.input_channels:
        _need_channel(log, ch, model)
    needs_twin = any(u in ("f_fric_cw", "f_fric_c") for u in model.input_names) and cw_friction == "twin"
    if twin_result is None and (needs_twin or "f_fric_c" in model.input_names
                                or (prior == "twin" and model.unknown_inputs)):
        twin_result = twin_for_log(log, params)
    inputs = model_inputs(model, log, params, twin_result, cw_friction)
    U = np.ascontiguousarray(np.column_stack([inputs[u] for u in model.input_names])
                             if model.input_names else np.zeros((log.n_rows, 0)))
    Z = np.ascontiguousarray(np.column_stack([np.asarray(log[c], float) for c in rows.channels]))
    values = parameter_values(params, log.meta.load_kg or 0.0)
    p = model.parameters(values)
    noise = noise or default_noise(params)
    Q, R, P0 = (tuning or Tuning()).matrices(model, rows.channels, noise)
    guess = {c: float(log[c][0]) for c in ("i_q", "i_d") if log.has(c)}
    x0 = initial_state(model, p, start_height(log), U[0], guess)
    n = log.n_rows
    DI, DR = np.zeros(0, np.int64), np.zeros((0, 0))
    if prior == "twin" and model.unknown_inputs:
        assert twin_result is not None  # run above for this prior
        pred = twin_prior(model, twin_result)
        DI = np.array([model.index(s) for s in pred], np.int64)
        DR = np.zeros((n, len(pred)))
        for j, (s, y) in enumerate(pred.items()):
            x0[DI[j]] = y[0]
            DR[1:, j] = np.diff(y)
            if tuning is None or tuning.p0_from_twin:
                P0[DI[j], DI[j]] = twin_prior_variance(s, y)
    dt = 1.0 / log.meta.rate_hz
    if n_sub is None:
        lam = float(np.max(np.abs(np.linalg.eigvals(model.A(x0, U[0], p)))))
        n_sub = _twin.substeps(log.meta.rate_hz, lam)
    return KernelArguments(model, rows, inputs, x0, P0, U, Z, Q, R, dt, n_sub, p, DI, DR)


def run_ekf(model: Model | str, sensor_set: str, log: TripLog, params: LiftParams, *,
            twin_result: TwinResult | None = None, cw_friction: str = "twin",
            tuning: Tuning | None = None, noise: SensorNoise | None = None,
            n_sub: int | None = None, prior: str = "zero", smoother: str = "none") -> EKFResult:
    """Run the EKF of ``model`` with ``sensor_set`` over a trip log.

    ``cw_friction``: ``twin`` (virtual input from the twin's run of the same trip), ``zero``, or
    ``estimate`` (the model is extended with group h, estimating it as an unknown input).

    ``prior``: ``zero``, the paper's unknown inputs (eq. 2-3: random walks from zero, the variance
    of ``tuning.p0``), or ``twin``: each unknown input starts at the twin's prediction with the
    twin's uncertainty as its variance (:func:`twin_prior_variance`, unless ``tuning.p0_from_twin``
    is off) and walks about it (the prediction's increments are the walk's known drift), so the
    filter estimates the deviation from the healthy-rail twin, which is what the KPI is.

    ``smoother``: ``none``; ``states``, the fixed-interval smoother's states over the trip
    (``smoothed_states``; the RTS smoother's, computed in the Bryson-Frazier form); ``covariances``,
    also their variances (the RTS form).
    """
    if prior not in ("zero", "twin"):
        raise ModelError(f"prior must be 'zero' or 'twin', got {prior!r}")
    if smoother not in SMOOTHERS:
        raise ModelError(f"smoother must be one of {', '.join(SMOOTHERS)}, got {smoother!r}")
    k = kernel_arguments(model, sensor_set, log, params, twin_result=twin_result, cw_friction=cw_friction,
                         tuning=tuning, noise=noise, n_sub=n_sub, prior=prior)
    model, rows, inputs = k.model, k.rows, k.inputs
    x0, P0, U, Z, Q, R, dt, n_sub, p, DI, DR = k.x0, k.P0, k.U, k.Z, k.Q, k.R, k.dt, k.n_sub, k.p, k.DI, k.DR
    n, nx, m = log.n_rows, model.n_states, len(rows.channels)
    X, Pd = np.empty((n, nx)), np.empty((n, nx))
    NU, NIS = np.empty((n, m)), np.empty(n)
    FT, MT = np.zeros((0, 7)), np.zeros((4, 5))
    # the smoother's records (ekf_filter's docstring says why these): gains, predictions and, for
    # smoothed variances, the packed covariance parts; none without a smoother
    # (the states alone by the Bryson-Frazier form, which needs no solve: ``bf_smooth``; with their
    # variances by the RTS form, which needs C_k)
    rts = n if smoother == "covariances" else 0
    bf = n if smoother == "states" else 0
    XP, G = np.empty((rts, nx)), np.empty((rts, nx, nx))
    DL = np.empty((rts, nx * (nx + 1) // 2))
    records = bf_records(model.module, bf, rows.rows)
    P_end = np.empty((nx, nx))
    model.module.ekf_filter(x0, P0, U, Z, rows.rows, Q, R, dt, n_sub, p, FT, MT, DI, DR,
                            X, Pd, NU, NIS, XP, G, DL, P_end, *records)
    XS = PS = None
    if smoother == "covariances":
        XS, PS = np.empty((n, nx)), np.empty((n, nx))
        model.module.rts_smooth(X, XP, G, DL, P_end, XS, PS)
    elif smoother == "states":
        XS = np.empty((n, nx))
        model.module.bf_smooth(X, *records, rows.rows, dt, n_sub, XS)
    return EKFResult(t=np.asarray(log["t"], float), states=X, variances=Pd, innovations=NU, nis=NIS,
                     model=model, sensor_set=sensor_set, channels=rows.channels, inputs=inputs,
                     smoothed_states=XS, smoothed_variances=PS, prior=prior,
                     smoother_bytes=int(XP.nbytes + G.nbytes + DL.nbytes + sum(r.nbytes for r in records)))


def bf_records(module, n: int, sel) -> tuple[np.ndarray, ...]:
    """``ekf_filter``'s records for ``bf_smooth`` over ``n`` samples of the generated estimation model
    ``module`` measuring its output rows ``sel`` (n = 0: none): df/dx's nonzeros, P_k packed, K_k',
    S_k^-1 nu_k and the rows ``sel`` of dh/dx (the kernel's docstring says why P_k is float32)."""
    nx, m = int(module.NX), len(sel)
    h_rows = int(np.isin(module.HJAC_ROWS, np.asarray(sel)).sum())
    return (np.empty((n, max(int(module.JAC_NNZ), 1))), np.empty((n, nx * (nx + 1) // 2), np.float32),
            np.empty((n, m, nx)), np.empty((n, m)), np.empty((n, max(h_rows, 1))))


def best_shift(estimate: np.ndarray, truth: np.ndarray, mask: np.ndarray, max_shift: int = 100) -> int:
    """The shift (samples; positive: the estimate lags) that best aligns ``estimate`` with ``truth``
    on ``mask``: least mean squared difference between estimate[k + s] and truth[k], |s| <= max_shift,
    over the samples of ``mask`` whose shifted index stays inside the trip."""
    estimate, truth = np.asarray(estimate, float), np.asarray(truth, float)
    idx = np.nonzero(mask)[0]
    best, best_s = np.inf, 0
    for s in range(-max_shift, max_shift + 1):
        k = idx[(idx + s >= 0) & (idx + s < len(estimate))]
        if len(k) == 0:
            continue
        c = float(np.mean((estimate[k + s] - truth[k]) ** 2))
        if c < best or (c == best and abs(s) < abs(best_s)):
            best, best_s = c, s
    return best_s


def warmup(models_to_build: tuple[str, ...] = ("x5np",)) -> None:
    """Generate and compile the twin and the given estimation models (numba's on-disk cache)."""
    _twin.warmup()
    for name in models_to_build:
        build_model(name)
