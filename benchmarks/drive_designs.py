"""Issue 11's two physics designs, measured: the cabin friction at cruise from the drive alone
(``liftcore.calibration.service_trip.cruise_friction``), with the absolute torque and referenced to the same
trip's holding torque, against the true friction, on six trips (loads evenly from empty to rated,
up and down alternating) of a lift that differs from its twin in one way at a time: the issue's
quick-check errors (flux linkage +2.6 %, current gain -0.7 %, bearing damping -19 %), the magnet's
temperature (+-10 K over the trips at -0.1 %/K), loads reported with +-2 %, and a lift drawn
within every tolerance of liftcore.physics.mismatch. Each with the preset as the twin and with the
twin calibrated from two commissioning round trips of that lift.

Figure: RMS over the trips of (estimated - true) mean cruise friction, N. The synthetic twin holds
its car without static friction; the holding-referenced figure on a real lift also carries the
static friction at the start (the last column: +- the sliding friction of both bodies, as a std
of a uniform draw).

    python benchmarks/drive_designs.py --preset mid-rise
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))


def cases(model):
    from liftcore.physics.mismatch import Mismatch
    none = Mismatch(0.0)
    return {
        "flux linkage +2.6 %": (model.with_overrides({"motor": {"flux_linkage": model.motor.flux_linkage * 1.026}}), none, 0, 0),
        "current gain -0.7 %": (model, "i-0.7", 0, 0),
        "bearing damping -19 %": (model.with_overrides({"machine": {"bearing_damping": model.machine.bearing_damping * 0.81}}), none, 0, 0),
        "magnet temperature +-10 K": (model, none, 10.0, 0),
        "loads reported +-2 %": (model, none, 0, 0.02),
        "drawn lift (all tolerances), seed 3": (Mismatch(1.0, seed=3).lift(model), Mismatch(1.0, seed=3), 0, 0),
    }


def main(argv=None) -> int:
    from liftcore.calibration.calibrate import calibrate
    from liftcore.calibration.service_trip import cruise_friction
    from liftcore.calibration.twin_file import nominal_twin
    from liftcore.physics import twin as _twin
    from liftcore.physics.commissioning_trips import simulate_commissioning
    from liftcore.physics.params import preset
    from liftcore.physics.rails import RailSet
    from liftcore.physics.sensors import trip_log
    from liftcore.trip.triplog import TripLog

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="mid-rise")
    args = parser.parse_args(argv)
    model = preset(args.preset)
    rated = model.motion.rated_load
    lo, hi = model.motion.lowest, model.motion.highest
    rng = np.random.default_rng(7)
    print(f"{args.preset}: RMS error of the mean cruise friction over 6 trips (N)")
    print(f"{'case':38s} {'preset: absolute':>17s} {'holding':>8s} {'calibrated: absolute':>21s} {'holding':>8s} "
          f"{'static-friction std':>20s}")
    for label, (real, mismatch, temp, load_err) in cases(model).items():
        if mismatch == "i-0.7":  # one sensor error only
            def sensors(log, _g=0.993):
                return log.with_columns({c: _g * np.asarray(log[c]) for c in ("i_q", "i_d")})
        else:
            sensors = mismatch.apply_to_log
        rails = RailSet.for_lift(real)
        comm = [sensors(simulate_commissioning(real, rails, L, trip_id=f"c{k}", seed=k))
                for k, L in enumerate((0.0, rated))]
        twins = {"preset": nominal_twin(args.preset), "calibrated": calibrate(comm, args.preset)}
        errs = {(tw, ref): [] for tw in twins for ref in ("absolute", "holding")}
        bound = []
        for k, L in enumerate(np.linspace(0.0, rated, 6)):
            h0, h1 = (lo, hi) if k % 2 == 0 else (hi, lo)
            dT = temp * rng.uniform(-1, 1)
            trip_real = real.with_overrides({"motor": {"flux_linkage": real.motor.flux_linkage * (1 - 1e-3 * dT)}})
            res = _twin.run(trip_real, _twin.speed_reference(real, h0, h1, 1000.0), 1000.0, h0, load_kg=float(L), rails=rails)
            log = sensors(trip_log(res, trip_id=f"s{k}", mode="service", seed=50 + k))
            if load_err:
                log = TripLog(log.meta.model_copy(update={"load_kg": float(L) * (1 + load_err * rng.uniform(-1, 1))}),
                              dict(log.columns))
            cruise = np.abs(res.outputs["v_cabin"]) > 0.9 * model.motion.rated_speed
            truth = float(np.mean(res.outputs["f_fric_cabin"][cruise]))
            bound.append(float(np.mean(np.abs(res.outputs["f_fric_cabin"][cruise])) + np.mean(np.abs(res.outputs["f_fric_cw"][cruise]))))
            for tw_label, tw in twins.items():
                for ref in ("absolute", "holding"):
                    errs[(tw_label, ref)].append(cruise_friction(log, tw, ref)["friction_N"] - truth)
        rms = {key: math.sqrt(float(np.mean(np.square(v)))) for key, v in errs.items()}
        print(f"{label:38s} {rms[('preset', 'absolute')]:17.2f} {rms[('preset', 'holding')]:8.2f} "
              f"{rms[('calibrated', 'absolute')]:21.2f} {rms[('calibrated', 'holding')]:8.2f} "
              f"{float(np.mean(bound)) / math.sqrt(3):20.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
