"""The model-sensor selection study (the paper's section 4.2, Figure 6), on our own twin.

For every applicable (model, sensor set) pair (the exclusion rule of :meth:`Model.sensor_rows`):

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

The synthetic trips come from a :class:`StudyCondition`: the exact model (default), or a real lift
drawn around it within documented tolerances (:mod:`liftcore.physics.mismatch`), on the preset's machine
frame or a stiff one. :func:`paper_findings` judges the paper's five section-4.2 conclusions against
the study's own figures; :func:`compare_studies` tabulates them across conditions.

Pairs run in worker processes; each finished pair is written to ``DIR/pairs/`` at once, so an
interrupted study resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from liftcore.estimation.ekf import run_ekf
from liftcore.physics.mismatch import FRAMES, Mismatch
from liftcore.estimation.family import CATALOGUE, ModelError, build_model
from liftcore.estimation.observability import pbh_along
from liftcore.physics.params import PRESETS, LiftParams, preset
from liftcore.physics.rails import JointMisalignment
from liftcore.physics.sensors import SENSOR_SETS, trip_log
from liftcore.physics.rails import RailSet
from liftcore.physics.twin import parameter_values, speed_reference
from liftcore.physics.twin import run as run_twin
from liftcore.estimation.tuning import GRIDS, moving_mask, reduced_truth, tune

#: Sensor cost for continuous monitoring: the drive's own signals are free, cabin sensors cost,
#: the support load cell more, the rope-tension cell is not an option in service (it may clash
#: with the sheave and is expensive): the paper's reasons in section 4.2.
SENSOR_COST = {"F": 0, "G": 0, "H": 0, "C": 2, "D": 1, "E": 1, "A": 3, "B": math.inf}
RATE_HZ = 1000.0  # log rate of the synthetic trips
INFORMATION_LIMIT = 0.25  # min variance / P0 above this: the sensors do not inform the state
GROWTH_LIMIT = 3.0  # variance at the end of the ride / its minimum above this: it keeps growing


@dataclass(frozen=True)
class StudyCondition:
    """What the synthetic trips come from, against what the estimator believes.

    ``frame``: the preset's machine frame as built, or ``stiff`` (supports 20x stiffer, the same
    damping ratios; :func:`liftcore.physics.mismatch.stiff_frame`). ``mismatch``: the real lift drawn
    around the model (:class:`liftcore.physics.mismatch.Mismatch`; scale 0 is the exact model). The
    estimator and the digital twin that supplies the virtual inputs use :meth:`model_params`; the
    synthetic trips come from :meth:`lift_params`, read by sensors with the drawn calibration errors.
    """

    preset: str
    frame: str = "as-built"
    mismatch: Mismatch = field(default_factory=Mismatch)

    def __post_init__(self) -> None:
        if self.frame not in FRAMES:
            raise ValueError(f"unknown machine frame {self.frame!r}; choose {', '.join(FRAMES)}")

    def model_params(self) -> LiftParams:
        params = preset(self.preset)
        variant = FRAMES[self.frame]
        return variant(params) if variant else params

    def lift_params(self) -> LiftParams:
        return self.mismatch.lift(self.model_params())

    @property
    def label(self) -> str:
        return f"{self.preset}, {self.frame} machine frame, mismatch: {self.mismatch.label}"

    def to_dict(self) -> dict:
        return {"preset": self.preset, "frame": self.frame,
                "mismatch": self.mismatch.describe(self.model_params()), "label": self.label}


def as_condition(condition: "StudyCondition | str") -> StudyCondition:
    return condition if isinstance(condition, StudyCondition) else StudyCondition(condition)


@dataclass(frozen=True)
class StudyTrip:
    name: str
    h0: float
    h1: float
    load_kg: float
    load_offset: tuple[float, float] = (0.0, 0.0)
    joint_offset_mm: float = 0.0  # a misaligned joint on cabin-right at the middle joint
    seed: int = 0


def default_trips(params: LiftParams, n: int = 4) -> list[StudyTrip]:
    """n trips: both directions, loads from empty to rated, one or more with a misaligned joint."""
    lo, hi = params.motion.lowest, params.motion.highest
    rated = params.motion.rated_load
    base = [
        StudyTrip("up-empty", lo, hi, 0.0, seed=101),
        StudyTrip("down-loaded", hi, lo, 0.75 * rated, (0.1 * params.cabin.half_gauge, 0.0), seed=102),
        StudyTrip("up-joint", lo, hi, 0.5 * rated, joint_offset_mm=1.0, seed=103),
        StudyTrip("down-joint", hi, lo, 0.25 * rated, (0.0, 0.1 * params.cabin.half_gauge), 1.0, seed=104),
    ]
    out = []
    for k in range(n):
        t = base[k % len(base)]
        if k >= len(base):
            t = StudyTrip(f"{t.name}-{k}", t.h0, t.h1, (t.load_kg + 0.3 * rated * k) % rated,
                          t.load_offset, t.joint_offset_mm, t.seed + 100 * k)
        out.append(t)
    return out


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
                  trips: tuple[StudyTrip, ...], basis: str = "magnitude") -> dict:
    """All figures of one (model, sensor set) pair; see the module docstring.

    ``condition`` is a :class:`StudyCondition` or a preset name (exact model, frame as built).
    """
    t0 = time.perf_counter()
    condition = as_condition(condition)
    model = build_model(model_name)
    record: dict = {"model": model_name, "groups": "".join(sorted(model.groups)), "sensors": sensor_set,
                    "sensor_groups": "".join(SENSOR_SETS[sensor_set]), "n_states": model.n_states}
    try:
        rows = model.sensor_rows(sensor_set)
    except ModelError as exc:
        record.update(verdict="excluded", reason=str(exc), pbh_cond=None, rmse={}, rmse_relative={},
                      covariance_growth={}, covariance_information={}, epsilon=None)
        return record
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
    for res in traj.results:
        for mode in res.modes:
            if mode.eigenvalue.real >= -1e-9 and mode.rank < res.n_states:
                undetectable.setdefault(mode.dominant_states, [mode.eigenvalue.real, mode.eigenvalue.imag])
    record.update(
        channels=list(rows.channels), input_channels=list(rows.input_channels),
        epsilon=tuned.epsilon, tuning_mismatch=[float(m) for m in tuned.mismatch],
        pbh_cond=float(traj.worst_condition), pbh_observable=traj.observable,
        pbh_detectable=traj.detectable,
        pbh_weakest_states=list(worst.dominant_states), pbh_weakest_eigenvalue=[worst.eigenvalue.real, worst.eigenvalue.imag],
        pbh_undetectable=[{"states": list(k), "eigenvalue": v} for k, v in undetectable.items()],
    )
    sq_err = {u: [] for u in model.unknown_inputs}
    mean_err = {u: [] for u in model.unknown_inputs}
    true_rms = {u: [] for u in model.unknown_inputs}
    information = {u: [] for u in model.unknown_inputs}
    growth = {u: [] for u in model.unknown_inputs}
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
    record["rmse"] = rmse
    # per trip: the mean error while moving (a bias that follows the direction or load points at a
    # model error, noise does not) and the RMSE
    record["trip_bias"] = {u: [float(x) for x in v] for u, v in mean_err.items()}
    record["trip_rmse"] = {u: [float(math.sqrt(x)) for x in v] for u, v in sq_err.items()}
    record["nis_mean"] = float(np.mean(nis)) / len(rows.channels)  # per channel: ~1 if consistent
    # relative to the RMS of the true unknown input (its span can be ~0 on a healthy trip)
    record["rmse_relative"] = {u: rmse[u] / max(float(np.mean(true_rms[u])), 1e-12) for u in rmse}
    record["covariance_information"] = {u: float(np.max(v)) for u, v in information.items()}
    record["covariance_growth"] = {u: float(np.max(v)) for u, v in growth.items()}
    flagged = [u for u in model.unknown_inputs
               if record["covariance_information"][u] > INFORMATION_LIMIT
               or record["covariance_growth"][u] > GROWTH_LIMIT]
    record["covariance_flagged"] = flagged
    if flagged:
        record["verdict"] = "not observable (covariance)"
    elif not record["pbh_detectable"]:
        record["verdict"] = "not detectable (PBH)"
    else:
        record["verdict"] = "observable"
    record["seconds"] = time.perf_counter() - t0
    return record


def pair_cost(sensor_set: str) -> float:
    return sum(SENSOR_COST[g] for g in SENSOR_SETS[sensor_set])


def main_unknown(record: dict) -> str | None:
    """The unknown input a pair is judged by: cabin friction if estimated, else the torque."""
    rmse = record.get("rmse") or {}
    for u in ("f_fric_c", "tau", "f_fric_cw"):
        if u in rmse:
            return u
    return None


def recommend(records: Sequence[dict], tolerance: float = 0.05) -> list[dict]:
    """Pairs for continuous monitoring, best first, each with its reasons.

    Candidates: observable, no rope-tension sensor. Order: sensor cost; then cabin-friction RMSE,
    with pairs within ``tolerance`` of each other taken as equal and the smaller model (fewer
    states, the paper's argument for dropping the pulley states) preferred among them.
    """
    cands = [r for r in records if r.get("verdict") == "observable" and math.isfinite(pair_cost(r["sensors"]))
             and "f_fric_c" in (r.get("rmse") or {})]
    if not cands:
        return []
    best_cost = min(pair_cost(r["sensors"]) for r in cands)
    ranked = sorted(cands, key=lambda r: (pair_cost(r["sensors"]), r["rmse"]["f_fric_c"]))
    out, i = [], 0
    while i < len(ranked):  # group near-equal RMSE at equal cost, then prefer fewer states
        j = i + 1
        while (j < len(ranked) and pair_cost(ranked[j]["sensors"]) == pair_cost(ranked[i]["sensors"])
               and ranked[j]["rmse"]["f_fric_c"] <= ranked[i]["rmse"]["f_fric_c"] * (1 + tolerance)):
            j += 1
        out += sorted(ranked[i:j], key=lambda r: (r["n_states"], r["rmse"]["f_fric_c"]))
        i = j
    result = []
    for rank, r in enumerate(out, 1):
        reasons = [f"sensor cost {pair_cost(r['sensors']):g} ({'drive signals only' if pair_cost(r['sensors']) == 0 else 'extra sensors'})",
                   f"cabin-friction RMSE {r['rmse']['f_fric_c']:.3g} N ({100 * r['rmse_relative']['f_fric_c']:.1f} % of its RMS)",
                   f"{r['n_states']} states", f"PBH worst condition {r['pbh_cond']:.3g}"]
        if pair_cost(r["sensors"]) == best_cost and rank == 1:
            reasons.append("cheapest sensors, and the most accurate (or as accurate with fewer states) among them")
        result.append({"rank": rank, "model": r["model"], "groups": r["groups"], "sensors": r["sensors"],
                       "reasons": reasons})
    return result


#: The paper's section 4.2 conclusions, in the order of the issue.
PAPER_FINDINGS = {
    1: "Joint estimation of cabin and counterweight friction (x1-x4) is accurate only with the rope "
       "tension (B); the support-force sets (A) look observable by PBH yet give large errors.",
    2: "Adding the cabin position Z_c to the encoder phi (y3, y5, y10, y12, y15, y17) gives larger "
       "errors than the same sets without Z_c.",
    3: "The sets without motor currents and voltages (y16, y18) are not observable: the augmented "
       "state's covariance keeps growing.",
    4: "The pulley-vibration states (group d) slightly worsen the estimate.",
    5: "The recommendation for continuous monitoring without a tension sensor is groups a,b,e,f,g "
       "(x5 without the pulley states, x5np) with y6.",
}
#: Criteria (ratios of cabin-friction RMSE) used to call a finding reproduced; see paper_findings.
LARGE_ERROR_RATIO = 3.0  # "large error": at least this many times the error with the rope tension
LARGE_ERROR_RELATIVE = 0.10  # ... and at least this fraction of the friction's RMS
EQUAL_TOLERANCE = 0.05  # RMSEs within 5 % are "equal" (as in the recommendation)

#: (with Z_c, without Z_c): the same set but for the cabin position.
ZC_PAIRS = (("y3", "y4"), ("y5", "y6"), ("y10", "y11"), ("y12", "y13"), ("y15", "y16"), ("y17", "y18"))
#: (with the pulley-vibration states, without): models that differ only by group d.
D_PAIRS = (("x5", "x5np"), ("x6", "x7"), ("x2", "x3"), ("x12", "x13"))
#: sensor sets without Z_c on which group d is compared (Z_c sets are dominated by finding 2)
D_SETS = ("y4", "y6", "y11", "y13", "y16", "y18")


def _worst_rmse(r: dict, relative: bool = False) -> float:
    """The larger error of the frictions a pair estimates (absolute N, or relative to their RMS)."""
    key = "rmse_relative" if relative else "rmse"
    return max(v for u, v in r[key].items() if u.startswith("f_fric"))


def _bias_share(r: dict, u: str = "f_fric_c") -> float:
    """RMS over trips of the mean error, over the RMSE: near 1 the error is a per-trip bias (a model
    error that the direction or load sets), near 0 it is noise or fast transients."""
    if "bias_share" in r:  # an aggregated record: the median over its lifts
        return r["bias_share"].get(u, math.nan)
    b = [x for x in r.get("trip_bias", {}).get(u, []) if math.isfinite(x)]
    return float(np.sqrt(np.mean(np.square(b))) / r["rmse"][u]) if b and r["rmse"][u] > 0 else math.nan


def paper_findings(records: Sequence[dict], condition: StudyCondition | str | None = None) -> list[dict]:
    # (``condition``: a StudyCondition, a preset name, or a condition's label from a results.json)
    """The paper's section 4.2 conclusions checked against this study, each with its figures.

    Each finding: ``id``, ``paper`` (the claim), ``reproduced`` (``yes``, ``partly``, ``no`` or
    ``not run`` when its pairs were not in the study), ``condition`` (this study's), ``figures``
    (the measured numbers the verdict rests on) and ``statement`` (one paragraph for the report).
    """
    by = {(r["model"], r["sensors"]): r for r in records}
    label = (condition if isinstance(condition, str) and condition not in PRESETS else
             as_condition(condition).label if condition is not None else "unknown")

    def get(m, s):
        r = by.get((m, s))
        return None if r is None or r["verdict"] == "excluded" else r

    def fric(m, s, u="f_fric_c"):
        r = get(m, s)
        return None if r is None else r["rmse"].get(u)

    def finding(i, reproduced, figures, statement):
        return {"id": i, "paper": PAPER_FINDINGS[i], "reproduced": reproduced, "condition": label,
                "figures": figures, "statement": f"({i}) {statement}"}

    out = []
    # 1. joint estimation: B needed; A looks observable but is inaccurate
    rows = []
    for m in ("x1", "x2", "x3", "x4"):
        for a, b, d in (("y1", "y2", "y6"), ("y8", "y9", "y13")):
            ra, rb, rd = get(m, a), get(m, b), get(m, d)
            if None in (ra, rb, rd):
                continue
            u = "f_fric_c"  # judged on the cabin friction, the monitored quantity; cw recorded too
            rows.append({
                "model": m, "A": a, "B": b, "drive": d,
                "rmse_A": ra["rmse"][u], "rmse_B": rb["rmse"][u], "rmse_drive": rd["rmse"][u],
                "relative_A": ra["rmse_relative"][u], "relative_B": rb["rmse_relative"][u],
                "rmse_cw_A": ra["rmse"]["f_fric_cw"], "rmse_cw_B": rb["rmse"]["f_fric_cw"],
                "rmse_cw_drive": rd["rmse"]["f_fric_cw"],
                "verdict_A": ra["verdict"], "verdict_B": rb["verdict"], "verdict_drive": rd["verdict"],
                "pbh_cond_A": ra["pbh_cond"], "pbh_detectable_A": ra["pbh_detectable"],
                "bias_share_A": _bias_share(ra), "nis_A": ra.get("nis_mean"), "nis_B": rb.get("nis_mean")})
    if rows:
        # the drive-only sets must fail everywhere; the A-versus-B claim is judged where the rope
        # tension does make joint estimation accurate (x2-x4 fail with every set of group C: their
        # Z_c reading with phi, finding 2, spoils both)
        drive_bad = all(x["verdict_drive"] != "observable" or x["rmse_drive"] > LARGE_ERROR_RATIO * x["rmse_B"]
                        for x in rows)
        works = [x for x in rows if x["relative_B"] < LARGE_ERROR_RELATIVE]
        a_bad = [x for x in works if x["rmse_A"] > LARGE_ERROR_RATIO * x["rmse_B"]
                 and x["relative_A"] > LARGE_ERROR_RELATIVE]
        a_pbh = sum(1 for x in works if x["pbh_detectable_A"])
        rep = ("yes" if drive_bad and works and len(a_bad) == len(works) else
               "partly" if drive_bad and works else "no")
        x = works[0] if works else rows[0]
        out.append(finding(1, rep, {"rows": rows, "b_accurate": len(works), "a_inaccurate": len(a_bad),
                                    "a_pbh_detectable": a_pbh},
            f"Joint estimation of both frictions, {x['model']}, cabin (counterweight) friction RMSE: rope "
            f"tension ({x['B']}) {x['rmse_B']:.3g} N ({x['rmse_cw_B']:.3g} N), {100 * x['relative_B']:.1f} % of "
            f"the cabin friction's RMS, {x['verdict_B']}; support force ({x['A']}) {x['rmse_A']:.3g} N "
            f"({x['rmse_cw_A']:.3g} N), {100 * x['relative_A']:.1f} %, {x['verdict_A']}, PBH condition "
            f"{x['pbh_cond_A']:.3g}, NIS/channel {x['nis_A']:.3g}, {100 * x['bias_share_A']:.0f} % of its "
            f"error a per-trip bias; drive only ({x['drive']}) {x['rmse_drive']:.3g} N ({x['rmse_cw_drive']:.3g} N), "
            f"{x['verdict_drive']}. "
            f"Drive-only sets {'fail in every' if drive_bad else 'do not fail in every'} one of {len(rows)} "
            f"comparisons (x1-x4); the rope tension makes joint estimation accurate (< "
            f"{100 * LARGE_ERROR_RELATIVE:g} % of the RMS) in {len(works)}; there the support-force sets are "
            f"inaccurate (> {LARGE_ERROR_RATIO:g}x the rope-tension error and > {100 * LARGE_ERROR_RELATIVE:g} % "
            f"of the RMS) in {len(a_bad)} of {len(works)}, while PBH calls {a_pbh} of them detectable. "
            f"Reproduced: {rep}."))
    else:
        out.append(finding(1, "not run", {}, "Joint estimation: the x1-x4 pairs with y1/y2/y6 were not run."))
    # 2. Z_c with phi
    rows = []
    for m in CATALOGUE:
        for w, wo in ZC_PAIRS:
            x, y = fric(m, w), fric(m, wo)
            if None not in (x, y):
                rows.append({"model": m, "with": w, "without": wo, "rmse_with": x, "rmse_without": y})
    if rows:
        worse = sum(1 for x in rows if x["rmse_with"] > x["rmse_without"] * (1 + EQUAL_TOLERANCE))
        ratio = float(np.median([x["rmse_with"] / x["rmse_without"] for x in rows]))
        rep = "yes" if worse == len(rows) else "partly" if worse > len(rows) / 2 else "no"
        shown = [x for x in rows if x["model"] in ("x5np", "x5")] or rows
        out.append(finding(2, rep, {"rows": rows, "worse": worse, "median_ratio": ratio},
            f"Adding the cabin position Z_c to the encoder: worse in {worse} of {len(rows)} set pairs over "
            f"all models (median ratio {ratio:.3g}); e.g. " + ", ".join(
                f"{x['model']} {x['with']} {x['rmse_with']:.3g} N vs {x['without']} {x['rmse_without']:.3g} N"
                for x in shown[:6]) + f". Reproduced: {rep}."))
    else:
        out.append(finding(2, "not run", {}, "Z_c with phi: no (with, without) set pairs were run."))
    # 3. y16/y18 flagged by covariance growth
    rows = []
    for m in ("x5np", "x5"):
        ref = get(m, "y6")
        for st in ("y16", "y18"):
            r = get(m, st)
            if r is None:
                continue
            rows.append({"model": m, "sensors": st, "verdict": r["verdict"], "rmse": r["rmse"]["f_fric_c"],
                         "rmse_y6": ref["rmse"]["f_fric_c"] if ref else None,
                         "growth": r["covariance_growth"].get("f_fric_c"),
                         "information": r["covariance_information"].get("f_fric_c"),
                         "pbh_detectable": r["pbh_detectable"],
                         "pbh_weakest_states": r.get("pbh_weakest_states"),
                         "pbh_weakest_eigenvalue": r.get("pbh_weakest_eigenvalue"),
                         "pbh_undetectable": r.get("pbh_undetectable") or [],
                         "epsilon": r["epsilon"], "nis": r.get("nis_mean")})
    if rows:
        by_cov = sum(1 for x in rows if x["verdict"] == "not observable (covariance)")
        flagged = sum(1 for x in rows if x["verdict"] != "observable")
        rep = "yes" if by_cov == len(rows) else "partly" if flagged == len(rows) else "no"
        out.append(finding(3, rep, {"rows": rows, "flagged_by_covariance": by_cov, "flagged": flagged},
            "Sets without currents and voltages: " + "; ".join(
                f"{x['model']}+{x['sensors']} {x['verdict']}, RMSE {x['rmse']:.3g} N"
                + (f" (y6 {x['rmse_y6']:.3g} N)" if x['rmse_y6'] is not None else "")
                + f", covariance growth {x['growth']:.3g} (limit {GROWTH_LIMIT:g}), information "
                  f"{x['information']:.3g} (limit {INFORMATION_LIMIT:g})"
                + (", PBH: undetectable mode of " + " and ".join(
                    f"{'/'.join(u['states'])} at s={u['eigenvalue'][0]:.2g}" for u in x["pbh_undetectable"])
                   if x["pbh_undetectable"] else "")
                for x in rows)
            + f". Flagged by covariance in {by_cov} of {len(rows)}, flagged at all in {flagged}. Reproduced: {rep}."))
    else:
        out.append(finding(3, "not run", {}, "y16/y18: the x5np/x5 pairs were not run."))
    # 4. pulley-vibration states
    rows = []
    for wd, wod in D_PAIRS:
        for st in D_SETS:
            x, y = fric(wd, st), fric(wod, st)
            if None not in (x, y):
                rows.append({"with": wd, "without": wod, "sensors": st, "rmse_with": x, "rmse_without": y})
    if rows:
        worse = sum(1 for x in rows if x["rmse_with"] > x["rmse_without"] * (1 + EQUAL_TOLERANCE))
        better = sum(1 for x in rows if x["rmse_with"] < x["rmse_without"] * (1 - EQUAL_TOLERANCE))
        primary = next((x for x in rows if (x["with"], x["sensors"]) == ("x5", "y6")), rows[0])
        ratio = primary["rmse_with"] / primary["rmse_without"]
        rep = ("yes" if ratio > 1 + EQUAL_TOLERANCE and worse > len(rows) / 2 else
               "partly" if ratio >= 1 - EQUAL_TOLERANCE and better <= len(rows) / 2 else "no")
        out.append(finding(4, rep, {"rows": rows, "worse": worse, "better": better, "equal": len(rows) - worse - better,
                                    "primary_ratio": ratio},
            f"Pulley-vibration states: {primary['with']}+{primary['sensors']} {primary['rmse_with']:.3g} N vs "
            f"{primary['without']}+{primary['sensors']} {primary['rmse_without']:.3g} N (ratio {ratio:.3g}); over "
            f"{len(rows)} model pairs differing only by group d, with d worse in {worse}, better in {better}, "
            f"equal (within {100 * EQUAL_TOLERANCE:g} %) in {len(rows) - worse - better}. Reproduced: {rep}."))
    else:
        out.append(finding(4, "not run", {}, "Pulley states: no model pairs differing by group d were run."))
    # 5. recommendation
    rec = recommend(records)
    if rec:
        top = rec[0]
        paper = next((x for x in rec if x["groups"] == "abefg" and x["sensors"] == "y6"), None)
        top_r, paper_r = fric(top["model"], top["sensors"]), (fric(paper["model"], "y6") if paper else None)
        rep = ("yes" if (top["groups"], top["sensors"]) == ("abefg", "y6") else
               "partly" if paper is not None and paper_r <= top_r * (1 + EQUAL_TOLERANCE) else "no")
        out.append(finding(5, rep, {"top": rec[:4], "paper_choice_rank": paper["rank"] if paper else None,
                                    "top_rmse": top_r, "paper_choice_rmse": paper_r},
            f"Recommendation: first {top['model']} ({top['groups']}) + {top['sensors']} at {top_r:.3g} N; the "
            f"paper's a,b,e,f,g + y6 is " + (f"rank {paper['rank']} at {paper_r:.3g} N" if paper else "not a candidate")
            + f". Reproduced: {rep}."))
    else:
        out.append(finding(5, "not run", {}, "Recommendation: no observable candidate pairs were run."))
    return out


# --- running ---------------------------------------------------------------------------------------

def _atomic_json(path: Path, obj) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(obj, fh, indent=1, default=float)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _worker_init() -> None:
    os.environ["OPENBLAS_NUM_THREADS"] = "1"


def lift_conditions(condition: StudyCondition, seeds: Sequence[int]) -> list[StudyCondition]:
    """One condition per drawn lift: ``condition`` with its mismatch drawn from each seed."""
    if not condition.mismatch.active:
        raise ValueError("several lifts need a model mismatch (--mismatch nominal or a scale > 0): "
                         "with the exact model every lift is the same")
    seeds = [int(k) for k in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"mismatch seeds must be distinct and at least one, got {seeds}")
    return [StudyCondition(condition.preset, condition.frame, dataclasses.replace(condition.mismatch, seed=k))
            for k in seeds]


def aggregate_label(condition: StudyCondition, seeds: Sequence[int]) -> str:
    name = condition.mismatch.label.rsplit(", seed", 1)[0]
    return (f"{condition.preset}, {condition.frame} machine frame, mismatch: {name}, median of {len(seeds)} "
            f"lifts (seeds {', '.join(str(k) for k in seeds)})")


def _majority(flags: Sequence[bool]) -> bool:
    return sum(bool(f) for f in flags) > len(flags) / 2


def aggregate_records(lifts: Sequence[tuple[int, Sequence[dict]]]) -> list[dict]:
    """One record per pair from the same pairs run on several drawn lifts (``(seed, records)``).

    Figures (RMSE, relative RMSE, PBH condition, covariance indicators, epsilon, NIS) are the median
    over the lifts, with ``rmse_spread`` (min, max and every lift's value) per unknown input. A pair is
    flagged when it is flagged on a majority of the lifts: ``not observable (covariance)`` if the
    covariance flags it on a majority, else ``not detectable (PBH)`` if PBH does, else (flagged on a
    majority, by either) the more frequent of the two. ``trip_bias``/``trip_rmse`` hold every trip of
    every lift; ``lifts`` keeps each lift's own figures and verdict.
    """
    seeds = [k for k, _ in lifts]
    n = len(lifts)
    out = []
    for i, first in enumerate(lifts[0][1]):
        recs = [rs[i] for _, rs in lifts]
        if any((r["model"], r["sensors"]) != (first["model"], first["sensors"]) for r in recs):
            raise ValueError("the lifts' studies do not hold the same pairs in the same order")
        if first["verdict"] == "excluded":
            out.append(dict(first))
            continue

        def med(values):
            return float(np.median(np.asarray(values, dtype=float)))

        agg = {k: first[k] for k in ("model", "groups", "sensors", "sensor_groups", "n_states", "channels",
                                     "input_channels") if k in first}
        for key in ("rmse", "rmse_relative", "covariance_growth", "covariance_information"):
            agg[key] = {u: med([r[key][u] for r in recs]) for u in first[key]}
        agg["rmse_spread"] = {u: {"min": float(min(r["rmse"][u] for r in recs)),
                                  "max": float(max(r["rmse"][u] for r in recs)),
                                  "lifts": [float(r["rmse"][u]) for r in recs]} for u in first["rmse"]}
        for key in ("pbh_cond", "epsilon", "nis_mean"):
            agg[key] = med([r[key] for r in recs])
        agg["pbh_observable"] = _majority([r["pbh_observable"] for r in recs])
        agg["pbh_detectable"] = not _majority([not r["pbh_detectable"] for r in recs])
        weakest = [tuple(r["pbh_weakest_states"]) for r in recs]
        agg["pbh_weakest_states"] = list(max(set(weakest), key=weakest.count))
        w = next(r for r in recs if tuple(r["pbh_weakest_states"]) == tuple(agg["pbh_weakest_states"]))
        agg["pbh_weakest_eigenvalue"] = w["pbh_weakest_eigenvalue"]
        undet: dict[tuple, dict] = {}
        for r in recs:
            for mode in r.get("pbh_undetectable") or []:
                undet.setdefault(tuple(mode["states"]), {**mode, "lifts": 0})["lifts"] += 1
        agg["pbh_undetectable"] = [m for m in undet.values() if m["lifts"] > n / 2]
        agg["trip_bias"] = {u: [x for r in recs for x in r["trip_bias"][u]] for u in first["trip_bias"]}
        agg["trip_rmse"] = {u: [x for r in recs for x in r["trip_rmse"][u]] for u in first["trip_rmse"]}
        agg["bias_share"] = {u: med([_bias_share(r, u) for r in recs]) for u in first["trip_bias"]}
        agg["covariance_flagged"] = [u for u in first["rmse"]
                                     if _majority([u in r["covariance_flagged"] for r in recs])]
        votes = {v: sum(1 for r in recs if r["verdict"] == v)
                 for v in ("observable", "not observable (covariance)", "not detectable (PBH)")}
        if votes["not observable (covariance)"] > n / 2:
            verdict = "not observable (covariance)"
        elif votes["not detectable (PBH)"] > n / 2:
            verdict = "not detectable (PBH)"
        elif n - votes["observable"] > n / 2:
            verdict = ("not observable (covariance)" if votes["not observable (covariance)"]
                       >= votes["not detectable (PBH)"] else "not detectable (PBH)")
        else:
            verdict = "observable"
        agg["verdict"] = verdict
        agg["verdict_votes"] = votes
        agg["lifts"] = [{"seed": k, "verdict": r["verdict"], "rmse": r["rmse"], "rmse_relative": r["rmse_relative"],
                         "pbh_cond": r["pbh_cond"], "epsilon": r["epsilon"],
                         "covariance_growth": r["covariance_growth"],
                         "covariance_information": r["covariance_information"], "nis_mean": r["nis_mean"]}
                        for k, r in zip(seeds, recs)]
        agg["seconds"] = float(sum(r.get("seconds", 0.0) for r in recs))
        out.append(agg)
    return out


def _check_config(out: Path, config: dict) -> None:
    config_path = out / "config.json"
    if config_path.exists() and json.loads(config_path.read_text()) != json.loads(json.dumps(config)):
        raise ValueError(f"{out} holds a study with another configuration; use a new --out directory")
    _atomic_json(config_path, config)


def run_study(condition: StudyCondition | str, out: str | os.PathLike, *, models: Iterable[str] | None = None,
              sensors: Iterable[str] | None = None, n_trips: int = 4, jobs: int = 2,
              q0_basis: str = "engineered", seeds: Sequence[int] | None = None,
              progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Run (or resume) the study; writes ``out/results.json`` and ``out/report.html``.

    ``condition``: a :class:`StudyCondition` (frame, model mismatch) or a preset name (the exact
    model, frame as built). ``seeds``: run the study on one drawn lift per seed (the condition's
    mismatch drawn from each; its own seed is ignored) and aggregate per pair
    (:func:`aggregate_records`): the findings and the recommendation are those of the median lift,
    ``lifts`` in results.json and in each pair record give every lift's own figures. Each lift's
    pairs are kept in ``out/lifts/seed-K/pairs/``; a later run with more seeds reuses them.
    """
    condition = as_condition(condition)
    preset_name = condition.preset
    models = list(models or CATALOGUE)
    sensors = list(sensors or SENSOR_SETS)
    for m in models:
        if m not in CATALOGUE:
            raise ModelError(f"unknown model {m!r}; choose from {', '.join(CATALOGUE)}")
    for s in sensors:
        if s not in SENSOR_SETS:
            raise ModelError(f"unknown sensor set {s!r}; choose y1..y18")
    lifts = lift_conditions(condition, seeds) if seeds is not None else None
    params = condition.model_params()
    trips = tuple(default_trips(params, n_trips))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mismatch_spec = asdict(condition.mismatch)
    if lifts is not None:
        del mismatch_spec["seed"]  # the seeds are the lifts' directories: more seeds later reuse these
    config = {"preset": preset_name, "trips": [asdict(t) for t in trips], "q0_basis": q0_basis,
              "grid": list(GRIDS[q0_basis]),
              "condition": {"frame": condition.frame, "mismatch": mismatch_spec}}
    if lifts is not None:
        config["aggregate"] = "median over drawn lifts"
    _check_config(out, config)
    t0 = time.perf_counter()
    pairs = [(m, s) for m in models for s in sensors]
    # units of work: (lift, pair); a single study is one lift whose pairs sit in out/pairs
    units = ([(None, m, s) for m, s in pairs] if lifts is None
             else [(c.mismatch.seed, m, s) for c in lifts for m, s in pairs])
    cond_of = {None: condition} if lifts is None else {c.mismatch.seed: c for c in lifts}

    def unit_file(k, m, s) -> Path:
        d = out / "pairs" if k is None else out / "lifts" / f"seed-{k}" / "pairs"
        return d / f"{m}_{s}.json"

    records: dict[tuple, dict] = {}
    todo = []
    for u in units:
        f = unit_file(*u)
        if f.exists():
            records[u] = json.loads(f.read_text())
        else:
            todo.append(u)
    for k in cond_of:
        unit_file(k, "x", "y").parent.mkdir(parents=True, exist_ok=True)
    done = len(units) - len(todo)
    noun = "pairs" if lifts is None else "(lift, pair) units"
    if progress:
        progress(done, len(units), f"{done} {noun} from an earlier run" if done else "")
    if todo:
        with ProcessPoolExecutor(max_workers=max(1, jobs), initializer=_worker_init) as pool:
            futures = {pool.submit(evaluate_pair, cond_of[k], m, s, trips, q0_basis): (k, m, s) for k, m, s in todo}
            for fut in as_completed(futures):
                k, m, s = futures[fut]
                rec = fut.result()
                _atomic_json(unit_file(k, m, s), rec)
                records[(k, m, s)] = rec
                done += 1
                if progress:
                    progress(done, len(units), ("" if k is None else f"lift {k} ") + f"{m}/{s}: {rec['verdict']}")
    if lifts is None:
        ordered = [records[(None, m, s)] for m, s in pairs]
        cond_dict, label, per_lift = condition.to_dict(), condition.label, None
    else:
        by_lift = [(c.mismatch.seed, [records[(c.mismatch.seed, m, s)] for m, s in pairs]) for c in lifts]
        ordered = aggregate_records(by_lift)
        label = aggregate_label(condition, seeds)
        cond_dict = {"preset": preset_name, "frame": condition.frame, "label": label, "aggregate": "median",
                     "mismatch": {"label": label.split("mismatch: ", 1)[1], "scale": condition.mismatch.scale,
                                  "seeds": [c.mismatch.seed for c in lifts],
                                  "groups": list(condition.mismatch.groups), "draws": []},
                     "lifts": [c.to_dict() for c in lifts]}
        per_lift = []
        for c, (k, recs) in zip(lifts, by_lift):
            found = paper_findings(recs, c)
            rec = recommend(recs)
            per_lift.append({"seed": k, "condition": c.label,
                             "findings": [{"id": f["id"], "reproduced": f["reproduced"], "figures": _key_figure(f)}
                                          for f in found],
                             "recommendation": rec[:3]})
    findings = paper_findings(ordered, label)
    results = {
        "preset": preset_name, "condition": cond_dict, "q0_basis": q0_basis,
        "models": models, "sensors": sensors, "trips": config["trips"],
        "pairs": ordered, "recommendation": recommend(ordered), "findings": findings,
        "notes": [f["statement"] for f in findings],
        "seconds": time.perf_counter() - t0,
    }
    if per_lift is not None:
        results["lifts"] = per_lift
    _atomic_json(out / "results.json", results)
    from liftcore.study.report import study_report
    (out / "report.html").write_text(study_report(results))
    return results


# --- comparing conditions -------------------------------------------------------------------------

def _key_figure(f: dict) -> str:
    """One line of a finding's figures, for the table across conditions."""
    fig = f.get("figures") or {}
    if f["reproduced"] == "not run":
        return ""
    if f["id"] == 1:
        x = fig["rows"][0]
        return (f"{x['model']}: A {x['rmse_A']:.3g} N, B {x['rmse_B']:.3g} N, drive {x['rmse_drive']:.3g} N; "
                f"A inaccurate in {fig['a_inaccurate']} of {fig.get('b_accurate', len(fig['rows']))} where B works")
    if f["id"] == 2:
        return f"worse in {fig['worse']}/{len(fig['rows'])}, median ratio {fig['median_ratio']:.3g}"
    if f["id"] == 3:
        return "; ".join(f"{x['model']}+{x['sensors']}: {x['verdict']}, growth {x['growth']:.3g}, "
                         f"{x['rmse']:.3g} N" for x in fig["rows"] if x["model"] == "x5np") or "; ".join(
            f"{x['model']}+{x['sensors']}: {x['verdict']}" for x in fig["rows"])
    if f["id"] == 4:
        p = next((x for x in fig["rows"] if (x["with"], x["sensors"]) == ("x5", "y6")), fig["rows"][0])
        return (f"{p['with']}+{p['sensors']} {p['rmse_with']:.3g} N vs {p['without']} {p['rmse_without']:.3g} N; "
                f"d worse {fig['worse']}, better {fig['better']}, equal {fig['equal']}")
    if f["id"] == 5:
        t = fig["top"][0]
        return (f"top {t['model']}+{t['sensors']} {fig['top_rmse']:.3g} N; abefg+y6 rank "
                f"{fig['paper_choice_rank']} {fig['paper_choice_rmse']:.3g} N" if fig["paper_choice_rmse"] is not None
                else f"top {t['model']}+{t['sensors']} {fig['top_rmse']:.3g} N; abefg+y6 not a candidate")
    return ""


def compare_studies(studies: Sequence[dict]) -> dict:
    """The paper's findings across study conditions: for each finding and condition, whether it is
    reproduced and its key figures. The findings are re-derived from each study's pairs (its
    ``results.json``), so studies run with older code are judged by the same criteria."""
    conditions = [s.get("condition", {}).get("label", s["preset"]) for s in studies]
    derived = [paper_findings(s["pairs"], label) for s, label in zip(studies, conditions)]
    table = []
    for i in PAPER_FINDINGS:
        cells = []
        for s, found in zip(studies, derived):
            f = next((x for x in found if x["id"] == i), None)
            cells.append({"reproduced": f["reproduced"] if f else "not run", "figures": _key_figure(f) if f else ""})
        table.append({"id": i, "paper": PAPER_FINDINGS[i], "conditions": cells})
    return {"conditions": conditions, "findings": table,
            "seconds": [s.get("seconds") for s in studies],
            "recommendation": [s["recommendation"][:3] for s in studies]}
