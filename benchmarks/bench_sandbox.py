"""Issue 21's benchmark: what the FMU sandbox costs a trip analysis with an FMU twin, and its start-up.

Side by side in one run, interleaved round by round, medians of wall time (the sandbox's cost is
the extra processes and mounts, which CPU time of this process would not see):

* start-up: a bare interpreter (``python -I -S -c pass``) started inside the sandbox
  (``liftcore.fmi.sandbox``) and started plainly with the same limits and empty environment;
* a trip analysis with an FMU twin, as the service runs it: the exported twin FMU (Co-Simulation)
  run in its child (``run_isolated``), then the x5np + y6 EKF, once with the sandbox and
  once without (the same child, limits and environment, no bwrap). The
  outputs of the two must be equal to the last digit.

Target (issue 21): the sandbox adds at most 10 % to the analysis; its start-up a few milliseconds.
Registered in ``run.py`` as ``sandbox``.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np

ROUNDS = 5
H0, H1, LOAD = 0.35, 2.15, 10.0


def register(harness: ModuleType) -> None:
    def bench_sandbox(ctx):
        return report(ctx, harness)

    harness.benchmark("sandbox", "the FMU sandbox's cost: start-up, and a trip analysis with an FMU twin, "
                                 "sandboxed vs not")(bench_sandbox)


def report(ctx, harness: ModuleType):
    from liftcore.estimation import ekf
    from liftcore.fmi import export, sandbox
    from liftcore.fmi.isolation import twin_for_log_isolated
    from liftcore.physics import sensors, twin
    from liftcore.physics.params import preset

    Report, Row, Target, Timing = harness.Report, harness.Row, harness.Target, harness.Timing
    problem = sandbox.availability()
    if problem:
        rep = Report("sandbox: not measured")
        rep.notes.append(problem)
        return rep
    params = preset("test-bench")
    result = twin.simulate_trip(params, H0, H1, load_kg=LOAD)
    log = sensors.trip_log(result, trip_id="bench-sandbox", mode="service", seed=11)
    tmp = tempfile.TemporaryDirectory(prefix="liftmon-bench-sandbox-")
    fmu = export.export_fmu(Path(tmp.name) / "twin.fmu", "twin", "test-bench", start_height=H0, load_kg=LOAD,
                            rate_hz=log.meta.rate_hz, kind="cs").path
    limits = sandbox.Limits()
    bare = [sys.executable, "-I", "-S", "-c", "pass"]

    def start(unsandboxed):
        return lambda: sandbox._run(bare, binds={}, stdin=None, limits=limits, unsandboxed=unsandboxed)

    def analysis(unsandboxed):
        def run():
            # run_python takes the sandbox whenever it works (``unsandboxed`` only allows a plain
            # child where it cannot start): for the reference, it is told the sandbox cannot
            real = sandbox.availability
            if unsandboxed:
                sandbox.availability = lambda: "benchmark reference: a plain child"
            try:
                tw = twin_for_log_isolated(log, params, fmu, kind="cs", unsandboxed=unsandboxed)
            finally:
                sandbox.availability = real
            ekf.run_ekf("x5np", "y6", log, params, twin_result=tw)
            return tw
        return run

    variants = {"start-up, sandboxed": start(False), "start-up, plain child": start(True),
                "analysis, sandboxed": analysis(False), "analysis, plain child": analysis(True)}
    analysis(True)()  # warm-up: numba caches, the FMU's first unpack
    wall = {k: [] for k in variants}
    out = {}
    for _ in range(max(ROUNDS, ctx.repeat // 2)):
        for label, fn in variants.items():
            t0 = time.perf_counter()
            out[label] = fn()
            wall[label].append(time.perf_counter() - t0)
    tmp.cleanup()
    med = {k: statistics.median(v) for k, v in wall.items()}
    a, b = out["analysis, sandboxed"], out["analysis, plain child"]
    same = all(np.array_equal(a.outputs[q], b.outputs[q]) for q in b.outputs) and set(a.outputs) == set(b.outputs)
    duration = (log.n_rows - 1) / log.meta.rate_hz
    rep = Report(f"sandbox: test-bench trip {H0} m -> {H1} m, {duration:.2f} s at {log.meta.rate_hz:g} Hz, "
                 f"exported twin FMU (CS) + x5np/y6 EKF; wall time, medians of {len(wall['analysis, sandboxed'])}")
    for label in variants:
        rep.rows.append(Row(label, Timing(tuple(wall[label]))))
    startup_ms = (med["start-up, sandboxed"] - med["start-up, plain child"]) * 1e3
    overhead = med["analysis, sandboxed"] / med["analysis, plain child"] - 1.0
    rep.targets.append(Target("sandbox's start-up over a plain child", startup_ms, "<=", 20.0, "ms"))
    rep.targets.append(Target("sandbox's share of a trip analysis with an FMU twin", overhead * 100, "<=", 10.0, "%"))
    rep.targets.append(Target("outputs inside and outside equal to the last digit", float(same), ">=", 1.0))
    rep.notes.append(f"start-up {med['start-up, sandboxed'] * 1e3:.1f} ms sandboxed vs "
                     f"{med['start-up, plain child'] * 1e3:.1f} ms plain (+{startup_ms:.1f} ms); analysis "
                     f"{med['analysis, sandboxed']:.3f} s vs {med['analysis, plain child']:.3f} s "
                     f"({overhead * 100:+.1f} %)")
    rep.info.update({"startup_ms": startup_ms, "analysis_overhead": overhead, "medians_s": med})
    return rep
