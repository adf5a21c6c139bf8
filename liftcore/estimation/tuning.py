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

from dataclasses import dataclass

import numpy as np

from liftcore.estimation.ekf import EKFResult, Tuning, run_ekf
from liftcore.io import TripLog
from liftcore.estimation.family import Model
from liftcore.physics.params import LiftParams
from liftcore.physics.twin import TwinResult, parameter_values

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


def covariance_mismatch(res: EKFResult, truth: np.ndarray, mask: np.ndarray) -> float:
    """Mean over states of |log10(mean estimated variance / real error variance)| on ``mask``."""
    err = res.states[mask] - truth[mask]
    real = np.maximum(np.mean(err ** 2, axis=0), 1e-30)
    est = np.maximum(np.mean(res.variances[mask], axis=0), 1e-30)
    return float(np.mean(np.abs(np.log10(est / real))))


def sweep(run, truth: np.ndarray, mask: np.ndarray, grid) -> tuple[float, list[float], object]:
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
         basis: str = "magnitude") -> TuningResult:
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
                       tuning=Tuning(q=base.q, p0=base.p0, q_scale=eps))

    epsilon, scores, best = sweep(run, truth, mask, grid)
    return TuningResult(epsilon=epsilon, q=q, grid=tuple(grid), mismatch=tuple(scores), result=best)
