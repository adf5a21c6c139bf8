"""Print the defect-location figures of issue 10 items 4-5: height error and misalignment error per
case, on the test bench through the estimator (x5np + y6) and on mid-rise on the true friction channel
and through the estimator. ``PYTHONPATH=. python docs/defect_figures.py``"""

from __future__ import annotations

import numpy as np

from liftcore import analysis
from liftcore.estimation import ekf
from liftcore.monitoring import binning
from liftcore.physics import params, rails, sensors, twin

CASES = [  # preset, from, to, joints (height, mm, rail), load kg
    ("test-bench", 0.4, 2.1, ((1.25, 1.0, "cabin-right"),), 10.0),
    ("test-bench", 2.1, 0.4, ((1.25, 1.0, "cabin-right"),), 10.0),
    ("test-bench", 2.1, 0.4, ((0.625, 2.5, "cabin-right"),), 0.0),
    ("test-bench", 0.4, 2.1, ((0.625, 1.5, "cabin-left"), (1.875, 3.0, "cabin-left")), 15.0),
    ("test-bench", 2.1, 0.4, ((1.25, 2.0, "cabin-left"), (1.875, 1.2, "cabin-left")), 20.0),
    ("mid-rise", 2.0, 18.0, ((10.0, 2.0, "cabin-right"),), 300.0),
    ("mid-rise", 18.0, 2.0, ((10.0, 2.0, "cabin-right"),), 300.0),
    ("mid-rise", 2.0, 20.0, ((15.0, 1.5, "cabin-right"),), 200.0),
    ("mid-rise", 20.0, 2.0, ((5.0, 2.5, "cabin-right"),), 0.0),
    ("mid-rise", 3.0, 21.0, ((10.0, 3.0, "cabin-left"),), 500.0),
    ("mid-rise", 21.0, 2.5, ((5.0, 1.0, "cabin-left"), (15.0, 3.0, "cabin-left")), 400.0),
    ("mid-rise", 2.0, 16.0, ((7.7, 2.0, "cabin-right"),), 630.0),
]


def main() -> None:
    print("preset      trip        load  channel    true h/mm    -> found h (err)      mm ± sd (err)     n_defects")
    for name, h0, h1, joints, load in CASES:
        p = params.preset(name)
        faults = [rails.JointMisalignment(h, mm, r) for h, mm, r in joints]
        res = twin.simulate_trip(p, h0, h1, load_kg=load, faults=faults, rate_hz=500.0)
        log = sensors.trip_log(res, trip_id="t", mode="service", seed=3, faults=faults)
        width = 0.25 if name == "mid-rise" else 0.05
        edges = binning.height_bins(p.motion.lowest, p.motion.highest, width)
        threshold = 10.0 if name == "mid-rise" else 5.0
        runs = [("estimate", analysis.analyse_trip(log, {"preset": name, "bin_edges": edges.tolist(),
                                                         "alarms": {"threshold_n": threshold}}))]
        if name == "mid-rise":
            healthy = ekf.twin_for_log(log, p)
            runs.insert(0, ("true", analysis.analyse_friction(
                np.asarray(log["true_z_cabin"]), np.asarray(log["true_v_cabin"]),
                np.asarray(log["true_f_fric_cabin"]), healthy, edges, threshold_n=threshold)))
        for channel, a in runs:
            (_, prof), = a.directions.items()
            for h, mm, _ in joints:
                d = min(prof.defects, key=lambda d: abs(d.height - h)) if prof.defects else None
                found = "none" if d is None else (
                    f"{d.height:6.3f} ({d.height - h:+.3f} m)  "
                    + (f"{d.misalignment_mm:5.2f} ± {d.misalignment_sd_mm:.2f} ({(d.misalignment_mm - mm) / mm:+.1%})"
                       if d.misalignment_mm is not None else f"-- ({d.fit_note})"))
                print(f"{name:11} {h0:4.1f}->{h1:4.1f}  {load:5.0f}  {channel:9}  {h:6.3f}/{mm:3.1f}  -> {found}"
                      f"   {len(prof.defects)}")


if __name__ == "__main__":
    main()
