"""Issue 12's cost benchmark: what updating the learned baseline and the alarms adds to a trip job.

A SQLite database with one test-bench installation and ``HISTORY`` trips already stored (profiles
on car and rail height, up and down, deviations with the scatter of a real lift), then, per new
trip, the part of the trip job's results transaction that issue 12 adds:

* absolute rule: ``alarms.evaluate`` on the rail profiles (what a trip job did before);
* learned baseline: ``alarms.evaluate`` against the baseline, then ``baselines.update_after_trip``;
* the same while a defect fires (a joint's change in the last 5 trips), by each rule: the alarm
  is raised too (its row, its outbox event), with the rail profiles' fits read for its size.

Both in the same run on the same data, interleaved repeat by repeat, inside a transaction that is
rolled back (so every repeat sees the same history). Registered in ``run.py`` as ``alarms``.
"""

from __future__ import annotations

import datetime as dt
import tempfile
from types import ModuleType

import numpy as np

HISTORY = 60  # stored trips per installation
TARGET_MS = 5.0  # issue 12: the baseline and the alarms add under 5 ms to a trip job


def register(harness: ModuleType) -> None:
    def bench_alarms(ctx):
        return report(ctx, harness)

    harness.benchmark("alarms", "baseline update + alarm evaluation per trip job: learned baseline vs absolute rule")(
        bench_alarms)


FIRING_TRIPS = 5  # the last trips of the "firing" installation carry a joint's change
MODES = ("absolute", "baseline", "absolute_firing", "firing")


def _setup(url: str, mode: str) -> int:
    from app.core.db import make_engine, make_sessionmaker, migrate, session_scope
    from app.core.settings import Settings
    from app.models import Installation, Tenant, Trip, TripProfile
    from app.services import baselines
    from liftcore.monitoring import binning, rail_defects, rail_mapping
    from liftcore.physics.params import preset

    migrate(url)
    sessions = make_sessionmaker(make_engine(Settings(database_url=url)))
    p = preset("test-bench")
    edges = binning.height_bins(p.motion.lowest, p.motion.highest, 0.05)
    offsets = (-p.cabin.shoe_half_spacing, p.cabin.shoe_half_spacing)
    rng = np.random.default_rng(5)
    normal = rng.uniform(-5, 5, edges.size - 1)
    # a 1 mm joint at 1.25 m as the car-height deviation sees it: a bump at each shoe level's crossing
    centres = binning.bin_centres(edges)
    joint = sum(20.0 * np.exp(-0.5 * ((centres - 1.25 - off) / 0.04) ** 2) for off in offsets)
    t0 = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)
    with session_scope(sessions) as s:
        s.add(Tenant(id=1, name="bench"))
        s.flush()
        inst = Installation(tenant_id=1, name=f"bench-{mode}", preset="test-bench", overrides={}, twin_version=1,
                            estimator={}, bins={"z_min": p.motion.lowest, "z_max": p.motion.highest, "width_m": 0.05},
                            alarm_config={"mode": "absolute" if mode.startswith("absolute") else "baseline",
                                          "threshold_n": 10.0, "k": 3, "n": 5})
        s.add(inst)
        s.flush()
        for k in range(HISTORY):
            trip = Trip(tenant_id=1, installation_id=inst.id, trip_uid=f"t{k}", started_at=t0 + dt.timedelta(hours=k),
                        load_kg=float(rng.uniform(0, 20)), mode="service", fmt="parquet", sha256="0" * 64,
                        size_bytes=1, storage_path=f"x{k}", n_samples=1, duration_s=1.0, meta={})
            s.add(trip)
            s.flush()
            for direction in ("up", "down"):
                dev = normal + rng.normal(0, 1.0, normal.size)
                if mode.endswith("firing") and k >= HISTORY - FIRING_TRIPS:
                    # more friction either way: the deviation (along +z) has the travel's sign flipped
                    dev = dev - rail_defects.RESISTANCE_SIGN[direction] * joint
                rail = rail_mapping.map_to_rail(edges, dev, offsets)
                s.add(TripProfile(tenant_id=1, installation_id=inst.id, trip_id=trip.id, direction=direction,
                                  started_at=trip.started_at, height_basis="car", bin_edges=edges.tolist(),
                                  counts=[100] * dev.size, estimated=dev.tolist(), twin=[0.0] * dev.size,
                                  deviation=dev.tolist(), measured=None, meta={}))
                s.add(TripProfile(tenant_id=1, installation_id=inst.id, trip_id=trip.id, direction=direction,
                                  started_at=trip.started_at, height_basis="rail",
                                  bin_edges=[float(e) for e in rail.bin_edges], counts=[100] * (len(rail.bin_edges) - 1),
                                  estimated=None, twin=None,
                                  deviation=[None if not np.isfinite(x) else float(x) for x in rail.deviation],
                                  measured=None, defects=[], meta={}))
            s.flush()
            if not mode.startswith("absolute"):
                baselines.update_after_trip(s, inst, trip.id)
        return sessions, inst.id, trip.id


def report(ctx, harness: ModuleType):
    import statistics
    import time

    from sqlalchemy import update

    from app.models import DeviationBaseline, Installation
    from app.services import alarms, baselines

    Report, Row, Target, Timing = harness.Report, harness.Row, harness.Target, harness.Timing
    rows, ms = [], {}
    with tempfile.TemporaryDirectory(prefix="liftmon-bench-alarms-") as tmp:
        setups = {mode: _setup(f"sqlite:///{tmp}/{mode}.db", mode) for mode in MODES}

        cpu: dict[str, list[float]] = {mode: [] for mode in setups}

        def one_trip(mode: str) -> float:
            sessions, iid, trip_id = setups[mode]
            with sessions() as s:
                inst = s.get(Installation, iid)
                # the last trip is folded in once already; forget that, so the update runs as for a new trip
                s.execute(update(DeviationBaseline).values(last_trip_id=None))
                t0, c0 = time.perf_counter(), time.process_time()
                raised = alarms.evaluate(s, inst, trip_id)
                if mode.endswith("firing"):
                    assert raised, f"the {mode} installation raised no alarm"
                if not mode.startswith("absolute"):
                    baselines.update_after_trip(s, inst, trip_id)
                s.flush()
                took = time.perf_counter() - t0
                cpu[mode].append(time.process_time() - c0)
                s.rollback()
            return took

        for mode in setups:
            one_trip(mode)  # warm: imports, statement caches
        # the two modes interleaved, so that both see the same machine state (a shared machine's load
        # moves in seconds; one mode's repeats after the other's would compare two moments)
        times: dict[str, list[float]] = {mode: [] for mode in setups}
        for _ in range(max(ctx.repeat, 40)):
            for mode in setups:
                times[mode].append(one_trip(mode))
        for mode in setups:
            timing = Timing(tuple(times[mode]))
            ms[mode] = 1e3 * statistics.median(timing.times)
            # CPU time of the process beside the wall time: on a loaded machine the wall time of a few
            # milliseconds of work is mostly waiting for a CPU
            ms["cpu_" + mode] = 1e3 * statistics.median(cpu[mode][-len(times[mode]):])
            label = {"absolute": "absolute: evaluate", "baseline": "baseline: evaluate + baseline update",
                     "absolute_firing": "absolute, a defect firing: evaluate (alarm raised)",
                     "firing": "baseline, a defect firing: evaluate (alarm raised) + update"}[mode]
            rows.append(Row(label, timing,
                            {"ms_per_trip": ms[mode], "cpu_ms_per_trip": ms["cpu_" + mode]}))
    return Report("alarm rules per trip job (SQLite, one installation, 60 stored trips, 36 bins per direction)",
                  rows, [Target("added to a trip job: baseline update + alarms minus the absolute rule's evaluation "
                                "it replaces", ms["baseline"] - ms["absolute"], "<=", TARGET_MS, "ms"),
                         Target("the same on a trip whose defect raises an alarm (either rule raises it)",
                                ms["firing"] - ms["absolute_firing"], "<=", TARGET_MS, "ms"),
                         Target("baseline update + alarms per trip job, in all", ms["baseline"], "<=", 4 * TARGET_MS, "ms")],
                  [f"learned baseline / absolute rule: {ms['baseline'] / ms['absolute']:.2f}x (same run, same data)",
                   f"CPU time per trip job: absolute {ms['cpu_absolute']:.2f} ms, baseline {ms['cpu_baseline']:.2f} ms, "
                   f"added {ms['cpu_baseline'] - ms['cpu_absolute']:.2f} ms; a defect firing: absolute "
                   f"{ms['cpu_absolute_firing']:.2f} ms, baseline {ms['cpu_firing']:.2f} ms"])
