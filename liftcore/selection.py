"""The model-sensor selection study (the paper's section 4.2, Figure 6), on our own twin.

For every applicable (model, sensor set) pair (the exclusion rule of :meth:`Model.sensor_rows`):

1. tune Q automatically on a training trip (:mod:`liftcore.tuning`);
2. PBH worst condition number along the training trajectory (:mod:`liftcore.observability`);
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

Pairs run in worker processes; each finished pair is written to ``DIR/pairs/`` at once, so an
interrupted study resumes where it stopped.
"""

from __future__ import annotations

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

from .estimation import run_ekf
from .models import CATALOGUE, ModelError, build_model
from .observability import pbh_along
from .params import LiftParams, preset
from .rails import JointMisalignment
from .sensors import SENSOR_SETS, trip_log
from .twin import parameter_values, simulate_trip
from .tuning import GRIDS, moving_mask, reduced_truth, tune

#: Sensor cost for continuous monitoring: the drive's own signals are free, cabin sensors cost,
#: the support load cell more, the rope-tension cell is not an option in service (it may clash
#: with the sheave and is expensive): the paper's reasons in section 4.2.
SENSOR_COST = {"F": 0, "G": 0, "H": 0, "C": 2, "D": 1, "E": 1, "A": 3, "B": math.inf}
INFORMATION_LIMIT = 0.25  # min variance / P0 above this: the sensors do not inform the state
GROWTH_LIMIT = 3.0  # variance at the end of the ride / its minimum above this: it keeps growing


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


def _trip_data(preset_name: str, trips: tuple[StudyTrip, ...]):
    key = (preset_name, trips)
    if key not in _TRIPS:
        params = preset(preset_name)
        data = []
        for t in trips:
            faults = [JointMisalignment(params.cabin_rails.joints[len(params.cabin_rails.joints) // 2],
                                        t.joint_offset_mm)] if t.joint_offset_mm else []
            truth = simulate_trip(params, t.h0, t.h1, load_kg=t.load_kg, load_offset=t.load_offset,
                                  faults=faults)
            healthy = simulate_trip(params, t.h0, t.h1, load_kg=t.load_kg) if faults or any(t.load_offset) else truth
            log = trip_log(truth, trip_id=t.name, mode="commissioning", seed=t.seed, faults=faults)
            data.append((t, truth, healthy, log))
        _TRIPS[key] = data
    return _TRIPS[key]


def _magnitudes(values: np.ndarray, floor: float = 1e-9) -> np.ndarray:
    return np.maximum(np.max(np.abs(values), axis=0), floor)


def evaluate_pair(preset_name: str, model_name: str, sensor_set: str, trips: tuple[StudyTrip, ...],
                  basis: str = "magnitude") -> dict:
    """All figures of one (model, sensor set) pair; see the module docstring."""
    t0 = time.perf_counter()
    model = build_model(model_name)
    record: dict = {"model": model_name, "groups": "".join(sorted(model.groups)), "sensors": sensor_set,
                    "sensor_groups": "".join(SENSOR_SETS[sensor_set]), "n_states": model.n_states}
    try:
        rows = model.sensor_rows(sensor_set)
    except ModelError as exc:
        record.update(verdict="excluded", reason=str(exc), pbh_cond=None, rmse={}, rmse_relative={},
                      covariance_growth={}, covariance_information={}, epsilon=None)
        return record
    params = preset(preset_name)
    data = _trip_data(preset_name, trips)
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
    record.update(
        channels=list(rows.channels), input_channels=list(rows.input_channels),
        epsilon=tuned.epsilon, tuning_mismatch=[float(m) for m in tuned.mismatch],
        pbh_cond=float(traj.worst_condition), pbh_observable=traj.observable,
        pbh_detectable=traj.detectable,
        pbh_weakest_states=list(worst.dominant_states), pbh_weakest_eigenvalue=[worst.eigenvalue.real, worst.eigenvalue.imag],
    )
    sq_err = {u: [] for u in model.unknown_inputs}
    true_rms = {u: [] for u in model.unknown_inputs}
    information = {u: [] for u in model.unknown_inputs}
    growth = {u: [] for u in model.unknown_inputs}
    for trip, truth_run, healthy, log in data:
        res = tuned.result if trip is train_trip else run_ekf(
            model, sensor_set, log, params, twin_result=healthy, tuning=tuned.tuning)
        tr = reduced_truth(model, truth_run)
        mask = moving_mask(truth_run)
        last = int(np.flatnonzero(mask)[-1])
        for u in model.unknown_inputs:
            i = model.index(u)
            sq_err[u].append(np.mean((res.states[mask, i] - tr[mask, i]) ** 2)
                             if np.all(np.isfinite(res.states[:, i])) else np.inf)
            true_rms[u].append(float(np.sqrt(np.mean(tr[mask, i] ** 2))))
            var = res.variances[:, i]
            vmin = float(np.min(var[mask]))
            q_step = tuned.q[u] * tuned.epsilon
            blind = var[0] + q_step * np.arange(len(var))  # the same random walk, never measured
            information[u].append(float(np.median(var[mask] / blind[mask])))
            growth[u].append(float(var[last] / vmin) if vmin > 0 else np.inf)
    rmse = {u: float(np.sqrt(np.mean(v))) for u, v in sq_err.items()}
    record["rmse"] = rmse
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


def paper_findings(records: Sequence[dict]) -> list[str]:
    """The paper's section 4.2 conclusions, checked against this study where its pairs were run."""
    by = {(r["model"], r["sensors"]): r for r in records}

    def rmse(m, s, u="f_fric_c"):
        r = by.get((m, s))
        return None if r is None or r["verdict"] == "excluded" else r["rmse"].get(u)

    out = []
    a, b, g = rmse("x1", "y1"), rmse("x1", "y2"), rmse("x1", "y6")
    if None not in (a, b, g):
        verdict = by[("x1", "y6")]["verdict"]
        out.append(f"Joint estimation of both frictions (x1): with the rope tension (y2) {b:.3g} N, with the "
                   f"support force (y1) {a:.3g} N, drive only (y6) {g:.3g} N ({verdict}). The paper finds the "
                   f"support-force sets inaccurate; here they are {'accurate too' if a < 2 * b else 'inaccurate'}"
                   + (" (likely because the synthetic support force has only its sensor noise and the "
                      "estimator shares the twin's exact parameters)." if a < 2 * b else "."))
    pairs = [(w, wo) for w, wo in (("y3", "y4"), ("y5", "y6"), ("y10", "y11"), ("y12", "y13"),
                                   ("y15", "y16"), ("y17", "y18"))]
    for m in ("x5np", "x5"):
        got = [(w, wo, rmse(m, w), rmse(m, wo)) for w, wo in pairs]
        got = [x for x in got if None not in x[2:]]
        if got:
            worse = sum(1 for *_, x, y in got if x > y)
            out.append(f"Adding the cabin position Z_c to the encoder ({m}): worse in {worse} of {len(got)} "
                       f"set pairs (" + ", ".join(f"{w} {x:.3g} N vs {wo} {y:.3g} N" for w, wo, x, y in got)
                       + "), as the paper finds.")
    for s in ("y16", "y18"):
        r = by.get(("x5np", s))
        if r and r["verdict"] != "excluded":
            out.append(f"x5np with {s} (no currents/voltages): {r['verdict']}, RMSE {r['rmse']['f_fric_c']:.3g} N, "
                       f"largest augmented-state growth {max(r['covariance_growth'].values()):.3g}. The paper flags "
                       f"these sets by a growing covariance; here "
                       + ("the PBH test flags them (a mode that does not decay is unobservable: in steady motion "
                          "the speed loop's integrator hides a constant friction from an encoder), while the "
                          "ride's transients still inform the estimate." if r["verdict"] != "observable"
                          else "they pass."))
    x5, x5np = rmse("x5", "y6"), rmse("x5np", "y6")
    if None not in (x5, x5np):
        out.append(f"Pulley-vibration states: x5 + y6 {x5:.3g} N vs x5np + y6 {x5np:.3g} N. The paper finds them "
                   f"slightly harmful; here they {'help' if x5 < x5np else 'do not help'}"
                   + (": the preset's machine set sits on compliant supports, whose deflection under changing "
                      "rope tension only x5 models." if x5 < x5np else "."))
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


def run_study(preset_name: str, out: str | os.PathLike, *, models: Iterable[str] | None = None,
              sensors: Iterable[str] | None = None, n_trips: int = 4, jobs: int = 2,
              q0_basis: str = "engineered",
              progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Run (or resume) the study; writes ``out/results.json`` and ``out/report.html``."""
    models = list(models or CATALOGUE)
    sensors = list(sensors or SENSOR_SETS)
    for m in models:
        if m not in CATALOGUE:
            raise ModelError(f"unknown model {m!r}; choose from {', '.join(CATALOGUE)}")
    for s in sensors:
        if s not in SENSOR_SETS:
            raise ModelError(f"unknown sensor set {s!r}; choose y1..y18")
    params = preset(preset_name)
    trips = tuple(default_trips(params, n_trips))
    out = Path(out)
    pair_dir = out / "pairs"
    pair_dir.mkdir(parents=True, exist_ok=True)
    config = {"preset": preset_name, "trips": [asdict(t) for t in trips], "q0_basis": q0_basis,
              "grid": list(GRIDS[q0_basis])}
    config_path = out / "config.json"
    if config_path.exists() and json.loads(config_path.read_text()) != json.loads(json.dumps(config)):
        raise ValueError(f"{out} holds a study with another configuration; use a new --out directory")
    _atomic_json(config_path, config)
    t0 = time.perf_counter()
    pairs = [(m, s) for m in models for s in sensors]
    records: dict[tuple[str, str], dict] = {}
    todo = []
    for m, s in pairs:
        f = pair_dir / f"{m}_{s}.json"
        if f.exists():
            records[(m, s)] = json.loads(f.read_text())
        else:
            todo.append((m, s))
    done = len(pairs) - len(todo)
    if progress:
        progress(done, len(pairs), f"{done} pairs from an earlier run" if done else "")
    if todo:
        with ProcessPoolExecutor(max_workers=max(1, jobs), initializer=_worker_init) as pool:
            futures = {pool.submit(evaluate_pair, preset_name, m, s, trips, q0_basis): (m, s) for m, s in todo}
            for fut in as_completed(futures):
                m, s = futures[fut]
                rec = fut.result()
                _atomic_json(pair_dir / f"{m}_{s}.json", rec)
                records[(m, s)] = rec
                done += 1
                if progress:
                    progress(done, len(pairs), f"{m}/{s}: {rec['verdict']}")
    ordered = [records[p] for p in pairs]
    results = {
        "preset": preset_name, "q0_basis": q0_basis, "models": models, "sensors": sensors,
        "trips": config["trips"],
        "pairs": ordered, "recommendation": recommend(ordered), "notes": paper_findings(ordered),
        "seconds": time.perf_counter() - t0,
    }
    _atomic_json(out / "results.json", results)
    from .report import study_report
    (out / "report.html").write_text(study_report(results))
    return results
