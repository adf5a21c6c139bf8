"""Issue 23's fleet false-alarm benchmark: drawn lifts of both presets, each calibrated from its
commissioning trips, then hundreds of healthy service trips of a realistic mix of trip patterns and
loads, each analysed and judged as the service does: the false alarms they raise, with an exact upper
confidence bound on their rate; then misaligned joints on the same lifts and how many trips that cross
them it takes until they are found.

The measuring instrument of the alarm-trust work: it holds no alarm logic of its own. What it judges
with is ``real_lifts.py``'s (``real_lifts.judge``: the service's rule without its database,
``liftcore.monitoring.baseline.find_changes`` per direction, each with the other's evidence
(``baseline.evidence``), the directions merged with
``rail_defects.merge_directions``, one alarm per place, then the baseline learns from the trip).
Per drawn lift (``liftcore.physics.mismatch.DrawnLift``: parameters and sensors within the
tolerances, its own mu_eq per segment, background misalignments up to 0.2 mm at every joint):

1. commissioning: two round trips (empty, rated), ``liftcore.calibration.calibrate``; a calibration
   that is not activated leaves the lift on its preset, as in the service;
2. every service trip is planned (:func:`plan_trip`: pattern, landings, load), simulated by the twin
   with the real lift's parameters, rails and sensors at 500 Hz and logged as a lift in service logs
   it (the service channels; the load as a weighing device reads it, +-2 % of rated; the magnet's
   temperature drifting +-10 K as in ``DrawnLift.trip``), then analysed as the service's trip job
   does (:func:`analyse_service_trip`); every direction the analysis returns is judged, with the
   device's load fraction as the service takes it (``Trip.load_kg``);
3. ``--learn-trips`` trips of the mix learn the baselines (a bin learns once 10 trips have travelled
   it; alarms raised meanwhile are counted apart), then ``--healthy-trips`` healthy trips: every alarm
   raised is a false alarm. Also counted: trips with a finding (a defect merged over both directions
   on that trip, whether or not it raised a new alarm: ``real_lifts.Alarms`` never resolves, so a
   false alarm that recurs at the same place counts once as an alarm and on every trip as a finding);
4. from the state after the healthy trips, for each of ``--sizes`` (mm) a misalignment of one joint
   of one cabin rail (a seeded permutation of the joints, so one lift's sizes are at different
   joints; the rail seeded too) and trips of the same mix until ``--fault-crossings`` of them crossed
   the joint (a shoe level passes its height) or six times as many trips ran: found is the first
   alarm within 0.1 m (bench) / 0.5 m (mid-rise) of the joint, counted in crossing trips; every other
   alarm raised meanwhile is listed ("exactly one" = one at the joint, none elsewhere). A false alarm of
   the healthy trips stays open (``real_lifts.Alarms`` never resolves), so a joint within its reach
   updates it instead of raising one: with false alarms, detection there is under-counted.

Trip patterns (``--mix``, weights) and loads: ``liftcore.physics.trip_patterns`` (floor-to-floor,
full travel, re-levelling moves, inspection travel, interrupted trips; its module docstring). A trip's
car position does not carry over to the next trip: the twin starts each trip at rest at its start
height, and nothing in the analysis depends on where the previous one ended. Landings: the presets
define none; evenly spaced, the test bench 4 floors of 0.45 m, the mid-rise 7 of 2.86 m (:data:`FLOORS`).

A trip that cannot be analysed (an error of the analysis, or no direction travelled) is recorded with
its reason and counted, never judged; an error of the judgement is recorded and the state restored.

Times: every trip's simulation, analysis and judgement are timed. On a calibrated twin the analysis
derives the estimator's tuning for each trip's own twin (its flux linkage from the trip's back-EMF is
part of ``liftcore.estimation.tuning.tuning_key``), as the service does, and caches it on disk: a
rerun of the same lifts finds those tunings and runs several times faster, so only a first run's times
are a trip's cost.

Results: one JSON line per finished lift appended to ``--state`` (a rerun skips the lifts whose line
was measured with the same configuration and the same code: ``liftcore`` and the two benchmark
files, hashed), a checkpoint per lift in progress in ``STATE.checkpoints/`` (every ``--chunk``
trips and after each size, so an interrupted run resumes), the summary printed, the report written
to ``--out`` (default ``benchmarks/results/fleet_alarms.report.json``). Parallel over ``--jobs``
processes, one lift per task, mid-rise lifts first; deterministic from the seeds (a resumed lift's
figures equal an uninterrupted run's). One run per state file at a time (``STATE.lock``).

    python benchmarks/fleet_alarms.py --lifts bench:20-29,mid-rise:20-29 --healthy-trips 510
    python benchmarks/fleet_alarms.py --quick        # one bench lift, 20 + 20 trips, 1 mm

Registered in ``run.py`` as ``fleet_alarms`` (the ``--quick`` configuration, in the runner's process).
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import pickle
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

import numpy as np
import real_lifts  # the library-level protocol whose judgement this benchmark reuses
import single_core  # noqa: F401  first: one thread per pool before numpy is imported; the checkout on sys.path

from liftcore.monitoring import coverage
from liftcore.physics import trip_patterns
from liftcore.physics.trip_patterns import (  # noqa: F401  (the benchmark's vocabulary, and its tests')
    DEFAULT_MIX,
    FLOORS,
    PATTERNS,
    RATE_HZ,
    TripPlan,
    coverage_ends,
    crosses,
    parse_mix,
    plan_trip,
    plan_trips,
    speed_reference,
)

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"

#: bump when the protocol changes in a way the configuration does not show: older state lines are not reused
# 2: judged on cells (a bin and how the trip passed it), start and stop bins left out; 3: ramp cells by the
# length of their run, each direction with the other's half-way evidence, defects placed once covered
PROTOCOL = 3

PRESET_NAMES = {"bench": "test-bench", "test-bench": "test-bench", "mid-rise": "mid-rise", "mid": "mid-rise",
                "low-rise-mrl": "low-rise-mrl", "high-rise": "high-rise", "goods": "goods"}
#: the service's estimator (``liftcore.analysis_config.EstimatorChoice``'s default): model, sensor set
SERVICE_ESTIMATOR = ("x5np", "y6")
SERVICE_ESTIMATOR_ARG = ":".join(SERVICE_ESTIMATOR)  # as --estimator spells it
FAULT_TRIPS_FACTOR = 6  # a fault phase ends after this many trips per crossing asked for, crossed or not
CONFIDENCE = 0.95

#: random streams per lift: numpy.random.default_rng([seed, STREAM])
STREAM_SERVICE, STREAM_FAULT, STREAM_JOINTS = 1, 2, 3


# --- confidence bounds -----------------------------------------------------------------------------------

def poisson_upper_bound(events: int, exposure: float, confidence: float = CONFIDENCE) -> float:
    """One-sided upper confidence bound of a Poisson rate (events per unit of ``exposure``), exact:
    ``chi2.ppf(confidence, 2 (events + 1)) / (2 exposure)``; zero events in N trips: 3.0 / N at 95 %."""
    from scipy.stats import chi2

    if exposure <= 0:
        return math.inf
    return float(chi2.ppf(confidence, 2 * (int(events) + 1)) / (2.0 * exposure))


def binomial_bounds(successes: int, trials: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Exact (Clopper-Pearson) one-sided bounds of a proportion: (lower, upper), each at ``confidence``."""
    from scipy.stats import beta

    if trials <= 0:
        return 0.0, 1.0
    x, n = int(successes), int(trials)
    lower = 0.0 if x == 0 else float(beta.ppf(1.0 - confidence, x, n - x + 1))
    upper = 1.0 if x == n else float(beta.ppf(confidence, x + 1, n - x))
    return lower, upper


# --- trip patterns (liftcore.physics.trip_patterns) ---------------------------------------------------------

def landings(params, preset: str) -> np.ndarray:
    """The lift's landings: evenly spaced from the lowest to the highest car height (:data:`FLOORS` of
    ``preset``), or a shipped lift type's own (its datasheet's)."""
    return trip_patterns.landings(params, FLOORS.get(preset))


def service_log(lift, plan: TripPlan, k: int, faults=()):
    """Trip ``k`` of ``lift`` along ``plan`` as the lift logs it (``trip_patterns.trip_log``)."""
    return trip_patterns.trip_log(lift, plan, k, faults, RATE_HZ)


def analyse_service_trip(log, twin, edges, preset: str, estimator: tuple[str, str] = SERVICE_ESTIMATOR):
    """The trip as the service's trip job analyses it: ``liftcore.calibration.service_trip.for_this_trip``
    (on a calibrated twin: the flux linkage from the trip's back-EMF, or the calibrated one when the trip
    has no constant-speed phase to track it on; the load estimated from the holding torque; on the
    preset, the trip as it is), then ``liftcore.analysis.analyse_trip`` against the installation's
    configuration, its estimator (model, sensor set) ``estimator``. ``twin`` None: the preset. Returns
    (analysis, what was done)."""
    from liftcore.analysis import analyse_trip
    from liftcore.analysis_config import EstimatorChoice
    from liftcore.calibration.service_trip import for_this_trip
    from liftcore.calibration.twin_file import nominal_twin

    log, twin, info = for_this_trip(log, twin if twin is not None else nominal_twin(preset))
    return analyse_trip(log, twin.analysis_config(edges, estimator=EstimatorChoice(*estimator))), info


@dataclass
class RecordedAlarms(real_lifts.Alarms):
    """``real_lifts.Alarms`` (one alarm per place, never resolved), keeping the defect of every alarm
    raised and the number of defects each trip showed."""

    defects: list = field(default_factory=list)  # (trip, Defect) per alarm raised, in order
    findings: dict = field(default_factory=dict)  # trip -> defects merged over both directions

    def see(self, trip: int, defects, resolution: float = 0.0) -> list[float]:
        new = super().see(trip, defects, resolution)
        if defects:
            self.findings[trip] = max(self.findings.get(trip, 0), len(defects))
        pending = list(new)
        for d in defects:
            if d.height in pending:
                pending.remove(d.height)
                self.defects.append((trip, d))
        return new


@dataclass
class Lift:
    """A drawn lift in service: what every trip is simulated, analysed and judged with."""

    preset: str
    seed: int
    drawn: Any  # liftcore.physics.mismatch.DrawnLift
    twin: Any  # the activated calibration (liftcore.calibration.twin_file.Twin), None: the preset
    edges: np.ndarray
    offsets: tuple[float, float]
    layout: Any
    rule: Any
    stops: np.ndarray
    estimator: tuple[str, str] = SERVICE_ESTIMATOR

    @classmethod
    def commission(cls, preset: str, seed: int, twin=None, calibrate: bool = True,
                   estimator: str = SERVICE_ESTIMATOR_ARG) -> tuple["Lift", dict]:
        from liftcore.calibration.calibrate import calibrate as fit
        from liftcore.monitoring import baseline as lb
        from liftcore.monitoring import binning
        from liftcore.monitoring.defect_size import cabin_shoe_offsets, rail_layout
        from liftcore.physics.mismatch import DrawnLift

        drawn = DrawnLift.draw(preset, seed)
        info: dict[str, Any] = {}
        if calibrate:
            t0 = time.perf_counter()
            fitted = fit(drawn.commissioning(), preset)
            verdict = fitted.calibration["verdict"]
            info = {"activated": bool(verdict["activate"]), "reasons": list(verdict["reasons"]),
                    "seconds": time.perf_counter() - t0}
            twin = fitted if verdict["activate"] else None  # as the service: an inactive calibration is not used
        p = drawn.params
        edges = binning.height_bins(p.motion.lowest, p.motion.highest, binning.default_bin_width(preset))
        model, sensors = parse_estimator(estimator)
        lift = cls(preset, seed, drawn, twin, edges, cabin_shoe_offsets(p), rail_layout(p), lb.BaselineRule(),
                   landings(p, preset), (model, sensors))
        return lift, info

    @property
    def key(self) -> str:
        return f"{self.preset}:{self.seed}"

    @property
    def rated(self) -> float:
        return float(self.drawn.params.motion.rated_load)

    def new_state(self) -> real_lifts.State:
        from liftcore.monitoring import baseline as lb
        from liftcore.monitoring import binning

        return real_lifts.State({d: lb.empty(self.edges, len(coverage.MOTION_CLASSES)) for d in binning.DIRECTIONS},
                                {d: [] for d in binning.DIRECTIONS},
                                learned_alarms=RecordedAlarms())

    def trip(self, state: real_lifts.State, plan: TripPlan, k: int, faults=()) -> dict:
        """Simulate, analyse and judge one trip; its record (timings in s)."""
        rec: dict[str, Any] = {"k": k, "pattern": plan.label, "h0": round(plan.h0, 4), "h1": round(plan.h1, 4),
                               "load": round(plan.load_fraction, 4)}
        if plan.stop_at is not None:
            rec["stop_at"] = round(plan.stop_at, 4)
        t0 = time.perf_counter()
        log = service_log(self.drawn, plan, k, faults)
        t1 = time.perf_counter()
        rec["sim_s"] = t1 - t0
        try:
            analysis, info = analyse_service_trip(log, self.twin, self.edges, self.preset, self.estimator)
        except Exception as exc:  # noqa: BLE001  a trip the analysis refuses is a finding to count, not a crash
            rec.update(analysed=False, why=f"{type(exc).__name__}: {exc}", analysis_s=time.perf_counter() - t1)
            return rec
        t2 = time.perf_counter()
        rec["analysis_s"] = t2 - t1
        rec["flux_tracked"] = "flux_ratio" in info
        if not analysis.directions:
            rec.update(analysed=False, why="too short: no direction travelled")
            return rec
        rec["analysed"] = True
        primary = "up" if plan.up else "down"
        order = sorted(analysis.directions, key=lambda d: d != primary)  # the trip's own direction first
        limits = coverage.MotionLimits.of(self.drawn.params)
        motions = {d: coverage.motion_of(analysis.directions[d], limits, self.edges) for d in order}
        # per direction, the bins the rules judge (not those it started or stopped in); none: too short to judge
        rec["directions"] = {d: int(coverage.judged(motions[d]).sum()) for d in order}
        rec["too_short"] = [d for d in order if coverage.says_nothing(motions[d])]
        # exposure: of the bins this trip is judged on, those whose cell its baseline had learned (only they can fire)
        if primary in analysis.directions:
            cells = coverage.cells_to_judge(analysis.directions[primary].deviation, motions[primary])
            rec["learned_bins"] = int((np.isfinite(cells) & state.base[primary].learned).sum())
        x = log.meta.load_kg / self.rated  # the device's reading, as the service's baseline takes it
        before = len(state.learned_alarms.defects)
        for d in order:
            p = analysis.directions[d]
            snapshot = copy.deepcopy(state)
            try:
                real_lifts.judge(state, k, d, p.deviation, x, np.asarray(p.rail.bin_edges),
                                 np.asarray(p.rail.deviation), self.rule, self.offsets, self.layout, motions[d])
            except Exception as exc:  # noqa: BLE001  recorded, the state as before: the run goes on
                state.__dict__.update(snapshot.__dict__)
                rec.setdefault("judge_errors", []).append(f"{d}: {type(exc).__name__}: {exc}")
        rec["new_alarms"] = len(state.learned_alarms.defects) - before
        rec["findings"] = state.learned_alarms.findings.get(k, 0)
        rec["judge_s"] = time.perf_counter() - t2
        return rec


# --- one lift: commissioning, learning, healthy trips, then the faults --------------------------------------

@dataclass(frozen=True)
class RunConfig:
    """What a lift's figures depend on besides its seed (and the code): part of a state line's identity."""

    learn_trips: int = 40
    healthy_trips: int = 500
    sizes: tuple[float, ...] = (0.3, 0.5, 1.0)
    fault_crossings: int = 10
    mix: tuple[tuple[str, float], ...] = tuple(sorted(DEFAULT_MIX.items()))
    #: ``centred`` (every load at the car's centre) or ``passengers`` (trip_patterns.with_passenger_positions)
    load_position: str = "centred"
    #: the installations' estimator, ``model:sensors`` (the service's default unless ``--estimator``)
    estimator: str = SERVICE_ESTIMATOR_ARG

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["sizes"], d["mix"] = list(self.sizes), dict(self.mix)
        if self.estimator == SERVICE_ESTIMATOR_ARG:
            del d["estimator"]  # the state lines measured before the option keep their identity
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RunConfig":
        return cls(int(d["learn_trips"]), int(d["healthy_trips"]), tuple(float(s) for s in d["sizes"]),
                   int(d["fault_crossings"]), tuple(sorted((str(k), float(v)) for k, v in d["mix"].items())),
                   str(d.get("load_position", "centred")), str(d.get("estimator", SERVICE_ESTIMATOR_ARG)))

    def trips_per_lift(self) -> int:
        """For the progress bar: the fault phases' trips estimated at two per crossing."""
        return self.learn_trips + self.healthy_trips + 2 * self.fault_crossings * len(self.sizes)


def code_fingerprint() -> str:
    """Hash of the code the figures come from: every liftcore module and the two benchmark files."""
    h = hashlib.sha256()
    files = sorted((ROOT / "liftcore").rglob("*.py")) + sorted((ROOT / "liftcore").rglob("*.in"))
    for path in files + [HERE / "fleet_alarms.py", HERE / "real_lifts.py"]:
        h.update(str(path.relative_to(ROOT)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def fingerprint(cfg: RunConfig, code: str) -> str:
    blob = json.dumps({"protocol": PROTOCOL, "config": cfg.to_dict(), "code": code}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def joint_place(joint: float, lift: Lift) -> dict[str, Any]:
    """Where a joint is against the travel: its distance to the nearest end of the travel (car
    heights) and to the nearest place a shoe level stands while the car is at a landing; tagged
    ``end`` within one shoe spacing of an end, ``landing`` within the finding tolerance of a shoe at a landing."""
    m = lift.drawn.params.motion
    spacing = max(lift.offsets) - min(lift.offsets)
    to_end = min(abs(joint - m.lowest), abs(joint - m.highest))
    to_landing = min(abs(joint - (s + off)) for s in lift.stops for off in lift.offsets)
    tags = (["end"] if to_end <= spacing else []) + (["landing"] if to_landing <= real_lifts.TOLERANCE_M.get(lift.preset, 0.5)
                                                     else [])
    return {"to_travel_end_m": round(to_end, 3), "to_shoe_at_landing_m": round(to_landing, 3), "tags": tags}


def alarm_record(lift: Lift, trip: int, defect, plan: TripPlan, phase: str) -> dict[str, Any]:
    """One alarm, with what is needed to study its cause: the trip's pattern and where its coverage ended."""
    ends = coverage_ends(plan, lift.offsets)
    m = lift.drawn.params.motion
    return {"lift": lift.key, "trip": trip, "phase": phase, "pattern": plan.label, "h0": round(plan.h0, 3),
            "h1": round(plan.h1, 3), "stop_at": None if plan.stop_at is None else round(plan.stop_at, 3),
            "load": round(plan.load_fraction, 3), "height_m": round(defect.height, 3),
            "height_lo_m": round(defect.height_lo, 3), "height_hi_m": round(defect.height_hi, 3),
            "size_n": round(defect.size_n, 2), "directions": list(defect.directions), "joint_m": defect.joint,
            "misalignment_mm": defect.misalignment_mm,
            "to_trip_coverage_end_m": round(min(abs(defect.height - e) for e in ends), 3),
            "to_travel_end_m": round(min(abs(defect.height - (m.lowest + min(lift.offsets))),
                                         abs(defect.height - (m.highest + max(lift.offsets)))), 3)}


class Checkpoint:
    """A lift in progress, pickled (every ``chunk`` trips, after each size); removed when the lift's
    line is in the state file. Unreadable or of another run: the lift starts again."""

    def __init__(self, path: Path | None, fp: str):
        self.path, self.fp = path, fp

    def load(self) -> dict | None:
        if self.path is None or not self.path.exists():
            return None
        try:
            data = pickle.loads(self.path.read_bytes())
        except Exception:  # noqa: BLE001  an older layout or a torn file: start the lift again
            return None
        return data if isinstance(data, dict) and data.get("fingerprint") == self.fp else None

    def save(self, data: dict) -> None:
        if self.path is None:
            return
        from liftcore.files import atomic_write_bytes

        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(self.path, pickle.dumps({**data, "fingerprint": self.fp}))

    def remove(self) -> None:
        if self.path is not None and self.path.exists():
            self.path.unlink()
            if not any(self.path.parent.iterdir()):
                self.path.parent.rmdir()


def run_lift(preset: str, seed: int, cfg: RunConfig, fp: str, *, checkpoint: Path | None = None,
             chunk: int = 25, progress: Callable[[int], None] = lambda n: None) -> dict[str, Any]:
    """One lift's figures (the state file's line, without the run's identity)."""
    from liftcore.monitoring import binning
    from liftcore.physics.rails import JointMisalignment

    t_start = time.perf_counter()
    ckpt = Checkpoint(checkpoint, fp)
    saved = ckpt.load()
    if saved is not None:
        lift, _ = Lift.commission(preset, seed, twin=saved["twin"], calibrate=False, estimator=cfg.estimator)
        calibration, state, records = saved["calibration"], saved["state"], saved["records"]
        post, fault_rows = saved["post"], saved["fault_rows"]
        learned_after, spent = saved["learned_after"], saved["seconds"]
        progress(len(records) + sum(len(r["trips"]) for r in fault_rows))
    else:
        lift, calibration = Lift.commission(preset, seed, estimator=cfg.estimator)
        state, records, post, fault_rows, learned_after, spent = lift.new_state(), [], None, [], None, 0.0
    mix = dict(cfg.mix)

    def save() -> None:
        ckpt.save({"twin": lift.twin, "calibration": calibration, "state": state, "records": records, "post": post,
                   "fault_rows": fault_rows, "learned_after": learned_after,
                   "seconds": spent + time.perf_counter() - t_start})

    plans = plan_trips(np.random.default_rng([seed, STREAM_SERVICE]), cfg.learn_trips + cfg.healthy_trips,
                       lift.drawn.params, lift.stops, mix)
    if cfg.load_position == "passengers":
        plans = trip_patterns.with_passenger_positions(plans, lift.drawn.params, seed)
    for k in range(len(records), len(plans)):
        rec = lift.trip(state, plans[k], k)
        rec["phase"] = "learn" if k < cfg.learn_trips else "healthy"
        records.append(rec)
        progress(1)
        if k + 1 == cfg.learn_trips:
            learned_after = {d: int(state.base[d].per_bin(state.base[d].learned).sum()) for d in binning.DIRECTIONS}
        if (k + 1) % chunk == 0:
            save()
    if post is None:
        post = copy.deepcopy(state)
        save()
    alarms: RecordedAlarms = post.learned_alarms
    phase_of = {r["k"]: r["phase"] for r in records}
    raised = [alarm_record(lift, t, d, plans[t], phase_of[t]) for t, d in alarms.defects]
    joints = np.asarray(lift.layout.joints)
    rng = np.random.default_rng([seed, STREAM_JOINTS])
    order = rng.permutation(len(joints))
    rails = rng.choice(["cabin-left", "cabin-right"], size=len(cfg.sizes))
    k0 = cfg.learn_trips + cfg.healthy_trips
    tol = real_lifts.TOLERANCE_M.get(preset, 0.5)
    for i in range(len(fault_rows), len(cfg.sizes)):
        size, joint, rail = float(cfg.sizes[i]), float(joints[order[i % len(joints)]]), str(rails[i])
        s = copy.deepcopy(post)
        before = len(s.learned_alarms.defects)
        fault = JointMisalignment(joint, size, rail)
        fault_rng = np.random.default_rng([seed, STREAM_FAULT, i])
        crossing, found, trips, alarms_raised = 0, None, [], []
        while crossing < cfg.fault_crossings and len(trips) < FAULT_TRIPS_FACTOR * cfg.fault_crossings:
            plan = plan_trip(fault_rng, lift.drawn.params, lift.stops, mix)
            k = k0 + len(trips)
            if cfg.load_position == "passengers":
                plan, = trip_patterns.with_passenger_positions([plan], lift.drawn.params, seed * 1000 + k)
            crossed = crosses(plan, joint, lift.offsets)
            crossing += crossed
            rec = lift.trip(s, plan, k, faults=(fault,))
            rec.update(phase="fault", crosses=crossed)
            trips.append(rec)
            progress(1)
            for t, d in s.learned_alarms.defects[before + len(alarms_raised):]:
                alarms_raised.append({**alarm_record(lift, t, d, plan, "fault"), "crossing_trips": crossing,
                                      "at_joint": abs(d.height - joint) <= tol})
                if found is None and abs(d.height - joint) <= tol:
                    found = {"crossing_trips": crossing, "trips": len(trips), "height_m": round(d.height, 3),
                             "misalignment_mm": d.misalignment_mm}
        at_joint = sum(a["at_joint"] for a in alarms_raised)
        fault_rows.append({"size_mm": size, "joint_m": joint, "rail": rail, "place": joint_place(joint, lift),
                           "crossing_trips_run": crossing, "trips_run": len(trips), "found": found,
                           "alarms_at_joint": at_joint, "alarms_elsewhere": len(alarms_raised) - at_joint,
                           "exactly_one": at_joint == 1 and len(alarms_raised) == 1, "alarms": alarms_raised,
                           "trips": trips})
        save()
    return {"lift": lift.key, "preset": preset, "seed": seed, "calibration": calibration,
            "landings_m": [round(float(x), 4) for x in lift.stops], "learned_bins_after_learning": learned_after,
            "bin_edges_m": [round(float(x), 4) for x in lift.edges],
            "trips": records, "alarms": raised, "faults": fault_rows,
            "seconds": spent + time.perf_counter() - t_start}


# --- the fleet: tasks, the state file, the summary ----------------------------------------------------------

def parse_estimator(text: str) -> tuple[str, str]:
    """``x13:y18`` -> ("x13", "y18"), checked: a model of the family with the cabin friction and a sensor
    set it can read (``ValueError`` naming what is wrong)."""
    from liftcore.estimation.family import ModelError, build_model

    model, sep, sensors = text.partition(":")
    if not (sep and model and sensors):
        raise ValueError(f"--estimator must be MODEL:SENSORS (for example x5np:y6), got {text!r}")
    try:
        built = build_model(model)
        built.sensor_rows(sensors)
    except ModelError as exc:
        raise ValueError(f"--estimator {text}: {exc}") from None
    if "f_fric_c" not in built.state_names:
        raise ValueError(f"--estimator {text}: model {built.name} does not estimate the cabin friction (group g)")
    return model, sensors


def parse_lifts(text: str) -> list[tuple[str, int]]:
    """``bench:20-29,mid-rise:20-29`` (or ``bench:1,4,6-8``) -> [(preset, seed), ...]."""
    out, preset = [], None
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if ":" in part:
            name, _, part = part.partition(":")
            if name.strip() not in PRESET_NAMES:
                raise ValueError(f"unknown preset {name!r} in --lifts; use bench (test-bench) or mid-rise")
            preset = PRESET_NAMES[name.strip()]
        if preset is None:
            raise ValueError(f"--lifts: {part!r} comes before any preset (write e.g. bench:{part})")
        lo, _, hi = part.partition("-")
        seeds = range(int(lo), int(hi or lo) + 1)
        if not seeds:
            raise ValueError(f"--lifts: empty seed range {part!r}")
        out += [(preset, s) for s in seeds if (preset, s) not in out]
    return out


def read_state(path: Path, fp: str) -> tuple[dict[str, dict], int]:
    """The finished lifts of this run's identity in the state file, and how many lines were of another."""
    done, other = {}, 0
    if not path.exists():
        return done, other
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line torn by a crash: that lift runs again
        if row.get("fingerprint") == fp:
            done[row["lift"]] = row
        else:
            other += 1
    return done, other


_LOCKS: list = []  # the state files this process holds, open (their locks last as long)


def lock_state(path: Path) -> None:
    """Hold ``STATE.lock`` for the rest of the process: two runs on one state file would measure the same
    lifts twice and resume each other's checkpoints."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    fh = open(path.with_name(path.name + ".lock"), "w")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise SystemExit(f"another run is using {path} (its .lock is held): wait for it, or use another --state")
    _LOCKS.append(fh)


def append_state(path: Path, row: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        fh.write(json.dumps(row, default=_json_default) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def _json_default(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.bool_,)):
        return bool(x)
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def checkpoint_path(state: Path, preset: str, seed: int) -> Path:
    return state.parent / f"{state.name}.checkpoints" / f"{preset}-{seed}.pkl"


_QUEUE = None  # the worker's progress queue (set by _worker_init)


def _worker_init(queue) -> None:
    global _QUEUE
    _QUEUE = queue


def _measure(preset: str, seed: int, cfg: dict, fp: str, checkpoint: str | None, chunk: int,
             progress: Callable[[int], None]):
    """One lift, in whichever process: (key, result or None, traceback or None)."""
    try:
        result = run_lift(preset, seed, RunConfig.from_dict(cfg), fp, chunk=chunk, progress=progress,
                          checkpoint=Path(checkpoint) if checkpoint else None)
        return f"{preset}:{seed}", result, None
    except Exception:  # noqa: BLE001  one lift's failure is reported; the others go on
        return f"{preset}:{seed}", None, traceback.format_exc()


def _lift_task(*args):
    """One lift in a worker process, its progress through the queue."""
    return _measure(*args, progress=lambda n: _QUEUE.put(n) if _QUEUE is not None else None)


def run_fleet(lifts: list[tuple[str, int]], cfg: RunConfig, *, state: Path | None, jobs: int, chunk: int = 25,
              reuse_any_code: bool = False, log: Callable[[str], None] = print,
              show_progress: bool = True) -> tuple[dict[str, dict], dict[str, str]]:
    """Every lift of ``lifts`` measured (or read from ``state``): (results by lift, errors by lift)."""
    from liftcore.progress import progress_bar

    code = code_fingerprint()
    fp = fingerprint(cfg, code)
    done: dict[str, dict] = {}
    if state is not None:
        lock_state(state)
        done, other = read_state(state, fp)
        if reuse_any_code and other:
            stale, _ = _read_any_code(state, cfg)
            done = {**stale, **done}
        if other and not reuse_any_code:
            log(f"  ({other} line(s) in {state} are of another configuration or code: not reused)")
    wanted = {f"{p}:{s}" for p, s in lifts}
    done = {k: v for k, v in done.items() if k in wanted}
    todo = [(p, s) for p, s in lifts if f"{p}:{s}" not in done]
    if done:
        log(f"  {len(done)} lift(s) already measured in {state}: {', '.join(sorted(done))}")
    errors: dict[str, str] = {}
    if not todo:
        return done, errors
    bar = progress_bar(len(todo) * cfg.trips_per_lift(), "fleet", unit="trip", disable=not show_progress)

    def finish(key: str, result: dict | None, error: str | None) -> None:
        preset, seed = key.split(":")
        if error is not None:
            errors[key] = error
            log(f"  {key}: FAILED (a rerun retries it)\n{error}")
            return
        assert result is not None
        row = {"fingerprint": fp, "code": code, "config": cfg.to_dict(), **result}
        if state is not None:
            append_state(state, row)
            Checkpoint(checkpoint_path(state, preset, int(seed)), fp).remove()
        done[key] = row
        log(f"  {key}: {_lift_line(row)}")

    slow_first = sorted(todo, key=lambda lift: lift[0] != "mid-rise")  # the longest tasks first: a shorter tail
    args = [(p, s, cfg.to_dict(), fp, str(checkpoint_path(state, p, s)) if state is not None else None, chunk)
            for p, s in slow_first]
    try:
        if jobs <= 1 or len(todo) == 1:
            for a in args:
                finish(*_measure(*a, progress=bar.update))
        else:
            _run_pool(args, jobs, bar, finish)
    finally:
        bar.close()
    return done, errors


def _run_pool(args, jobs: int, bar, finish) -> None:
    import multiprocessing as mp
    import queue as queue_module

    ctx = mp.get_context("spawn")  # a fresh interpreter per worker: no numba or tqdm state forked
    progress = ctx.Queue()
    with ctx.Pool(min(jobs, len(args)), initializer=_worker_init, initargs=(progress,)) as pool:
        pending = [pool.apply_async(_lift_task, a) for a in args]
        while pending:
            try:
                bar.update(progress.get(timeout=0.5))
            except queue_module.Empty:
                pass
            for r in [r for r in pending if r.ready()]:
                pending.remove(r)
                finish(*r.get())
        while True:
            try:
                bar.update(progress.get_nowait())
            except queue_module.Empty:
                break


def _read_any_code(path: Path, cfg: RunConfig) -> tuple[dict[str, dict], int]:
    """Lines of this configuration whatever code measured them (``--reuse-any-code``)."""
    done = {}
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if row.get("config") == cfg.to_dict():
            done[row["lift"]] = row
    return done, 0


def _lift_line(row: dict) -> str:
    healthy = [t for t in row["trips"] if t["phase"] == "healthy"]
    judged = sum(t.get("analysed", False) for t in healthy)
    fa = [a for a in row["alarms"] if a["phase"] == "healthy"]
    cal = row["calibration"]
    faults = "; ".join(f"{f['size_mm']:g} mm at {f['joint_m']:g} m "
                       + (f"found after {f['found']['crossing_trips']} crossing trips" if f["found"] else "not found")
                       + ("" if f["exactly_one"]
                          else f" ({f['alarms_at_joint']} alarm(s) at it, {f['alarms_elsewhere']} elsewhere)")
                       for f in row["faults"])
    learned, bins = row.get("learned_bins_after_learning"), len(row.get("bin_edges_m", [0])) - 1
    left_s = ("" if not learned else
              f" (bins learned after them: {learned['up']}/{bins} up, {learned['down']}/{bins} down)")
    return (f"calibration {'activated' if cal.get('activated') else 'NOT activated (the preset)'}; "
            f"{len(row['trips']) - len(healthy)} learning trips{left_s}; "
            f"{judged}/{len(healthy)} healthy trips judged, {len(fa)} false alarm(s); {faults + '; ' if faults else ''}"
            f"{row['seconds']:.0f} s")


def _median(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def summarise(rows: list[dict], cfg: RunConfig) -> dict[str, Any]:
    """The fleet's figures: false alarms with their bound, per preset and pattern; detection per size;
    per-trip times."""
    out: dict[str, Any] = {"lifts": len(rows), "config": cfg.to_dict()}
    groups = {"all": rows, **{p: [r for r in rows if r["preset"] == p] for p in dict.fromkeys(r["preset"] for r in rows)}}
    fa_table = {}
    for name, rs in groups.items():
        if not rs:
            continue
        healthy = [t for r in rs for t in r["trips"] if t["phase"] == "healthy"]
        judged = sum(t.get("analysed", False) for t in healthy)
        alarms = [a for r in rs for a in r["alarms"] if a["phase"] == "healthy"]
        fa_table[name] = {
            "lifts": len(rs), "healthy_trips": len(healthy), "judged": judged,
            "judged_all_bins_learned": sum(t.get("analysed", False) and t.get("learned_bins") == _travelled(t)
                                           for t in healthy),
            "judged_no_bin_learned": sum(t.get("analysed", False) and not t.get("learned_bins") for t in healthy),
            "not_analysed": len(healthy) - judged, "false_alarms": len(alarms),
            "trips_with_a_finding": sum(t.get("findings", 0) > 0 for t in healthy),
            "judge_errors": sum(bool(t.get("judge_errors")) for t in healthy),
            "per_1000": 1000.0 * len(alarms) / judged if judged else None,
            "upper_95_per_1000": 1000.0 * poisson_upper_bound(len(alarms), judged) if judged else None,
            "alarms_while_learning": sum(a["phase"] == "learn" for r in rs for a in r["alarms"]),
            "calibrations_not_activated": sum(not r["calibration"].get("activated") for r in rs)}
    out["false_alarms"] = fa_table
    out["false_alarm_list"] = [a for r in rows for a in r["alarms"] if a["phase"] == "healthy"]
    out["learning_alarm_list"] = [a for r in rows for a in r["alarms"] if a["phase"] == "learn"]
    patterns: dict[str, dict] = {}
    for r in rows:
        for t in r["trips"]:
            if t["phase"] != "healthy":
                continue
            p = patterns.setdefault(f"{r['preset']} {t['pattern']}", {"trips": 0, "not_analysed": 0, "false_alarms": 0,
                                                                       "findings": 0, "why": {}})
            p["trips"] += 1
            if not t.get("analysed"):
                p["not_analysed"] += 1
                p["why"][t.get("why", "?")] = p["why"].get(t.get("why", "?"), 0) + 1
            p["false_alarms"] += t.get("new_alarms", 0)
            p["findings"] += t.get("findings", 0) > 0
    out["patterns"] = dict(sorted(patterns.items()))
    detection = {}
    for size in cfg.sizes:
        fs = [f for r in rows for f in r["faults"] if f["size_mm"] == size]
        if not fs:
            continue
        n = len(fs)
        within = {c: sum(f["found"] is not None and f["found"]["crossing_trips"] <= c for f in fs) for c in (5, 10)}
        detection[f"{size:g}"] = {
            "lifts": n, "found": sum(f["found"] is not None for f in fs),
            "found_within_5": within[5] / n, "found_within_10": within[10] / n,
            "found_within_10_lower_95": binomial_bounds(within[10], n)[0],
            "exactly_one_alarm": sum(f["exactly_one"] for f in fs) / n,
            "median_crossing_trips": _median([f["found"]["crossing_trips"] for f in fs if f["found"]]),
            "alarms_elsewhere": sum(f["alarms_elsewhere"] for f in fs),
            "by_place": _by_place(fs)}
    out["detection"] = detection
    times: dict[str, dict] = {}
    for r in rows:
        for t in r["trips"] + [x for f in r["faults"] for x in f["trips"]]:
            total = sum(t.get(k, 0.0) for k in ("sim_s", "analysis_s", "judge_s"))
            for key in (f"{r['preset']} all", f"{r['preset']} {t['pattern']}"):
                times.setdefault(key, []).append(total)
    out["seconds_per_trip"] = {k: {"trips": len(v), "median": float(np.median(v)), "mean": float(np.mean(v))}
                               for k, v in sorted(times.items())}
    out["issue_23"] = issue_targets(fa_table.get("all"), detection, cfg)
    return out


def _travelled(trip: dict) -> int | None:
    """Bins the trip is judged on in its own direction (the first of its record's directions)."""
    d = trip.get("directions")
    return next(iter(d.values())) if d else None


def _by_place(faults: list[dict]) -> dict[str, dict[str, int]]:
    """Lifts and found within 5 crossing trips per place of the joint: ``end``, ``landing`` (a joint
    may be both) and ``inner`` (neither)."""
    out: dict[str, dict[str, int]] = {}
    for f in faults:
        found5 = f["found"] is not None and f["found"]["crossing_trips"] <= 5
        for tag in f["place"]["tags"] or ["inner"]:
            g = out.setdefault(tag, {"lifts": 0, "found_within_5": 0})
            g["lifts"] += 1
            g["found_within_5"] += found5
    return out


def issue_targets(fa: dict | None, detection: dict, cfg: RunConfig) -> list[dict[str, Any]]:
    """The issue's claims, each with its verdict on this run."""
    out = []
    if fa:
        ok = fa["false_alarms"] == 0 and fa["judged"] >= 10_000 and fa["lifts"] >= 20
        out.append({"claim": "0 false alarms over >= 10,000 healthy trips on >= 20 lifts",
                    "measured": f"{fa['false_alarms']} over {fa['judged']} judged trips on {fa['lifts']} lifts "
                                f"(95 % bound {fa['upper_95_per_1000']:.3g} per 1,000)", "passed": ok})
    one = detection.get("1")
    if one:
        ok = one["found_within_5"] == 1.0 and one["exactly_one_alarm"] == 1.0
        out.append({"claim": "1 mm found within 5 crossing trips on every lift, exactly one alarm",
                    "measured": f"found within 5 on {one['found_within_5']:.0%}, exactly one alarm on "
                                f"{one['exactly_one_alarm']:.0%} of {one['lifts']} lifts", "passed": ok})
    if detection:
        # the smallest size from which on every larger size tried is found on 90 % of lifts too
        ok = {float(s): d["found_within_10"] >= 0.9 for s, d in detection.items()}
        sizes = sorted(ok)
        smallest = next((s for i, s in enumerate(sizes) if all(ok[x] for x in sizes[i:])), None)
        short = "" if cfg.fault_crossings >= 10 else f" (only {cfg.fault_crossings} crossing trips run)"
        each = ", ".join(f"{s:g} mm {detection[f'{s:g}']['found_within_10']:.0%}" for s in sizes)
        out.append({"claim": "the smallest size found on 90 % of lifts within 10 crossing trips, and every larger",
                    "measured": (f"{smallest:g} mm" if smallest is not None else "none") + f" ({each}){short}",
                    "passed": smallest is not None and not short})
    return out


def print_summary(summary: dict[str, Any], out=print) -> None:
    out("\nfalse alarms over the healthy trips (after the learning trips). judged: analysed and judged; of them "
        "'learned': every bin the trip travelled was learned, 'none': none was (only learned bins can fire); "
        "'learning': alarms during the learning trips (not counted); 'preset': lifts whose calibration was not "
        "activated")
    out(f"  {'lifts':<10s} {'n':>3s} {'trips':>6s} {'judged':>6s} {'learned':>7s} {'none':>5s} {'not an.':>7s} "
        f"{'alarms':>6s} {'w/ finding':>10s} {'per 1000':>8s} {'95% upper':>9s} {'learning':>8s} {'preset':>6s}")
    for name, f in summary["false_alarms"].items():
        out(f"  {name:<10s} {f['lifts']:3d} {f['healthy_trips']:6d} {f['judged']:6d} {f['judged_all_bins_learned']:7d} "
            f"{f['judged_no_bin_learned']:5d} {f['not_analysed']:7d} {f['false_alarms']:6d} "
            f"{f['trips_with_a_finding']:10d} {_num(f['per_1000']):>8s} {_num(f['upper_95_per_1000']):>9s} "
            f"{f['alarms_while_learning']:8d} {f['calibrations_not_activated']:6d}")
    if summary["false_alarm_list"]:
        out("  each false alarm:")
        for a in summary["false_alarm_list"]:
            out("    " + _alarm_line(a))
    else:
        out("  no false alarm")
    if summary["learning_alarm_list"]:
        out("  alarms while learning (not counted above):")
        for a in summary["learning_alarm_list"]:
            out("    " + _alarm_line(a))
    out("\nhealthy trips by pattern:")
    out(f"  {'pattern':<24s} {'trips':>6s} {'not an.':>7s} {'alarms':>6s} {'findings':>8s}  why not analysed")
    for name, p in summary["patterns"].items():
        why = "; ".join(f"{n}x {w[:70]}" for w, n in p["why"].items())
        out(f"  {name:<24s} {p['trips']:6d} {p['not_analysed']:7d} {p['false_alarms']:6d} {p['findings']:8d}  {why}")
    if summary["detection"]:
        out("\ndetection (crossing trips: trips on which a shoe level passes the joint):")
        out(f"  {'size':>6s} {'lifts':>5s} {'found':>5s} {'<=5':>5s} {'<=10':>5s} {'one alarm':>9s} "
            f"{'median':>6s} {'elsewhere':>9s}  by place (found within 5 / lifts)")
        for size, d in summary["detection"].items():
            places = ", ".join(f"{t} {v['found_within_5']}/{v['lifts']}" for t, v in d["by_place"].items())
            out(f"  {size + ' mm':>6s} {d['lifts']:5d} {d['found']:5d} {d['found_within_5']:5.0%} "
                f"{d['found_within_10']:5.0%} {d['exactly_one_alarm']:9.0%} {_num(d['median_crossing_trips']):>6s} "
                f"{d['alarms_elsewhere']:9d}  {places}")
    out("\nseconds per trip (simulation + analysis + judgement, this machine and load):")
    for name, t in summary["seconds_per_trip"].items():
        out(f"  {name:<24s} {t['trips']:6d} trips  median {t['median']:6.2f}  mean {t['mean']:6.2f}")
    out("\nissue 23:")
    for c in summary["issue_23"]:
        out(f"  {'PASS' if c['passed'] else 'FAIL'}  {c['claim']}: {c['measured']}")


def _num(x) -> str:
    return "-" if x is None else f"{x:.3g}"


def _alarm_line(a: dict) -> str:
    stop = f" stop {a['stop_at']:g}" if a.get("stop_at") is not None else ""
    return (f"{a['lift']} trip {a['trip']} ({a['pattern']} {a['h0']:g} -> {a['h1']:g} m{stop}, load {a['load']:.0%}): "
            f"rail {a['height_m']:g} m [{a['height_lo_m']:g}..{a['height_hi_m']:g}], {a['size_n']:+.1f} N, "
            f"{'+'.join(a['directions'])}, {a['to_trip_coverage_end_m']:g} m from the trip's coverage end, "
            f"{a['to_travel_end_m']:g} m from the rail's covered end")


# --- the command and run.py's registration -----------------------------------------------------------------

QUICK = {"lifts": "bench:21",  # its calibration activates: the calibrated path (flux, load estimate)
         "learn_trips": 20, "healthy_trips": 20, "sizes": "1.0", "fault_crossings": 5}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description="Issue 23's fleet false-alarm benchmark (see the module docstring).",
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--lifts", default="bench:20-29,mid-rise:20-29",
                        help="drawn lifts: PRESET:SEEDS[,SEEDS...][,PRESET:SEEDS...], presets bench and mid-rise, "
                             "seeds as 20-29 or 3")
    parser.add_argument("--learn-trips", type=int, default=40, help="trips of the mix that learn the baselines")
    parser.add_argument("--healthy-trips", type=int, default=500, help="healthy trips judged per lift after learning")
    parser.add_argument("--sizes", default="0.3,0.5,1.0", help="joint misalignments to find afterwards, mm")
    parser.add_argument("--fault-crossings", type=int, default=10,
                        help="trips crossing the joint per size (at most six times as many trips run)")
    parser.add_argument("--mix", default=",".join(f"{k}:{v:g}" for k, v in DEFAULT_MIX.items()),
                        help=f"trip patterns and their weights ({', '.join(PATTERNS)})")
    parser.add_argument("--load-position", choices=("centred", "passengers"), default="centred",
                        help="where a trip's load stands: at the car's centre, or as passengers stand "
                             "(one per 75 kg, anywhere on the floor; the analysis is not told)")
    parser.add_argument("--estimator", default=SERVICE_ESTIMATOR_ARG,
                        help="the installations' estimator, MODEL:SENSORS (a model of the family and a sensor "
                             "set: liftmon study's names)")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes, one lift each")
    parser.add_argument("--state", type=Path, default=RESULTS / "fleet_alarms.state.jsonl",
                        help="JSON-lines state file: one line per finished lift; a rerun skips them")
    parser.add_argument("--chunk", type=int, default=25, help="trips between a lift's checkpoints")
    parser.add_argument("--out", type=Path, default=RESULTS / "fleet_alarms.report.json",
                        help="the JSON report (run.py's fleet_alarms.json is the smoke size's)")
    parser.add_argument("--reuse-any-code", action="store_true",
                        help="reuse state lines of this configuration measured on other code")
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: one bench lift, 20 learning + 20 healthy trips, 1 mm, 5 crossing trips "
                             "(its own state and report files)")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.quick:
        for k, v in QUICK.items():
            setattr(args, k, v)
        if args.state == parser.get_default("state"):
            args.state = RESULTS / "fleet_alarms-quick.state.jsonl"
        if args.out == parser.get_default("out"):
            args.out = RESULTS / "fleet_alarms-quick.report.json"
    try:
        lifts = parse_lifts(args.lifts)
        cfg = RunConfig(args.learn_trips, args.healthy_trips, tuple(float(s) for s in args.sizes.split(",") if s),
                        args.fault_crossings, tuple(sorted(parse_mix(args.mix).items())), args.load_position,
                        ":".join(parse_estimator(args.estimator)))
    except ValueError as exc:
        parser.error(str(exc))
    if min(cfg.learn_trips, cfg.healthy_trips, cfg.fault_crossings, args.chunk) < 0 or args.chunk < 1:
        parser.error("trip counts must be >= 0 and --chunk >= 1")
    print(f"fleet false alarms: {len(lifts)} drawn lift(s) ({args.lifts}); {cfg.learn_trips} learning + "
          f"{cfg.healthy_trips} healthy trips each, mix {', '.join(f'{k} {v:.0%}' for k, v in cfg.mix)}, "
          f"loads {cfg.load_position}, estimator {cfg.estimator}; then "
          + (f"{', '.join(f'{s:g}' for s in cfg.sizes)} mm until {cfg.fault_crossings} crossing trips; "
             if cfg.sizes else "no joint moved; ")
          + f"{min(args.jobs, len(lifts))} process(es); state {args.state}", flush=True)
    t0 = time.perf_counter()
    try:
        results, errors = run_fleet(lifts, cfg, state=args.state, jobs=args.jobs, chunk=args.chunk,
                                    reuse_any_code=args.reuse_any_code, log=lambda m: print(m, flush=True))
    except KeyboardInterrupt:
        print("\ninterrupted: the finished lifts are in the state file and the others have checkpoints; "
              "the same command resumes", flush=True)
        return 130
    rows = [results[f"{p}:{s}"] for p, s in lifts if f"{p}:{s}" in results]
    summary = summarise(rows, cfg)
    print_summary(summary)
    if errors:
        print(f"\n{len(errors)} lift(s) failed: {', '.join(errors)} (tracebacks above; a rerun retries them)")
    from liftcore.files import atomic_write_json

    args.out.parent.mkdir(parents=True, exist_ok=True)
    command = ["python", "benchmarks/fleet_alarms.py", *(argv if argv is not None else sys.argv[1:])]
    report = {"command": " ".join(command),
              "lifts": [f"{p}:{s}" for p, s in lifts], "failed": errors, "wall_s": time.perf_counter() - t0,
              "load_average": list(os.getloadavg()), "code": code_fingerprint(), "summary": summary, "rows": rows}
    atomic_write_json(args.out, json.loads(json.dumps(report, default=_json_default)))
    print(f"\nreport written to {args.out}")
    return 1 if errors else 0


def register(harness: ModuleType) -> None:
    def bench_fleet_alarms(ctx):
        return report(ctx, harness)

    harness.benchmark("fleet_alarms", "issue 23's fleet false-alarm protocol, smoke size: one drawn bench lift, 20 + 20 "
                                      "trips of the mix, a 1 mm joint")(bench_fleet_alarms)


def report(ctx, harness: ModuleType):
    """The ``--quick`` configuration in the runner's process (no state file: measured afresh), as a
    :class:`run.Report`: per-pattern trip times, the false alarms and the detection as targets."""
    cfg = RunConfig(QUICK["learn_trips"], QUICK["healthy_trips"], (1.0,), QUICK["fault_crossings"])
    lines: list[str] = []
    results, errors = run_fleet(parse_lifts(QUICK["lifts"]), cfg, state=None, jobs=1, log=lines.append,
                                show_progress=False)
    rows = list(results.values())
    summary = summarise(rows, cfg)
    out = harness.Report("Issue 23: fleet false alarms (smoke size: 1 bench lift, 20 + 20 trips, 1 mm)")
    for r in rows:
        if r["calibration"].get("seconds") is not None:
            out.rows.append(harness.Row(f"{r['lift']}: calibration from two commissioning round trips",
                                        harness.Timing((r["calibration"]["seconds"],)),
                                        note="activated" if r["calibration"]["activated"] else "not activated"))
    first = rows[0]["trips"][0] if rows else None
    if first is not None:
        out.rows.append(harness.Row("first trip (tuning, compilation and cache loading)",
                                    harness.Timing((first["sim_s"] + first.get("analysis_s", 0.0),)),
                                    note="warm-up, not in the medians"))
    times: dict[str, list[float]] = {}
    for r in rows:
        for t in r["trips"][1:] + [x for f in r["faults"] for x in f["trips"]]:
            times.setdefault(t["pattern"], []).append(sum(t.get(k, 0.0) for k in ("sim_s", "analysis_s", "judge_s")))
    for name, ts in sorted(times.items()):
        out.rows.append(harness.Row(f"trip: {name}", harness.Timing(tuple(ts)),
                                    note=f"median over its {len(ts)} trips (distinct trips, not repeats)"))
    fa = summary["false_alarms"].get("all", {})
    out.targets.append(harness.Target("false alarms over the healthy trips", float(fa.get("false_alarms", math.inf)),
                                      "<=", 0.0))
    one = summary["detection"].get("1")
    out.targets.append(harness.Target("1 mm found within 5 crossing trips (share of lifts)",
                                      float(one["found_within_5"]) if one else math.nan, ">=", 1.0))
    out.targets.append(harness.Target("1 mm raised exactly one alarm (share of lifts)",
                                      float(one["exactly_one_alarm"]) if one else math.nan, ">=", 1.0))
    out.notes += lines + [_alarm_line(a) for a in summary["false_alarm_list"]]
    out.notes += [f"{k} failed: {v.strip().splitlines()[-1]}" for k, v in errors.items()]
    out.notes.append("--repeat does not apply: each trip runs once; the full fleet: python benchmarks/fleet_alarms.py")
    out.info["summary"] = json.loads(json.dumps(summary, default=_json_default))
    return out


if __name__ == "__main__":
    import fleet_alarms  # the module by its name, so that spawned workers and pickled checkpoints agree on it

    sys.exit(fleet_alarms.main())
