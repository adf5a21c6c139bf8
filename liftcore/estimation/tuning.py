"""Automatic Q tuning (the paper's section 3.2, Figure 4), so models compare under equal conditions.

1. Q0 is diagonal. ``basis="magnitude"`` is the paper's rule: each state's standard deviation per
   step 1 % of that state's magnitude along the true trajectory (we read "covariance ... 1 % of the
   magnitude" as a standard deviation, which keeps Q0 in the states' units squared).
   ``basis="engineered"`` starts instead from :data:`liftcore.estimation.ekf.DEFAULT_Q`, which puts the
   process noise on the unknown inputs (random walks) and almost none on states the reduced model
   predicts well. On our twin the paper's rule gives the sheave angle (~40 rad) and the friction
   (~30 N) comparable noise and leaves every friction estimate sluggish (see the study notes).
2. The filter runs with Q = epsilon * Q0 for epsilon on a log grid.
3. The chosen epsilon minimises the mismatch between the filter's estimated variances and the real
   error variances (from the synthetic truth): the mean over states of |log10(P_est / P_real)|.

R comes from the sensors' noise alone (:func:`liftcore.estimation.ekf.measurement_variance`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, TypeVar

import numpy as np

from liftcore.estimation.ekf import EKFResult, Tuning, run_ekf
from liftcore.estimation.family import Model
from liftcore.physics.params import LiftParams
from liftcore.physics.twin import TwinResult, parameter_values
from liftcore.trip.triplog import TripLog

DEFAULT_GRID = tuple(float(e) for e in np.logspace(-6, 2, 9))


def reduced_truth(model: Model, result: TwinResult) -> np.ndarray:
    """The states of ``model`` along a twin trip (samples x states).

    A reduced model without the machine set's rocking (and vertical motion, without group d)
    carries the sheave centre's displacement in its sheave angle: phi_red = phi + s_m / r, so its
    ropes' stretch equals the twin's. Unknown inputs take the twin's friction forces and torque.
    """
    values = parameter_values(result.params, result.load_kg, result.load_offset)
    r = values["r"]
    s_m = values["e_s"] * result.state("alpha_m")
    ds_m = values["e_s"] * result.state("dalpha_m")
    if "d" not in model.groups:
        s_m = s_m + result.state("z_m")
        ds_m = ds_m + result.state("dz_m")
    source = {
        "f_fric_c": result.outputs["f_fric_cabin"], "f_fric_cw": result.outputs["f_fric_cw"],
        "tau": result.outputs["torque"], "phi": result.state("phi") + s_m / r,
        "omega": result.state("omega") + ds_m / r,
    }
    cols = []
    for s in model.state_names:
        cols.append(source[s] if s in source else result.state(s))
    return np.column_stack(cols)


def q0(model: Model, truth: np.ndarray, basis: str = "magnitude", floor: float = 1e-9) -> dict[str, float]:
    """Q0 per step: ``magnitude`` (1 % of each state's largest magnitude)², or ``engineered``."""
    if basis == "engineered":
        from liftcore.estimation.ekf import DEFAULT_Q
        return {s: DEFAULT_Q[s] for s in model.state_names}
    if basis != "magnitude":
        raise ValueError(f"Q0 basis must be 'magnitude' or 'engineered', got {basis!r}")
    mag = np.maximum(np.max(np.abs(truth), axis=0), floor)
    return {s: float((0.01 * m) ** 2) for s, m in zip(model.state_names, mag)}


GRIDS = {"magnitude": DEFAULT_GRID, "engineered": tuple(float(e) for e in np.logspace(-3, 3, 7))}


def moving_mask(result: TwinResult, fraction: float = 0.05) -> np.ndarray:
    v = np.abs(result.outputs["v_cabin"])
    return v > fraction * max(v.max(), 1e-12)


class _StatesAndVariances(Protocol):
    """What the mismatch reads of a filter run: an :class:`EKFResult`, or runs stacked (any object with the two)."""

    @property
    def states(self) -> np.ndarray: ...

    @property
    def variances(self) -> np.ndarray: ...


_Run = TypeVar("_Run", bound=_StatesAndVariances)


def covariance_mismatch(res: _StatesAndVariances, truth: np.ndarray, mask: np.ndarray) -> float:
    """Mean over states of |log10(mean estimated variance / real error variance)| on ``mask``."""
    err = res.states[mask] - truth[mask]
    real = np.maximum(np.mean(err ** 2, axis=0), 1e-30)
    est = np.maximum(np.mean(res.variances[mask], axis=0), 1e-30)
    return float(np.mean(np.abs(np.log10(est / real))))


def sweep(run: Callable[[float], _Run], truth: np.ndarray, mask: np.ndarray,
          grid) -> tuple[float, list[float], _Run]:
    """Run ``run(epsilon) -> result`` (with ``.states``/``.variances``) over ``grid``.

    Returns the epsilon of least covariance mismatch, the mismatch of every grid point (infinite
    where the filter diverged) and the result at the chosen epsilon.
    """
    scores, best = [], None
    for eps in grid:
        res = run(eps)
        ok = np.all(np.isfinite(res.states)) and np.all(np.isfinite(res.variances))
        score = covariance_mismatch(res, truth, mask) if ok else np.inf
        scores.append(float(score))
        if best is None or score < best[0]:
            best = (score, float(eps), res)
    assert best is not None, "empty epsilon grid"
    return best[1], scores, best[2]


@dataclass(frozen=True)
class TuningResult:
    epsilon: float
    q: dict[str, float]
    grid: tuple[float, ...]
    mismatch: tuple[float, ...]
    result: EKFResult  # the filter run at the chosen epsilon

    @property
    def tuning(self) -> Tuning:
        return Tuning(q=self.q, q_scale=self.epsilon)


def tune(model: Model, sensor_set: str, log: TripLog, params: LiftParams, truth_run: TwinResult,
         virtual_run: TwinResult | None = None, grid=None, p0: dict | None = None,
         basis: str = "magnitude", prior: str = "zero") -> TuningResult:
    """Pick epsilon for Q = epsilon * Q0 on one synthetic trip (``truth_run`` made ``log``).

    ``virtual_run`` is the twin as the service would run it (healthy rails): its friction forces
    are the virtual inputs. Grid points where the filter diverges score infinitely bad.
    """
    truth = reduced_truth(model, truth_run)
    q = q0(model, truth, basis)
    grid = GRIDS[basis] if grid is None else grid
    mask = moving_mask(truth_run)
    base = Tuning(q=q) if p0 is None else Tuning(q=q, p0=p0)

    def run(eps):
        return run_ekf(model, sensor_set, log, params, twin_result=virtual_run or truth_run,
                       tuning=Tuning(q=base.q, p0=base.p0, q_scale=eps), prior=prior)

    epsilon, scores, best = sweep(run, truth, mask, grid)
    return TuningResult(epsilon=epsilon, q=q, grid=tuple(grid), mismatch=tuple(scores), result=best)


# --- tuning per lift ---------------------------------------------------------------------------------
#
# The service needs one tuning per lift (an installation's parameters, or a preset), derived on
# synthetic trips of that lift, never a constant tuned on another. Two stages:
#
# 1. the Figure 4 procedure as above (Q = epsilon * Q0, Q0 the engineered basis, epsilon of least
#    covariance mismatch over all states), on the lift's tuning trips;
# 2. the process noise of each unknown input (its random walk about the twin's prediction) on its own
#    grid, the other states at stage 1's Q. Scaling all of Q by one epsilon does not set it: the
#    friction's bandwidth depends on its noise relative to that of the motion states, which epsilon
#    keeps. Its score is the RMSE of the smoothed unknown input against the synthetic truth (the
#    accuracy figure of the paper's section 3.2), not the covariance mismatch: a random walk is a
#    model of a friction that changes at joints, and the covariance-consistent level is the slow one
#    (measured on the mid-rise lift, x5np + y6: consistent at q = 1 N² per step, 20 % RMSE and 0.3 s
#    of filter lag; the RMSE's minimum at q ~ 300, 2 %).
#
# The result is cached on disk by a hash of everything it depends on (parameters, model, sensors,
# counterweight mode, rate, sensor noise, the code of this procedure and of the kernels).

#: Unknown-input process noise grid of stage 2 (per-step variance, the input's units squared).
UNKNOWN_INPUT_GRID = tuple(float(q) for q in np.logspace(-2, 5, 15))
#: The tuning trips: travel between these fractions of the lift's travel, up and down.
TUNING_SPAN = (0.1, 0.9)
#: Joint misalignment of the tuning trips (mm), at alternate joints on the up and the down trip.
TUNING_MISALIGNMENT_MM = 1.5
TUNING_SEEDS = (9101, 9102)


@dataclass(frozen=True)
class LiftTuning:
    """The tuning of one estimator on one lift, and how it was derived."""

    key: str
    lift: str
    model: str
    sensor_set: str
    cw_friction: str
    rate_hz: float
    epsilon: float                       # stage 1
    epsilon_grid: tuple[float, ...]
    epsilon_mismatch: tuple[float, ...]
    q: dict[str, float]                  # final per-step process variances (epsilon folded in)
    unknown_input_q: dict[str, float]    # stage 2's choice per unknown input
    unknown_input_grid: tuple[float, ...]
    unknown_input_rmse: dict[str, tuple[float, ...]]
    trips: tuple[str, ...]               # a description of each tuning trip
    seconds: float = 0.0
    cached: bool = False

    @property
    def tuning(self) -> Tuning:
        return Tuning(q=dict(self.q))

    def summary(self) -> dict:
        """What ``liftmon estimate`` prints."""
        return {"key": self.key, "lift": self.lift, "epsilon": self.epsilon,
                "unknown_input_q": dict(self.unknown_input_q), "trips": list(self.trips),
                "cached": self.cached, "seconds": round(self.seconds, 2)}

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("cached")
        return d

    @classmethod
    def from_json(cls, d: dict) -> "LiftTuning":
        d = dict(d)
        for k in ("epsilon_grid", "epsilon_mismatch", "unknown_input_grid", "trips"):
            d[k] = tuple(d[k])
        d["unknown_input_rmse"] = {k: tuple(v) for k, v in d["unknown_input_rmse"].items()}
        return cls(**d, cached=True)


def tuning_trips(params: LiftParams) -> list[tuple[float, float, float, list]]:
    """(start, end, load kg, faults) of the lift's tuning trips: up and down over the middle of the
    travel, misaligned joints at alternate joints inside it, half and a quarter of the rated load."""
    from liftcore.physics.rails import JointMisalignment

    lo, hi = params.motion.lowest, params.motion.highest
    a, b = lo + TUNING_SPAN[0] * (hi - lo), lo + TUNING_SPAN[1] * (hi - lo)
    shoe = params.cabin.shoe_half_spacing
    joints = [j for j in params.cabin_rails.joints if a + shoe < j < b - shoe] or \
        [min(params.cabin_rails.joints, key=lambda j: abs(j - (a + b) / 2))]
    up = [JointMisalignment(j, TUNING_MISALIGNMENT_MM) for j in joints[0::2]]
    down = [JointMisalignment(j, TUNING_MISALIGNMENT_MM) for j in (joints[1::2] or joints[0::2])]
    rated = params.motion.rated_load
    return [(a, b, 0.5 * rated, up), (b, a, 0.25 * rated, down)]


def tuning_key(params: LiftParams, model: str, sensor_set: str, cw_friction: str, rate_hz: float) -> str:
    """Hash of everything a lift's tuning depends on."""
    import inspect
    import json

    from liftcore.estimation import ekf as _ekf
    from liftcore.estimation.kernels import kernel_source
    from liftcore.physics.sensors import default_noise

    h = hashlib.sha256()
    h.update(json.dumps(params.to_dict(), sort_keys=True, default=repr).encode())
    h.update(json.dumps([model, sensor_set, cw_friction, float(rate_hz)]).encode())
    h.update(json.dumps(dataclasses.asdict(default_noise(params)), sort_keys=True).encode())
    h.update(inspect.getsource(sys.modules[__name__]).encode())
    h.update(inspect.getsource(_ekf).encode())
    h.update(kernel_source().encode())
    return h.hexdigest()[:20]


def tuning_cache_dir() -> Path:
    """``tuning/`` under the liftmon cache directory (beside the generated code)."""
    from liftcore.codegen.numba_code import cache_dir

    path = cache_dir().parent / "tuning"
    path.mkdir(parents=True, exist_ok=True)
    return path


_MEMO: dict[str, LiftTuning] = {}

#: The flux linkage a tuning is derived at is the lift's rounded to this relative step (a log grid,
#: 0.5 %). Why: the service tracks each trip's flux linkage from its back-EMF (the magnet's temperature,
#: -0.1 %/K), so a calibrated lift's every trip had parameters of its own, a tuning key of its own, and
#: derived its tuning again (twelve tuning trips simulated and filtered over the epsilon grid: most of
#: a trip's analysis, and a 4 kB cache file per trip). The tuning chooses decades (epsilon and each
#: unknown input's variance on grids a factor of 10 apart); a quarter of a per cent of flux linkage
#: moves none of them (checked in tests/liftcore/test_tuning.py), so trips within 0.5 % share one.
#: The estimator itself still runs on the trip's own flux linkage.
TUNING_FLUX_STEP = 0.005


def tuning_params(params: LiftParams) -> LiftParams:
    """``params`` with the flux linkage on the tuning's grid (:data:`TUNING_FLUX_STEP`): what a
    tuning is derived at and keyed by."""
    import math

    psi = float(params.motor.flux_linkage)
    if not (psi > 0 and math.isfinite(psi)):
        return params
    step = math.log1p(TUNING_FLUX_STEP)
    on_grid = math.exp(round(math.log(psi) / step) * step)
    return params.replace(motor=dataclasses.replace(params.motor, flux_linkage=on_grid))


#: the progress stage of a lift's first tuning (``liftcore.progress.report``)
TUNING_STAGE = "tuning the estimator for this lift (once per lift type and model)"


def lift_tuning(params: LiftParams, model: str = "x5np", sensor_set: str = "y6", cw_friction: str = "twin",
                rate_hz: float = 1000.0, *, use_cache: bool = True) -> LiftTuning:
    """The estimator's tuning on the lift ``params`` describes (computed once, then from the cache), at
    its flux linkage on the tuning's grid (:func:`tuning_params`)."""
    params = tuning_params(params)
    key = tuning_key(params, model, sensor_set, cw_friction, rate_hz)
    if use_cache and key in _MEMO:
        return _MEMO[key]
    path = tuning_cache_dir() / f"{key}.json"
    if use_cache and path.exists():
        import json
        try:
            result = LiftTuning.from_json(json.loads(path.read_text()))
            _MEMO[key] = result
            return result
        except (ValueError, TypeError, KeyError):
            pass  # unreadable (an older layout): computed again and replaced
    result = derive_lift_tuning(params, model, sensor_set, cw_friction, rate_hz, key=key)
    _write_atomic(path, result.to_json())
    _MEMO[key] = result
    return result


def _write_atomic(path: Path, data: dict) -> None:
    import json
    import os
    import tempfile

    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(data, fh, indent=1)
    os.replace(tmp, path)


def derive_lift_tuning(params: LiftParams, model_name: str = "x5np", sensor_set: str = "y6",
                       cw_friction: str = "twin", rate_hz: float = 1000.0, *, key: str = "") -> LiftTuning:
    """Stages 1 and 2 (see above) on the lift's :func:`tuning_trips`; uncached."""
    import time

    from liftcore.estimation.family import build_model
    from liftcore.physics import sensors as _sensors
    from liftcore.physics import twin as _twin

    t0 = time.perf_counter()
    model = build_model(model_name)
    if cw_friction == "estimate" and "h" not in model.groups:
        model = build_model(model.groups | {"h"}, name=f"{model.name}+h")
    if not model.unknown_inputs:
        raise ValueError(f"model {model.name} has no unknown input to tune")
    from liftcore.progress import report

    stage = TUNING_STAGE
    plan = tuning_trips(params)
    grid = GRIDS["engineered"]
    total = len(plan) + len(grid) + len(model.unknown_inputs) * len(UNKNOWN_INPUT_GRID)
    done = 0
    report(stage, done, total)
    trips, described = [], []
    for i, (h0, h1, load, faults) in enumerate(plan):
        truth_run = _twin.simulate_trip(params, h0, h1, load_kg=load, faults=faults, rate_hz=rate_hz)
        healthy = _twin.simulate_trip(params, h0, h1, load_kg=load, rate_hz=rate_hz)
        log = _sensors.trip_log(truth_run, trip_id=f"tuning-{i}", mode="service", seed=TUNING_SEEDS[i])
        trips.append((log, healthy, reduced_truth(model, truth_run), moving_mask(truth_run)))
        described.append(f"{h0:.2f}->{h1:.2f} m, {load:.0f} kg, joints "
                         + ",".join(f"{f.height:g}" for f in faults) + f" m {TUNING_MISALIGNMENT_MM} mm")
        done += 1
        report(stage, done, total)

    def run_all(tuning: Tuning, smoother: str) -> list[EKFResult]:
        return [run_ekf(model, sensor_set, log, params, twin_result=healthy, cw_friction=cw_friction,
                        tuning=tuning, prior="twin", smoother=smoother) for log, healthy, _, _ in trips]

    # stage 1: Figure 4, epsilon * Q0 (engineered), covariance mismatch over every state and trip
    base_q = q0(model, trips[0][2], "engineered")
    mismatch = []
    for eps in grid:
        results = run_all(Tuning(q=base_q, q_scale=eps), "none")
        done += 1
        report(stage, done, total)
        if not all(np.all(np.isfinite(r.states)) and np.all(np.isfinite(r.variances)) for r in results):
            mismatch.append(float("inf"))
            continue
        stacked = _Stacked(np.vstack([r.states[m] for r, (_, _, _, m) in zip(results, trips)]),
                           np.vstack([r.variances[m] for r, (_, _, _, m) in zip(results, trips)]))
        truth = np.vstack([tr[m] for _, _, tr, m in trips])
        mismatch.append(covariance_mismatch(stacked, truth, np.ones(len(truth), bool)))
    epsilon = float(grid[int(np.argmin(mismatch))])
    q = {s: base_q[s] * epsilon for s in model.state_names}
    # stage 2: each unknown input's own process noise, smoothed RMSE against the truth
    chosen, scores = {}, {}
    for s in model.unknown_inputs:
        i = model.index(s)
        rmse = []
        for qs in UNKNOWN_INPUT_GRID:
            results = run_all(Tuning(q={**q, s: qs}), "states")
            done += 1
            report(stage, done, total)
            errs = []
            for r, (_, _, tr, m) in zip(results, trips):
                assert r.smoothed_states is not None  # run with the smoother
                errs.append(r.smoothed_states[m, i] - tr[m, i])
            err = np.concatenate(errs)
            rmse.append(float(np.sqrt(np.mean(err ** 2))) if np.all(np.isfinite(err)) else float("inf"))
        chosen[s] = float(UNKNOWN_INPUT_GRID[int(np.argmin(rmse))])
        scores[s] = tuple(rmse)
        q[s] = chosen[s]
    return LiftTuning(key=key, lift=params.name, model=model.name, sensor_set=sensor_set,
                      cw_friction=cw_friction, rate_hz=float(rate_hz), epsilon=epsilon,
                      epsilon_grid=tuple(grid), epsilon_mismatch=tuple(mismatch), q=q,
                      unknown_input_q=chosen, unknown_input_grid=UNKNOWN_INPUT_GRID,
                      unknown_input_rmse=scores, trips=tuple(described),
                      seconds=time.perf_counter() - t0)


@dataclass(frozen=True)
class _Stacked:
    states: np.ndarray
    variances: np.ndarray
