"""``liftmon fmu``: export the twin as an FMU, and ``liftmon fmu check`` any tool's FMU (in the sandbox)."""

from __future__ import annotations

import argparse
import sys

from liftcore.cli.common import CommandError, json_option, load_and_fault_options, positive, print_json


def cmd_fmu_check(args: argparse.Namespace) -> int:
    """``liftmon fmu check FMU [--mapping M]``: validation, variables, smoke run, what is missing, all
    in the FMU sandbox; exit status 0 exactly when it says the FMU is usable as the twin."""
    from liftcore.fmi import sandbox
    from liftcore.fmi.isolation import check
    from liftcore.fmi.mapping import FMUImportError

    try:
        res = check(args.fmu, args.mapping, args.kind, timeout_s=args.timeout,
                             unsandboxed=args.unsandboxed)
    except (sandbox.SandboxUnavailable, FMUImportError) as exc:
        print(f"liftmon fmu check: {exc}", file=sys.stderr)
        return 1
    if res.error:
        print(f"liftmon fmu check: {res.error}", file=sys.stderr)
        return 1
    assert res.smoke is not None  # check() gives the smoke run's verdict whenever there is no error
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
        print_json({"path": str(res.path), "identifier": res.identifier, "guid": res.guid, "kinds": list(res.kinds),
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


def register(sub: argparse._SubParsersAction) -> None:
    """``liftmon fmu`` and ``liftmon fmu check``."""
    from liftcore.physics.params import preset_names

    f = sub.add_parser("fmu", help="export the twin (or a family model) as an FMI 2.0 FMU (Model Exchange, Co-Simulation)",
                       description="Generate C code from the model's equations, compile it with the "
                                   "system C compiler and write an FMI 2.0 FMU (Model Exchange and/or Co-Simulation) whose "
                                   "states start at rest at the start height.")
    f.add_argument("--preset", choices=preset_names(), help="preset of the exported twin (required to export)")
    f.add_argument("--model", default="twin",
                   help="twin (default), a catalogue model with groups a and e (x1, x5, x5np) or groups, e.g. abefg")
    f.add_argument("--start-height", type=float, metavar="H",
                   help="cabin height of the start equilibrium (m; default: the bottom landing)")
    load_and_fault_options(f, "rail fault (start values of the FMU's fault table), repeatable; as for simulate")
    f.add_argument("--kind", choices=("me", "cs", "both"), default="both",
                   help="FMI kind: Model Exchange, Co-Simulation or one FMU offering both (default)")
    f.add_argument("--rate", type=positive, default=1000.0, metavar="HZ",
                   help="communication rate the FMU is stepped at (the log rate); the Co-Simulation "
                        "internal step is the twin's at this rate")
    f.add_argument("-o", "--output", metavar="OUT", help="OUT.fmu (required to export)")
    json_option(f)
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
    fc.add_argument("--timeout", type=positive, default=60.0, metavar="S", help="smoke run wall-time limit (s)")
    fc.add_argument("--unsandboxed", action="store_true",
                    help="run the FMU without the sandbox (where it cannot start here): only an FMU you trust")
    fc.set_defaults(func=cmd_fmu)
