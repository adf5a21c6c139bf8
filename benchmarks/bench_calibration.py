"""Issue 11's benchmark: a calibration from two commissioning trips, on one core, beside one twin
run of the same trip measured in the same run.

The trips: the mid-rise lift (the larger problem: 20 m of travel, 5 segments per rail, ~50 s per
round trip at 1 kHz), drawn within liftcore.physics.mismatch's nominal tolerances (seed 3), with its
own mu_eq per segment and rail; two round trips bottom -> top -> bottom, empty and at rated load
(``liftcore.physics.commissioning_trips.simulate_commissioning``). Timed:

* ``calibrate``: ``liftcore.calibration.calibrate`` on the two logs (two fixed-point passes: per
  pass and trip one twin run, the shoe-force regressors and both least-squares fits);
* the reference: one ``twin.run`` of one of those round trips with the same parameters.

Target: the calibration under 10 s (issue 11). The first calibration in a process also loads the
compiled output function for calls from Python (numba cache); it is timed on its own as warm-up.

Registered in ``run.py`` as ``calibration``; also runs on its own::

    python benchmarks/bench_calibration.py [--repeat N]
"""

from __future__ import annotations

import sys
import time
from types import ModuleType

import numpy as np
import single_core  # noqa: F401  first: one thread per pool before numpy is imported; the checkout on sys.path

TARGET_S = 10.0  # issue 11: a calibration from two commissioning trips in under 10 s on one core


def problem():
    from liftcore.physics.commissioning_trips import simulate_commissioning
    from liftcore.physics.mismatch import Mismatch
    from liftcore.physics.params import preset
    from liftcore.physics.rails import RailSet

    model = preset("mid-rise")
    mismatch = Mismatch(1.0, seed=3)
    real = mismatch.lift(model)
    rng = np.random.default_rng(103)
    n = int(model.cabin_rails.n_segments)
    mu = {r: tuple(model.cabin_rails.mu_nominal * (1 + rng.uniform(-0.25, 0.25, n)))
          for r in ("cabin-left", "cabin-right", "cw-left", "cw-right")}
    rails = RailSet.for_lift(real, (), mu)
    logs = [simulate_commissioning(real, rails, load, trip_id=f"c{k}", mismatch=mismatch, seed=k)
            for k, load in enumerate((0.0, model.motion.rated_load))]
    return model, logs, mu


def register(harness: ModuleType) -> None:
    def bench_calibration(ctx):
        return report(ctx, harness)

    harness.benchmark("calibration", "calibration of a mid-rise twin from two commissioning round trips "
                                     "vs one twin run")(bench_calibration)


def report(ctx, harness: ModuleType):
    from liftcore.calibration.calibrate import calibrate
    from liftcore.estimation.ekf import start_height
    from liftcore.physics import twin as _twin

    Report, Row, Target = harness.Report, harness.Row, harness.Target
    model, logs, mu = problem()
    t0 = time.perf_counter()
    first = calibrate(logs, "mid-rise")
    warm = time.perf_counter() - t0
    log = logs[0]
    w = np.asarray(log["w_ref"])

    def twin_run():
        return _twin.run(model, w, log.meta.rate_hz, start_height(log), load_kg=0.0)

    twin_run()
    t_twin, _ = ctx.time(twin_run)
    t_cal, twin = ctx.time(lambda: calibrate(logs, "mid-rise"))
    rep = Report(f"calibration: mid-rise, two commissioning round trips of {log.n_rows} samples at "
                 f"{log.meta.rate_hz:g} Hz (empty, rated), drawn lift seed 3")
    rep.rows.append(Row("warm-up: first calibrate in this process", harness.Timing((warm,)),
                        note="includes loading the compiled output function for calls from Python"))
    rep.rows.append(Row("reference: one twin.run of one round trip", t_twin))
    segs = twin.calibration["cabin"]["segments"]
    errs = [abs(row["mean"]["value"] / (0.5 * (mu["cabin-left"][row["segment"]] + mu["cabin-right"][row["segment"]])) - 1)
            for row in segs if row["passed"]]
    rep.rows.append(Row("calibrate (2 trips, 2 passes)", t_cal,
                        figures={"ratio_to_twin_run": t_cal.median / t_twin.median,
                                 "max_mu_error_percent": 100 * max(errs)}))
    rep.targets.append(Target("calibration from two commissioning trips", t_cal.median, "<=", TARGET_S, "s"))
    rep.notes.append(f"calibrate {t_cal.median:.2f} s = {t_cal.median / t_twin.median:.0f} twin runs "
                     f"({t_twin.median * 1e3:.0f} ms each); verdict "
                     f"{'activated' if twin.calibration['verdict']['activate'] else 'not activated'}")
    rep.info.update({"calibrate_s": t_cal.median, "twin_run_s": t_twin.median, "warmup_s": warm,
                     "samples_per_trip": log.n_rows, "verdict": twin.calibration["verdict"],
                     "first_verdict": first.calibration["verdict"]["activate"]})
    return rep


def main(argv: list[str] | None = None) -> int:
    import run as harness

    return harness.run_alone(report, "Issue 11: calibration from two commissioning trips", argv)


if __name__ == "__main__":
    sys.exit(main())
