"""``liftmon estimate``: the twin with a trip's inputs and the EKF; est_* columns and a summary, with the
trip's rail defects as the service finds them."""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any

from liftcore.analysis_config import DEFAULT_DEFECT_THRESHOLD_N, AnalysisConfig, EstimatorChoice, TwinFMUConfig
from liftcore.cli.common import CommandError, check_twin_fmu_mapping, positive, twin_fmu_flags
from liftcore.cli.twin_run import installation_twin_run
from liftcore.summary import estimate_columns, estimate_summary

if TYPE_CHECKING:
    from liftcore.physics.params import LiftParams
    from liftcore.trip.triplog import TripLog

# --- estimate ---------------------------------------------------------------------------------------

def cmd_estimate(args: argparse.Namespace) -> int:
    import time

    from liftcore.estimation import ekf as estimation
    from liftcore.estimation.family import ModelError
    from liftcore.physics.params import preset
    from liftcore.trip.codecs import load_trip, write_trip
    from liftcore.trip.triplog import TripLog, TripLogError

    try:
        log = load_trip(args.trip)
    except (TripLogError, OSError) as exc:
        raise CommandError(f"cannot use trip log {args.trip!r}: {exc}") from None
    from liftcore.estimation.tuning import lift_tuning

    params = preset(args.preset)
    twin_info = None
    trip_as_uploaded = log  # what the service would be given: its analysis prepares the trip itself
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
        # the lift's own tuning (derived on its synthetic trips the first time, with a progress bar, then cached)
        from liftcore.progress import stage_bars

        with stage_bars():
            tuned = lift_tuning(params, args.model, args.sensors, args.cw_friction, log.meta.rate_hz)
        t0 = time.perf_counter()
        res = estimation.run_ekf(args.model, args.sensors, log, params, twin_result=twin_result,
                                 cw_friction=args.cw_friction, tuning=tuned.tuning, prior="twin",
                                 smoother="covariances")
        runtime = time.perf_counter() - t0
    except (ModelError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    cols = estimate_columns(res, twin_result)
    defects = service_rail_defects(trip_as_uploaded, args, params)
    if args.output:  # the log carries them too, in its metadata
        meta = log.meta.model_copy(update={"extra": {**log.meta.extra, "rail_defects": defects}})
        write_trip(TripLog(meta, dict(log.columns)).with_columns(cols), args.output)
    summary = estimate_summary(log, res, cols, runtime)
    summary["smoother"] = "rts"
    summary["tuning"] = tuned.summary()
    if twin_info is not None:
        summary["twin"] = twin_info
    if args.output:
        summary["output"] = args.output
    summary["rail_defects"] = defects
    json.dump(summary, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


# --- the trip's rail defects, as the service computes them ------------------------------------------

#: the CLI's output is ASCII (its JSON escapes anything else, unreadable in a terminal), as ``calibrate``'s "+-"
_ASCII = str.maketrans({"≈": "~", "±": "+-"})


def service_rail_defects(log: TripLog, args: argparse.Namespace, params: LiftParams) -> dict[str, Any]:
    """The trip's defects on the rail (height, nearest joint, size in N and mm) as the service finds
    them for an installation of ``args.preset`` with its default bins and ``--threshold-n``: by the
    service's own analysis, :func:`liftcore.analysis.analyse_trip`, on the trip as uploaded (``log``),
    against the same twin (native, ``--twin-fmu``, or ``--twin`` prepared for this trip as the
    service prepares it). So the twin and the EKF run a second time: the service's runs differ from
    this command's with ``--twin`` (the service tracks the magnet's flux on every trip), calling its
    analysis keeps the two from drifting apart, and the defects' size fits cost more than both runs.
    ``params`` are the lift's (the travel the bins cover).

    Returns the JSON section the summary and the ``-o`` log carry: ``defects`` (per direction, each
    with its one-line ``description``), or ``not_computed`` saying why there are none to give
    (an estimator model without the cabin friction, a trip the analysis refuses)."""
    from liftcore.analysis import analyse_trip
    from liftcore.monitoring.binning import default_bin_width, height_bins
    from liftcore.monitoring.rail_defects import describe_defect

    width = default_bin_width(args.preset)
    section: dict[str, Any] = {"analysis": "liftcore.analysis:analyse_trip", "threshold_n": float(args.threshold_n),
                               "bin_width_m": width}
    fmu = (TwinFMUConfig(path=args.twin_fmu, mapping=args.mapping, unsandboxed=bool(args.unsandboxed))
           if args.twin_fmu else None)
    try:
        config = AnalysisConfig(preset=args.preset,
                                bin_edges=tuple(height_bins(params.motion.lowest, params.motion.highest, width)),
                                estimator=EstimatorChoice(args.model, args.sensors, args.cw_friction),
                                threshold_n=float(args.threshold_n), twin_fmu=fmu)
        if getattr(args, "twin", None):
            log, config, section["trip_twin"] = _as_the_service_prepares(log, args.twin, config)
        analysis = analyse_trip(log, config)
        section["defects"] = [{"direction": name, **d.to_dict(), "description": describe_defect(d).translate(_ASCII)}
                              for name, p in analysis.directions.items() for d in p.defects]
    except ValueError as exc:  # the model's, the configuration's, the calibration's errors: all ValueErrors
        section.update(defects=[], not_computed=str(exc))
    # plain JSON values (numpy's scalars as Python's): the trip log's metadata takes nothing else
    return json.loads(json.dumps(section, default=lambda x: x.item()))


def _as_the_service_prepares(log: TripLog, twin_path: str,
                             config: AnalysisConfig) -> tuple[TripLog, AnalysisConfig, dict[str, Any]]:
    """(trip, configuration, what was done) of a trip against the twin file ``twin_path`` as the service
    analyses a trip against a twin version (:func:`liftcore.calibration.service_trip.for_this_trip`)."""
    from liftcore.calibration.service_trip import for_this_trip
    from liftcore.calibration.twin_file import Twin

    log, twin, info = for_this_trip(log, Twin.load(twin_path))
    return log, twin.configure(config), info


def register(sub: argparse._SubParsersAction) -> None:
    """``liftmon estimate``."""
    from liftcore.physics.params import preset_names

    e = sub.add_parser("estimate", help="estimate a trip's guide friction with the twin and an EKF",
                       description="Run the twin with the trip's inputs (virtual inputs), run the EKF "
                                   "of an estimation model with a sensor set, write est_* columns and "
                                   "print a JSON summary (with RMSE against true_* columns if present).")
    e.add_argument("trip", metavar="TRIP", help="trip log (.parquet, .csv or .json)")
    e.add_argument("--preset", required=True, choices=preset_names(), help="lift parameters the twin and EKF use")
    e.add_argument("--model", default="x5np", help="catalogue model (x1..x13, x5np) or groups, e.g. abefg")
    e.add_argument("--sensors", default="y6", help="sensor set y1..y18")
    e.add_argument("--cw-friction", choices=("twin", "estimate", "zero"), default="twin",
                   help="counterweight friction: the twin's prediction (virtual input), estimated, or zero")
    e.add_argument("-o", "--output", metavar="OUT", help="write the log with est_* columns (.parquet/.csv)")
    twin_fmu_flags(e)
    e.add_argument("--json", action="store_true", help="the summary is JSON in any case (accepted for uniformity)")
    e.add_argument("--twin", metavar="TWIN.json",
                   help="the installation's calibrated twin (liftmon calibrate) instead of the bare preset")
    e.add_argument("--threshold-n", type=positive, default=DEFAULT_DEFECT_THRESHOLD_N, metavar="N",
                   help="rail defects: rail bins whose |deviation| exceeds this (N) make a defect "
                        "(the service's alarm threshold)")
    e.set_defaults(func=cmd_estimate)
