"""Issue 15's benchmark: trip analyses per core-second with an FMU as the twin against the native twin.

One trip analysis is what ``liftmon estimate`` does for a trip: the twin's run of the trip's speed
reference (the counterweight-friction virtual input and the cabin-friction prediction), then the
x5np + y6 EKF over the log. Three twins, measured in the same run, interleaved round by round:

* native: ``twin.run`` (the compiled numba AB2);
* FMU, Co-Simulation: the exported twin FMU stepped by ``liftcore.fmi.twin`` (the FMU's own
  AB2 in C, one ``fmi2DoStep`` per log sample);
* FMU, Model Exchange: the same FMU integrated by the importer's Python AB2, inputs set at every
  stage (four ctypes calls per internal step).

Figures are CPU seconds of this process (``time.process_time``; one thread), so "per core-second"
does not depend on how busy the shared machine is; wall times are shown as well. The FMU runs
must agree with the native twin (relative RMS on the cabin friction) or the comparison is void.

Registered in ``run.py`` as ``fmu``.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np

ROUNDS = 3
H0, H1, LOAD = 0.35, 2.15, 10.0


def register(harness: ModuleType) -> None:
    def bench_fmu(ctx):
        return report(ctx, harness)

    harness.benchmark("fmu", "trip analyses per core-second: FMU twin (CS, ME) vs the native twin")(bench_fmu)


def report(ctx, harness: ModuleType):
    from liftcore.estimation import ekf
    from liftcore.fmi import export
    from liftcore.fmi.twin import FMUTwin, twin_for_log
    from liftcore.physics import sensors, twin
    from liftcore.physics.params import preset
    from liftcore.physics.rails import JointMisalignment, RailSet

    Report, Row, Target, Timing = harness.Report, harness.Row, harness.Target, harness.Timing
    params = preset("test-bench")
    rails = RailSet.for_lift(params, [JointMisalignment(1.25, 1.0)])
    result = twin.simulate_trip(params, H0, H1, load_kg=LOAD, rails=rails)
    log = sensors.trip_log(result, trip_id="bench-fmu", mode="service", seed=11)
    tmp = tempfile.TemporaryDirectory(prefix="liftmon-bench-fmu-")
    t0 = time.perf_counter()
    fmu = export.export_fmu(Path(tmp.name) / "twin.fmu", "twin", "test-bench", start_height=H0, load_kg=LOAD,
                            rails=rails, rate_hz=log.meta.rate_hz)
    t_export = time.perf_counter() - t0
    twins = {"cs": FMUTwin(fmu.path, kind="cs"), "me": FMUTwin(fmu.path, kind="me")}

    def native_twin():
        return twin.run(params, np.asarray(log["w_ref"]), log.meta.rate_hz, H0, load_kg=LOAD, rails=rails)

    native_label, cs_label, me_label = ("native twin (numba AB2)", "FMU twin, Co-Simulation",
                                        "FMU twin, Model Exchange (importer's AB2)")
    variants = {
        native_label: native_twin,
        cs_label: lambda: twin_for_log(log, params, twins["cs"]),
        me_label: lambda: twin_for_log(log, params, twins["me"]),
    }

    ekf.run_ekf("x5np", "y6", log, params, twin_result=native_twin())  # warm-up: numba cache loads
    cpu = {k: [] for k in variants}
    wall = {k: [] for k in variants}
    twin_cpu = {k: [] for k in variants}
    out = {}
    for _ in range(max(ROUNDS, ctx.repeat // 2)):
        for label, make in variants.items():
            c0, w0 = time.process_time(), time.perf_counter()
            tw = make()
            c1 = time.process_time()
            res = ekf.run_ekf("x5np", "y6", log, params, twin_result=tw)
            cpu[label].append(time.process_time() - c0)
            wall[label].append(time.perf_counter() - w0)
            twin_cpu[label].append(c1 - c0)
            out[label] = (tw, res)
    for t in twins.values():
        t.close()
    tmp.cleanup()

    duration = (log.n_rows - 1) / log.meta.rate_hz
    report = Report(f"fmu: trip analyses (twin + x5np/y6 EKF), test-bench {H0} m -> {H1} m with {LOAD:g} kg "
                    f"and a 1 mm joint, {duration:.2f} s at {log.meta.rate_hz:g} Hz; CPU s of one thread")
    report.rows.append(Row("export of the twin FMU (cached C and binary after the first)", Timing((t_export,))))
    ref_tw = out[native_label][0]
    rates = {}
    for label in variants:
        c = statistics.median(cpu[label])
        rates[label] = 1.0 / c
        tw, res = out[label]
        row = Row(label, Timing(tuple(wall[label])))
        row.figures["analyses per core-second"] = rates[label]
        row.figures["twin CPU s"] = statistics.median(twin_cpu[label])
        row.figures["analysis CPU s"] = c
        row.figures["rel RMS f_fric_cabin vs native"] = harness.rel_rms(tw.outputs["f_fric_cabin"],
                                                                        ref_tw.outputs["f_fric_cabin"])
        report.rows.append(row)
    worst = max(r.figures["rel RMS f_fric_cabin vs native"] for r in report.rows[2:])
    report.targets.append(Target("FMU twins agree with the native twin (cabin friction, rel RMS)", worst, "<=", 1e-4))
    report.notes.append("analyses per core-second: " + ", ".join(f"{k} {v:.2f}" for k, v in rates.items())
                        + f"; CS / native {rates[cs_label] / rates[native_label]:.2f}, "
                        f"ME / native {rates[me_label] / rates[native_label]:.2f}")
    report.info.update({"analyses_per_core_second": rates, "cs_step_s": fmu.cs_step})
    return report
