"""Issue 11's friction error budget per source of mismatch, before and after calibration.

Not a timing benchmark: the figures the issue's table asks for, measured with the service's own
trip analysis (``liftcore.analysis.analyse_trip``, x5np + y6, counterweight friction from the twin)
on ten service trips up the full travel of one drawn lift, loads evenly from empty to rated (known
exactly), one source of mismatch at a time, then all together:

* before: the installation's twin is its preset, the deviation as it is (the service before issue 11);
* after: the twin calibrated (``liftcore.calibration.calibrate``) from two commissioning round trips
  of the same lift (empty and rated), synthetic, through the same miscalibrated sensors; each
  service trip through ``liftcore.calibration.service_trip.prepare_service_trip`` (its flux linkage from its
  back-EMF, a weighing device's load combined with the holding torque) and analysed with the load
  level taken out (``liftcore.analysis``, step 4; forced here also where the load is known, which is
  what the service does with any load it cannot know exactly);
* ``--kept``: also the after with the load level kept (the design before).

Per-bin deviation (EKF minus twin, 25 cm bins on the mid-rise lift, 10 cm on the bench, up trips):
*spread* is the median over bins of its standard deviation from trip to trip, *offset* the RMS over
bins of its mean over the trips. With ``loads`` the service trips' loads are reported by a weighing
device with +-2 % error (``load err rms``: the estimate's error against the truth). The sources
(liftcore.physics.mismatch groups at nominal tolerances, seed ``--seed`` or ``--seeds``): own mu_eq
per segment and rail (+-25 %, one segment +60 %), background joint misalignments (+-0.2 mm at every
joint of every rail), masses+rope+supports+controller, drive, sensors, the magnet's temperature
(+-10 K over the service trips, -0.1 %/K of the flux linkage; commissioning at the reference
temperature), and all of them together (``all+loads`` with the device's loads).

    python benchmarks/calibration_budget.py --preset mid-rise --seeds 6,7,8 --sources all+loads --kept
    python benchmarks/calibration_budget.py --preset mid-rise --seed 3 [--sources drive,sensors]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))

SOURCES = ("none", "mu", "roughness", "masses+rope+support+controller", "drive", "sensors",
           "temperature", "loads", "all", "all+loads")
RAILS = ("cabin-left", "cabin-right", "cw-left", "cw-right")


def installation(name: str, seed: int, source: str):
    """(model, real lift, mismatch, rails, per-trip flux factor function) of one source."""
    from liftcore.physics.mismatch import GROUPS, Mismatch
    from liftcore.physics.params import preset
    from liftcore.physics.rails import JointMisalignment, RailSet

    model = preset(name)
    groups = {"masses+rope+support+controller": ("masses", "rope", "support", "controller"),
              "drive": ("drive",), "sensors": ("sensors",), "all": GROUPS, "all+loads": GROUPS}.get(source, ())
    mismatch = Mismatch(1.0, seed=seed, groups=groups) if groups else Mismatch(0.0)
    real = mismatch.lift(model)
    rng = np.random.default_rng(1000 + seed)
    mu = {}
    if source in ("mu", "all", "all+loads"):
        n = int(model.cabin_rails.n_segments)
        mu = {r: list(model.cabin_rails.mu_nominal * (1 + rng.uniform(-0.25, 0.25, n))) for r in RAILS}
        mu["cabin-right"][1] = 1.6 * model.cabin_rails.mu_nominal
        mu = {r: tuple(v) for r, v in mu.items()}
    faults = []
    if source in ("roughness", "all", "all+loads"):
        for rail in RAILS:
            geo = model.cabin_rails if rail.startswith("cabin") else model.counterweight_rails
            for h in geo.joints:
                faults.append(JointMisalignment(h, float(rng.uniform(-0.2, 0.2)), rail))
    temps = rng.uniform(-10, 10, 64) if source in ("temperature", "all", "all+loads") else np.zeros(64)
    load_errors = rng.uniform(-0.02, 0.02, 64) if source in ("loads", "all+loads") else np.zeros(64)
    return model, real, mismatch, RailSet.for_lift(real, faults, mu), temps, load_errors


def measure(name: str, seed: int, source: str, n_trips: int, load_from_holding: bool = False,
            track_flux: bool = True, kept: bool = False) -> dict:
    from liftcore.analysis import analyse_trip
    from liftcore.analysis_config import AnalysisConfig, EstimatorChoice
    from liftcore.calibration.calibrate import calibrate
    from liftcore.calibration.service_trip import prepare_service_trip
    from liftcore.monitoring import binning
    from liftcore.physics import twin as _twin
    from liftcore.physics.commissioning_trips import simulate_commissioning
    from liftcore.physics.sensors import trip_log
    from liftcore.trip.triplog import LOAD_SOURCE_DEVICE, LOAD_SOURCE_KEY, LOAD_TOLERANCE_KEY

    model, real, mismatch, rails, temps, load_errors = installation(name, seed, source)
    rated = model.motion.rated_load
    t0 = time.perf_counter()
    logs = [simulate_commissioning(real, rails, load, trip_id=f"c{k}", mismatch=mismatch, seed=k)
            for k, load in enumerate((0.0, rated))]
    twin = calibrate(logs, name)
    t_cal = time.perf_counter() - t0
    lo, hi = model.motion.lowest, model.motion.highest
    width = 0.25 if hi - lo > 5 else 0.1
    edges = binning.height_bins(lo, hi, width)
    base = AnalysisConfig(preset=name, bin_edges=tuple(edges), estimator=EstimatorChoice("x5np", "y6", "twin"))
    labels = ("before", "after", "after_level_kept") if kept else ("before", "after")
    loads = np.linspace(0.0, rated, n_trips)
    devs = {k: [] for k in labels}
    load_err = []
    w = _twin.speed_reference(model, lo, hi, 1000.0)
    for k, load in enumerate(loads):
        trip_real = real.with_overrides({"motor": {"flux_linkage": real.motor.flux_linkage * (1 - 1e-3 * temps[k])}})
        res = _twin.run(trip_real, w, 1000.0, lo, load_kg=float(load), rails=rails)
        log = mismatch.apply_to_log(trip_log(res, trip_id=f"s{k}", mode="service", seed=100 + k))
        if load_errors[k]:  # reported by the load-weighing device, +-2 %
            log = type(log)(log.meta.model_copy(update={"load_kg": float(load) * (1 + load_errors[k]), "extra": {
                **log.meta.extra, LOAD_SOURCE_KEY: LOAD_SOURCE_DEVICE,
                LOAD_TOLERANCE_KEY: 0.02 * rated}}), dict(log.columns))
        # before: the preset, the load as logged, the deviation as it is (the service before issue 11)
        devs["before"].append(analyse_trip(log, base.replace(load_level="keep")).directions["up"].deviation)
        # after: the calibrated twin with this trip's flux linkage and load estimate, the load level out
        if load_from_holding:  # the holding torque alone sets the load (the device's reading ignored)
            log = type(log)(log.meta.model_copy(update={"load_kg": None}), dict(log.columns))
        trip, tw, info = prepare_service_trip(log, twin, track_flux=track_flux)
        if "load_estimate" in info:
            load_err.append(info["load_estimate"]["value"] - float(load))
        cfg = tw.configure(base)
        devs["after"].append(analyse_trip(trip, cfg.replace(load_level="project")).directions["up"].deviation)
        if kept:  # the old design: the load estimate's error left in the level
            devs["after_level_kept"].append(analyse_trip(trip, cfg.replace(load_level="keep")).directions["up"].deviation)
    out = {"source": source, "calibration_s": t_cal, "verdict": twin.calibration["verdict"],
           "load_error_kg": {"rms": float(np.sqrt(np.mean(np.square(load_err)))) if load_err else None,
                             "max": float(np.max(np.abs(load_err))) if load_err else None}}
    for label, rows in devs.items():
        out[label] = spread_and_offset(np.array(rows))
    return out


def spread_and_offset(D: np.ndarray) -> dict:
    """Per-bin deviation over trips (rows): median over bins of the trip-to-trip std, RMS over bins of
    the mean, and the std after removing each trip's mean (the shape)."""
    full = np.all(np.isfinite(D), axis=0)
    F = D[:, full]
    shape = F - F.mean(axis=1, keepdims=True)  # each trip's own level removed
    return {"spread_N": float(np.median(np.std(F, axis=0, ddof=1))),
            "offset_N": float(np.sqrt(np.mean(np.mean(F, axis=0) ** 2))),
            "shape_spread_N": float(np.median(np.std(shape, axis=0, ddof=1)))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="mid-rise")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--trips", type=int, default=10)
    parser.add_argument("--sources", default=",".join(SOURCES))
    parser.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    parser.add_argument("--load-from-holding", action="store_true",
                        help="after calibration, every trip's load from its holding torque alone (the "
                             "known or reported load ignored): the holding-torque reference of design 1")
    parser.add_argument("--no-track-flux", action="store_true",
                        help="after calibration, keep the commissioning flux linkage (do not follow the "
                             "magnet's temperature from each trip's back-EMF, liftcore.calibration.service_trip.trip_twin)")
    parser.add_argument("--kept", action="store_true",
                        help="also show 'after' with the load level kept in the deviation (the design "
                             "before liftcore.analysis took it out)")
    parser.add_argument("--seeds", help="several drawn lifts (comma-separated; overrides --seed)")
    args = parser.parse_args(argv)
    rows = []
    seeds = [int(x) for x in args.seeds.split(",")] if args.seeds else [args.seed]
    print(f"{args.preset}, drawn lift seed(s) {', '.join(map(str, seeds))}, {args.trips} up trips, loads 0..rated; "
          "before: preset, deviation as it is; after: calibrated from two commissioning round trips"
          + ("" if args.no_track_flux else ", flux linkage from each trip's back-EMF")
          + (", every load from the holding torque alone" if args.load_from_holding else
             ", a device's load combined with the holding torque")
          + ", the load level taken out (liftcore.analysis, step 4)")
    print("per-bin deviation: trip-to-trip spread / mean offset (N)")
    head = f"{'source':34s} {'seed':>4s} {'before':>17s} {'after':>17s}"
    if args.kept:
        head += f" {'after, level kept':>19s}"
    print(head + f" {'load err rms':>12s}  verdict")
    for source in args.sources.split(","):
        for seed in seeds:
            r = measure(args.preset, seed, source, args.trips, args.load_from_holding, not args.no_track_flux,
                        args.kept)
            r["seed"] = seed
            rows.append(r)
            line = f"{source:34s} {seed:4d}"
            for label in ("before", "after") + (("after_level_kept",) if args.kept else ()):
                x = r[label]
                line += f" {x['spread_N']:7.2f} / {x['offset_N']:6.2f}"
            le = r["load_error_kg"]["rms"]
            line += f" {'' if le is None else f'{le:9.2f} kg':>12s}"
            print(line + "  " + ("activated" if r["verdict"]["activate"] else "NOT: " + "; ".join(r["verdict"]["reasons"])),
                  flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"preset": args.preset, "seeds": seeds, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
