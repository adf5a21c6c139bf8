"""Issue 3's benchmark: microseconds per EKF step for x5np + y6 at 1 kHz, the compiled whole-trip
kernel against filterpy's ``ExtendedKalmanFilter``, measured side by side in one run.

The trip: the test bench from 0.35 m to 2.15 m with 10 kg, a 1 mm misaligned joint at 1.25 m,
service-mode sensors (seed 11), as in ``tests/liftcore/test_estimation.py``. Both filters run the
same model with the same inputs, tuning and n_sub (``run_ekf``'s choice, from the fastest mode):

* the kernel: ``ekf_run`` over the whole trip in one call, the median of repeated calls after a
  warm-up (numba's cache load or compilation) that is reported on its own;
* filterpy: ``ExtendedKalmanFilter.predict``/``update`` driven step by step, with the prediction
  and F from the same compiled ``predict_state``/``transition`` and h, H from the model (exactly
  the driving code of the equality test), over the first ``FILTERPY_STEPS`` steps of the trip;
  its wall time per step is extrapolated from those steps (median of repeated runs).

The two are timed in interleaved rounds (``KERNEL_CALLS`` kernel calls, then one filterpy run),
so that a load change on a shared machine affects both; the kernel's CPU time per step is shown
too (it excludes the time the machine gave to other processes).

The ratio is filterpy's time per step over the kernel's; the kernel and filterpy must agree to
1e-8 relative (per state, relative to its largest magnitude) over the steps compared.

Issue 10's smoother, in the same rounds: ``ekf_filter`` recording what the backward pass needs
(gains C_k, predictions, and for smoothed variances the packed D_k; see the kernel's docstring),
then ``rts_smooth``. Its cost per step is what it adds to the filter (the records plus the
backward pass), shown beside the filter's and as a ratio (target at most 2x); its memory per trip
beside the filter's own outputs and the textbook records (F, P_k|k and P_k+1|k whole per step).

Registered in ``run.py`` as ``ekf`` (:func:`register`); also runs on its own::

    python benchmarks/bench_ekf.py [--repeat N]
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from types import ModuleType

import numpy as np
import single_core  # noqa: F401  first: one thread per pool before numpy is imported; the checkout on sys.path

TARGET_US_PER_STEP = 3.0  # issue 3: at most 3 us per EKF step on one core ...
TARGET_SPEEDUP = 30.0  # ... and at least 30x faster than filterpy's ExtendedKalmanFilter
TARGET_AGREEMENT = 1e-8  # the equality the tests assert, over the steps compared
FILTERPY_STEPS = 2000  # 2 s of the trip: standstill, jerk, acceleration and cruise
KERNEL_CALLS = 10  # kernel calls per round (a trip takes ~10 ms); one filterpy run per round


@dataclass(frozen=True)
class Problem:
    """One EKF run: the kernel's arguments and what the filterpy driver needs besides."""

    model: object
    sensor_set: str
    x0: np.ndarray
    P0: np.ndarray
    U: np.ndarray
    Z: np.ndarray
    sel: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    dt: float
    n_sub: int
    p: np.ndarray
    reference: np.ndarray  # run_ekf's states, which the kernel must reproduce

    @property
    def steps(self) -> int:
        return self.U.shape[0] - 1


NO_RAILS = (np.zeros((0, 7)), np.zeros((4, 5)))


def problem() -> tuple[Problem, float]:
    """The trip and its EKF problem, and the seconds of the first ``run_ekf`` (the warm-up)."""
    from liftcore.estimation import ekf as estimation
    from liftcore.estimation import family as models
    from liftcore.physics import sensors, twin
    from liftcore.physics.params import preset
    from liftcore.physics.rails import JointMisalignment

    params = preset("test-bench")
    load = 10.0
    result = twin.simulate_trip(params, 0.35, 2.15, load_kg=load, faults=[JointMisalignment(1.25, 1.0)])
    log = sensors.trip_log(result, trip_id="bench-joint-1mm", mode="service", seed=11)
    model = models.build_model("x5np")
    t0 = time.perf_counter()
    ref = estimation.run_ekf(model, "y6", log, params, twin_result=result)
    warm = time.perf_counter() - t0
    k = estimation.kernel_arguments(model, "y6", log, params, twin_result=result)  # as run_ekf prepares them
    return Problem(model, "y6", k.x0, k.P0, k.U, k.Z, k.rows.rows, k.Q, k.R, k.dt, k.n_sub, k.p, ref.states), warm


def run_kernel(pb: Problem) -> np.ndarray:
    """The whole trip in one call of the compiled kernel; returns the posterior states."""
    n, nx, m = pb.U.shape[0], pb.x0.size, pb.sel.size
    X, Pd, NU, NIS = np.empty((n, nx)), np.empty((n, nx)), np.empty((n, m)), np.empty(n)
    pb.model.module.ekf_run(pb.x0, pb.P0, pb.U, pb.Z, pb.sel, pb.Q, pb.R, pb.dt, pb.n_sub, pb.p,
                            *NO_RAILS, X, Pd, NU, NIS)
    return X


def run_smoother(pb: Problem, covariances: bool) -> tuple[float, float, int]:
    """The filter with the smoother's records, then the backward pass, as ``run_ekf`` runs them (the
    states alone: the Bryson-Frazier records and ``bf_smooth``; with variances: the RTS records and
    ``rts_smooth``): (CPU seconds of the forward pass, CPU seconds of the backward pass, bytes of the
    records). CPU time, as the filter's CPU figure it is compared with: on a shared machine wall time
    is mostly the other processes'."""
    n, nx, m = pb.U.shape[0], pb.x0.size, pb.sel.size
    X, Pd, NU, NIS = np.empty((n, nx)), np.empty((n, nx)), np.empty((n, m)), np.empty(n)
    rts, bf = (n, 0) if covariances else (0, n)
    XP, G, DL = np.empty((rts, nx)), np.empty((rts, nx, nx)), np.empty((rts, nx * (nx + 1) // 2))
    mod = pb.model.module
    from liftcore.estimation.ekf import bf_records

    records = bf_records(mod, bf, pb.sel)
    P_end, XS, PS = np.empty((nx, nx)), np.empty((n, nx)), np.empty((rts, nx))
    t0 = time.thread_time()
    mod.ekf_filter(pb.x0, pb.P0, pb.U, pb.Z, pb.sel, pb.Q, pb.R, pb.dt, pb.n_sub, pb.p, *NO_RAILS,
                   np.zeros(0, np.int64), np.zeros((0, 0)), X, Pd, NU, NIS, XP, G, DL, P_end, *records)
    t1 = time.thread_time()
    if covariances:
        mod.rts_smooth(X, XP, G, DL, P_end, XS, PS)
    else:
        mod.bf_smooth(X, *records, pb.sel, pb.dt, pb.n_sub, XS)
    t2 = time.thread_time()
    return t1 - t0, t2 - t1, XP.nbytes + G.nbytes + DL.nbytes + sum(r.nbytes for r in records)


def run_filterpy(pb: Problem, n: int) -> np.ndarray:
    """filterpy's ExtendedKalmanFilter over samples 0..n-1, driven as the equality test drives it."""
    from tests.liftcore.filterpy_reference import run_filterpy as reference

    return reference(pb.model, pb.sensor_set, pb.x0, pb.P0, pb.Q, pb.R, pb.U, pb.Z, pb.p, pb.dt, pb.n_sub, n)


def max_rel_diff(a: np.ndarray, ref: np.ndarray) -> float:
    """max |a - ref| per state relative to that state's largest |ref| (floor 1e-6), as the test."""
    scale = np.maximum(np.max(np.abs(ref), axis=0), 1e-6)
    return float(np.max(np.abs(a - ref) / scale))


def register(harness: ModuleType) -> None:
    """Add ``ekf`` to the runner's registry (``run.py`` passes itself, as for bench_service)."""
    def bench_ekf(ctx):
        return report(ctx, harness)

    harness.benchmark("ekf", "x5np + y6 at 1 kHz: the compiled whole-trip EKF kernel vs filterpy's "
                             "ExtendedKalmanFilter")(bench_ekf)


def report(ctx, harness: ModuleType):
    """The benchmark's Report: ``harness`` (run.py) provides Report, Row, Target and Timing, ``ctx``
    the repeat count and ``ctx.time``."""
    Report, Row, Target, Timing = harness.Report, harness.Row, harness.Target, harness.Timing
    pb, warm = problem()
    t0 = time.perf_counter()
    run_filterpy(pb, 3)  # loads transition and predict_state for calls from Python
    warm += time.perf_counter() - t0
    n_fp = min(FILTERPY_STEPS, pb.U.shape[0])
    report = Report(f"ekf: x5np + y6, test-bench trip 0.35 m -> 2.15 m with a 1 mm joint at 1.25 m, "
                    f"{pb.U.shape[0]} samples at {1 / pb.dt:g} Hz, n_sub {pb.n_sub}")
    report.rows.append(Row("warm-up: first run_ekf and filterpy steps in this process", Timing((warm,)),
                           note="numba cache load, or compilation if the cache is cold"))

    # interleaved rounds, so that both filters see the same machine state (load drifts on a
    # shared machine): per round KERNEL_CALLS kernel calls, then one filterpy run
    kernel_times: list[float] = []
    fp_times: list[float] = []
    cpu_times: list[float] = []
    smooth = {False: ([], []), True: ([], [])}  # covariances -> (forward times, backward times)
    record_bytes = {}
    for cov in (False, True):
        run_smoother(pb, cov)  # compile / load
    for _round in range(ctx.repeat):
        t, X = ctx.time(lambda: run_kernel(pb), KERNEL_CALLS)
        kernel_times += t.times
        for _ in range(KERNEL_CALLS):  # as many calls in CPU time (without the time others got)
            c0 = time.thread_time()
            run_kernel(pb)
            cpu_times.append(time.thread_time() - c0)
        for _ in range(KERNEL_CALLS):
            for cov in (False, True):
                fwd, bwd, record_bytes[cov] = run_smoother(pb, cov)
                smooth[cov][0].append(fwd)
                smooth[cov][1].append(bwd)
        t, X_fp = ctx.time(lambda: run_filterpy(pb, n_fp), 1)
        fp_times += t.times
    kernel, fp = Timing(tuple(kernel_times)), Timing(tuple(fp_times))
    us_kernel = 1e6 * kernel.median / pb.steps
    us_cpu = 1e6 * float(np.median(cpu_times)) / pb.steps
    us_fp = 1e6 * fp.median / (n_fp - 1)
    agreement = max_rel_diff(X[:n_fp], X_fp)
    report.rows.append(Row(f"compiled kernel ekf_run, whole trip ({pb.steps} steps)", kernel,
                           figures={"us/step": us_kernel, "us/step CPU time": us_cpu,
                                    "max rel diff vs run_ekf": max_rel_diff(X, pb.reference)},
                           note=f"median of {len(kernel_times)} calls, {KERNEL_CALLS} per round"))
    report.rows.append(Row(f"filterpy ExtendedKalmanFilter, first {n_fp - 1} steps", fp,
                           figures={"us/step": us_fp, "max rel diff vs kernel": agreement},
                           note="one run per round; the same compiled f, F and model h, H"))

    nx, n = pb.x0.size, pb.U.shape[0]
    filter_bytes = 8 * n * (2 * nx + pb.sel.size + 1)  # X, Pd, NU, NIS
    textbook_bytes = 8 * n * 3 * nx * nx
    smoother_ratio = {}
    for cov, label in ((False, "states"), (True, "states and variances")):
        fwd, bwd = (float(np.median(v)) for v in smooth[cov])
        added = 1e6 * (fwd + bwd) / pb.steps - us_cpu
        smoother_ratio[cov] = added / us_cpu
        backward = "rts_smooth" if cov else "bf_smooth"
        report.rows.append(Row(f"smoother, {label}: ekf_filter with records + {backward}",
                               Timing(tuple(a + b for a, b in zip(*smooth[cov]))),
                               figures={"CPU us/step forward with records": 1e6 * fwd / pb.steps,
                                        "CPU us/step backward": 1e6 * bwd / pb.steps,
                                        "CPU us/step added to the filter's": added,
                                        "x filter's CPU time": smoother_ratio[cov],
                                        "MB records/trip": record_bytes[cov] / 1e6,
                                        "MB filter outputs/trip": filter_bytes / 1e6,
                                        "MB textbook F,P,P_pred/trip": textbook_bytes / 1e6},
                               note=f"CPU time, median of {len(smooth[cov][0])} runs; records {record_bytes[cov] // n} "
                                    f"bytes/step (textbook {textbook_bytes // n})"))

    speedup = us_fp / us_kernel
    report.targets += [
        Target("smoother (states): cost added per step over the filter's", smoother_ratio[False], "<=", 2.0, "x"),
        Target("smoother (states and variances): cost added per step over the filter's",
               smoother_ratio[True], "<=", 2.0, "x"),
        Target("kernel: wall time per EKF step (x5np + y6, 1 kHz, one core)", us_kernel, "<=",
               TARGET_US_PER_STEP, " us"),
        Target("kernel: speed-up vs filterpy's ExtendedKalmanFilter", speedup, ">=", TARGET_SPEEDUP, "x"),
        Target(f"kernel == filterpy over {n_fp - 1} steps (max rel diff)", agreement, "<=", TARGET_AGREEMENT),
    ]
    report.notes.append(f"kernel {us_kernel:.3f} us/step, filterpy {us_fp:.1f} us/step: {speedup:.1f}x")
    report.info.update({
        "trip": {"preset": "test-bench", "from_height_m": 0.35, "to_height_m": 2.15, "load_kg": 10.0,
                 "faults": ["JointMisalignment(1.25 m, 1 mm)"], "mode": "service", "seed": 11,
                 "samples": int(pb.U.shape[0]), "rate_hz": 1 / pb.dt},
        "model": "x5np", "sensor_set": pb.sensor_set, "n_states": int(pb.x0.size),
        "n_channels": int(pb.sel.size), "n_sub": pb.n_sub, "filterpy_steps": n_fp - 1,
        "us_per_step_kernel": us_kernel, "us_per_step_filterpy": us_fp, "speedup": speedup,
    })
    return report


def main(argv: list[str] | None = None) -> int:
    import run as harness  # the registry's classes and printer (benchmarks/run.py)

    return harness.run_alone(report, "Issue 3: the EKF kernel against filterpy", argv,
                             f"rounds: {KERNEL_CALLS} kernel calls and one filterpy run each (medians)")


if __name__ == "__main__":
    sys.exit(main())
