"""The trip analysis the service runs for every uploaded trip: twin + EKF -> friction KPIs.

1. run the twin with the trip's own inputs (speed reference, load) on the installation's
   parameters: the predicted friction and the counterweight friction as a virtual input;
2. run the installation's estimator (model, sensor set, counterweight-friction mode) over the trip;
3. bin friction against the estimated cabin height per direction: estimated, twin-predicted and,
   on commissioning trips, measured (rope tension minus inertia and weight); the deviation
   estimated - twin is the KPI (:mod:`liftcore.kpi`).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from liftcore.estimation import ekf as estimation
from liftcore import kpi
from liftcore.io import TripLog
from liftcore.estimation.family import ModelError
from liftcore.physics.params import preset

#: the service's names for the counterweight-friction modes -> run_ekf's
_CW_MODES = {"twin": "twin", "estimated": "estimate", "estimate": "estimate", "zero": "zero"}


def analyse_trip(log: TripLog, installation_config: Mapping[str, Any]) -> kpi.TripAnalysis:
    """Profiles and KPIs of one trip; ``installation_config`` as built by the service.

    Keys used: ``preset``, ``overrides``, ``estimator`` (``model``, ``sensors``, ``cw_friction``)
    and ``bin_edges``; optionally ``mu`` (rail -> mu_eq per segment, bottom first: a calibrated
    twin's tables, ``liftcore.calibration.Twin.installation_config``) and ``channel_gains``
    (channel -> gain applied to the log first: the calibrated voltage scale).
    """
    if installation_config.get("channel_gains"):
        from liftcore.calibration import apply_channel_gains
        log = apply_channel_gains(log, installation_config["channel_gains"])
    params = preset(installation_config["preset"]).with_overrides(installation_config.get("overrides") or {})
    est_cfg = dict(installation_config.get("estimator") or {})
    model = est_cfg.get("model", "x5np")
    sensors = est_cfg.get("sensors", "y6")
    try:
        cw = _CW_MODES[est_cfg.get("cw_friction", "twin")]
    except KeyError:
        raise ModelError(f"unknown counterweight-friction mode {est_cfg.get('cw_friction')!r}") from None
    if installation_config.get("mu"):
        from liftcore.physics import twin as _twin
        from liftcore.physics.rails import RailSet
        rails = RailSet.for_lift(params, (), {k: tuple(v) for k, v in installation_config["mu"].items()})
        twin_result = _twin.run(params, np.asarray(log["w_ref"]), log.meta.rate_hz, estimation.start_height(log),
                                load_kg=log.meta.load_kg or 0.0, rails=rails)
    else:
        twin_result = estimation.twin_for_log(log, params)
    res = estimation.run_ekf(model, sensors, log, params, twin_result=twin_result, cw_friction=cw)
    if "f_fric_c" not in res.model.state_names:
        raise ModelError(f"estimator model {res.model.name} does not estimate the cabin friction (group g)")
    if "z_c" in res.model.state_names:
        z, v = res.estimate("z_c"), res.estimate("dz_c")
    else:  # rigid models: the twin's height
        z, v = twin_result.outputs["z_cabin"], twin_result.outputs["v_cabin"]
    measured = None
    if log.has("f_rope_cabin") and log.has("a_cabin"):
        mass = params.cabin.mass + (log.meta.load_kg or 0.0)
        measured = kpi.measured_friction(np.asarray(log["f_rope_cabin"]), np.asarray(log["a_cabin"]), mass)
    meta = {"analysis": "liftcore.analysis:analyse_trip", "model": res.model.name,
            "groups": "".join(sorted(res.model.groups)), "sensors": sensors, "cw_friction": cw,
            "nis_mean": float(np.mean(res.nis[1:])) if log.n_rows > 1 else None}
    return kpi.analyse_profiles(z, v, res.estimate("f_fric_c"), twin_result.outputs["f_fric_cabin"],
                                np.asarray(installation_config["bin_edges"], float), measured, meta=meta)
