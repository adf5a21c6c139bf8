"""Running (or resuming) a study: pairs in worker processes, each finished pair written to
``DIR/pairs/`` (``DIR/lifts/seed-K/pairs/`` per drawn lift) at once, so an interrupted study
resumes where it stopped; then the findings, the recommendation, ``results.json`` and
``report.html``. This module is the study's JSON edge: records are typed inside, dicts here."""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Iterable, Sequence

from liftcore.estimation.family import CATALOGUE, ModelError
from liftcore.estimation.tuning import GRIDS
from liftcore.files import atomic_write_json, atomic_write_text
from liftcore.physics.sensors import SENSOR_SETS
from liftcore.study.aggregate import aggregate, aggregate_label, lift_conditions
from liftcore.study.condition import StudyCondition, as_condition, default_trips
from liftcore.study.evaluate import evaluate_pair
from liftcore.study.findings import key_figure, paper_findings
from liftcore.study.recommend import recommend
from liftcore.study.records import PairRecord
from liftcore.study.report import study_report


def _worker_init() -> None:
    os.environ["OPENBLAS_NUM_THREADS"] = "1"


def _check_config(out: Path, config: dict) -> None:
    config_path = out / "config.json"
    if config_path.exists() and json.loads(config_path.read_text()) != json.loads(json.dumps(config)):
        raise ValueError(f"{out} holds a study with another configuration; use a new --out directory")
    atomic_write_json(config_path, config)


def run_study(condition: StudyCondition | str, out: str | os.PathLike, *, models: Iterable[str] | None = None,
              sensors: Iterable[str] | None = None, n_trips: int = 4, jobs: int = 2,
              q0_basis: str = "engineered", seeds: Sequence[int] | None = None,
              progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Run (or resume) the study; writes ``out/results.json`` and ``out/report.html`` and returns
    what results.json holds.

    ``condition``: a :class:`StudyCondition` (frame, model mismatch) or a preset name (the exact
    model, frame as built). ``seeds``: run the study on one drawn lift per seed (the condition's
    mismatch drawn from each; its own seed is ignored) and aggregate per pair
    (:func:`liftcore.study.aggregate.aggregate`): the findings and the recommendation are those of
    the median lift, ``lifts`` in results.json and in each pair record give every lift's own
    figures. Each lift's pairs are kept in ``out/lifts/seed-K/pairs/``; a later run with more seeds
    reuses them. ``progress(done, total, note)`` is called as units of work finish.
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
    cond_of: dict[int | None, StudyCondition] = ({None: condition} if lifts is None
                                                 else {c.mismatch.seed: c for c in lifts})

    def unit_file(k, m, s) -> Path:
        d = out / "pairs" if k is None else out / "lifts" / f"seed-{k}" / "pairs"
        return d / f"{m}_{s}.json"

    records: dict[tuple, PairRecord] = {}
    todo = []
    for u in units:
        f = unit_file(*u)
        if f.exists():
            records[u] = PairRecord.from_dict(json.loads(f.read_text()))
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
                atomic_write_json(unit_file(k, m, s), rec.to_dict())
                records[(k, m, s)] = rec
                done += 1
                if progress:
                    progress(done, len(units), ("" if k is None else f"lift {k} ") + f"{m}/{s}: {rec.verdict}")
    if lifts is None:
        ordered = [records[(None, m, s)] for m, s in pairs]
        cond_dict, label, per_lift = condition.to_dict(), condition.label, None
    else:
        by_lift = [(c.mismatch.seed, [records[(c.mismatch.seed, m, s)] for m, s in pairs]) for c in lifts]
        ordered = aggregate(by_lift)
        assert seeds is not None  # the lifts were drawn from them
        label = aggregate_label(condition, seeds)
        cond_dict = {"preset": preset_name, "frame": condition.frame, "label": label, "aggregate": "median",
                     "mismatch": {"label": label.split("mismatch: ", 1)[1], "scale": condition.mismatch.scale,
                                  "seeds": [c.mismatch.seed for c in lifts],
                                  "groups": list(condition.mismatch.groups), "draws": []},
                     "lifts": [c.to_dict() for c in lifts]}
        per_lift = []
        for c, (k, recs) in zip(lifts, by_lift):
            per_lift.append({"seed": k, "condition": c.label,
                             "findings": [{"id": f.id, "reproduced": f.reproduced.value, "figures": key_figure(f)}
                                          for f in paper_findings(recs, c)],
                             "recommendation": [x.to_dict() for x in recommend(recs)[:3]]})
    findings = paper_findings(ordered, label)
    results = {
        "preset": preset_name, "condition": cond_dict, "q0_basis": q0_basis,
        "models": models, "sensors": sensors, "trips": config["trips"],
        "pairs": [r.to_dict() for r in ordered], "recommendation": [x.to_dict() for x in recommend(ordered)],
        "findings": [f.to_dict() for f in findings],
        "notes": [f.statement for f in findings],
        "seconds": time.perf_counter() - t0,
    }
    if per_lift is not None:
        results["lifts"] = per_lift
    atomic_write_json(out / "results.json", results)
    atomic_write_text(out / "report.html", study_report(results))
    return results
