"""``liftmon`` command line: the domain commands (simulate, estimate, study, study-compare, fmu, calibrate,
whatif, warmup, schema). They parse arguments and call the library (summaries: :mod:`liftcore.summary`).

The service commands (serve, worker, upload, ...) live in ``app.cli``, which composes these with its
own; ``liftcore`` never imports ``app``. Wrong arguments exit with status 2 and a message naming
the argument.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Callable, Sequence

from liftcore import __version__
from liftcore.summary import estimate_columns, estimate_summary, format_trip_summary, trip_summary


class CommandError(Exception):
    """A usage error detected after parsing (bad value combination); exit status 2."""


def _print_json(obj: Any) -> None:
    """A command's result as JSON on stdout (``--json``); numpy scalars as numbers."""
    json.dump(obj, sys.stdout, indent=2, default=float)
    sys.stdout.write("\n")


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help with each option's default appended where the help does not already say it
    (``None``/``False`` defaults mean "not given" and are not shown)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        given = not (action.default is None or action.default is False or action.default == argparse.SUPPRESS)
        if given and action.option_strings and "default" not in text:
            text += " (default: %(default)s)"
        return text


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

def cmd_simulate(args: argparse.Namespace) -> int:
    from liftcore.physics import sensors, twin
    from liftcore.physics.params import preset
    from liftcore.physics.rails import RailSet
    from liftcore.trip.codecs import write_trip

    if not (args.output.endswith(".parquet") or args.output.endswith(".csv")):
        raise CommandError(f"-o/--output must end in .parquet or .csv, got {args.output!r}")
    params = preset(args.preset)
    faults = list(args.fault or [])
    if args.twin_fmu:
        if faults:
            raise CommandError("--fault cannot be combined with --twin-fmu: an FMU's rail faults are its own")
        result = _fmu_trip(args, params)
    else:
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
    summary = trip_summary(result, healthy)
    if args.json:
        _print_json({**summary, "output": args.output})
    else:
        print(format_trip_summary(summary, args.output))
    return 0


def _check_twin_fmu_mapping(args, needed) -> None:
    """``--twin-fmu FMU --mapping M``: the FMU opens and its mapping binds the outputs ``needed``
    (else a usage error). Reads its archive and XML only; no code of the FMU runs here."""
    from liftcore.fmi.importer import FMUImportError, FMUTwin

    try:
        ft = FMUTwin(args.twin_fmu, args.mapping)
    except FMUImportError as exc:
        raise CommandError(f"--twin-fmu: {exc}") from None
    with ft:
        missing = ft.missing_outputs(needed)
    if missing:
        raise CommandError(f"--twin-fmu: the FMU (with mapping {ft.mapping.source}) gives no {', '.join(missing)}; "
                           f"map them in --mapping")


def _fmu_trip(args, params):
    """One trip of ``liftmon simulate`` with the FMU as the twin."""
    from liftcore.fmi import importer, sandbox
    from liftcore.physics import sensors, twin

    channels = sensors.SERVICE_CHANNELS + (sensors.COMMISSIONING_CHANNELS if args.mode == "commissioning" else ())
    needed = tuple(dict.fromkeys((*channels, *sensors.TRUTH.values(), "v_cabin", "f_fric_cabin", "f_fric_cw")))
    try:
        w_ref = twin.speed_reference(params, args.from_height, args.to_height, args.rate)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    _check_twin_fmu_mapping(args, needed)
    try:  # the FMU's code runs in the sandbox
        res = importer.run_isolated(args.twin_fmu, args.mapping, {"w_ref": w_ref}, args.rate, load_kg=args.load,
                                    start_height=args.from_height, params=params, load_offset=args.load_offset,
                                    unsandboxed=args.unsandboxed)
    except (importer.FMUImportError, ValueError, sandbox.SandboxUnavailable) as exc:
        raise CommandError(f"--twin-fmu: {exc}") from None
    return res  # (run() refuses an FMU whose cabin starts elsewhere than --from-height)


# --- estimate ---------------------------------------------------------------------------------------

def cmd_estimate(args: argparse.Namespace) -> int:
    import json
    import time

    from liftcore.estimation import ekf as estimation
    from liftcore.estimation.family import ModelError
    from liftcore.physics.params import preset
    from liftcore.trip.codecs import load_trip, write_trip
    from liftcore.trip.triplog import TripLogError

    try:
        log = load_trip(args.trip)
    except (TripLogError, OSError) as exc:
        raise CommandError(f"cannot use trip log {args.trip!r}: {exc}") from None
    from liftcore.estimation.tuning import lift_tuning

    params = preset(args.preset)
    twin_info = None
    try:
        if args.twin_fmu and getattr(args, "twin", None):
            raise CommandError("give --twin (a calibrated twin) or --twin-fmu (an FMU as the twin), not both")
        if args.twin_fmu:
            from liftcore.fmi import importer, sandbox
            _check_twin_fmu_mapping(args, importer.ANALYSIS_OUTPUTS)
            try:  # the FMU's code runs in the sandbox
                twin_result = importer.twin_for_log_isolated(log, params, args.twin_fmu, args.mapping,
                                                             unsandboxed=args.unsandboxed)
            except (importer.FMUImportError, sandbox.SandboxUnavailable) as exc:
                raise CommandError(f"--twin-fmu: {exc}") from None
        elif getattr(args, "twin", None):
            params, log, twin_result, twin_info = _installation_twin_run(args.twin, args.preset, log)
        else:
            twin_result = estimation.twin_for_log(log, params)
        # the lift's own tuning (derived on its synthetic trips the first time, then cached)
        tuned = lift_tuning(params, args.model, args.sensors, args.cw_friction, log.meta.rate_hz)
        t0 = time.perf_counter()
        res = estimation.run_ekf(args.model, args.sensors, log, params, twin_result=twin_result,
                                 cw_friction=args.cw_friction, tuning=tuned.tuning, prior="twin",
                                 smoother="covariances")
        runtime = time.perf_counter() - t0
    except (ModelError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    cols = estimate_columns(res, twin_result)
    if args.output:
        write_trip(log.with_columns(cols), args.output)
    summary = estimate_summary(log, res, cols, runtime)
    summary["smoother"] = "rts"
    summary["tuning"] = tuned.summary()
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
    from liftcore.physics.mismatch import Mismatch
    from liftcore.progress import study_progress
    from liftcore.study.condition import StudyCondition
    from liftcore.study.run import run_study

    progress, close_bar = study_progress()
    def split(text):
        return [v.strip() for v in text.split(",") if v.strip()] if text else None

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
        close_bar()
    top = results["recommendation"][:3]
    if args.json:
        _print_json({"condition": results["condition"]["label"], "pairs": len(results["pairs"]),
                     "seconds": results["seconds"], "recommendation": top,
                     "findings": [{"id": f["id"], "reproduced": f["reproduced"]} for f in results["findings"]],
                     "results": f"{args.out}/results.json", "report": f"{args.out}/report.html"})
        return 0
    print(f"study of {len(results['pairs'])} pairs in {results['seconds']:.0f} s ({results['condition']['label']}): "
          f"{args.out}/results.json, {args.out}/report.html")
    for r in top:
        print(f"  {r['rank']}. {r['model']} ({r['groups']}) + {r['sensors']}: {'; '.join(r['reasons'][:2])}")
    return 0


def cmd_fmu_check(args: argparse.Namespace) -> int:
    """``liftmon fmu check FMU [--mapping M]``: validation, variables, smoke run, what is missing, all
    in the FMU sandbox; exit status 0 exactly when it says the FMU is usable as the twin."""
    from liftcore.fmi import importer, sandbox

    try:
        res = importer.check(args.fmu, args.mapping, args.kind, timeout_s=args.timeout,
                             unsandboxed=args.unsandboxed)
    except (sandbox.SandboxUnavailable, importer.FMUImportError) as exc:
        print(f"liftmon fmu check: {exc}", file=sys.stderr)
        return 1
    if res.error:
        print(f"liftmon fmu check: {res.error}", file=sys.stderr)
        return 1
    d = res.description
    kinds = {"me": "Model Exchange", "cs": "Co-Simulation"}
    print(f"{args.fmu}: FMI 2.0 {' + '.join(kinds[k] for k in d['kinds'])}, model {d['model']!r} "
          f"({d['generation_tool'] or 'unknown tool'}), {d['states']} states, {d['event_indicators']} event indicators")
    print(f"  validation  {'no problems' if not res.problems else f'{len(res.problems)} problem(s)'}")
    for p in res.problems[:10]:
        print(f"    - {p}")
    print("  variables (inputs, outputs, parameters):")
    shown = [v for v in d["variables"] if v["causality"] != "parameter"]
    params = [v for v in d["variables"] if v["causality"] == "parameter"]
    for v in shown + params[:12]:
        print(f"    {v['causality']:<10} {v['name']:<28} {v['unit'] or '-':<8} {v['variability']}")
    if len(params) > 12:
        print(f"    ... and {len(params) - 12} more parameters")
    print(f"  mapping     {d['mapping_source']}")
    for q, b in d["inputs"].items():
        scale = "" if b["factor"] == 1 else f", x{b['factor']:g} to liftmon's unit"
        print(f"    in  {q:<16} <- {b['variable']} ({b['causality']}{scale})")
    for q, b in d["outputs"].items():
        scale = "" if b["factor"] == 1 else f" (x{b['factor']:g} to liftmon's unit)"
        print(f"    out {q:<16} <- {b['variable']}{scale}")
    print(f"  smoke run   {'ok: ' if res.smoke.ok else 'FAILED: '}{res.smoke.message}"
          f"{'' if not args.unsandboxed else ' (unsandboxed)'}")
    if not d["needs_speed_reference"]:
        print("  note        no input takes w_ref: the FMU is not driven by the trip's speed reference")
    reasons = res.reasons()
    if reasons:
        print("  NOT usable as the twin of a trip:")
        for r in reasons:
            print(f"    - {r}")
        return 1
    extra = [q for q in d["missing_for_twin"] if q not in d["missing_for_analysis"]]
    print("  usable as the twin of a trip" + (f" (without {', '.join(extra)})" if extra else ""))
    return 0


def cmd_fmu(args: argparse.Namespace) -> int:
    from liftcore.fmi.export import FMUError, export_fmu

    if getattr(args, "fmu_action", None) == "check":
        return cmd_fmu_check(args)
    if args.preset is None or args.output is None:
        raise CommandError("exporting an FMU needs --preset and -o/--output (or: liftmon fmu check FMU)")
    if not args.output.endswith(".fmu"):
        raise CommandError(f"-o/--output must end in .fmu, got {args.output!r}")
    try:
        res = export_fmu(args.output, model=args.model, preset_name=args.preset,
                         start_height=args.start_height, load_kg=args.load, load_offset=args.load_offset,
                         faults=list(args.fault or []), kind=args.kind, rate_hz=args.rate)
    except FMUError as exc:  # the environment (compiler, headers, platform), not the arguments
        print(f"liftmon fmu: error: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    kinds = " + ".join({"me": "Model Exchange", "cs": "Co-Simulation"}[k] for k in res.kinds)
    if args.json:
        _print_json({"path": str(res.path), "identifier": res.identifier, "guid": res.guid, "kinds": list(res.kinds),
                     "n_states": res.n_states, "n_parameters": res.n_parameters,
                     "start_height_m": res.start_height, "inputs": list(res.inputs), "outputs": list(res.outputs)})
        return 0
    print(f"wrote {res.path}: FMI 2.0 {kinds} FMU {res.identifier} ({res.n_states} states, "
          f"{res.n_parameters} model parameters), at rest at {res.start_height:g} m")
    if "cs" in res.kinds:
        print(f"  co-simulation: AB2 at an internal step of {res.cs_step * 1e3:.4g} ms (the twin's at {args.rate:g} Hz)")
    print(f"  inputs   {', '.join(res.inputs) or '-'}")
    print(f"  outputs  {', '.join(res.outputs)}")
    return 0


def cmd_study_compare(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from liftcore.files import atomic_write_json, atomic_write_text
    from liftcore.study.findings import compare_studies
    from liftcore.study.report import comparison_report

    studies = []
    for d in args.studies:
        f = Path(d) / "results.json"
        if not f.exists():
            raise CommandError(f"{d} has no results.json (run liftmon study --out {d} first)")
        studies.append(json.loads(f.read_text()))
    comparison = compare_studies(studies)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "comparison.json", comparison)
    atomic_write_text(out / "comparison.html", comparison_report(comparison))
    if args.json:
        _print_json(comparison)
        return 0
    for f in comparison["findings"]:
        print(f"({f['id']}) " + " | ".join(c["reproduced"] for c in f["conditions"]))
    print(f"{out}/comparison.json, {out}/comparison.html")
    return 0


def cmd_warmup(args: argparse.Namespace) -> int:
    import time

    from liftcore.estimation.family import build_model
    from liftcore.physics import twin
    from liftcore.progress import progress_bar

    models = [m.strip() for m in args.models.split(",") if m.strip()]
    from liftcore.monitoring import kernels

    steps = ([("twin", twin.warmup)] + [(m, lambda m=m: build_model(m)) for m in models]
             + [("KPI kernels", kernels.warmup)])
    t0 = time.perf_counter()
    seconds = {}
    with progress_bar(len(steps), "warmup", unit="model") as bar:
        for name, step in steps:
            bar.set_postfix_str(f"compiling {name}")
            t = time.perf_counter()
            step()
            seconds[name] = time.perf_counter() - t
            bar.update(1)
    total = time.perf_counter() - t0
    if args.json:
        _print_json({"seconds": total, "models": seconds})
        return 0
    print(f"twin and estimation model{'s' if len(models) > 1 else ''} {', '.join(models)} ready in {total:.1f} s "
          f"(generated code and numba cache reused by later runs)")
    return 0


def _twin_fmu_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--twin-fmu", metavar="FMU", help="an FMI 2.0 FMU (ME or CS, any tool's) as the twin instead "
                                                     "of the native one (see liftmon fmu check)")
    p.add_argument("--mapping", metavar="M", help="with --twin-fmu: mapping JSON of its variables to liftmon's")
    p.add_argument("--unsandboxed", action="store_true", help="with --twin-fmu: run it without the FMU sandbox "
                   "(where the sandbox cannot start here): only an FMU you trust")


def cmd_schema(args: argparse.Namespace) -> int:
    from liftcore.files import atomic_write_text
    from liftcore.trip.schema import schema_text

    text = schema_text()
    if args.output:
        atomic_write_text(args.output, text)
        print(f"wrote {args.output}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def _load_and_fault_options(p: argparse.ArgumentParser, fault_help: str) -> None:
    """The load and rail-fault options simulate and fmu share."""
    p.add_argument("--load", type=_non_negative, default=0.0, metavar="KG", help="cabin load (kg)")
    p.add_argument("--load-offset", type=_load_offset, default=(0.0, 0.0), metavar="X,Y",
                   help="load position on the car floor from its centre (m)")
    p.add_argument("--fault", type=_fault, action="append", metavar="SPEC", help=fault_help)


# --- calibration, the installation's twin, what-if --------------------------------------------------

def _installation_twin_run(path: str, preset_name: str, log):
    """(params, log, twin run, summary) of a trip against the installation's twin in ``path``: a
    missing or weighing-device load is replaced by the holding-torque estimate first."""
    import numpy as np

    from liftcore.calibration.commissioning import CalibrationError
    from liftcore.calibration.load_estimate import estimate_load, load_needs_estimate, with_estimated_load
    from liftcore.calibration.twin_file import Twin
    from liftcore.estimation.ekf import start_height
    from liftcore.physics import twin as _twin

    try:
        twin = Twin.load(path)
    except CalibrationError as exc:
        raise CommandError(str(exc)) from None
    if twin.preset != preset_name:
        raise CommandError(f"--twin {path} is a twin of preset {twin.preset!r}, not --preset {preset_name!r}")
    if not twin.active:
        raise CommandError(f"--twin {path}: its calibration was not activated ("
                           + "; ".join(twin.calibration["verdict"]["reasons"]) + ")")
    info: dict = {"file": path, "created": (twin.calibration or {}).get("created"),
                  "channel_gains": dict(twin.channel_gains)}
    log = twin.corrected(log)
    if load_needs_estimate(log):
        try:
            est = estimate_load(log, twin)
        except CalibrationError as exc:
            raise CommandError(str(exc)) from None
        log = with_estimated_load(log, est)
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

    from liftcore.calibration.calibrate import calibrate
    from liftcore.calibration.commissioning import CalibrationError
    from liftcore.calibration.twin_file import Twin
    from liftcore.trip.codecs import load_trip
    from liftcore.trip.triplog import TripLogError

    logs = []
    for path in args.trips:
        try:
            logs.append(load_trip(path))
        except (TripLogError, OSError) as exc:
            raise CommandError(f"cannot use trip log {path!r}: {exc}") from None
    try:
        prior = Twin.load(args.twin) if args.twin else None
        twin = calibrate(logs, args.preset, prior=prior)
    except CalibrationError as exc:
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

    from liftcore.calibration.commissioning import CalibrationError
    from liftcore.calibration.twin_file import Twin
    from liftcore.calibration.whatif import parse_action, whatif

    try:
        twin = Twin.load(args.twin)
        actions = [parse_action(a) for a in args.action]
        result = whatif(twin, actions, extra_faults=args.fault or (), load_kg=args.load)
    except (CalibrationError, ValueError) as exc:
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
    c.add_argument("--preset", required=True, choices=sorted(PRESETS), help="the installation's preset (its nominal lift)")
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
    s.add_argument("--preset", required=True, choices=sorted(PRESETS), help="lift parameters")
    s.add_argument("--from-height", type=float, required=True, metavar="H0",
                   help="start height of the cabin guide reference point (m)")
    s.add_argument("--to-height", type=float, required=True, metavar="H1", help="end height (m)")
    _load_and_fault_options(s, "rail fault, repeatable: joint:HEIGHT:OFFSET_MM[:RAIL], "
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
    _twin_fmu_flags(s)
    _json_option(s)
    s.set_defaults(func=cmd_simulate)

    e = sub.add_parser("estimate", help="estimate a trip's guide friction with the twin and an EKF",
                       description="Run the twin with the trip's inputs (virtual inputs), run the EKF "
                                   "of an estimation model with a sensor set, write est_* columns and "
                                   "print a JSON summary (with RMSE against true_* columns if present).")
    e.add_argument("trip", metavar="TRIP", help="trip log (.parquet, .csv or .json)")
    e.add_argument("--preset", required=True, choices=sorted(PRESETS), help="lift parameters the twin and EKF use")
    e.add_argument("--model", default="x5np", help="catalogue model (x1..x13, x5np) or groups, e.g. abefg")
    e.add_argument("--sensors", default="y6", help="sensor set y1..y18")
    e.add_argument("--cw-friction", choices=("twin", "estimate", "zero"), default="twin",
                   help="counterweight friction: the twin's prediction (virtual input), estimated, or zero")
    e.add_argument("-o", "--output", metavar="OUT", help="write the log with est_* columns (.parquet/.csv)")
    _twin_fmu_flags(e)
    e.add_argument("--json", action="store_true", help="the summary is JSON in any case (accepted for uniformity)")
    e.add_argument("--twin", metavar="TWIN.json",
                   help="the installation's calibrated twin (liftmon calibrate) instead of the bare preset")
    e.set_defaults(func=cmd_estimate)

    st = sub.add_parser("study", help="model-sensor selection study (the paper's Figure 6)",
                        description="Evaluate every applicable (model, sensor set) pair on synthetic "
                                    "trips: PBH condition, RMSE of the unknown inputs, covariance "
                                    "growth; write DIR/results.json and DIR/report.html. Resumable.")
    st.add_argument("--preset", required=True, choices=sorted(PRESETS), help="lift parameters of the study")
    st.add_argument("--models", help="comma-separated catalogue models (default: all)")
    st.add_argument("--sensors", help="comma-separated sensor sets (default: y1..y18)")
    st.add_argument("--trips", type=int, default=4, metavar="N", help="synthetic trips per pair")
    st.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N",
                    help="worker processes (default: the number of CPUs)")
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
    _json_option(st)
    st.set_defaults(func=cmd_study)

    f = sub.add_parser("fmu", help="export the twin (or a family model) as an FMI 2.0 FMU (Model Exchange, Co-Simulation)",
                       description="Generate C code from the model's equations, compile it with the "
                                   "system C compiler and write an FMI 2.0 FMU (Model Exchange and/or Co-Simulation) whose "
                                   "states start at rest at the start height.")
    f.add_argument("--preset", choices=sorted(PRESETS), help="preset of the exported twin (required to export)")
    f.add_argument("--model", default="twin",
                   help="twin (default), a catalogue model with groups a and e (x1, x5, x5np) or groups, e.g. abefg")
    f.add_argument("--start-height", type=float, metavar="H",
                   help="cabin height of the start equilibrium (m; default: the bottom landing)")
    _load_and_fault_options(f, "rail fault (start values of the FMU's fault table), repeatable; as for simulate")
    f.add_argument("--kind", choices=("me", "cs", "both"), default="both",
                   help="FMI kind: Model Exchange, Co-Simulation or one FMU offering both (default)")
    f.add_argument("--rate", type=_positive, default=1000.0, metavar="HZ",
                   help="communication rate the FMU is stepped at (the log rate); the Co-Simulation "
                        "internal step is the twin's at this rate")
    f.add_argument("-o", "--output", metavar="OUT", help="OUT.fmu (required to export)")
    _json_option(f)
    f.set_defaults(func=cmd_fmu)
    fsub = f.add_subparsers(dest="fmu_action", metavar="check")
    fc = fsub.add_parser("check", help="check an FMI 2.0 FMU (any tool's) for use as an installation's twin",
                         description="Validate the FMU (fmpy), list its variables with causality and units, "
                                     "bind the mapping, run a short smoke simulation in a child process with "
                                     "a wall-time and memory limit, and say what is missing for use as a twin. "
                                     "Exit status 0 if usable.")
    fc.add_argument("fmu", metavar="FMU", help="the FMU file (.fmu) to check")
    fc.add_argument("--mapping", metavar="M", help="mapping JSON (liftcore/fmi/mapping.schema.json); default: "
                                                   "FMU names that are liftmon quantities")
    fc.add_argument("--kind", choices=("me", "cs"), help="kind to check if the FMU offers both (default: cs)")
    fc.add_argument("--timeout", type=_positive, default=60.0, metavar="S", help="smoke run wall-time limit (s)")
    fc.add_argument("--unsandboxed", action="store_true",
                    help="run the FMU without the sandbox (where it cannot start here): only an FMU you trust")
    fc.set_defaults(func=cmd_fmu)

    sc = sub.add_parser("study-compare", help="the paper's findings across several studies' conditions",
                        description="Read DIR/results.json of several studies (e.g. without and with model "
                                    "mismatch) and tabulate, per paper finding, whether each reproduces it.")
    sc.add_argument("studies", nargs="+", metavar="DIR", help="study output directories")
    sc.add_argument("--out", required=True, metavar="DIR", help="writes DIR/comparison.json and comparison.html")
    _json_option(sc)
    sc.set_defaults(func=cmd_study_compare)

    register_calibration(sub)

    w = sub.add_parser("warmup", help="generate and compile the twin and the default estimation model (numba cache)")

    w.add_argument("--models", default="x5np", metavar="M,...",
                   help="estimation models to compile besides the twin (catalogue names or groups)")
    _json_option(w)
    w.set_defaults(func=cmd_warmup)

    sch = sub.add_parser("schema", help="print (or write) the JSON Schema of the trip-log format",
                         description="The versioned JSON Schema of a trip log's JSON form, generated from "
                                     "liftcore.trip (docs/trip-log.schema.json is its published copy).")
    sch.add_argument("-o", "--output", metavar="PATH", help="write it to PATH instead of stdout")
    sch.set_defaults(func=cmd_schema)


class _Parser(argparse.ArgumentParser):
    """Every (sub)command's parser: options' defaults in their help."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def _json_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")


def build_parser(extra: Sequence[Callable[[argparse._SubParsersAction], None]] = ()) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="liftmon", description="Guide-rail condition monitoring for lift fleets.",
                                     formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"liftmon {__version__}",
                        help="print the installed version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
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
