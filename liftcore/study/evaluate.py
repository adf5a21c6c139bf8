"""Evaluating one (model, sensor set) pair on the study's synthetic trips.

1. tune Q automatically on a training trip (:mod:`liftcore.estimation.tuning`);
2. PBH worst condition number along the training trajectory (:mod:`liftcore.estimation.observability`);
3. RMSE of each estimated unknown input against the twin's truth over several synthetic trips
   (loads, both directions, a rail fault), the twin run on healthy rails supplying the virtual
   inputs, as the service does;
4. covariance indicators of the augmented states: ``information`` (median, while moving, of the
   filter's variance over the variance of the same random walk with no measurement at all,
   P0 + k*q: near 1 means the sensors never told the filter anything) and ``growth`` (variance at
   the end of the ride over its smallest value while moving);
5. a verdict: ``not observable (covariance)``, ``not detectable (PBH)`` (a mode that does not
   decay by itself is unobservable), or ``observable``; ``pbh_observable`` records the strict
   PBH test as well (a stable unobservable mode, such as the d-axis loop without an i_d sensor,
   breaks it but not the filter).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from liftcore.estimation.ekf import run_ekf
from liftcore.estimation.family import ModelError, build_model
from liftcore.estimation.observability import pbh_along
from liftcore.estimation.tuning import moving_mask, reduced_truth, tune
from liftcore.physics.rails import JointMisalignment, RailSet
from liftcore.physics.sensors import SENSOR_SETS, trip_log
from liftcore.physics.twin import parameter_values, speed_reference
from liftcore.physics.twin import run as run_twin
from liftcore.study.condition import RATE_HZ, StudyCondition, StudyTrip, as_condition
from liftcore.study.records import PairRecord, Verdict

INFORMATION_LIMIT = 0.25  # min variance / P0 above this: the sensors do not inform the state
GROWTH_LIMIT = 3.0  # variance at the end of the ride / its minimum above this: it keeps growing

# --- per-process cache of the synthetic trips -------------------------------------------------------

_TRIPS: dict[tuple, list] = {}


def _trip_data(condition: StudyCondition, trips: tuple[StudyTrip, ...]):
    """Per trip: (trip, the real lift's run, the digital twin's run on healthy rails, the log).

    The digital twin is the model (``condition.model_params()``) run with the trip's inputs, load
    centred, rails healthy, as the service runs it; its friction forces are the virtual inputs.
    """
    key = (condition, trips)
    if key not in _TRIPS:
        while len(_TRIPS) >= 2:  # an aggregated study visits its lifts in turn: keep the last two
            _TRIPS.pop(next(iter(_TRIPS)))
        model_params, lift_params = condition.model_params(), condition.lift_params()
        exact = not condition.mismatch.active
        data = []
        for t in trips:
            faults = [JointMisalignment(lift_params.cabin_rails.joints[len(lift_params.cabin_rails.joints) // 2],
                                        t.joint_offset_mm)] if t.joint_offset_mm else []
            # the lift controller's speed reference is computed with the model's sheave radius
            w_ref = speed_reference(model_params, t.h0, t.h1, RATE_HZ)
            truth = run_twin(lift_params, w_ref, RATE_HZ, t.h0, load_kg=t.load_kg, load_offset=t.load_offset,
                             rails=RailSet.for_lift(lift_params, faults))
            healthy = (truth if exact and not (faults or any(t.load_offset))
                       else run_twin(model_params, w_ref, RATE_HZ, t.h0, load_kg=t.load_kg))
            log = condition.mismatch.apply_to_log(
                trip_log(truth, trip_id=t.name, mode="commissioning", seed=t.seed, faults=faults))
            data.append((t, truth, healthy, log))
        _TRIPS[key] = data
    return _TRIPS[key]


def _magnitudes(values: np.ndarray, floor: float = 1e-9) -> np.ndarray:
    return np.maximum(np.max(np.abs(values), axis=0), floor)


def evaluate_pair(condition: StudyCondition | str, model_name: str, sensor_set: str,
                  trips: tuple[StudyTrip, ...], basis: str = "magnitude") -> PairRecord:
    """All figures of one (model, sensor set) pair; see the module docstring.

    ``condition`` is a :class:`StudyCondition` or a preset name (exact model, frame as built).
    """
    t0 = time.perf_counter()
    condition = as_condition(condition)
    model = build_model(model_name)
    head: dict[str, Any] = dict(model=model_name, groups="".join(sorted(model.groups)), sensors=sensor_set,
                                sensor_groups="".join(SENSOR_SETS[sensor_set]), n_states=model.n_states)
    try:
        rows = model.sensor_rows(sensor_set)
    except ModelError as exc:
        return PairRecord(**head, verdict=Verdict.EXCLUDED, reason=str(exc))
    params = condition.model_params()  # what the estimator knows
    data = _trip_data(condition, trips)
    train_trip, train_truth, train_healthy, train_log = data[0]
    tuned = tune(model, sensor_set, train_log, params, train_truth, virtual_run=train_healthy, basis=basis)
    # PBH along the training trajectory, in coordinates scaled by the states' and outputs' magnitudes
    truth = reduced_truth(model, train_truth)
    inputs = tuned.result.inputs
    U = np.column_stack([inputs[u] for u in model.input_names]) if model.input_names else np.zeros((len(truth), 0))
    p = model.parameters(parameter_values(params, train_trip.load_kg))
    Y = np.array([model.h(truth[k], U[k], p, sensor_set) for k in range(0, len(truth), 50)])
    traj = pbh_along(model, sensor_set, truth, U, p, train_truth.t, n_points=12,
                     state_scale=_magnitudes(truth), output_scale=_magnitudes(Y))
    worst = traj.worst.worst
    # modes that do not decay by themselves and that the sensors do not see, at any sampled point
    undetectable: dict[tuple[str, ...], list[float]] = {}
    for point in traj.results:
        for mode in point.modes:
            if mode.eigenvalue.real >= -1e-9 and mode.rank < point.n_states:
                undetectable.setdefault(mode.dominant_states, [mode.eigenvalue.real, mode.eigenvalue.imag])
    sq_err: dict[str, list[float]] = {u: [] for u in model.unknown_inputs}
    mean_err: dict[str, list[float]] = {u: [] for u in model.unknown_inputs}
    true_rms: dict[str, list[float]] = {u: [] for u in model.unknown_inputs}
    information: dict[str, list[float]] = {u: [] for u in model.unknown_inputs}
    growth: dict[str, list[float]] = {u: [] for u in model.unknown_inputs}
    nis = []
    for trip, truth_run, healthy, log in data:
        res = tuned.result if trip is train_trip else run_ekf(
            model, sensor_set, log, params, twin_result=healthy, tuning=tuned.tuning)
        tr = reduced_truth(model, truth_run)
        mask = moving_mask(truth_run)
        last = int(np.flatnonzero(mask)[-1])
        nis.append(float(np.mean(res.nis[mask])) if np.all(np.isfinite(res.nis[mask])) else math.inf)
        for u in model.unknown_inputs:
            i = model.index(u)
            finite = np.all(np.isfinite(res.states[:, i]))
            sq_err[u].append(np.mean((res.states[mask, i] - tr[mask, i]) ** 2) if finite else np.inf)
            mean_err[u].append(float(np.mean(res.states[mask, i] - tr[mask, i])) if finite else math.nan)
            true_rms[u].append(float(np.sqrt(np.mean(tr[mask, i] ** 2))))
            var = res.variances[:, i]
            vmin = float(np.min(var[mask]))
            q_step = tuned.q[u] * tuned.epsilon
            blind = var[0] + q_step * np.arange(len(var))  # the same random walk, never measured
            information[u].append(float(np.median(var[mask] / blind[mask])))
            growth[u].append(float(var[last] / vmin) if vmin > 0 else np.inf)
    rmse = {u: float(np.sqrt(np.mean(v))) for u, v in sq_err.items()}
    cov_information = {u: float(np.max(v)) for u, v in information.items()}
    cov_growth = {u: float(np.max(v)) for u, v in growth.items()}
    flagged = [u for u in model.unknown_inputs
               if cov_information[u] > INFORMATION_LIMIT or cov_growth[u] > GROWTH_LIMIT]
    verdict = (Verdict.NOT_OBSERVABLE_COVARIANCE if flagged else
               Verdict.NOT_DETECTABLE_PBH if not traj.detectable else Verdict.OBSERVABLE)
    return PairRecord(
        **head, verdict=verdict,
        channels=list(rows.channels), input_channels=list(rows.input_channels),
        epsilon=tuned.epsilon, tuning_mismatch=[float(m) for m in tuned.mismatch],
        pbh_cond=float(traj.worst_condition), pbh_observable=traj.observable, pbh_detectable=traj.detectable,
        pbh_weakest_states=list(worst.dominant_states),
        pbh_weakest_eigenvalue=[worst.eigenvalue.real, worst.eigenvalue.imag],
        pbh_undetectable=[{"states": list(k), "eigenvalue": v} for k, v in undetectable.items()],
        rmse=rmse,
        # per trip: the mean error while moving (a bias that follows the direction or load points at
        # a model error, noise does not) and the RMSE
        trip_bias={u: [float(x) for x in v] for u, v in mean_err.items()},
        trip_rmse={u: [float(math.sqrt(x)) for x in v] for u, v in sq_err.items()},
        nis_mean=float(np.mean(nis)) / len(rows.channels),  # per channel: ~1 if consistent
        # relative to the RMS of the true unknown input (its span can be ~0 on a healthy trip)
        rmse_relative={u: rmse[u] / max(float(np.mean(true_rms[u])), 1e-12) for u in rmse},
        covariance_information=cov_information, covariance_growth=cov_growth,
        covariance_flagged=flagged, seconds=time.perf_counter() - t0)
