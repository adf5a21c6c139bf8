"""``liftmon`` command line: the domain commands (simulate, estimate, study, fmu, calibrate, whatif,
warmup).

The service commands (serve, worker, upload, ...) live in ``app.cli``, which composes these with its
own; ``liftcore`` never imports ``app``. Wrong arguments exit with status 2 and a message naming
the argument.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Callable, Sequence

import numpy as np


class CommandError(Exception):
    """A usage error detected after parsing (bad value combination); exit status 2."""


def _load_offset(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres (e.g. 0.1,0), got {text!r}") from None
    return x, y


def _fault(text: str):
    from liftcore.physics.rails import parse_fault
    try:
        return parse_fault(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def _non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


# --- simulate ---------------------------------------------------------------------------------------

def _cruise(result, fraction: float = 0.9) -> np.ndarray:
    v = np.abs(result.outputs["v_cabin"])
    return v > fraction * v.max() if v.max() > 0 else np.zeros(v.size, bool)


def trip_summary(result, healthy=None) -> dict:
    """Duration, peak speed, friction ranges and where the cabin friction changes most.

    With ``healthy`` (the same trip on fault-free rails) the change is measured against it; else
    against the median friction at cruise speed.
    """
    o = result.outputs
    fric = o["f_fric_cabin"]
    moving = np.abs(o["v_cabin"]) > 0.2 * np.abs(o["v_cabin"]).max()
    if healthy is not None:
        change = fric - healthy.outputs["f_fric_cabin"]
        reference = "fault-free twin"
    else:
        cruise = _cruise(result)
        change = fric - (np.median(fric[cruise]) if cruise.any() else 0.0)
        reference = "median at cruise speed"
    k = int(np.argmax(np.abs(change) * moving))
    return {
        "preset": result.params.name,
        "duration_s": float(result.t[-1]),
        "samples": int(result.t.size),
        "rate_hz": result.rate_hz,
        "internal_rate_hz": result.internal_rate_hz,
        "from_height_m": float(o["z_cabin"][0]),
        "to_height_m": float(o["z_cabin"][-1]),
        "peak_speed_m_s": float(np.abs(o["v_cabin"]).max()),
        "cabin_friction_range_n": [float(fric[moving].min()), float(fric[moving].max())],
        "cw_friction_range_n": [float(o["f_fric_cw"][moving].min()), float(o["f_fric_cw"][moving].max())],
        "rope_tension_cabin_range_n": [float(o["f_rope_cabin"].min()), float(o["f_rope_cabin"].max())],
        "largest_friction_change_n": float(change[k]),
        "largest_friction_change_height_m": float(o["z_cabin"][k]),
        "friction_change_reference": reference,
    }


def _print_summary(s: dict, out_path: str) -> None:
    lines = [
        f"trip on {s['preset']}: {s['from_height_m']:.3f} m -> {s['to_height_m']:.3f} m, written to {out_path}",
        f"  duration            {s['duration_s']:.3f} s ({s['samples']} samples at {s['rate_hz']:g} Hz, "
        f"internal {s['internal_rate_hz']:g} Hz)",
        f"  peak speed          {s['peak_speed_m_s']:.3f} m/s",
        f"  cabin friction      {s['cabin_friction_range_n'][0]:.2f} .. {s['cabin_friction_range_n'][1]:.2f} N (while moving)",
        f"  cw friction         {s['cw_friction_range_n'][0]:.2f} .. {s['cw_friction_range_n'][1]:.2f} N (while moving)",
        f"  cabin rope tension  {s['rope_tension_cabin_range_n'][0]:.1f} .. {s['rope_tension_cabin_range_n'][1]:.1f} N",
        f"  largest friction change {s['largest_friction_change_n']:+.2f} N at height "
        f"{s['largest_friction_change_height_m']:.3f} m (vs {s['friction_change_reference']})",
    ]
    print("\n".join(lines))


def cmd_simulate(args: argparse.Namespace) -> int:
    from liftcore.physics import sensors
    from liftcore.physics import twin
    from liftcore.io import write_trip
    from liftcore.physics.params import preset
    from liftcore.physics.rails import RailSet

    if not (args.output.endswith(".parquet") or args.output.endswith(".csv")):
        raise CommandError(f"-o/--output must end in .parquet or .csv, got {args.output!r}")
    params = preset(args.preset)
    faults = list(args.fault or [])
    try:
        rails = RailSet.for_lift(params, faults)
        result = twin.simulate_trip(params, args.from_height, args.to_height, load_kg=args.load,
                                    load_offset=args.load_offset, rails=rails, rate_hz=args.rate)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    healthy = None
    if faults:
        healthy = twin.simulate_trip(params, args.from_height, args.to_height, load_kg=args.load,
                                     load_offset=args.load_offset, rate_hz=args.rate)
    noise = sensors.default_noise(params.name).scaled(args.noise_scale)
    log = sensors.trip_log(result, trip_id=args.trip_id, mode=args.mode, noise=noise, seed=args.seed,
                           faults=faults)
    write_trip(log, args.output)
    _print_summary(trip_summary(result, healthy), args.output)
    return 0


# --- estimate ---------------------------------------------------------------------------------------

#: est_* columns written by ``liftmon estimate``: column -> (source, name); source "state" or "output".
ESTIMATE_COLUMNS = {
    "est_f_fric_cabin": ("state", "f_fric_c"),
    "est_f_fric_cw": ("state", "f_fric_cw"),
    "est_torque": ("state", "tau"),
    "est_z_cabin": ("state", "z_c"),
    "est_v_cabin": ("state", "dz_c"),
    "est_z_cw": ("state", "z_cw"),
}
#: est_* column -> the true_* column it is compared with
TRUTH_OF = {
    "est_f_fric_cabin": "true_f_fric_cabin", "est_f_fric_cw": "true_f_fric_cw",
    "est_z_cabin": "true_z_cabin", "est_v_cabin": "true_v_cabin", "est_z_cw": "true_z_cw",
}


def estimate_columns(res, twin_result) -> dict[str, np.ndarray]:
    """The est_* columns of an EKF run (and the twin's prediction of the cabin friction)."""
    cols: dict[str, np.ndarray] = {}
    for col, (_, state) in ESTIMATE_COLUMNS.items():
        if state in res.model.state_names:
            cols[col] = res.estimate(state)
            cols[col.replace("est_", "est_std_", 1)] = np.sqrt(np.maximum(res.variance(state), 0.0))
    if "est_f_fric_cw" not in cols and "f_fric_cw" in res.inputs:
        cols["est_f_fric_cw"] = res.inputs["f_fric_cw"]  # the virtual input the filter used
    if twin_result is not None:
        cols["est_twin_f_fric_cabin"] = twin_result.outputs["f_fric_cabin"]
        cols["est_twin_f_fric_cw"] = twin_result.outputs["f_fric_cw"]
    return cols


def estimate_summary(log, res, cols: dict[str, np.ndarray], runtime_s: float) -> dict:
    v = cols.get("est_v_cabin")
    moving = np.abs(v) > 0.05 * np.abs(v).max() if v is not None else np.ones(log.n_rows, bool)
    summary: dict = {
        "trip_id": log.meta.trip_id,
        "model": res.model.name,
        "groups": "".join(sorted(res.model.groups)),
        "states": list(res.model.state_names),
        "sensors": res.sensor_set,
        "channels": list(res.channels),
        "samples": log.n_rows,
        "rate_hz": log.meta.rate_hz,
        "ekf_seconds": runtime_s,
        "us_per_step": 1e6 * runtime_s / max(1, log.n_rows - 1),
        "nis_mean": float(np.mean(res.nis[1:])) if log.n_rows > 1 else None,
        "rmse": {},
    }
    for est, true in TRUTH_OF.items():
        if est in cols and log.has(true):
            err = cols[est][moving] - np.asarray(log[true])[moving]
            truth = np.asarray(log[true])[moving]
            summary["rmse"][est.removeprefix("est_")] = {
                "rmse": float(np.sqrt(np.mean(err ** 2))),
                "relative_to_peak_to_peak": float(np.sqrt(np.mean(err ** 2)) / max(np.ptp(truth), 1e-12)),
            }
    if "est_twin_f_fric_cabin" in cols and "est_f_fric_cabin" in cols and "est_z_cabin" in cols:
        dev = (cols["est_f_fric_cabin"] - cols["est_twin_f_fric_cabin"]) * moving
        k = int(np.argmax(np.abs(dev)))
        summary["kpi"] = {
            "rms_deviation_n": float(np.sqrt(np.mean(dev[moving] ** 2))),
            "max_deviation_n": float(dev[k]),
            "max_deviation_height_m": float(cols["est_z_cabin"][k]),
        }
    return summary


def cmd_estimate(args: argparse.Namespace) -> int:
    import json
    import time

    from liftcore.estimation import ekf as estimation
    from liftcore.io import TripLogError, load_trip, write_trip
    from liftcore.estimation.family import ModelError
    from liftcore.physics.params import preset

    try:
        log = load_trip(args.trip)
    except (TripLogError, OSError) as exc:
        raise CommandError(f"cannot use trip log {args.trip!r}: {exc}") from None
    params = preset(args.preset)
    twin_info = None
    try:
        if getattr(args, "twin", None):
            params, log, twin_result, twin_info = _installation_twin_run(args.twin, args.preset, log)
        else:
            twin_result = estimation.twin_for_log(log, params)
        t0 = time.perf_counter()
        res = estimation.run_ekf(args.model, args.sensors, log, params, twin_result=twin_result,
                                 cw_friction=args.cw_friction)
        runtime = time.perf_counter() - t0
    except (ModelError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    cols = estimate_columns(res, twin_result)
    if args.output:
        write_trip(log.with_columns(cols), args.output)
    summary = estimate_summary(log, res, cols, runtime)
    if twin_info is not None:
        summary["twin"] = twin_info
    if args.output:
        summary["output"] = args.output
    json.dump(summary, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


# --- study ------------------------------------------------------------------------------------------

#: The default condition of ``liftmon study``. The realistic condition (a real lift never matches
#: its model) aggregated over drawn lifts would be the better default if its findings did not depend
#: on which lifts were drawn; measured, they do (README, "Study conditions"): seeds 1-3 and 4-6 disagree
#: on findings 1, 2, 4 and 5 and on the first choice. So the default stays the exact-parameter study,
#: deterministic and comparable run to run, and the lifts are asked for explicitly.
DEFAULT_MISMATCH = "none"
DEFAULT_SEEDS: tuple[int, ...] = ()
DEFAULT_HELP = ("none, the exact-parameter study: the median over drawn lifts still changes its findings "
                "and first choice with the seed set, see README 'Study conditions'")


def _seeds(text: str) -> list[int]:
    """``N`` (seeds 1..N), ``K,L,...`` or ``K-L``."""
    try:
        text = text.strip()
        if "," in text:
            seeds = [int(v) for v in text.split(",") if v.strip()]
        elif "-" in text[1:]:
            a, b = text.split("-", 1)
            seeds = list(range(int(a), int(b) + 1))
        else:
            seeds = list(range(1, int(text) + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N, K,L,... or K-L, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct seeds, at least one, got {text!r}")
    return seeds


def cmd_study(args: argparse.Namespace) -> int:
    from liftcore.estimation.family import ModelError
    from liftcore.progress import Progress
    from liftcore.physics.mismatch import Mismatch
    from liftcore.study.selection import StudyCondition, run_study

    bar: list[Progress] = []

    def progress(done: int, total: int, note: str) -> None:
        if not bar:
            bar.append(Progress(total, "study"))
            bar[0].advance(done, note)
        else:
            bar[0].advance(done - bar[0].done, note)

    split = (lambda text: [v.strip() for v in text.split(",") if v.strip()] if text else None)
    try:
        spec = args.mismatch if args.mismatch is not None else DEFAULT_MISMATCH
        mismatch = Mismatch.parse(spec, seed=args.mismatch_seed or 1, groups=args.mismatch_groups)
        seeds = None
        if args.mismatch_seeds is not None and args.mismatch_seed is not None:
            raise ValueError("give --mismatch-seed (one lift) or --mismatch-seeds (several), not both")
        if args.mismatch_seeds is not None:
            if not mismatch.active:
                raise ValueError("--mismatch-seeds needs a model mismatch (--mismatch nominal or a scale > 0)")
            seeds = args.mismatch_seeds
        elif args.mismatch_seed is None and args.mismatch is None and mismatch.active:
            seeds = list(DEFAULT_SEEDS)  # the default: the median of several drawn lifts
        condition = StudyCondition(args.preset, frame=args.frame, mismatch=mismatch)
        results = run_study(condition, args.out, models=split(args.models), sensors=split(args.sensors),
                            n_trips=args.trips, jobs=args.jobs, q0_basis=args.q0, seeds=seeds,
                            progress=progress)
    except (ModelError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    finally:
        if bar:
            bar[0].close()
    top = results["recommendation"][:3]
    print(f"study of {len(results['pairs'])} pairs in {results['seconds']:.0f} s ({results['condition']['label']}): "
          f"{args.out}/results.json, {args.out}/report.html")
    for r in top:
        print(f"  {r['rank']}. {r['model']} ({r['groups']}) + {r['sensors']}: {'; '.join(r['reasons'][:2])}")
    return 0


def cmd_fmu(args: argparse.Namespace) -> int:
    from liftcore.fmi.export import FMUError, export_fmu

    if not args.output.endswith(".fmu"):
        raise CommandError(f"-o/--output must end in .fmu, got {args.output!r}")
    try:
        res = export_fmu(args.output, model=args.model, preset_name=args.preset,
                         start_height=args.start_height, load_kg=args.load, load_offset=args.load_offset,
                         faults=list(args.fault or []))
    except FMUError as exc:  # the environment (compiler, headers, platform), not the arguments
        print(f"liftmon fmu: error: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    print(f"wrote {res.path}: FMI 2.0 Model Exchange FMU {res.identifier} ({res.n_states} states, "
          f"{res.n_parameters} model parameters), at rest at {res.start_height:g} m")
    print(f"  inputs   {', '.join(res.inputs) or '-'}")
    print(f"  outputs  {', '.join(res.outputs)}")
    return 0


def cmd_study_compare(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from liftcore.study.report import comparison_report
    from liftcore.study.selection import compare_studies

    studies = []
    for d in args.studies:
        f = Path(d) / "results.json"
        if not f.exists():
            raise CommandError(f"{d} has no results.json (run liftmon study --out {d} first)")
        studies.append(json.loads(f.read_text()))
    comparison = compare_studies(studies)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "comparison.json").write_text(json.dumps(comparison, indent=1))
    (out / "comparison.html").write_text(comparison_report(comparison))
    for f in comparison["findings"]:
        print(f"({f['id']}) " + " | ".join(c["reproduced"] for c in f["conditions"]))
    print(f"{out}/comparison.json, {out}/comparison.html")
    return 0


def cmd_warmup(args: argparse.Namespace) -> int:
    import time

    from liftcore.estimation import ekf as estimation
    t0 = time.perf_counter()
    estimation.warmup()
    print(f"twin and estimation model x5np ready in {time.perf_counter() - t0:.1f} s "
          f"(generated code and numba cache reused by later runs)")
    return 0


# --- calibration, the installation's twin, what-if --------------------------------------------------

def _installation_twin_run(path: str, preset_name: str, log):
    """(params, log, twin run, summary) of a trip against the installation's twin in ``path``: a
    missing or weighing-device load is replaced by the holding-torque estimate first."""
    from liftcore import calibration as cal
    from liftcore.estimation.ekf import start_height
    from liftcore.physics import twin as _twin

    try:
        twin = cal.Twin.load(path)
    except cal.CalibrationError as exc:
        raise CommandError(str(exc)) from None
    if twin.preset != preset_name:
        raise CommandError(f"--twin {path} is a twin of preset {twin.preset!r}, not --preset {preset_name!r}")
    if not twin.active:
        raise CommandError(f"--twin {path}: its calibration was not activated ("
                           + "; ".join(twin.calibration["verdict"]["reasons"]) + ")")
    info: dict = {"file": path, "created": (twin.calibration or {}).get("created"),
                  "channel_gains": dict(twin.channel_gains)}
    log = twin.corrected(log)
    if cal.load_needs_estimate(log):
        try:
            est = cal.estimate_load(log, twin)
        except cal.CalibrationError as exc:
            raise CommandError(str(exc)) from None
        log = cal.with_estimated_load(log, est)
        info["load_estimate"] = est.to_dict()
    params = twin.params()
    offset = tuple(log.meta.extra.get("load_offset") or (0.0, 0.0))
    result = _twin.run(params, np.asarray(log["w_ref"]), log.meta.rate_hz, start_height(log),
                       load_kg=log.meta.load_kg or 0.0, load_offset=(float(offset[0]), float(offset[1])),
                       rails=twin.rails())
    return params, log, result, info


def calibration_text(twin) -> str:
    """The fit of ``liftmon calibrate`` as text: mu_eq per rail and segment, the drive, fit, verdict."""
    rec = twin.calibration
    cab, drive = rec["cabin"], rec["drive"]

    def pm(est, fmt=".4f"):
        if not est:
            return "-"
        std = est.get("std")
        std_fmt = fmt if fmt == ".4f" else ".2g"
        return (f"{est['value']:{fmt}} +- {std:{std_fmt}}" if std is not None
                else f"{est['value']:{fmt}} (not identified)")

    lines = [f"calibration of a {twin.preset} twin from {len(rec['source_trips'])} trip(s): "
             + ", ".join(f"{t['trip_id']} ({t['load_kg']:g} kg, {t['directions']}, {t['travel_m']:.2f} m)"
                         for t in rec["source_trips"])]
    lines.append("cabin rails, mu_eq per segment (bottom first):")
    for row in cab.get("segments") or []:
        if not row["passed"]:
            lines.append(f"  segment {row['segment']}: not passed (slid {row['cover_m']:.2f} m), keeps "
                         f"{twin.mu['cabin-left'][row['segment']]:.4f}")
            continue
        split = "" if row["separable"] else "  (left/right not separable: both get the mean)"
        lines.append(f"  segment {row['segment']}: cabin-left {pm(row['cabin-left'])}  "
                     f"cabin-right {pm(row['cabin-right'])}{split}")
    lines.append("counterweight rails, mu_eq per segment (mean of cw-left and cw-right):")
    for row in drive.get("cw_segments") or []:
        lines.append(f"  segment {row['segment']}: {pm(row['mean'])}")
    lines.append("drive and masses:")
    for key, label, fmt in (("torque_per_logged_ampere", "torque per logged ampere (N m/A)", ".5g"),
                            ("bearing_damping", "bearing damping (N m s/rad)", ".4g"),
                            ("total_inertia", "inertia at the sheave J_r + m_cw r^2 (kg m^2)", ".4g"),
                            ("rotor_inertia", "rotor inertia (kg m^2)", ".4g"),
                            ("counterweight_effective_mass", "counterweight effective mass (kg)", ".5g"),
                            ("constant_torque", "constant torque C (N m)", ".5g")):
        lines.append(f"  {label}: {pm(drive.get(key), fmt)}")
    volt = drive.get("voltage") or {}
    for key, label, fmt in (("resistance", "stator resistance, logged amperes (Ohm)", ".4g"),
                            ("inductance_q", "q inductance, logged amperes (H)", ".4g"),
                            ("voltage_scale", "scale of the logged voltages", ".5f")):
        if volt.get(key):
            lines.append(f"  {label}: {pm(volt.get(key), fmt)}")
    lines.append(f"  tension cell gain: {pm(cab.get('tension_gain'), '.5f')}")
    lines.append(f"  cabin mass (kg): {pm(cab.get('cabin_mass'), '.5g')}")
    fit = cab.get("fit") or {}
    if fit:
        lines.append(f"fit: cabin force balance rms {fit['rms_N']:.3g} N (R^2 {fit['r2']:.6f}, "
                     f"{fit['samples']} samples); sheave torque balance rms {drive['fit']['rms_Nm']:.3g} N m "
                     f"(R^2 {drive['fit']['r2']:.6f})")
    ver = rec["verdict"]
    lines.append("verdict: " + ("activated" if ver["activate"] else "NOT activated"))
    lines += [f"  - {r}" for r in ver["reasons"]]
    return "\n".join(lines)


def cmd_calibrate(args: argparse.Namespace) -> int:
    import json

    from liftcore import calibration as cal
    from liftcore.io import TripLogError, load_trip

    logs = []
    for path in args.trips:
        try:
            logs.append(load_trip(path))
        except (TripLogError, OSError) as exc:
            raise CommandError(f"cannot use trip log {path!r}: {exc}") from None
    try:
        prior = cal.Twin.load(args.twin) if args.twin else None
        twin = cal.calibrate(logs, args.preset, prior=prior)
    except cal.CalibrationError as exc:
        raise CommandError(str(exc)) from None
    active = twin.calibration["verdict"]["activate"]
    if active:
        twin.save(args.output)
    if args.json:
        json.dump({**twin.to_dict(), "output": args.output if active else None}, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(calibration_text(twin))
        print(f"wrote {args.output}" if active else f"{args.output} not written: the fit is not activated")
    return 0 if active else 1


def cmd_whatif(args: argparse.Namespace) -> int:
    import json

    from liftcore import calibration as cal

    try:
        twin = cal.Twin.load(args.twin)
        actions = [cal.parse_action(a) for a in args.action]
        result = cal.whatif(twin, actions, extra_faults=args.fault or (), load_kg=args.load)
    except (cal.CalibrationError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    edges = result["bin_edges_m"]
    print(f"what-if on the {twin.preset} twin at {args.load:g} kg: " + ", ".join(args.action))
    for direction, d in result["directions"].items():
        print(f"{direction}: predicted cabin friction (N) per height bin, before -> after (change)")
        for k, (b, a, c) in enumerate(zip(d["before_N"], d["after_N"], d["change_N"])):
            if b is None:
                continue
            print(f"  {edges[k]:7.2f}-{edges[k + 1]:<7.2f} m  {b:9.2f} -> {a:9.2f}  ({c:+.2f})")
        if d["max_change_N"] is not None:
            print(f"  largest change {d['max_change_N']:+.2f} N at {d['max_change_height_m']:.2f} m, "
                  f"rms {d['rms_change_N']:.2f} N")
    return 0


def register_calibration(sub: argparse._SubParsersAction) -> None:
    """``liftmon calibrate`` and ``liftmon whatif``."""
    from liftcore.physics.params import PRESETS

    c = sub.add_parser("calibrate", help="calibrate an installation's twin from commissioning trips",
                       description="Fit mu_eq per rail segment, the drive's torque scale and losses, the "
                                   "tension cell's gain and the masses from commissioning trips (rope "
                                   "tension, cabin acceleration and position; known loads; both "
                                   "directions). Prints the fit with uncertainties and a verdict; writes "
                                   "the twin only when the fit is activated (exit status 1 otherwise).")
    c.add_argument("trips", nargs="+", metavar="TRIPS", help="commissioning trip logs (.parquet, .csv, .json)")
    c.add_argument("--preset", required=True, choices=sorted(PRESETS))
    c.add_argument("--twin", metavar="TWIN.json", help="prior twin (default: the preset)")
    c.add_argument("-o", "--output", required=True, metavar="TWIN.json", help="the calibrated twin")
    c.add_argument("--json", action="store_true", help="print the twin and its fit as JSON")
    c.set_defaults(func=cmd_calibrate)

    w = sub.add_parser("whatif", help="predict a maintenance action's effect on the friction profile",
                       description="Simulate maintenance actions on the installation's twin and print "
                                   "the predicted cabin friction against height, before and after, per "
                                   "direction.")
    w.add_argument("--twin", required=True, metavar="TWIN.json", help="the installation's twin")
    w.add_argument("--action", required=True, action="append", metavar="ACTION",
                   help="repeatable: realign:HEIGHT[:RAIL] (remove the misalignment of that joint) or "
                        "mu:RAIL:SEGMENT:VALUE (a segment's new mu_eq; segment 0 is the bottom one)")
    w.add_argument("--fault", type=_fault, action="append", metavar="SPEC",
                   help="a fault the twin does not hold yet (e.g. the KPI's diagnosis), as for simulate")
    w.add_argument("--load", type=_non_negative, default=0.0, metavar="KG", help="cabin load (kg)")
    w.add_argument("--json", action="store_true", help="print the result as JSON")
    w.set_defaults(func=cmd_whatif)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the domain commands to a ``liftmon`` sub-parser set."""
    from liftcore.physics.params import PRESETS

    s = sub.add_parser("simulate", help="simulate one trip with the digital twin and write its log",
                       description="Simulate one trip and write a trip log with every sensor channel "
                                   "and the true_* ground truth; print a one-screen summary.")
    s.add_argument("--preset", required=True, choices=sorted(PRESETS))
    s.add_argument("--from-height", type=float, required=True, metavar="H0",
                   help="start height of the cabin guide reference point (m)")
    s.add_argument("--to-height", type=float, required=True, metavar="H1", help="end height (m)")
    s.add_argument("--load", type=_non_negative, default=0.0, metavar="KG", help="cabin load (kg)")
    s.add_argument("--load-offset", type=_load_offset, default=(0.0, 0.0), metavar="X,Y",
                   help="load position on the car floor from its centre (m)")
    s.add_argument("--fault", type=_fault, action="append", metavar="SPEC",
                   help="rail fault, repeatable: joint:HEIGHT:OFFSET_MM[:RAIL], "
                        "bump:HEIGHT:HEIGHT_MM[:RAIL], narrowing:START:END:DEPTH_MM[:RAIL]; "
                        "RAIL is cabin-left, cabin-right (default), cw-left or cw-right")
    s.add_argument("--rate", type=_positive, default=1000.0, metavar="HZ", help="log rate (Hz)")
    s.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the sensor noise")
    s.add_argument("--noise-scale", type=_non_negative, default=1.0, metavar="F",
                   help="multiply every sensor's noise (0: noise-free)")
    s.add_argument("--mode", choices=("commissioning", "service"), default="commissioning",
                   help="service logs carry only encoder and drive channels")
    s.add_argument("--trip-id", default="sim-0001", help="trip id recorded in the log's metadata")
    s.add_argument("-o", "--output", required=True, metavar="OUT", help="OUT.parquet or OUT.csv")
    s.set_defaults(func=cmd_simulate)

    e = sub.add_parser("estimate", help="estimate a trip's guide friction with the twin and an EKF",
                       description="Run the twin with the trip's inputs (virtual inputs), run the EKF "
                                   "of an estimation model with a sensor set, write est_* columns and "
                                   "print a JSON summary (with RMSE against true_* columns if present).")
    e.add_argument("trip", metavar="TRIP", help="trip log (.parquet, .csv or .json)")
    e.add_argument("--preset", required=True, choices=sorted(PRESETS))
    e.add_argument("--model", default="x5np", help="catalogue model (x1..x13, x5np) or groups, e.g. abefg")
    e.add_argument("--sensors", default="y6", help="sensor set y1..y18")
    e.add_argument("--cw-friction", choices=("twin", "estimate", "zero"), default="twin",
                   help="counterweight friction: the twin's prediction (virtual input), estimated, or zero")
    e.add_argument("-o", "--output", metavar="OUT", help="write the log with est_* columns (.parquet/.csv)")
    e.add_argument("--twin", metavar="TWIN.json",
                   help="the installation's calibrated twin (liftmon calibrate) instead of the bare preset")
    e.set_defaults(func=cmd_estimate)

    st = sub.add_parser("study", help="model-sensor selection study (the paper's Figure 6)",
                        description="Evaluate every applicable (model, sensor set) pair on synthetic "
                                    "trips: PBH condition, RMSE of the unknown inputs, covariance "
                                    "growth; write DIR/results.json and DIR/report.html. Resumable.")
    st.add_argument("--preset", required=True, choices=sorted(PRESETS))
    st.add_argument("--models", help="comma-separated catalogue models (default: all)")
    st.add_argument("--sensors", help="comma-separated sensor sets (default: y1..y18)")
    st.add_argument("--trips", type=int, default=4, metavar="N", help="synthetic trips per pair")
    st.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N", help="worker processes")
    st.add_argument("--out", required=True, metavar="DIR", help="output directory (resumes if it exists)")
    st.add_argument("--q0", choices=("magnitude", "engineered"), default="engineered",
                    help="Q0 of the automatic tuning: process noise on the unknown inputs (default), "
                         "or the paper's 1 %% of each state's magnitude (see liftcore.estimation.tuning)")
    st.add_argument("--mismatch", default=None, metavar="none|nominal|SCALE",
                    help="model mismatch: the synthetic lift's parameters and sensor calibration differ "
                         "from the estimator's by seeded draws within documented tolerances "
                         "(liftcore.physics.mismatch; nominal = scale 1); none: the estimator is exact "
                         f"(default: {DEFAULT_HELP})")
    st.add_argument("--mismatch-seed", type=int, default=None, metavar="N",
                    help="seed of the mismatch draw: one lift (an anecdote; see --mismatch-seeds)")
    st.add_argument("--mismatch-seeds", type=_seeds, default=None, metavar="N|K,L,...|K-L",
                    help="several drawn lifts: N (seeds 1..N), a list or a range; the study runs on each "
                         "and reports per pair the median over the lifts (with min/max), a pair flagged "
                         "if flagged on a majority; findings and recommendation from the median")
    st.add_argument("--mismatch-groups", metavar="G,...",
                    help="only these tolerance groups (masses, rope, support, drive, controller, sensors)")
    st.add_argument("--frame", choices=("as-built", "stiff"), default="as-built",
                    help="machine frame: the preset's, or 20x stiffer supports (same damping ratios)")
    st.set_defaults(func=cmd_study)

    f = sub.add_parser("fmu", help="export the twin (or a family model) as an FMI 2.0 Model Exchange FMU",
                       description="Generate C code from the model's equations, compile it with the "
                                   "system C compiler and write an FMI 2.0 Model Exchange FMU whose "
                                   "states start at rest at the start height.")
    f.add_argument("--preset", required=True, choices=sorted(PRESETS))
    f.add_argument("--model", default="twin",
                   help="twin (default), a catalogue model with groups a and e (x1, x5, x5np) or groups, e.g. abefg")
    f.add_argument("--start-height", type=float, metavar="H",
                   help="cabin height of the start equilibrium (m; default: the bottom landing)")
    f.add_argument("--load", type=_non_negative, default=0.0, metavar="KG", help="cabin load (kg)")
    f.add_argument("--load-offset", type=_load_offset, default=(0.0, 0.0), metavar="X,Y",
                   help="load position on the car floor from its centre (m)")
    f.add_argument("--fault", type=_fault, action="append", metavar="SPEC",
                   help="rail fault (start values of the FMU's fault table), repeatable; as for simulate")
    f.add_argument("-o", "--output", required=True, metavar="OUT", help="OUT.fmu")
    f.set_defaults(func=cmd_fmu)

    sc = sub.add_parser("study-compare", help="the paper's findings across several studies' conditions",
                        description="Read DIR/results.json of several studies (e.g. without and with model "
                                    "mismatch) and tabulate, per paper finding, whether each reproduces it.")
    sc.add_argument("studies", nargs="+", metavar="DIR", help="study output directories")
    sc.add_argument("--out", required=True, metavar="DIR", help="writes DIR/comparison.json and comparison.html")
    sc.set_defaults(func=cmd_study_compare)

    register_calibration(sub)

    w = sub.add_parser("warmup", help="generate and compile the twin and the default estimation model (numba cache)")
    w.set_defaults(func=cmd_warmup)


def build_parser(extra: Sequence[Callable[[argparse._SubParsersAction], None]] = ()) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="liftmon", description="Guide-rail condition monitoring for lift fleets.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    register(sub)
    for reg in extra:
        reg(sub)
    return parser


def run(argv: Sequence[str] | None, parser: argparse.ArgumentParser) -> int:
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CommandError as exc:
        parser.exit(2, f"liftmon {args.command}: error: {exc}\n")
    except KeyboardInterrupt:
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    return run(argv, build_parser())


if __name__ == "__main__":
    sys.exit(main())
