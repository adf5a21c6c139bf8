"""Issue 25's repair verification figures, through the HTTP API.

Per preset and drawn lift (``DrawnLift``), the lift is calibrated from its commissioning trips, learns
its baseline over ``--learn`` full-travel service trips, then a joint of the cabin's right rail is
misaligned by ``--size`` mm until its alarm is open (and two trips more). A technician then records a
realignment at the joint's height (``POST .../maintenance-actions``); the service is forked: on one copy
the joint is realigned (the trips are healthy again), on the other the "repair" changed nothing. The
table gives, per lift, the verdict and the trips after the action it took, and whether the alarm closed.

    python benchmarks/repair.py --presets test-bench,mid-rise --seeds 7,8,9
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MAX_AFTER = 8  # trips after the action the verdict may take before it counts as none


def _upload(api, iid: int, lift, k: int, t0: dt.datetime, faults) -> None:
    trip, _ = lift.trip(k, up=k % 2 == 0, faults=faults)
    trip = type(trip)(trip.meta.model_copy(update={"start_time": t0 + dt.timedelta(hours=k)}), dict(trip.columns))
    api.upload(iid, trip)
    api.drain()


def run_lift(preset: str, seed: int, learn: int, size: float, log) -> dict:
    from liftcore.physics.mismatch import DrawnLift
    from liftcore.physics.rails import JointMisalignment
    from tests.app.real_lifts import Service

    lift = DrawnLift.draw(preset, seed)
    service = Service()
    api = service.api
    out: dict = {"preset": preset, "seed": seed}
    try:
        iid = api.create(f"{preset}-{seed}", preset, {})
        api.calibrate(iid, lift.commissioning())
        t0 = dt.datetime.now(dt.timezone.utc).replace(microsecond=0) - dt.timedelta(hours=learn + 40)
        for k in range(learn):
            _upload(api, iid, lift, k, t0, ())
        joints = lift.params.cabin_rails.joints
        joint = joints[(seed + len(joints) // 2) % len(joints)]
        fault = JointMisalignment(joint, size, "cabin-right")
        k, found = learn, None
        for j in range(10):
            _upload(api, iid, lift, k, t0, (fault,))
            k += 1
            if any(a["status"] == "open" for a in api.alarms(iid)):
                found = j + 1
                break
        out["found_after"] = found
        if found is None:
            return out
        for _ in range(2):
            _upload(api, iid, lift, k, t0, (fault,))
            k += 1
        r = api.client.post(f"/api/v1/installations/{iid}/maintenance-actions",
                            json={"kind": "realign", "height_m": joint,
                                  "performed_at": (t0 + dt.timedelta(hours=k - 0.5)).isoformat()},
                            headers=api.admin)
        assert r.status_code == 201, r.text
        action = r.json()
        out["attached"] = action["alarm_id"] is not None
        for case, faults in (("realigned", ()), ("unchanged", (fault,))):
            fork = service.fork()
            try:
                verdict = None
                for n in range(1, MAX_AFTER + 1):
                    _upload(fork.api, iid, DrawnLift.draw(preset, seed), k + n - 1, t0, faults)
                    got = fork.api.client.get(f"/api/v1/installations/{iid}/maintenance-actions",
                                              headers=fork.api.viewer).json()
                    (mine,) = [a for a in got if a["id"] == action["id"]]
                    if mine["status"] != "verifying":
                        verdict = (mine["status"], n)
                        break
                alarm = [a for a in fork.api.alarms(iid) if a["id"] == action["alarm_id"]]
                out[case] = {"verdict": verdict, "alarm": alarm[0]["status"] if alarm else None}
            finally:
                fork.close()
        log(f"{preset} {seed}: {out}")
        return out
    finally:
        service.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="test-bench,mid-rise")
    ap.add_argument("--seeds", default="7,8,9")
    ap.add_argument("--learn", type=int, default=20)
    ap.add_argument("--size", type=float, default=1.0)
    args = ap.parse_args(argv)
    rows = []
    t_start = time.perf_counter()
    for preset in args.presets.split(","):
        for seed in (int(x) for x in args.seeds.split(",")):
            rows.append(run_lift(preset, seed, args.learn, args.size, lambda m: print(m, flush=True)))
    print(f"\n{args.size:g} mm joint, realignment recorded two trips after its alarm ({time.perf_counter() - t_start:.0f} s)")
    print(f"{'lift':18s} {'found after':>11s} {'realigned: verdict, trips, alarm':>36s} {'unchanged: verdict, trips, alarm':>36s}")
    for r in rows:
        def cell(case):
            c = r.get(case)
            if not c:
                return "-"
            v = c["verdict"]
            return f"{v[0] if v else 'none'}, {v[1] if v else '>' + str(MAX_AFTER)}, {c['alarm']}"
        print(f"{r['preset'] + ' ' + str(r['seed']):18s} {str(r.get('found_after')):>11s} {cell('realigned'):>36s} "
              f"{cell('unchanged'):>36s}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
