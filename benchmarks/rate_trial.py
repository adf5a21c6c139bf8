"""Issue 26's first lead, measured: can the estimator run at a lower rate than the log's and give the
same KPIs? Each 1 kHz trip of a drawn mid-rise is analysed as the service does (its estimator at the
log's rate, the lift's tuning), then again on the same log with every channel averaged over blocks of
``d`` samples (1000/d Hz), the estimator tuned for the same filter per unit time: the per-step process
variances Q times d (the same random-walk intensity), the measurement variances R over d (the averaged
noise). The car-height deviation profiles (the KPI, after the load level) are compared bin by bin,
in units of the learned spread (the bins' robust spread over the 1 kHz trips of the same direction).

    python benchmarks/rate_trial.py [--seed 43] [--trips 16] [--factors 2,4] [--tuning matched|lift]
                                    [--model x5np --sensors y6]

``--tuning lift`` takes instead the lift's own tuning derived at the lower rate (``lift_tuning``,
what the service would run on a log at that rate), the trial of stop 32. ``--model`` and ``--sensors``
take another estimator of the family (its own tuning at 1 kHz); its 1 kHz KPIs are then also compared
with the service's (x5np, y6), in the same spreads.

Measured (stop 34, drawn mid-rise seed 43, 16 trips, 8 up and 8 down; the spread over all loads of a
direction, 6.6-11.7 N median, wider than a learned cell's, so these understate the move in learned
spreads): matched tuning, 500 Hz: the KPIs moved by a median 3.3 spreads (1 % of bins under 0.1),
the estimator 1.6x cheaper; 250 Hz: 1.6 spreads (4 % under 0.1), 2.5x cheaper. The lift's own tuning
at the lower rate gave the same to two figures (3.0 and 1.6 spreads): the tuning is not what moves them.
``--model x13 --sensors y18`` (no drive or machine states: the torque from the measured currents, the
encoder and the motor's angle measured; 7 states): its KPIs move by a median 0.077 of its spread at 500
Hz and 0.10 at 250 Hz (max 1.7 and 2.5), and its estimator costs 20.4 ms at 1 kHz and 12.4 at 250 Hz
against the service's 54.0 (side by side); but its 1 kHz KPIs are 1.6 of the service's spreads from the
service's, and on the fleet (``fleet_alarms.py --estimator x13:y18``) it raised 13 false alarms where
the service's estimator raised none.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import single_core  # noqa: E402,F401,I001  one thread per pool before numpy is imported
import numpy as np  # noqa: E402

from liftcore import analysis  # noqa: E402
from liftcore.estimation import ekf  # noqa: E402
from liftcore.estimation.family import build_model  # noqa: E402
from liftcore.estimation.tuning import lift_tuning  # noqa: E402
from liftcore.monitoring import binning  # noqa: E402
from liftcore.monitoring.baseline import MAD_TO_SIGMA  # noqa: E402
from liftcore.physics import trip_patterns  # noqa: E402
from liftcore.physics.mismatch import DrawnLift  # noqa: E402
from liftcore.physics.params import preset  # noqa: E402
from liftcore.physics.sensors import default_noise  # noqa: E402

P = preset("mid-rise")
M = P.motion
SERVICE = ("x5np", "y6")
EDGES = binning.height_bins(M.lowest, M.highest, binning.bin_width(P))


def block_mean(log, d: int):
    """The log with every channel averaged over consecutive blocks of d samples (a trailing part
    block dropped), at 1/d of its rate: what an anti-aliased logger at that rate would record."""
    n = log.n_rows // d * d
    cols = {name: np.asarray(a[:n], float).reshape(-1, d).mean(axis=1) for name, a in log.columns.items()}
    meta = log.meta.model_copy(update={"rate_hz": log.meta.rate_hz / d})
    return type(log)(meta, cols)


def matched_tuning(model, sensors: str, tuning: ekf.Tuning, d: int) -> ekf.Tuning:
    """The same filter per unit time at 1/d of the rate: Q per step times d, R over d."""
    noise = default_noise(P)
    channels = model.sensor_rows(sensors).channels
    r = {c: (tuning.r or {}).get(c, ekf.measurement_variance(c, noise)) / d for c in channels}
    return ekf.Tuning(q={s: v * d for s, v in tuning.q.items()}, p0=dict(tuning.p0), r=r,
                      q_scale=tuning.q_scale, p0_from_twin=tuning.p0_from_twin)


def kpi(model, sensors: str, log, tuning, tw=None):
    """(the trip's direction, its deviation profile as the service bins it, estimator CPU seconds);
    ``tw`` the twin's run of ``log`` when it has been run already."""
    tw = tw if tw is not None else ekf.twin_for_log(log, P)
    t0 = time.process_time()
    res = ekf.run_ekf(model, sensors, log, P, twin_result=tw, tuning=tuning, prior="twin", smoother="states")
    cpu = time.process_time() - t0
    a = analysis.analyse_friction(res.smoothed("z_c"), res.smoothed("dz_c"), res.smoothed("f_fric_c"), tw, EDGES,
                                  fit=False, load_sensitivity=analysis.load_sensitivity(tw))
    ((direction, prof),) = a.directions.items()
    return direction, np.asarray(prof.deviation, float), cpu


def robust_spread(rows: np.ndarray) -> np.ndarray:
    """Per bin, the median absolute deviation over trips as a standard deviation (NaN where fewer than
    4 trips)."""
    med = np.nanmedian(rows, axis=0)
    mad = MAD_TO_SIGMA * np.nanmedian(np.abs(rows - med), axis=0)
    mad[np.sum(np.isfinite(rows), axis=0) < 4] = np.nan
    return mad


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=43)
    ap.add_argument("--trips", type=int, default=16)
    ap.add_argument("--factors", default="2,4", help="block lengths d (the estimator at 1000/d Hz)")
    ap.add_argument("--tuning", choices=("matched", "lift"), default="matched")
    ap.add_argument("--model", default=SERVICE[0], help="the estimation model (a catalogue name or groups)")
    ap.add_argument("--sensors", default=SERVICE[1], help="its sensor set")
    args = ap.parse_args(argv)
    factors = [int(f) for f in args.factors.split(",")]
    lift = DrawnLift.draw("mid-rise", args.seed)
    rng = np.random.default_rng(args.seed)
    stops = trip_patterns.landings(lift.params)
    model, sensors = build_model(args.model), args.sensors
    other = (args.model, sensors) != SERVICE
    service_model, service_tuning = build_model(SERVICE[0]), lift_tuning(P, *SERVICE, "twin", 1000.0).tuning
    base = lift_tuning(P, args.model, sensors, "twin", 1000.0).tuning
    tunings = {d: matched_tuning(model, sensors, base, d) if args.tuning == "matched"
               else lift_tuning(P, args.model, sensors, "twin", 1000.0 / d).tuning for d in factors}
    ref: dict[str, list] = {}
    service: dict[str, list] = {}
    low: dict[int, dict[str, list]] = {d: {} for d in factors}
    cpu: dict[int, list[float]] = {0: [], 1: [], **{d: [] for d in factors}}  # 0: the service's estimator
    for k in range(args.trips):
        plan = trip_patterns.plan_trip(rng, lift.params, stops, {"full": 1.0})
        h0, h1 = (M.lowest, M.highest) if k % 2 == 0 else (M.highest, M.lowest)
        plan = trip_patterns.TripPlan("full", h0, h1, plan.load_fraction, plan.device_error, plan.noise_seed,
                                      floors=len(stops) - 1)
        log = trip_patterns.trip_log(lift, plan, k, rate_hz=1000.0)
        tw = ekf.twin_for_log(log, P)
        direction, dev, c = kpi(model, sensors, log, base, tw)
        ref.setdefault(direction, []).append(dev)
        cpu[1].append(c)
        if other:
            _, dev_s, c = kpi(service_model, SERVICE[1], log, service_tuning, tw)
            service.setdefault(direction, []).append(dev_s)
            cpu[0].append(c)
        for d in factors:
            _, dev_d, c = kpi(model, sensors, block_mean(log, d), tunings[d])
            low[d].setdefault(direction, []).append(dev_d)
            cpu[d].append(c)
        print(f"trip {k} ({direction}, {log.meta.load_kg:.0f} kg) done", file=sys.stderr, flush=True)
    print(f"drawn mid-rise seed {args.seed}, {args.trips} full-travel trips, {model.name} + {sensors}, "
          f"tuning {args.tuning}")
    if other:
        moved_all = []
        for direction, rows in service.items():
            r = np.array(rows)
            moved = np.abs(np.array(ref[direction]) - r) / robust_spread(r)
            moved_all.append(moved[np.isfinite(moved)])
        allm = np.concatenate(moved_all)
        print(f"1000 Hz against the service's {'+'.join(SERVICE)} at 1000 Hz: KPIs moved by a median "
              f"{np.median(allm):.3f} of its spread, share of bins under 0.1: {np.mean(allm < 0.1):.3f}; the "
              f"service's estimator and smoother {1e3 * np.median(cpu[0]):.1f} ms CPU a trip "
              f"({np.median(cpu[0]) / np.median(cpu[1]):.2f}x this one's)")
    print(f"1000 Hz: estimator and smoother {1e3 * np.median(cpu[1]):.1f} ms CPU a trip (median)")
    for d in factors:
        moved_all = []
        for direction, rows in ref.items():
            r = np.array(rows)
            spread = robust_spread(r)
            moved = np.abs(np.array(low[d][direction]) - r) / spread
            moved_all.append(moved[np.isfinite(moved)])
            print(f"  {1000 // d} Hz, {direction}: spread median {np.nanmedian(spread):.2f} N; KPI moved by a median "
                  f"{np.median(moved[np.isfinite(moved)]):.3f} spread, p90 {np.nanquantile(moved, 0.9):.3f}, "
                  f"max {np.nanmax(moved):.3f}")
        allm = np.concatenate(moved_all)
        print(f"{1000 // d} Hz: estimator and smoother {1e3 * np.median(cpu[d]):.1f} ms CPU a trip "
              f"({np.median(cpu[1]) / np.median(cpu[d]):.2f}x cheaper); KPIs moved by a median {np.median(allm):.3f} "
              f"learned spread, share of bins under 0.1: {np.mean(allm < 0.1):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
