"""``liftmon estimate``: the twin with a trip's inputs and the EKF; est_* columns and a summary."""

from __future__ import annotations

import argparse
import json
import sys

from liftcore.cli.common import CommandError, check_twin_fmu_mapping, twin_fmu_flags
from liftcore.cli.twin_run import installation_twin_run
from liftcore.summary import estimate_columns, estimate_summary

# --- estimate ---------------------------------------------------------------------------------------

def cmd_estimate(args: argparse.Namespace) -> int:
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
            from liftcore.fmi import sandbox
            from liftcore.fmi.isolation import twin_for_log_isolated
            from liftcore.fmi.mapping import ANALYSIS_OUTPUTS, FMUImportError
            check_twin_fmu_mapping(args, ANALYSIS_OUTPUTS)
            try:  # the FMU's code runs in the sandbox
                twin_result = twin_for_log_isolated(log, params, args.twin_fmu, args.mapping,
                                                             unsandboxed=args.unsandboxed)
            except (FMUImportError, sandbox.SandboxUnavailable) as exc:
                raise CommandError(f"--twin-fmu: {exc}") from None
        elif getattr(args, "twin", None):
            params, log, twin_result, twin_info = installation_twin_run(args.twin, args.preset, log)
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


def register(sub: argparse._SubParsersAction) -> None:
    """``liftmon estimate``."""
    from liftcore.physics.params import PRESETS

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
    twin_fmu_flags(e)
    e.add_argument("--json", action="store_true", help="the summary is JSON in any case (accepted for uniformity)")
    e.add_argument("--twin", metavar="TWIN.json",
                   help="the installation's calibrated twin (liftmon calibrate) instead of the bare preset")
    e.set_defaults(func=cmd_estimate)
