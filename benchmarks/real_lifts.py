"""Issue 12's "real lifts" figures at library level: a learned baseline on drawn lifts, no alarm over
their healthy trips, one alarm at a joint that moves, and the old absolute rule beside it.

Not a timing benchmark. Per drawn lift (``liftcore.physics.mismatch.DrawnLift``: parameters and
sensors within the tolerances, own mu_eq per segment +-25 %, background misalignments up to 0.2 mm
at every joint, loads 0..rated reported by a weighing device with +-2 %, magnet temperature +-10 K):

1. calibrate its twin from two commissioning round trips (empty and rated,
   ``liftcore.calibration.calibrate``); a calibration that is not activated (its verdict) is not
   used: the lift then runs on its preset, as in the service;
2. service trips alternate up and down over the full travel; each is analysed as the service would
   with the calibrated twin: ``liftcore.calibration.service_trip.prepare_service_trip`` (flux linkage from the
   trip's back-EMF, load from the holding torque combined with the device's reading) then
   ``liftcore.analysis.analyse_trip`` (the load level taken out, its module docstring, step 4);
3. the first ``--learn`` trips (10 per direction by default) learn each direction's baseline
   (``liftcore.monitoring.baseline.update``, the service's default rule); every later trip is judged by the
   service's rule without its database (``liftcore.monitoring.baseline.find_changes``: k of n over z spreads
   and the CUSUM, the change mapped onto the rail, directions merged with
   ``liftcore.monitoring.rail_defects.merge_directions``) *before* it is learned from, as the trip job does;
4. ``--healthy`` healthy trips: every alarm raised is a false alarm. The old absolute rule (10 N in
   3 of the last 5 trips on the rail-height deviation, ``mode: absolute``) runs on the same trips'
   analyses beside it;
5. from the state after the healthy trips, for each size of ``--sizes`` (mm), a misalignment of
   that size at one joint of the cabin's right rail, ``--faulty`` trips: found when an alarm is
   raised within the tolerance (0.1 m bench, 0.5 m mid-rise) of the joint; the alarms raised are
   counted over all of those trips (one defect must stay one alarm).

An alarm here is what the service keeps: one per place, raised when a defect appears that no open
alarm covers, kept (not re-raised) while a defect overlaps it. Trips with any finding are counted too.

    python benchmarks/real_lifts.py --preset mid-rise --seeds 6,7,8      # ~10 min per mid-rise lift
    python benchmarks/real_lifts.py --quick                               # one bench lift, ~1 min

``--http``: the same protocol through the service's HTTP API, in this process on a temporary
SQLite database (``tests.app.real_lifts.run_lift``, which the suite's test uses too): per lift an
installation in baseline mode and one with the absolute rule, each calibrated from the two
commissioning trips through ``POST .../calibrations`` and the version activated, the service trips
uploaded with their device-read loads, alarms counted through ``GET /api/v1/alarms``; each
misalignment size starts from a copy of the service after the healthy trips.

    python benchmarks/real_lifts.py --http --preset test-bench --seeds 9,10,11
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))

TOLERANCE_M = {"test-bench": 0.10}  # issue 12: where one alarm must be; any full-size lift 0.5 m
ABSOLUTE = {"threshold_n": 10.0, "k": 3, "n": 5}  # the old rule's defaults (app.schemas.AlarmConfig)
DEVICE_TOLERANCE = 0.02  # the load-weighing device: +-2 % of rated


@dataclass
class Alarms:
    """One alarm per place: a defect overlapping an open alarm updates it, any other raises one."""

    open: list[tuple[float, float, float]] = field(default_factory=list)  # (lo, hi, height) on the rail
    raised: list[tuple[int, float]] = field(default_factory=list)  # (trip, height)

    def see(self, trip: int, defects, resolution: float = 0.0) -> list[float]:
        new = []
        for d in defects:  # as app.services.alarms._covers: overlapping, or within a shoe spacing
            hit = [i for i, (lo, hi, h) in enumerate(self.open)
                   if (lo < d.height_hi and d.height_lo < hi) or abs(h - d.height) < resolution]
            if hit:
                self.open[hit[0]] = (d.height_lo, d.height_hi, d.height)
            else:
                self.open.append((d.height_lo, d.height_hi, d.height))
                self.raised.append((trip, d.height))
                new.append(d.height)
        return new


@dataclass
class State:
    """Per direction: the baseline (which keeps each cell's recent visits), the last n rail deviations
    (for the absolute rule); and both rules' alarms."""

    base: dict
    rail: dict
    learned_alarms: Alarms = field(default_factory=Alarms)
    absolute_alarms: Alarms = field(default_factory=Alarms)
    findings_trips: int = 0


def analyse(lift, twin, k: int, up: bool, faults=()):
    """Trip ``k`` as the service analyses it against the calibrated twin: (direction, car deviation,
    load fraction, rail edges, rail deviation, seconds, how it passed each bin)."""
    from liftcore.analysis import analyse_trip
    from liftcore.calibration.service_trip import prepare_service_trip
    from liftcore.monitoring import binning, coverage

    t0 = time.perf_counter()
    rated = lift.params.motion.rated_load
    log = lift.service_trip(k, up=up, faults=faults, device_tolerance=DEVICE_TOLERANCE)
    log, tw, _ = prepare_service_trip(log, twin)
    lo, hi = lift.params.motion.lowest, lift.params.motion.highest
    cfg = tw.analysis_config(binning.height_bins(lo, hi, binning.default_bin_width(lift.preset)))
    a = analyse_trip(log, cfg)
    direction = "up" if up else "down"
    p = a.directions[direction]
    return (direction, p.deviation, log.meta.load_kg / rated, np.asarray(p.rail.bin_edges), np.asarray(p.rail.deviation),
            time.perf_counter() - t0, coverage.motion_of(p, coverage.MotionLimits.of(lift.params), a.bin_edges))


def judge(state: State, trip: int, direction: str, dev, x, rail_edges, rail_dev, rule, offsets, layout,
          motion=None) -> tuple[list, list]:
    """Both rules after one more trip, then the baseline learns from it (as the trip job does).
    ``motion`` is how the trip passed each bin (``liftcore.monitoring.coverage.bin_motion``; None:
    every bin it has a value for at speed). Returns the new alarms' heights (learned baseline,
    absolute rule)."""
    from liftcore.monitoring import alarm_rules, binning, coverage, rail_defects
    from liftcore.monitoring import baseline as lb

    n = rule.n
    if motion is None:
        motion = np.where(np.isfinite(dev), coverage.CRUISE, coverage.NOT_TRAVELLED)
    cells = coverage.cells_to_judge(dev, motion, state.base[direction].n_classes)
    state.rail[direction] = (state.rail[direction] + [rail_dev])[-n:]
    # each direction's reading after this trip (the trip adds to its own direction's), so that each
    # can take the other's half-way evidence at the same rail height into account
    args = {d: (cells, x, trip) if d == direction else (None, None, None) for d in binning.DIRECTIONS}
    ev = {d: lb.evidence(state.base[d], args[d][0], args[d][1], rule, d, args[d][2]) for d in binning.DIRECTIONS}
    found = {}
    for d in binning.DIRECTIONS:
        other = ev[binning.DIRECTIONS[1 - binning.DIRECTIONS.index(d)]]
        found[d] = [f.defect for f in lb.find_changes(state.base[d], *args[d][:2], rule, offsets, layout, d,
                                                      args[d][2], other=other)]
    resolution = rail_defects.mapping_resolution(offsets, state.base[direction].edges)
    merged = rail_defects.merge_directions(found["up"], found["down"], layout, resolution)
    state.findings_trips += bool(merged)
    new_learned = state.learned_alarms.see(trip, merged, resolution)
    # the absolute rule on the rail-height deviation (N), as app.services.alarms in absolute mode
    abs_found = {}
    for d in binning.DIRECTIONS:
        R = np.array(state.rail[d]) if state.rail[d] else None
        if R is None:
            abs_found[d] = []
            continue
        active = alarm_rules.evaluate_alarms(R, rail_edges, threshold=ABSOLUTE["threshold_n"], k=ABSOLUTE["k"], n=ABSOLUTE["n"])
        firing = np.zeros(rail_edges.size - 1, dtype=bool)
        for a in active:
            firing[a.bin_index] = True
        with np.errstate(invalid="ignore"), lb._quiet():
            recent = np.nanmean(R, axis=0)
        recent = np.where(np.isfinite(recent), recent, np.nan_to_num(R[-1]))
        abs_found[d] = rail_defects.find_defects(rail_edges, recent, firing, layout, d) if firing.any() else []
    new_abs = state.absolute_alarms.see(trip, rail_defects.merge_directions(abs_found["up"], abs_found["down"], layout,
                                                                   resolution), resolution)
    state.base[direction] = lb.update(state.base[direction], cells, rule, x, trip)
    return new_learned, new_abs


def evaluate_lift(preset: str, seed: int, learn: int, healthy: int, faulty: int, sizes, log=print,
                  rail: str = "cabin-right", joint_index: int | None = None) -> dict:
    from liftcore.calibration.calibrate import calibrate
    from liftcore.calibration.twin_file import nominal_twin
    from liftcore.monitoring import baseline as lb
    from liftcore.monitoring import binning, coverage, rail_defects
    from liftcore.physics.mismatch import DrawnLift
    from liftcore.physics.rails import JointMisalignment

    rule = lb.BaselineRule()
    lift = DrawnLift.draw(preset, seed)
    t0 = time.perf_counter()
    twin = calibrate(lift.commissioning(), preset)
    verdict = twin.calibration["verdict"]
    if not verdict["activate"]:  # as the service: an inactive calibration never replaces the twin
        twin = nominal_twin(preset)
    p = lift.params
    offsets = (-p.cabin.shoe_half_spacing, p.cabin.shoe_half_spacing)
    g = p.cabin_rails
    layout = rail_defects.RailLayout(g.bottom, g.segment_length, int(g.n_segments), float(g.bracket_half_span))
    edges = binning.height_bins(p.motion.lowest, p.motion.highest, binning.default_bin_width(preset))
    state = State({d: lb.empty(edges, len(coverage.MOTION_CLASSES)) for d in binning.DIRECTIONS},
                  {d: [] for d in binning.DIRECTIONS})
    out = {"preset": preset, "seed": seed, "activated": bool(verdict["activate"]), "reasons": verdict["reasons"],
           "calibration_s": time.perf_counter() - t0}
    k, seconds = 0, []
    learn_raised = 0
    for phase, n_trips in (("learn", learn), ("healthy", healthy)):
        for _ in range(n_trips):
            direction, dev, x, rail_edges, rail_dev, sec, motion = analyse(lift, twin, k, up=k % 2 == 0)
            seconds.append(sec)
            new_l, new_a = judge(state, k, direction, dev, x, rail_edges, rail_dev, rule, offsets, layout, motion)
            if phase == "learn":
                learn_raised += len(new_l)
            k += 1
        if phase == "learn":
            still = [d for d in binning.DIRECTIONS if state.base[d].learning]
            out["learning_after_learn_trips"] = still
            start_abs = len(state.absolute_alarms.raised)
            state.findings_trips = 0
    out["false_alarms"] = {"learned_baseline": len(state.learned_alarms.raised) - learn_raised,
                           "learned_baseline_trips_with_a_finding": state.findings_trips,
                           "absolute_rule": len(state.absolute_alarms.raised) - start_abs,
                           "absolute_rule_during_learning": start_abs,
                           "heights_m": [round(h, 3) for _, h in state.learned_alarms.raised]}
    log(f"  {preset} seed {seed}: calibration {'activated' if out['activated'] else 'NOT activated, the preset used (' + '; '.join(out['reasons']) + ')'}; "
        f"{healthy} healthy trips: learned baseline {out['false_alarms']['learned_baseline']} alarms "
        f"({state.findings_trips} trips with a finding), absolute rule {out['false_alarms']['absolute_rule']} "
        f"(+{start_abs} during the {learn} learning trips); {np.median(seconds):.1f} s per trip")
    joints = g.joints
    joint = float(joints[(seed if joint_index is None else joint_index) % len(joints)])
    tol = TOLERANCE_M.get(preset, 0.50)
    out["joint_m"] = joint
    out["faults"] = []
    for size in sizes:
        s = copy.deepcopy(state)
        before = len(s.learned_alarms.raised)
        fault = JointMisalignment(joint, float(size), rail)
        found = None
        for j in range(faulty):
            kk = k + j
            direction, dev, x, rail_edges, rail_dev, _, motion = analyse(lift, twin, kk, up=kk % 2 == 0, faults=(fault,))
            judge(s, kk, direction, dev, x, rail_edges, rail_dev, rule, offsets, layout, motion)
            new = [h for _, h in s.learned_alarms.raised[before:]]
            if found is None and any(abs(h - joint) <= tol for h in new):
                found = j + 1  # and on: the one alarm must stay one over all ``faulty`` trips
        new = [h for _, h in s.learned_alarms.raised[before:]]
        row = {"size_mm": size, "found_after_trips": found, "alarms_raised": len(new),
               "heights_m": [round(h, 3) for h in new],
               "height_error_m": min((abs(h - joint) for h in new), default=None)}
        out["faults"].append(row)
        log(f"    {size:g} mm at {joint:g} m: " + (f"one alarm after {found} trip(s) at {row['heights_m']}"
                                                    if found and len(new) == 1 else
                                                    f"found after {found} trips, alarms at {row['heights_m']}" if found
                                                    else f"not found in {faulty} trips (alarms at {row['heights_m']})"))
    found_sizes = [r["size_mm"] for r in out["faults"] if r["found_after_trips"] is not None and r["alarms_raised"] == 1]
    out["smallest_found_mm"] = min(found_sizes) if found_sizes else None
    return out


def main(argv=None) -> int:
    from liftcore.physics.params import preset_names

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="test-bench", choices=preset_names())
    parser.add_argument("--seeds", default="6,7,8", help="drawn lifts (comma-separated seeds)")
    parser.add_argument("--learn", type=int, default=20, help="learning trips (alternating up and down)")
    parser.add_argument("--healthy", type=int, default=50, help="healthy trips judged after learning")
    parser.add_argument("--faulty", type=int, default=5, help="trips with the misalignment, at most")
    parser.add_argument("--sizes", default="1.0,0.5,0.3,0.2",
                        help="misalignments to try, mm (negative: the rail stands away from the car)")
    parser.add_argument("--rail", default="cabin-right", choices=("cabin-right", "cabin-left"),
                        help="the rail whose joint moves")
    parser.add_argument("--joint", type=int, default=None,
                        help="which joint moves (index from the bottom; default: the seed's)")
    parser.add_argument("--quick", action="store_true", help="one bench lift, 10 healthy trips, 1 mm only")
    parser.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    parser.add_argument("--load-position", choices=("centred", "passengers"), default="centred",
                        help="--http with --mix: each trip's load at the car's centre, or placed as passengers "
                             "stand (one per 75 kg, anywhere on the floor; the upload does not say where)")
    parser.add_argument("--mix", default=None,
                        help="--http: service trips of this mix of patterns instead of the full travel "
                             "(liftcore.physics.trip_patterns, e.g. floor:0.5,full:0.2,relevel:0.1,inspection:0.1,"
                             "interrupted:0.1; 'default' for that one); --faulty then counts crossing trips")
    parser.add_argument("--lift-type", action="store_true",
                        help="with --http: create the installations from a lift type posted from the preset's "
                             "shipped datasheet (POST /api/v1/lift-types), not by the preset's name")
    parser.add_argument("--http", action="store_true",
                        help="through the service's HTTP API (in-process, temporary SQLite database)")
    args = parser.parse_args(argv)
    if args.http:
        return main_http(args)
    if args.quick:
        args.preset, args.seeds, args.healthy, args.sizes = "test-bench", args.seeds.split(",")[0], 10, "1.0"
    seeds = [int(x) for x in str(args.seeds).split(",")]
    sizes = [float(x) for x in args.sizes.split(",")]
    print(f"{args.preset}: drawn lifts {', '.join(map(str, seeds))}; {args.learn} learning + {args.healthy} healthy "
          f"trips, then up to {args.faulty} with a misalignment of {', '.join(f'{s:g}' for s in sizes)} mm", flush=True)
    rows = [evaluate_lift(args.preset, seed, args.learn, args.healthy, args.faulty, sizes,
                          log=lambda m: print(m, flush=True), rail=args.rail, joint_index=args.joint)
            for seed in seeds]
    print(f"\n{'seed':>4s} {'false alarms: learned / absolute':>33s} {'1 mm found after':>17s} {'smallest found':>15s}")
    for r in rows:
        one = next((f for f in r["faults"] if f["size_mm"] == 1.0), None)
        print(f"{r['seed']:4d} {r['false_alarms']['learned_baseline']:>20d} / {r['false_alarms']['absolute_rule']:<10d} "
              f"{'' if one is None else (str(one['found_after_trips']) + ' trips' if one['found_after_trips'] else 'not found'):>17s} "
              f"{'' if r['smallest_found_mm'] is None else format(r['smallest_found_mm'], 'g') + ' mm':>15s}")
    if args.json:
        Path(args.json).write_text(json.dumps({"preset": args.preset, "rows": rows}, indent=2, default=float))
    return 0


def main_http(args) -> int:
    from liftcore.physics import trip_patterns
    from tests.app.real_lifts import Service, run_lift

    mix = None if args.mix is None else trip_patterns.parse_mix(None if args.mix == "default" else args.mix)
    if args.load_position == "passengers" and mix is None:
        print("--load-position passengers places the loads of a mix's trips: give --mix", file=sys.stderr)
        return 2

    if args.quick:
        args.preset, args.seeds, args.healthy, args.sizes = "test-bench", str(args.seeds).split(",")[0], 10, "1.0"
    seeds = [int(x) for x in str(args.seeds).split(",")]
    sizes = [float(x) for x in args.sizes.split(",")]
    print(f"{args.preset}{' (as a posted lift type)' if args.lift_type else ''} through the HTTP API: drawn lifts {', '.join(map(str, seeds))}; {args.learn} learning + "
          f"{args.healthy} healthy trips, then up to {args.faulty} with a misalignment of "
          f"{', '.join(f'{s:g}' for s in sizes)} mm", flush=True)
    rows = []
    for seed in seeds:
        service, forks = Service(), []

        def fork():
            forks.append(service.fork())
            return forks[-1].api

        t0 = time.perf_counter()
        try:
            run = run_lift(service.api, args.preset, seed, learn=args.learn, healthy=args.healthy, faulty=args.faulty,
                           mix=mix, passengers=args.load_position == "passengers",
                           rail=args.rail, joint_index=args.joint,
                           sizes=sizes, fork=fork, log=lambda m: print(m, flush=True),
                           via_lift_type=args.lift_type)
        finally:
            for f in forks:
                f.close()
            service.close()
        rows.append({**run.to_dict(), "seconds": time.perf_counter() - t0})
        if args.json:  # after each lift: a run cut short keeps what finished
            Path(args.json).write_text(json.dumps({"preset": args.preset, "http": True, "lift_type": args.lift_type, "rows": rows}, indent=2,
                                                  default=float))
    print(f"\n{'seed':>4s} {'false alarms: learned / absolute':>33s} {'1 mm: trips, alarms, error':>27s} "
          f"{'smallest found (one alarm)':>27s}")
    for r in rows:
        one = next((f for f in r["faults"] if f["size_mm"] == 1.0), None)
        fa = r["false_alarms"]
        one_s = "" if one is None else (f"{one['found_after_trips']}, {one['alarms_raised']}, {one['height_error_m']} m"
                                        if one["found_after_trips"] else "not found")
        print(f"{r['seed']:4d} {fa['learned_baseline']:>20d} / {fa.get('absolute_rule', '-')!s:<10s} {one_s:>27s} "
              f"{'' if r['smallest_found_mm'] is None else format(r['smallest_found_mm'], 'g') + ' mm':>27s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
