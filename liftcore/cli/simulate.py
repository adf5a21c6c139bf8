"""``liftmon simulate``: one trip of the twin (or of an FMU as the twin) as a trip log."""

from __future__ import annotations

import argparse

from liftcore.cli.common import (
    CommandError,
    check_twin_fmu_mapping,
    json_option,
    load_and_fault_options,
    non_negative,
    positive,
    print_json,
    twin_fmu_flags,
)
from liftcore.summary import format_trip_summary, trip_summary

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
        result = fmu_trip(args, params)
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
    noise = sensors.default_noise(params).scaled(args.noise_scale)
    log = sensors.trip_log(result, trip_id=args.trip_id, mode=args.mode, noise=noise, seed=args.seed,
                           faults=faults)
    write_trip(log, args.output)
    summary = trip_summary(result, healthy)
    if args.json:
        print_json({**summary, "output": args.output})
    else:
        print(format_trip_summary(summary, args.output))
    return 0


def fmu_trip(args, params):
    """One trip of ``liftmon simulate`` with the FMU as the twin."""
    from liftcore.fmi import sandbox
    from liftcore.fmi.isolation import run_isolated
    from liftcore.fmi.mapping import FMUImportError
    from liftcore.physics import sensors, twin

    channels = sensors.SERVICE_CHANNELS + (sensors.COMMISSIONING_CHANNELS if args.mode == "commissioning" else ())
    needed = tuple(dict.fromkeys((*channels, *sensors.TRUTH.values(), "v_cabin", "f_fric_cabin", "f_fric_cw")))
    try:
        w_ref = twin.speed_reference(params, args.from_height, args.to_height, args.rate)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    check_twin_fmu_mapping(args, needed)
    try:  # the FMU's code runs in the sandbox
        res = run_isolated(args.twin_fmu, args.mapping, {"w_ref": w_ref}, args.rate, load_kg=args.load,
                                    start_height=args.from_height, params=params, load_offset=args.load_offset,
                                    unsandboxed=args.unsandboxed)
    except (FMUImportError, ValueError, sandbox.SandboxUnavailable) as exc:
        raise CommandError(f"--twin-fmu: {exc}") from None
    return res  # (run() refuses an FMU whose cabin starts elsewhere than --from-height)


def register(sub: argparse._SubParsersAction) -> None:
    """``liftmon simulate``."""
    from liftcore.physics.params import preset_names

    s = sub.add_parser("simulate", help="simulate one trip with the digital twin and write its log",
                       description="Simulate one trip and write a trip log with every sensor channel "
                                   "and the true_* ground truth; print a one-screen summary.")
    s.add_argument("--preset", required=True, choices=preset_names(), help="lift parameters")
    s.add_argument("--from-height", type=float, required=True, metavar="H0",
                   help="start height of the cabin guide reference point (m)")
    s.add_argument("--to-height", type=float, required=True, metavar="H1", help="end height (m)")
    load_and_fault_options(s, "rail fault, repeatable: joint:HEIGHT:OFFSET_MM[:RAIL], "
                               "bump:HEIGHT:HEIGHT_MM[:RAIL], narrowing:START:END:DEPTH_MM[:RAIL]; "
                               "RAIL is cabin-left, cabin-right (default), cw-left or cw-right")
    s.add_argument("--rate", type=positive, default=1000.0, metavar="HZ", help="log rate (Hz)")
    s.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the sensor noise")
    s.add_argument("--noise-scale", type=non_negative, default=1.0, metavar="F",
                   help="multiply every sensor's noise (0: noise-free)")
    s.add_argument("--mode", choices=("commissioning", "service"), default="commissioning",
                   help="service logs carry only encoder and drive channels")
    s.add_argument("--trip-id", default="sim-0001", help="trip id recorded in the log's metadata")
    s.add_argument("-o", "--output", required=True, metavar="OUT", help="OUT.parquet or OUT.csv")
    twin_fmu_flags(s)
    json_option(s)
    s.set_defaults(func=cmd_simulate)
