"""Issue 25's rail side: what the drive signals can say about which cabin rail a misaligned joint is on.

Two measurements on the twin, per lift type, a 1 mm joint at mid-travel, full-travel trips up at 1 kHz:

1. **The mirror.** A joint on the left rail with the load at x = +e (towards the right rail, x is the
   rail-to-rail axis) against the same joint on the right rail with the load at x = -e: the logged
   service channels (encoder, currents, voltages) of the two trips, their largest difference against
   the channel's range. The equations are mirror-symmetric about the car's centre plane, so the two
   trips are the same trip: no estimator of any kind can tell them apart from these channels. With
   the load's position unknown (the trip log does not carry it; passengers stand where they like, on
   either side with the same odds), the rail side is therefore not identifiable from drive signals.
2. **What a known load position would give.** The same joint on the left and on the right rail at one
   known load x-offset: the largest difference between the two friction responses, against the
   response's peak. This is what a trip log that carried the load's position (a car-floor weighing
   device with corner cells) would have to separate the rails by, against the estimator's per-bin
   noise (about 1 N on the mid-rise).

    python benchmarks/rail_side.py [--presets mid-rise,goods] [--offsets 0.1,0.2,0.3]
"""

from __future__ import annotations

import argparse

import single_core  # noqa: F401  first: one thread per pool before numpy is imported; the checkout on sys.path

CHANNELS = ("phi", "i_q", "i_d", "v_q", "v_d")


def main(argv=None) -> int:
    import numpy as np

    from liftcore.monitoring.defect_size import misalignment_response
    from liftcore.physics import datasheet, twin
    from liftcore.physics.params import preset
    from liftcore.physics.rails import JointMisalignment, RailSet

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default=",".join(datasheet.builtin_names()))
    ap.add_argument("--offsets", default="0.1,0.2,0.3", help="load x-offsets, m (limited to 0.8 of the half gauge)")
    ap.add_argument("--load", type=float, default=0.5, help="load, share of rated")
    args = ap.parse_args(argv)
    rate = 1000.0
    print("1 mm joint at mid-travel, full travel up at 1 kHz, load "
          f"{args.load:.0%} of rated\n")
    print(f"{'lift':14s} {'x m':>5s}  {'mirror: max |diff| / range of the drive channels':>48s}   "
          f"{'known x: |left - right| / peak':>30s}  peak N")
    for name in args.presets.split(","):
        p = preset(name)
        m = p.motion
        w = twin.speed_reference(p, m.lowest, m.highest, rate)
        h = 0.5 * (m.lowest + m.highest)
        load = args.load * m.rated_load
        for e in (float(v) for v in args.offsets.split(",")):
            e = min(e, 0.8 * p.cabin.half_gauge)

            def trip(rail: str, x: float, h=h, p=p, w=w, load=load, m=m):
                return twin.run(p, w, rate, m.lowest, load_kg=load, load_offset=(x, 0.0),
                                rails=RailSet.for_lift(p, [JointMisalignment(h, 1.0, rail)]))

            a, b = trip("cabin-left", e), trip("cabin-right", -e)
            mirror = max(float(np.max(np.abs(a.outputs[c] - b.outputs[c])))
                         / max(float(np.ptp(a.outputs[c])), 1e-12) for c in CHANNELS if c in a.outputs)
            healthy = twin.run(p, w, rate, m.lowest, load_kg=load, load_offset=(e, 0.0))
            left, right = (misalignment_response(healthy, [JointMisalignment(h, 1.0, r)])
                           for r in ("cabin-left", "cabin-right"))
            peak = float(np.max(np.abs(left)))
            known = float(np.max(np.abs(left - right))) / max(peak, 1e-12)
            print(f"{name:14s} {e:5.2f}  {mirror:48.2e}   {known:30.3f}  {peak:6.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
