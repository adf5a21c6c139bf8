"""The trip analysis the service runs for every uploaded trip: twin + EKF -> friction KPIs.

1. run the twin with the trip's own inputs (speed reference, load) on the installation's
   parameters: the predicted friction and the counterweight friction as a virtual input;
2. run the installation's estimator (model, sensor set, counterweight-friction mode) over the trip,
   tuned for the installation's own parameters (:func:`liftcore.estimation.tuning.lift_tuning`),
   its unknown inputs starting at the twin's prediction, then the fixed-interval RTS smoother over
   the whole trip: the trip has ended, so the causal filter's lag need not be paid;
3. bin the smoothed friction against the smoothed cabin height per direction: estimated, twin-predicted and,
   on commissioning trips, measured (rope tension minus inertia and weight); the deviation
   estimated - twin is the KPI (:mod:`liftcore.monitoring`); the twin's counterweight friction on the same bins;
   on commissioning trips also the estimator's prediction of the rope tension and cabin acceleration
   (the model's output equations on the smoothed states) against their measurement (the paper's
   Figure 8, :func:`predicted_signals`);
4. when the trip's load is not known exactly (a load-weighing device's reading, an estimate, or
   none), take the trip's *load level* out of each direction's deviation (:func:`load_level`);
5. map the deviation onto rail height through the cabin's shoe levels (:func:`liftcore.monitoring.rail_mapping.map_to_rail`),
   group the bins over the alarm threshold into defects and size each by fitting the twin's own
   response to a joint misalignment there (:mod:`liftcore.monitoring.defect_size`).

Why step 4. The cabin's balance ``F_fric = (m_c + L)(g + a) - T_rope`` makes the estimated friction
follow any error dL of the load the estimator is given as ``dL (g + a(t))``: a known function of the
trip, up to one number per trip. On the mid-rise lift a +-2 % weighing device is +-20 kg, up to 200 N
against about 108 N of friction, and it changes from trip to trip; the holding torque before the
ride does not pin it either on a real lift, because the car may be held partly by the shoes' static
friction (indeterminate within +- the sliding friction of both bodies, about 8 kg there). Within one
trip in one direction nothing else tells dL from a uniform change of the friction, so the per-bin
KPI is made insensitive to it: per direction, the component of the deviation along the binned
``g + a`` is estimated by robust least squares (an augmented load state with a flat prior: a prior
as wide as the device's tolerance would keep less than 0.1 N of it; robust, so that a joint's
excursion stays in the deviation, however wide, see :func:`load_level`) and removed, and the estimated friction is reported as if the trip's load were corrected by it. What
remains is the deviation's *shape*: a joint, a segment whose mu changed relative to the others;
the removed level is kept in ``meta["load_level"]`` per direction (kg and N). A uniform friction
change is not lost: it changes sign with the travel direction and a load error does not, so it is
the mean over trips of (up level - down level) / 2, which the per-trip levels keep.

Steps 3-4 (:func:`analyse_friction`) take any cabin-friction series: the estimator's, or a trip's
true friction when the mapping is checked on its own.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from liftcore.analysis_config import DEFAULT_DEFECT_THRESHOLD_N, AnalysisConfig, SizingGate, as_config
from liftcore.estimation import ekf as estimation
from liftcore.estimation.family import ModelError, build_model
from liftcore.estimation.tuning import lift_tuning
from liftcore.monitoring import binning, coverage, rail_defects, trip_result
from liftcore.monitoring import defect_size as _defects
from liftcore.physics.params import preset
from liftcore.physics.twin import TwinResult, parameter_values
from liftcore.trip.triplog import TripLog

#: the service's names for the counterweight-friction modes -> run_ekf's
_CW_MODES = {"twin": "twin", "estimated": "estimate", "estimate": "estimate", "zero": "zero"}


def _twin(log: TripLog, params, config: AnalysisConfig):
    """The native twin's run of the trip (on a calibrated twin's ``mu`` tables when given), or the
    installation's own FMU's (``config.twin_fmu``), in the FMU sandbox with its limits
    (:mod:`liftcore.fmi.sandbox`; it raises SandboxUnavailable where the sandbox cannot start,
    unless the operator allowed unsandboxed runs)."""
    fmu = config.twin_fmu
    if fmu is None:
        if not config.mu:
            return estimation.twin_for_log(log, params)
        from liftcore.physics import twin as native
        from liftcore.physics.rails import RailSet

        rails = RailSet.for_lift(params, (), {k: tuple(v) for k, v in config.mu.items()})
        return native.run(params, np.asarray(log["w_ref"]), log.meta.rate_hz, estimation.start_height(log),
                          load_kg=log.meta.load_kg or 0.0, rails=rails)
    from liftcore.fmi.isolation import twin_for_log_isolated
    from liftcore.fmi.mapping import ANALYSIS_OUTPUTS, FMUImportError

    try:
        res = twin_for_log_isolated(log, params, fmu.path, fmu.mapping, kind=fmu.kind,
                                    timeout_s=float(fmu.timeout_s), memory_mb=int(fmu.memory_mb),
                                    unsandboxed=bool(fmu.unsandboxed))
    except FMUImportError as exc:
        raise ModelError(f"the installation's twin FMU {fmu.path}: {exc}") from None
    missing = [n for n in ANALYSIS_OUTPUTS + ("v_cabin",) if n not in res.outputs]
    if missing:
        raise ModelError(f"the installation's twin FMU {fmu.path} gives no {', '.join(missing)} "
                         f"(map them in its mapping)")
    return res


def analyse_trip(log: TripLog, config: AnalysisConfig | Mapping[str, Any]) -> trip_result.TripAnalysis:
    """Profiles and KPIs of one trip against the installation's :class:`AnalysisConfig` (or its JSON
    form, :meth:`AnalysisConfig.from_dict`): the channel gains applied to the log first (the
    calibrated voltage scale), the twin's run (:func:`_twin`), the estimator and smoother, and the
    load level taken out per ``config.load_level`` (``auto``: when the trip's load is not exactly
    known, :func:`load_uncertain`; ``project``: always; ``keep``: never).
    """
    config = as_config(config)
    if config.channel_gains:
        from liftcore.calibration.twin_file import apply_channel_gains
        log = apply_channel_gains(log, config.channel_gains)
    params = preset(config.preset).with_overrides(config.overrides)
    sensors = config.estimator.sensors
    try:
        cw = _CW_MODES[config.estimator.cw_friction]
    except KeyError:
        raise ModelError(f"unknown counterweight-friction mode {config.estimator.cw_friction!r}") from None
    twin_result = _twin(log, params, config)
    res, tuned = run_estimator(log, params, config.estimator.model, sensors, cw, twin_result)
    if "z_c" in res.model.state_names:
        z, v = res.smoothed("z_c"), res.smoothed("dz_c")
    else:  # rigid models: the twin's height
        z, v = twin_result.outputs["z_cabin"], twin_result.outputs["v_cabin"]
    measured = None
    if log.has("f_rope_cabin") and log.has("a_cabin"):
        mass = params.cabin.mass + (log.meta.load_kg or 0.0)
        measured = binning.measured_friction(np.asarray(log["f_rope_cabin"]), np.asarray(log["a_cabin"]), mass)
    meta = {"analysis": "liftcore.analysis:analyse_trip", "model": res.model.name,
            "groups": "".join(sorted(res.model.groups)), "sensors": sensors, "cw_friction": cw,
            "nis_mean": float(np.mean(res.nis[1:])) if log.n_rows > 1 else None,
            "twin": config.twin_fmu.label() if config.twin_fmu is not None else "native",
            "smoothed": True, "tuning_key": tuned.key, "tuning_epsilon": tuned.epsilon,
            "tuning_unknown_input_q": dict(tuned.unknown_input_q)}
    mode = config.load_level
    project = mode == "project" or (mode == "auto" and load_uncertain(log))
    sensitivity = load_sensitivity(twin_result) if project else None
    load = log.meta.load_kg
    out = analyse_friction(z, v, res.smoothed("f_fric_c"), twin_result, np.asarray(config.bin_edges, float),
                           measured=measured, threshold_n=config.threshold_n, meta=meta,
                           load_sensitivity=sensitivity, sizing_gate=config.sizing_gate,
                           load_fraction=None if load is None else float(load) / float(params.motion.rated_load))
    return dataclasses.replace(out, signals=predicted_signals(log, res, params))


def predicted_signals(log: TripLog, res, params) -> dict[str, trip_result.SignalComparison]:
    """The commissioning channels the trip carries (rope tension at the cabin, cabin acceleration)
    against the estimator's prediction of them: the model's output function h(x, u, p) on the
    smoothed state at each sample. The sensor set need not read these channels (y6 does not): the
    prediction is the model's, so it checks the estimated state, friction included, against
    independent sensors."""
    model = res.model
    wanted = [c for c in trip_result.SIGNAL_UNITS if log.has(c) and c in model.output_names]
    if not wanted or res.smoothed_states is None:
        return {}
    p = model.parameters(parameter_values(params, log.meta.load_kg or 0.0))
    U = (np.column_stack([res.inputs[u] for u in model.input_names]) if model.input_names
         else np.zeros((log.n_rows, 0)))
    rows = [model.output_names.index(c) for c in wanted]
    Y = np.empty((log.n_rows, len(rows)))
    for k, x in enumerate(res.smoothed_states):
        Y[k] = model.h(x, U[k], p)[rows]
    t = np.asarray(log["t"], float)
    return {c: trip_result.compare_signal(c, t - t[0], np.asarray(log[c], float), Y[:, j]) for j, c in enumerate(wanted)}


def load_uncertain(log: TripLog) -> bool:
    """The trip's load is not known exactly: missing, read from a load-weighing device, or an
    estimate (``liftcore.calibration.load_estimate.with_estimated_load``). Commissioning test weights are known."""
    from liftcore.trip.triplog import LOAD_SOURCE_DEVICE, LOAD_SOURCE_KEY
    extra = log.meta.extra or {}
    return (log.meta.load_kg is None or extra.get(LOAD_SOURCE_KEY) == LOAD_SOURCE_DEVICE
            or "load_estimate" in extra)


def load_sensitivity(twin_result: TwinResult) -> np.ndarray:
    """Per sample, the estimated cabin friction's response to 1 kg more load than the estimator was
    given: ``g + a_cabin`` (N/kg; the twin's cabin acceleration, which the trip's follows)."""
    from liftcore.physics.params import G
    return G + np.asarray(twin_result.outputs["a_cabin"], float)


#: Huber's constant (in robust spreads of the residual) of :func:`load_level`'s first fit
LEVEL_HUBER = 2.0
#: Tukey's biweight constant (in the same spreads) of its second fit: bins beyond get no weight
LEVEL_TUKEY = 3.0


def load_level(deviation, sensitivity) -> float:
    """The load error (kg) whose ``dL x sensitivity`` best explains one direction's deviation: a
    robust fit over the travelled bins, Huber's then Tukey's biweight (an MM-type estimate).

    Robust, because what must survive is local: a joint out of line is an excursion over some bins,
    and in plain least squares its mean over the travel would go with the level (on the bench, 34
    bins, a 1 mm joint lost a quarter of its peak that way). Huber's weights (``LEVEL_HUBER x
    spread / |residual|`` beyond ``LEVEL_HUBER`` robust spreads, 1.4826 x MAD) bound each bin's
    pull but do not remove it, and "local" is not few: a bench joint's response spans 0.6 m of the
    1.8 m travel, and a real lift's normal profile (its joints, its segments' friction) makes the
    spread a few N, so the excursion's bins still moved the level by a fifth of the peak (a 1 mm
    joint, 27 N, shifted every other bin by 4.7 N: alarms all along the rail). Tukey's biweight
    from Huber's solution, with the spread held, gives a bin beyond ``LEVEL_TUKEY`` spreads no
    weight at all (the same joint: 0.3 N); its weight falls to zero smoothly, so the level does not
    jump from trip to trip where a bin sits near that limit.

    Why no prior on dL: with a prior of std ``s_L`` (kg) and a per-bin scatter ``s_d`` (N) the
    estimate is ``sum(s d) / (sum(s^2) + s_d^2 / s_L^2)``; ``sum(s^2)`` is about 100 N^2/kg^2 per bin
    (``g`` squared) times tens to hundreds of bins, while ``s_d^2 / s_L^2`` is below 1 for any load
    known no better than to 1 kg: the prior would keep less than 1 % of the level."""
    d = np.asarray(deviation, float)
    s = np.asarray(sensitivity, float)
    ok = np.isfinite(d) & np.isfinite(s) & (s != 0)
    if not ok.any():
        return 0.0
    d, s = d[ok], s[ok]
    level = float(np.median(d / s))
    scale = 0.0
    for _ in range(10):
        r = d - level * s
        scale = _robust_spread(r)
        if not scale > 0:
            return level
        w = np.minimum(1.0, LEVEL_HUBER * scale / np.maximum(np.abs(r), 1e-300))
        new = float(np.sum(w * s * d) / np.sum(w * s * s))
        if abs(new - level) < 1e-6:
            level = new
            break
        level = new
    scale = _robust_spread(d - level * s)
    if not scale > 0:
        return level
    for _ in range(30):
        u = (d - level * s) / (LEVEL_TUKEY * scale)
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        if not np.sum(w * s * s) > 0:
            break
        new = float(np.sum(w * s * d) / np.sum(w * s * s))
        if abs(new - level) < 1e-7:
            level = new
            break
        level = new
    return level


def _robust_spread(r: np.ndarray) -> float:
    return 1.4826 * float(np.median(np.abs(r - np.median(r))))


def analyse_friction(z, v, f_cabin, twin_result: TwinResult, edges, *, measured=None,
                     threshold_n: float = DEFAULT_DEFECT_THRESHOLD_N, fit: bool = True,
                     meta: Mapping[str, Any] | None = None, load_sensitivity=None,
                     sizing_gate: SizingGate | None = None, load_fraction: float | None = None) -> trip_result.TripAnalysis:
    """Car-height profiles, the rail-height deviation and the trip's defects from a cabin-friction
    series ``f_cabin`` (per sample, the twin's sign convention) and the healthy twin's run.

    ``z``/``v`` are the per-sample cabin height and velocity the friction is binned with. A rail bin
    whose |deviation| exceeds ``threshold_n`` is part of a defect; with ``fit`` each defect is sized
    by the twin's response (:func:`liftcore.monitoring.defect_size.fit_defects`). With ``load_sensitivity`` (per
    sample, :func:`load_sensitivity`) each direction's load level is taken out first (module
    docstring, step 4): its estimated profile becomes ``estimated - dL x binned sensitivity``. With
    ``sizing_gate`` only the defects that depart from the installation's learned normal are sized
    (:class:`liftcore.analysis_config.SizingGate`; ``load_fraction`` is the trip's load as a fraction
    of rated, None when not known); the others keep their height and force and say why they have no size.
    """
    params = twin_result.params
    offsets = _defects.cabin_shoe_offsets(params)
    layout = _defects.rail_layout(params)
    edges = np.asarray(edges, float)
    meta = {**(meta or {}), "shoe_offsets": list(offsets), "defect_threshold_n": float(threshold_n)}
    a = trip_result.analyse_profiles(z, v, f_cabin, twin_result.outputs["f_fric_cabin"], edges, measured, meta=meta,
                                     f_cw_twin=twin_result.outputs.get("f_fric_cw"),
                                     a=_cabin_acceleration(twin_result))
    masks = binning.direction_masks(np.asarray(v, float))
    limits = coverage.MotionLimits.of(params)
    gate = _sizing_baselines(sizing_gate, edges)
    out = {}
    levels = {}
    motions = {}
    for name, p in a.directions.items():
        if load_sensitivity is not None:
            s_bins, _ = binning.binned_mean(z, load_sensitivity, edges, masks[name])
            dl = load_level(p.deviation, s_bins)
            est = p.estimated - dl * s_bins
            p = dataclasses.replace(p, estimated=est, kpis=binning.scalar_kpis(edges, p.count, est, p.twin, p.measured))
            levels[name] = {"kg": dl, "N": dl * float(np.nanmean(s_bins))}
        motions[name] = coverage.motion_of(p, limits, edges)
        rail, found = rail_defects.locate_on_rail(edges, p.deviation, offsets, layout, name, threshold_n)
        found = rail_defects.merge_nearby(found, rail_defects.mapping_resolution(offsets, edges), layout)  # a joint's lobes: one
        if fit and found:
            found = _size_defects(found, p, motions[name], (gate or {}).get(name), sizing_gate, load_fraction, edges,
                                  offsets, healthy=twin_result, z=np.asarray(z, float), mask=masks[name],
                                  layout=layout)
        out[name] = dataclasses.replace(p, rail=rail, defects=tuple(found))
    if load_sensitivity is not None:
        a.meta["load_level"] = levels
    # what each direction covered, and how: the bins the alarm rules will judge (a re-levelling move
    # covers too little to say anything, and is labelled so)
    a.meta["coverage"] = {name: coverage.summary(motions[name], edges) for name in out}
    return trip_result.TripAnalysis(a.bin_edges, out, a.meta)


#: why a defect the sizing gate passed over has no size
WITHIN_NORMAL_NOTE = "within the installation's learned normal there (not a change): not sized"


def _sizing_baselines(gate: SizingGate | None, edges: np.ndarray) -> dict[str, Any] | None:
    """The gate's baselines, per direction, on the analysis' own bins (a baseline on other bins, from
    before the installation's bins changed, vouches for nothing: that direction's defects are all sized)."""
    if gate is None:
        return None
    from liftcore.monitoring import baseline as lb

    out = {}
    for direction, stored in gate.baselines.items():
        b = lb.Baseline.from_dict({"pending": [], "count": [0] * len(stored["centre"]), **stored})
        if b.edges.shape == edges.shape and np.allclose(b.edges, edges, rtol=0.0, atol=1e-9):
            out[direction] = b
    return out


def _size_defects(found, profile, motion, base, gate: SizingGate | None, load_fraction, edges, offsets,
                  **fit_args) -> list:
    """``found`` with the twin's size fit (:func:`liftcore.monitoring.defect_size.fit_defects`) for the
    defects the sizing gate passes (all of them without a gate, or without the direction's baseline
    ``base``), the others labelled :data:`WITHIN_NORMAL_NOTE`; in their order on the rail. ``motion``
    is the direction's per-bin motion class (``coverage.motion_of``)."""
    if base is None or gate is None:
        return _defects.fit_defects(found, car_edges=edges, car_deviation=profile.deviation, **fit_args)
    from liftcore.monitoring import baseline as lb

    departing = lb.departing_bins(base, profile.deviation, motion, load_fraction, gate.z, gate.min_change_n)
    sized = [lb.departs(d, departing, edges, offsets) for d in found]
    fitted = iter(_defects.fit_defects([d for d, s in zip(found, sized) if s], car_edges=edges,
                                       car_deviation=profile.deviation, **fit_args))
    return [next(fitted) if s else dataclasses.replace(d, fit_note=WITHIN_NORMAL_NOTE) for d, s in zip(found, sized)]


def _cabin_acceleration(twin_result: TwinResult) -> np.ndarray:
    """The twin's cabin acceleration per sample (an FMU that does not give it: its speed differentiated)."""
    a = twin_result.outputs.get("a_cabin")
    if a is not None:
        return np.asarray(a, float)
    return np.gradient(np.asarray(twin_result.outputs["v_cabin"], float)) * float(twin_result.rate_hz)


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
