"""liftmon benchmarks: figures measured side by side in one run, on one core.

Usage::

    python benchmarks/run.py [NAME ...] [--repeat N] [--cold] [--pin CPU] [--strict] [--list]

Runs the named benchmarks (all when none is named), prints each one's table and a PASS/FAIL line
per target, and writes the figures to ``benchmarks/results/<name>.json`` (kept out of git: the
figures belong to a machine, not to the code).

A benchmark is a function registered with :func:`benchmark`. Its contract:

1. It takes a :class:`Context` and returns a :class:`Report`; it prints nothing (the runner does).
2. It builds its own inputs and measures every variant it compares *in the same process and run*,
   so that the figures share one machine state; a ratio of figures from different runs is not a
   measurement.
3. Wall times come from :meth:`Context.time`: the median of ``ctx.repeat`` calls, after any
   warm-up (first-call compilation, cache loading) has been measured separately and reported as
   a row of its own.
4. Targets (the numbers an issue asks for) are :class:`Target` entries; the runner prints PASS or
   FAIL for each. A benchmark never hides a FAIL by changing its inputs.

Everything runs on one core: the thread pools of OpenBLAS, OpenMP, MKL and numba are set to one
thread before numpy is imported (nothing measured here is multi-threaded otherwise). ``--pin CPU``
also binds the process to that CPU (Linux); it is off by default because on a shared machine a
fixed CPU may be the busy one. The load average is recorded with the figures: on a loaded machine
absolute times grow, ratios measured in the same run much less.
"""

from __future__ import annotations

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Callable  # noqa: E402

import numpy as np  # noqa: E402
import single_core  # noqa: F401  first: one thread per pool before numpy is imported; the checkout on sys.path

from liftcore.files import atomic_write_text  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"


# --- the harness ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Timing:
    """Wall times of repeated calls (s); ``median`` is the figure reported."""

    times: tuple[float, ...]

    @property
    def median(self) -> float:
        return statistics.median(self.times)

    @property
    def spread(self) -> tuple[float, float]:
        return min(self.times), max(self.times)

    def to_dict(self) -> dict[str, Any]:
        lo, hi = self.spread
        return {"median_s": self.median, "min_s": lo, "max_s": hi, "times_s": list(self.times)}


@dataclass
class Row:
    """One measured variant: a label, its wall time (if timed) and named figures."""

    label: str
    timing: Timing | None = None
    figures: dict[str, float] = field(default_factory=dict)
    note: str = ""


@dataclass(frozen=True)
class Target:
    """A number an issue asks for: ``value`` must be ``<=`` or ``>=`` ``threshold``."""

    name: str
    value: float
    op: str  # "<=" or ">="
    threshold: float
    unit: str = ""

    @property
    def passed(self) -> bool:
        if not math.isfinite(self.value):
            return False
        return self.value <= self.threshold if self.op == "<=" else self.value >= self.threshold


@dataclass
class Report:
    """What a benchmark returns: rows, targets, free-form notes and info for the JSON file."""

    title: str
    rows: list[Row] = field(default_factory=list)
    targets: list[Target] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Context:
    """Run-wide options handed to every benchmark."""

    repeat: int = 5
    cold: bool = False  # also measure a cold start (empty code cache) in a fresh process

    def time(self, fn: Callable[[], Any], repeat: int | None = None) -> tuple[Timing, Any]:
        """Call ``fn`` ``repeat`` times; return the timings and the last call's result."""
        times = []
        result = None
        for _ in range(repeat or self.repeat):
            gc.collect()
            t0 = time.perf_counter()
            result = fn()
            times.append(time.perf_counter() - t0)
        return Timing(tuple(times)), result


@dataclass(frozen=True)
class Benchmark:
    name: str
    doc: str
    fn: Callable[[Context], Report]


BENCHMARKS: dict[str, Benchmark] = {}


def benchmark(name: str, doc: str) -> Callable[[Callable[[Context], Report]], Callable[[Context], Report]]:
    """Register ``fn(ctx) -> Report`` under ``name`` (see the module docstring for the contract)."""
    def register(fn: Callable[[Context], Report]) -> Callable[[Context], Report]:
        if name in BENCHMARKS:
            raise ValueError(f"benchmark {name!r} is registered twice")
        BENCHMARKS[name] = Benchmark(name, doc, fn)
        return fn
    return register


def rel_rms(a: np.ndarray, ref: np.ndarray) -> float:
    """||a - ref||_rms / ||ref||_rms, the accuracy measure of issue 2."""
    return float(np.sqrt(np.mean((a - ref) ** 2)) / np.sqrt(np.mean(ref ** 2)))


# --- benchmark: twin ----------------------------------------------------------------------------------

TWIN_CHANNELS = ("f_rope_cabin", "a_cabin", "f_fric_cabin")
TWIN_TARGET_SPEEDUP = 20.0  # issue 2: at least 20x faster than LSODA rtol 1e-6 ...
TWIN_TARGET_ACCURACY = 1e-3  # ... at 1e-3 relative RMS on rope tension, cabin acceleration, friction
TWIN_TARGET_WALL = 0.3  # s per 20 s trip, one core


def _twin_cold_start(h0: float, h1: float) -> float:
    """Seconds for a fresh process with an empty code cache to run its first trip."""
    code = ("import time; t0 = time.perf_counter()\n"
            "from liftcore import twin\nfrom liftcore.physics.params import preset\n"
            "p = preset('mid-rise')\n"
            f"twin.run(p, twin.speed_reference(p, {h0}, {h1}, 1000.0), 1000.0, {h0})\n"
            "print(time.perf_counter() - t0)\n")
    with tempfile.TemporaryDirectory(prefix="liftmon-cold-") as cache:
        env = {**os.environ, "LIFTMON_CACHE_DIR": cache}
        done = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True,
                              text=True, check=True)
    return float(done.stdout.strip().splitlines()[-1])


@benchmark("twin", "one ~20 s mid-rise trip: compiled twin vs scipy solve_ivp on the same right-hand side")
def bench_twin(ctx: Context) -> Report:
    """Issue 2's benchmark: the compiled fixed-step simulator against ``solve_ivp`` (LSODA at
    rtol 1e-6, with and without the exact Jacobian), each calling the same generated right-hand
    side, with a Radau rtol 1e-9 solution as the truth for the accuracy of both.

    The trip: the mid-rise lift from the bottom (1.5 m) to the top landing (21.5 m) with half the
    rated load off-centre and one misaligned joint, so the friction really varies along the trip.
    """
    from liftcore.physics import twin
    from liftcore.physics.params import preset
    from liftcore.physics.rails import JointMisalignment, RailSet

    params = preset("mid-rise")
    rate, h0, h1 = 1000.0, 1.5, 21.5
    w_ref = twin.speed_reference(params, h0, h1, rate)
    duration = (w_ref.size - 1) / rate
    scenario = {"load_kg": 0.5 * params.motion.rated_load, "load_offset": (0.1, 0.05),
                "rails": RailSet.for_lift(params, [JointMisalignment(10.0, 1.0)])}
    report = Report(f"twin: mid-rise trip {h0} m -> {h1} m, {duration:.3f} s incl. 0.5 s dwells, "
                    f"{w_ref.size} samples at {rate:g} Hz")

    def compiled(**kw):
        return lambda: twin.run(params, w_ref, rate, h0, **scenario, **kw)

    def scipy(method, rtol, atol, jac):
        return lambda: twin.run_scipy(params, w_ref, rate, h0, **scenario, method=method, rtol=rtol,
                                      atol=atol, use_jacobian=jac)

    # warm-up: the first call loads the generated module and numba's cache (or compiles)
    warm, _ = ctx.time(compiled(), repeat=1)
    report.rows.append(Row("warm-up: first twin.run in this process", warm,
                           note="code generation + numba compile if the cache is cold, else cache load"))
    if ctx.cold:
        cold = _twin_cold_start(h0, h1)
        report.rows.append(Row("cold start: fresh process, empty code cache", Timing((cold,)),
                               note="sympy code generation + numba compilation + first trip"))

    variants: list[tuple[str, Callable[[], Any], int | None, str]] = [
        ("compiled AB2 (twin.run, the default)", compiled(), None,
         "the default method and step (module docstring of liftcore.physics.twin)"),
        ("compiled midpoint rule", compiled(method="midpoint"), None, "same step"),
        ("compiled RK4", compiled(method="rk4"), None, "same step"),
        ("solve_ivp LSODA rtol 1e-6, exact Jacobian", scipy("LSODA", 1e-6, 1e-8, True), None, "atol 1e-8"),
        ("solve_ivp LSODA rtol 1e-6, no Jacobian", scipy("LSODA", 1e-6, 1e-8, False), None,
         "atol 1e-8, finite-difference Jacobian"),
        ("solve_ivp Radau rtol 1e-9 (truth)", scipy("Radau", 1e-9, 1e-10, True), 1,
         "atol 1e-10, exact Jacobian; timed once"),
    ]
    results = {}
    for label, fn, repeat, note in variants:
        timing, result = ctx.time(fn, repeat)
        results[label] = result
        row = Row(label, timing, note=note)
        if result.info.get("nfev") is not None:
            row.figures["rhs calls"] = float(result.info["nfev"])
            row.figures["jac calls"] = float(result.info.get("njev") or 0)
        else:
            row.figures["internal rate (Hz)"] = result.internal_rate_hz
            row.figures["rhs calls"] = float(result.info["rhs_calls"])
        report.rows.append(row)

    truth = results[variants[-1][0]]
    for row in report.rows[-len(variants):-1]:
        res = results[row.label]
        for name in TWIN_CHANNELS:
            row.figures[f"rel RMS {name}"] = rel_rms(res.outputs[name], truth.outputs[name])
        row.figures["rel RMS worst"] = max(row.figures[f"rel RMS {n}"] for n in TWIN_CHANNELS)

    rows = {r.label: r for r in report.rows}
    fast = rows[variants[0][0]]
    lsoda = [rows[variants[3][0]], rows[variants[4][0]]]
    t_fast = fast.timing.median
    for ref in lsoda:
        ref.figures["time / compiled"] = ref.timing.median / t_fast
    best_lsoda = min(lsoda, key=lambda r: r.timing.median)
    speedup = best_lsoda.timing.median / t_fast
    report.targets += [
        Target("compiled: worst rel RMS vs Radau (rope tension, cabin acc., friction)",
               fast.figures["rel RMS worst"], "<=", TWIN_TARGET_ACCURACY),
        Target(f"compiled: speed-up vs the faster LSODA rtol 1e-6 ({best_lsoda.label.split(', ')[-1]})",
               speedup, ">=", TWIN_TARGET_SPEEDUP, "x"),
        Target(f"compiled: wall time of the whole {duration:.1f} s trip (stricter than per 20 s)",
               t_fast, "<=", TWIN_TARGET_WALL, "s"),
    ]
    others = [rows[variants[1][0]], rows[variants[2][0]]]
    report.notes += [
        f"wall time per 20 s of trip: compiled AB2 {t_fast * 20 / duration:.3f} s, "
        + ", ".join(f"{r.label.split()[1]} {r.timing.median * 20 / duration:.3f} s" for r in others)
        + f", LSODA {best_lsoda.timing.median * 20 / duration:.3f} s",
        f"speed-up of AB2 vs LSODA: with Jacobian {lsoda[0].figures['time / compiled']:.2f}x, "
        f"without {lsoda[1].figures['time / compiled']:.2f}x; of the midpoint rule "
        f"{best_lsoda.timing.median / others[0].timing.median:.2f}x, of RK4 "
        f"{best_lsoda.timing.median / others[1].timing.median:.2f}x",
        f"LSODA's own accuracy: worst rel RMS {min(r.figures['rel RMS worst'] for r in lsoda):.2e} "
        f"(target {TWIN_TARGET_ACCURACY:g}); the compiled twin's: AB2 {fast.figures['rel RMS worst']:.2e}, "
        + ", ".join(f"{r.label.split()[1]} {r.figures['rel RMS worst']:.2e}" for r in others),
    ]
    report.info.update({
        "trip": {"preset": params.name, "from_height_m": h0, "to_height_m": h1, "duration_s": duration,
                 "samples": int(w_ref.size), "rate_hz": rate, "load_kg": scenario["load_kg"],
                 "load_offset_m": list(scenario["load_offset"]),
                 "faults": [str(f) for f in scenario["rails"].faults]},
        "lambda_max_rad_s": float(results[variants[0][0]].info["lambda_max"]),
        "speedup_vs_lsoda": speedup,
    })
    return report


# --- benchmarks: the service (issue 5), in bench_service.py ---------------------------------------------

if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
import bench_service  # noqa: E402

bench_service.register(sys.modules[__name__])


# --- benchmark: the EKF (issue 3), in bench_ekf.py ---------------------------------------------------

import bench_ekf  # noqa: E402

bench_ekf.register(sys.modules[__name__])


# --- benchmark: FMU twins (issue 15), in bench_fmu.py ----------------------------------------------------

import bench_fmu  # noqa: E402

bench_fmu.register(sys.modules[__name__])

# --- benchmark: the FMU sandbox's cost (issue 21), in bench_sandbox.py -----------------------------------

import bench_sandbox  # noqa: E402

bench_sandbox.register(sys.modules[__name__])

# --- benchmark: a new lift type's first and later trips (issue 24), in bench_lift_types.py ---------------

import bench_lift_types  # noqa: E402

bench_lift_types.register(sys.modules[__name__])


# --- benchmark: the learned baseline and the alarms (issue 12), in bench_alarms.py ------------------------

import bench_alarms  # noqa: E402

bench_alarms.register(sys.modules[__name__])


# --- benchmark: the calibration (issue 11), in bench_calibration.py ---------------------------------------

import bench_calibration  # noqa: E402

bench_calibration.register(sys.modules[__name__])

import bench_calibration_job  # noqa: E402

bench_calibration_job.register(sys.modules[__name__])


# --- benchmark: the analysis' child process (issue 14), in bench_jobs.py -----------------------------------

import bench_jobs  # noqa: E402

bench_jobs.register(sys.modules[__name__])


# --- benchmark: fleet false alarms (issue 23), in fleet_alarms.py (its smoke size; the fleet runs on its own) ----

import fleet_alarms  # noqa: E402

fleet_alarms.register(sys.modules[__name__])


# --- the runner -----------------------------------------------------------------------------------------

def environment() -> dict[str, Any]:
    import numba
    import scipy

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "time": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "commit": commit, "python": platform.python_version(), "numpy": np.__version__,
        "scipy": scipy.__version__, "numba": numba.__version__, "cpu": cpu,
        "cpus_allowed": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "threads": {v: os.environ[v] for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                               "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")},
    }


def _fmt(value: float) -> str:
    if value == 0 or (1e-2 <= abs(value) < 1e5):
        return f"{value:.4g}"
    return f"{value:.2e}"


def run_alone(report: Callable[[Context, Any], Report], description: str, argv: list[str] | None = None,
              repeat_help: str = "timed repeats (medians)") -> int:
    """``main`` of a benchmark module run on its own (``python benchmarks/bench_NAME.py --repeat N``):
    ``report(ctx, harness)`` with this module as the harness, printed as the runner prints it."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--repeat", type=int, default=5, metavar="N", help=repeat_help)
    args = parser.parse_args(argv)
    ctx = Context(repeat=args.repeat)
    print_report(report(ctx, sys.modules[__name__]), ctx.repeat)
    return 0


def print_report(report: Report, repeat: int) -> None:
    print(f"\n== {report.title}")
    width = max(len(r.label) for r in report.rows)
    for row in report.rows:
        if row.timing is None:
            t = " " * 24
        elif len(row.timing.times) == 1:
            t = f"{row.timing.median:9.4f} s (1 run)      "
        else:
            lo, hi = row.timing.spread
            t = f"{row.timing.median:9.4f} s [{lo:.3f}..{hi:.3f}]"
        print(f"  {row.label:<{width}}  {t}")
        figures = "  ".join(f"{k} {_fmt(v)}" for k, v in row.figures.items())
        if figures:
            print(f"  {'':<{width}}    {figures}")
        if row.note:
            print(f"  {'':<{width}}    ({row.note})")
    for note in report.notes:
        print(f"  * {note}")
    print(f"  (times: median of {repeat} runs unless marked, [min..max]; one core)")
    for target in report.targets:
        verdict = "PASS" if target.passed else "FAIL"
        print(f"  {verdict}  {target.name}: {_fmt(target.value)}{target.unit} "
              f"(target {target.op} {target.threshold:g}{target.unit})")


def write_report(name: str, report: Report, ctx: Context, env: dict[str, Any]) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    payload = {
        "benchmark": name, "title": report.title, "repeat": ctx.repeat, "environment": env,
        "rows": [{"label": r.label, "timing": r.timing.to_dict() if r.timing else None,
                  "figures": r.figures, "note": r.note} for r in report.rows],
        "targets": [{**asdict(t), "passed": t.passed} for t in report.targets],
        "notes": report.notes, "info": report.info,
    }
    atomic_write_text(path, json.dumps(payload, indent=2, default=float) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", metavar="NAME", help="benchmarks to run (default: all)")
    parser.add_argument("--repeat", type=int, default=5, metavar="N", help="timed runs per variant (median)")
    parser.add_argument("--cold", action="store_true",
                        help="also time a cold start (empty code cache, fresh process; takes minutes)")
    parser.add_argument("--pin", type=int, metavar="CPU", help="bind the process to this CPU (Linux)")
    parser.add_argument("--strict", action="store_true", help="exit with status 1 if any target fails")
    parser.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    args = parser.parse_args(argv)
    if args.list:
        for b in BENCHMARKS.values():
            print(f"{b.name:<12} {b.doc}")
        return 0
    unknown = [n for n in args.names if n not in BENCHMARKS]
    if unknown:
        parser.error(f"unknown benchmark(s) {', '.join(unknown)}; choose from {', '.join(BENCHMARKS)}")
    if args.repeat < 1:
        parser.error(f"--repeat must be >= 1, got {args.repeat}")
    if args.pin is not None:
        try:
            os.sched_setaffinity(0, {args.pin})
        except (AttributeError, OSError) as exc:
            parser.error(f"--pin {args.pin}: cannot bind to that CPU ({exc})")
    ctx = Context(repeat=args.repeat, cold=args.cold)
    env = environment()
    print(f"liftmon benchmarks on {env['cpu']} (CPUs allowed {env['cpus_allowed']}, 1 thread), "
          f"Python {env['python']}, numpy {env['numpy']}, scipy {env['scipy']}, numba {env['numba']}; "
          f"load average {', '.join(f'{x:.2f}' for x in env['load_average'] or [])}")
    failed = 0
    for name in args.names or list(BENCHMARKS):
        report = BENCHMARKS[name].fn(ctx)
        print_report(report, ctx.repeat)
        env["load_average_after"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
        path = write_report(name, report, ctx, env)
        print(f"  figures written to {path.relative_to(ROOT)}")
        failed += sum(not t.passed for t in report.targets)
    return 1 if (args.strict and failed) else 0


if __name__ == "__main__":
    sys.exit(main())
