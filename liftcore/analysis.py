"""The trip analysis the service runs for every uploaded trip: twin + EKF -> friction KPIs.

1. run the twin with the trip's own inputs (speed reference, load) on the installation's
   parameters: the predicted friction and the counterweight friction as a virtual input;
2. run the installation's estimator (model, sensor set, counterweight-friction mode) over the trip,
   tuned for the installation's own parameters (:func:`liftcore.estimation.tuning.lift_tuning`),
   its unknown inputs starting at the twin's prediction, then the fixed-interval RTS smoother over
   the whole trip: the trip has ended, so the causal filter's lag need not be paid;
3. bin the smoothed friction against the smoothed cabin height per direction: estimated, twin-predicted and,
   on commissioning trips, measured (rope tension minus inertia and weight); the deviation
   estimated - twin is the KPI (:mod:`liftcore.kpi`).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from liftcore.estimation import ekf as estimation
from liftcore.estimation.tuning import lift_tuning
from liftcore import kpi
from liftcore.io import TripLog
from liftcore.estimation.family import ModelError, build_model
from liftcore.physics.params import preset

#: the service's names for the counterweight-friction modes -> run_ekf's
_CW_MODES = {"twin": "twin", "estimated": "estimate", "estimate": "estimate", "zero": "zero"}


def analyse_trip(log: TripLog, installation_config: Mapping[str, Any]) -> kpi.TripAnalysis:
    """Profiles and KPIs of one trip; ``installation_config`` as built by the service.

    Keys used: ``preset``, ``overrides``, ``estimator`` (``model``, ``sensors``, ``cw_friction``)
    and ``bin_edges``.
    """
    params = preset(installation_config["preset"]).with_overrides(installation_config.get("overrides") or {})
    est_cfg = dict(installation_config.get("estimator") or {})
    model = est_cfg.get("model", "x5np")
    sensors = est_cfg.get("sensors", "y6")
    try:
        cw = _CW_MODES[est_cfg.get("cw_friction", "twin")]
    except KeyError:
        raise ModelError(f"unknown counterweight-friction mode {est_cfg.get('cw_friction')!r}") from None
    twin_result = estimation.twin_for_log(log, params)
    res, tuned = run_estimator(log, params, model, sensors, cw, twin_result)
    if "z_c" in res.model.state_names:
        z, v = res.smoothed("z_c"), res.smoothed("dz_c")
    else:  # rigid models: the twin's height
        z, v = twin_result.outputs["z_cabin"], twin_result.outputs["v_cabin"]
    measured = None
    if log.has("f_rope_cabin") and log.has("a_cabin"):
        mass = params.cabin.mass + (log.meta.load_kg or 0.0)
        measured = kpi.measured_friction(np.asarray(log["f_rope_cabin"]), np.asarray(log["a_cabin"]), mass)
    meta = {"analysis": "liftcore.analysis:analyse_trip", "model": res.model.name,
            "groups": "".join(sorted(res.model.groups)), "sensors": sensors, "cw_friction": cw,
            "nis_mean": float(np.mean(res.nis[1:])) if log.n_rows > 1 else None,
            "smoothed": True, "tuning_key": tuned.key, "tuning_epsilon": tuned.epsilon,
            "tuning_unknown_input_q": dict(tuned.unknown_input_q)}
    return kpi.analyse_profiles(z, v, res.smoothed("f_fric_c"), twin_result.outputs["f_fric_cabin"],
                                np.asarray(installation_config["bin_edges"], float), measured, meta=meta)


def run_estimator(log: TripLog, params, model: str, sensors: str, cw_friction: str, twin_result):
    """The installation's estimator over one trip: (the EKF run with its smoothed states, the lift's
    tuning). The smoothed states are ``res.smoothed_states``; the filter's stay in ``res.states``."""
    built = build_model(model)
    if "f_fric_c" not in built.state_names:
        raise ModelError(f"estimator model {built.name} does not estimate the cabin friction (group g)")
    tuned = lift_tuning(params, model, sensors, cw_friction, log.meta.rate_hz)
    res = estimation.run_ekf(built, sensors, log, params, twin_result=twin_result, cw_friction=cw_friction,
                             tuning=tuned.tuning, prior="twin", smoother="states")
    return res, tuned
