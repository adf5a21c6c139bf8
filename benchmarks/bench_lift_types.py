"""Issue 24's cost benchmark: a new lift type's first trip, its later trips, and a preset's trip,
measured side by side in one fresh process each.

A lift type is new to liftmon when its estimator has no tuning yet: the models' code is generated
and compiled once per model (every lift type shares it: the parameters are the compiled code's
inputs), the tuning once per lift type (``liftcore.estimation.tuning.lift_tuning``: its synthetic
trips and two grid searches, a fixed number of steps reported as progress). Each shipped lift type
runs in a fresh process whose cache holds the compiled code of this checkout but no tuning:

* ``first``: ``liftcore.analysis.analyse_trip`` on the type's first trip (the tuning included);
* ``later``: the median of ``--repeat`` further trips of the same type;
* ``preset``: in the same process, the median of as many trips of the mid-rise preset, whose tuning
  is warmed first: the reference a later trip must not exceed.

Targets (issue 24): the first trip bounded (under 60 s on one core) and a later trip no dearer than
the preset's (a ratio to its own trip length, within 1.5x of the mid-rise's per second of trip).

Registered in ``run.py`` as ``lift_types``; also runs on its own::

    python benchmarks/bench_lift_types.py [--repeat N]
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from types import ModuleType

import single_core  # noqa: F401  first: one thread per pool before numpy is imported; the checkout on sys.path

ROOT = Path(__file__).resolve().parent.parent
FIRST_TRIP_TARGET_S = 60.0
LATER_PER_TRIP_SECOND_RATIO = 1.5

CHILD = r"""
import json, statistics, sys, time
import numpy as np
from liftcore.analysis import analyse_trip
from liftcore.analysis_config import AnalysisConfig
from liftcore.monitoring import binning
from liftcore.physics import sensors, twin
from liftcore.physics.params import preset

name, repeat = sys.argv[1], int(sys.argv[2])

def trip(lift, k):
    m = lift.motion
    h0, h1 = (m.lowest, m.highest) if k % 2 == 0 else (m.highest, m.lowest)
    res = twin.simulate_trip(lift, h0, h1, load_kg=0.3 * m.rated_load, rate_hz=500.0)
    log = sensors.trip_log(res, trip_id=f"{lift.name}-{k}", mode="service", seed=k)
    edges = tuple(binning.height_bins(m.lowest, m.highest, binning.default_bin_width(lift.name)))
    return log, AnalysisConfig(preset=lift.name, bin_edges=edges)

def timed(log, config):
    t0 = time.perf_counter()
    analyse_trip(log, config)
    return time.perf_counter() - t0

lift, ref = preset(name), preset("mid-rise")
ref_trips = [trip(ref, k) for k in range(repeat + 1)]
timed(*ref_trips[0])  # the preset's tuning and the process's code loading, before anything is timed
trips = [trip(lift, k) for k in range(repeat + 1)]
first = timed(*trips[0])
later = [timed(*t) for t in trips[1:]]
preset_s = [timed(*t) for t in ref_trips[1:]]
print(json.dumps({"first_s": first, "later_s": statistics.median(later), "preset_s": statistics.median(preset_s),
                  "trip_s": float(trips[0][0]["t"][-1]),
                  "preset_trip_s": float(ref_trips[0][0]["t"][-1])}))
"""


def _measure(name: str, repeat: int, cache: Path) -> dict:
    env = {**os.environ, "LIFTMON_CACHE_DIR": str(cache)}
    done = subprocess.run([sys.executable, "-c", CHILD, name, str(repeat)], env=env, cwd=ROOT,
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{name}: {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _code_cache() -> Path:
    from liftcore.codegen.numba_code import cache_dir

    return cache_dir()


def report(ctx, harness: ModuleType):
    from liftcore.physics import datasheet

    Report, Row, Target, Timing = harness.Report, harness.Row, harness.Target, harness.Timing
    rep = Report("lift types: a new type's first trip (its tuning), its later trips, the mid-rise preset's "
                 "(500 Hz, full travel, 30 % load, one fresh process per type)")
    code = _code_cache()
    for name in datasheet.builtin_names():
        if name == "mid-rise":
            continue
        with tempfile.TemporaryDirectory(prefix="liftmon-type-") as tmp:
            cache = Path(tmp) / "cache"
            shutil.copytree(code, cache / "codegen")  # compiled code: shared by every lift type
            fig = _measure(name, ctx.repeat, cache)
        per_s, ref_per_s = fig["later_s"] / fig["trip_s"], fig["preset_s"] / fig["preset_trip_s"]
        rep.rows.append(Row(f"{name}: first trip (tuning)", Timing((fig["first_s"],)),
                            figures={"trip_s": fig["trip_s"]}))
        rep.rows.append(Row(f"{name}: later trip", Timing((fig["later_s"],)),
                            figures={"per_trip_second_ms": 1e3 * per_s,
                                     "ratio_to_preset_per_trip_second": per_s / ref_per_s}))
        rep.rows.append(Row(f"{name}: mid-rise preset trip, same process", Timing((fig["preset_s"],)),
                            figures={"per_trip_second_ms": 1e3 * ref_per_s}))
        rep.targets.append(Target(f"{name}: first trip bounded", fig["first_s"], "<=", FIRST_TRIP_TARGET_S, "s"))
        rep.targets.append(Target(f"{name}: later trip per trip-second vs the preset's", per_s / ref_per_s, "<=",
                                  LATER_PER_TRIP_SECOND_RATIO, "x"))
        rep.info[name] = fig
    rep.notes.append("later trips are timed per second of trip: the types' travels differ (9 m to 60 m)")
    return rep


def register(harness: ModuleType) -> None:
    def bench_lift_types(ctx):
        return report(ctx, harness)

    harness.benchmark("lift_types", "a new lift type's first trip (its tuning) and later trips vs the "
                                    "mid-rise preset's")(bench_lift_types)


def main(argv: list[str] | None = None) -> int:
    import run as harness

    return harness.run_alone(report, "Issue 24: the cost of a new lift type's trips", argv)


if __name__ == "__main__":
    sys.exit(main())
