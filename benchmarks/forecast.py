"""Issue 25's forecast figures: how a defect's due date converges, through the HTTP API.

Per preset, one drawn lift (``DrawnLift``: its own parameters, sensors, rails) is calibrated from its
commissioning trips and learns its baseline over ``--learn`` service trips (full travel, alternating
up and down, loads 0..rated, one an hour). The service is then forked, one copy per scenario of a
joint of the cabin's right rail:

* ``linear``: working loose from 0.2 to 2 mm over 200 trips (crosses the limit at trip 144.4);
* ``jump``: healthy, then 1.8 mm from trip 40 on (crosses it at trip 40);
* ``accelerating``: 0.2 + 1.8 (j/200)^2 mm (crosses it at trip 170.0);
* ``healthy``: no change: no alarm, so no due date, ever.

After every trip, the open alarm's forecast due date (for a 1.5 mm maintenance limit) is read from
the API and turned into a trip number (the trips are an hour apart); the table gives its error
against the true crossing trip as the trips seen grow: the trip at which the misalignment made
reaches the limit. The drawn lift's own (background) misalignments at that joint, on both cabin rails
(printed), are in every size it reads, so they shift the date by their effect over the growth rate.

    python benchmarks/forecast.py --presets test-bench,mid-rise --seed 5 [--json out.json]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LIMIT_MM = 1.5
TRIPS = 200


def size_mm(scenario: str, j: int) -> float:
    if scenario == "linear":
        return 0.2 + 1.8 * j / TRIPS
    if scenario == "jump":
        return 1.8 if j >= 40 else 0.0
    if scenario == "accelerating":
        return 0.2 + 1.8 * (j / TRIPS) ** 2
    return 0.0


def true_crossing(scenario: str) -> float | None:
    """The trip at which the misalignment made (the scenario's) reaches the limit."""
    limit = LIMIT_MM
    return {"linear": (limit - 0.2) / 1.8 * TRIPS, "jump": 40.0,
            "accelerating": math.sqrt((limit - 0.2) / 1.8) * TRIPS}.get(scenario)


def joint_of(lift) -> float:
    return lift.params.cabin_rails.joints[len(lift.params.cabin_rails.joints) // 2]


def run_scenario(service, lift, iid: int, scenario: str, k0: int, t0: dt.datetime, log) -> list[dict]:
    from liftcore.physics.rails import JointMisalignment

    api = service.api
    joint = joint_of(lift)
    rows = []
    for j in range(TRIPS):
        k = k0 + j
        mm = size_mm(scenario, j)
        faults = (JointMisalignment(joint, mm, "cabin-right"),) if mm > 0 else ()
        trip, _ = lift.trip(k, up=k % 2 == 0, faults=faults)
        trip = type(trip)(trip.meta.model_copy(update={"start_time": t0 + dt.timedelta(hours=k)}), dict(trip.columns))
        api.upload(iid, trip)
        api.drain()
        open_ = [a for a in api.alarms(iid) if a["status"] in ("open", "acknowledged")]
        due = [a for a in open_ if a.get("due_at")]
        row = {"trip": j, "true_mm": mm, "alarms": len(open_)}
        if due:
            a = min(due, key=lambda a: a["due_at"])
            at = dt.datetime.fromisoformat(a["due_at"])
            row.update(due_trip=(at - t0).total_seconds() / 3600 - k0, model=a["growth_model"],
                       mm=a["misalignment_mm"], height=a["height_m"],
                       lo=(dt.datetime.fromisoformat(a["due_lo_at"]) - t0).total_seconds() / 3600 - k0
                       if a.get("due_lo_at") else None,
                       hi=(dt.datetime.fromisoformat(a["due_hi_at"]) - t0).total_seconds() / 3600 - k0
                       if a.get("due_hi_at") else None)
        rows.append(row)
        if j % 20 == 19:
            log(f"  {scenario} trip {j + 1}: {row}")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="test-bench,mid-rise")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--learn", type=int, default=40)
    ap.add_argument("--scenarios", default="linear,jump,accelerating,healthy")
    ap.add_argument("--json")
    args = ap.parse_args(argv)

    from liftcore.physics.mismatch import DrawnLift
    from tests.app.real_lifts import Service

    out = {}
    for preset in args.presets.split(","):
        lift = DrawnLift.draw(preset, args.seed)
        service = Service()
        t_start = time.perf_counter()
        iid = service.api.create(f"{preset}-{args.seed}", preset, {"maintenance_limit_mm": LIMIT_MM})
        service.api.calibrate(iid, lift.commissioning())
        t0 = dt.datetime.now(dt.timezone.utc).replace(microsecond=0) - dt.timedelta(hours=args.learn + TRIPS)
        for k in range(args.learn):
            trip, _ = lift.trip(k, up=k % 2 == 0)
            trip = type(trip)(trip.meta.model_copy(update={"start_time": t0 + dt.timedelta(hours=k)}),
                              dict(trip.columns))
            service.api.upload(iid, trip)
            service.api.drain()
        print(f"{preset} {args.seed}: calibrated and learned over {args.learn} trips "
              f"({time.perf_counter() - t_start:.0f} s)", flush=True)
        for scenario in args.scenarios.split(","):
            fork = service.fork()
            try:
                rows = run_scenario(fork, DrawnLift.draw(preset, args.seed), iid, scenario, args.learn, t0,
                                    lambda m: print(m, flush=True))
            finally:
                fork.close()
            background = {b.rail: round(b.offset_mm, 3) for b in lift.background if b.height == joint_of(lift)}
            out[f"{preset}/{scenario}"] = {"true_crossing": true_crossing(scenario), "background_mm": background,
                                           "rows": rows}
            if args.json:
                Path(args.json).write_text(json.dumps(out, indent=1, default=float))
        service.close()
    print(f"\ndue-date error (forecast trip - true crossing trip, for {LIMIT_MM} mm), by trips seen since the "
          "change began; model; 90 % interval")
    marks = (20, 40, 60, 80, 100, 120, 140, 160, 180, 200)
    print(f"{'preset/scenario':28s} " + " ".join(f"{m:>14d}" for m in marks))
    for name, r in out.items():
        true = r["true_crossing"]
        cells = []
        for m in marks:
            row = r["rows"][m - 1] if len(r["rows"]) >= m else None
            if row is None or "due_trip" not in row:
                cells.append(f"{'alarm, no date' if row and row['alarms'] else '-':>14s}")
            elif true is None:
                cells.append(f"{'DUE ' + format(row['due_trip'], '.0f'):>14s}")
            else:
                cells.append(f"{row['due_trip'] - true:+6.1f} {row['model'][:3]:>3s}    ")
        print(f"{name:28s} " + " ".join(cells))
        if name.endswith("/linear"):
            print(f"{'':28s} the lift's own misalignment at that joint, mm: {r['background_mm']}")
        if true is None:
            dated = sum("due_trip" in row for row in r["rows"])
            print(f"{'':28s} trips with an alarm: {sum(row['alarms'] > 0 for row in r['rows'])}, with a due date: {dated}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
