"""The ``liftmon simulate``, ``liftmon estimate`` and ``liftmon warmup`` commands (liftcore.cli).

* a simulated trip is written as a valid Parquet or CSV trip log with the sensor and ``true_*``
  channels, and the printed summary gives duration, peak speed, friction range and the height of
  the largest friction change (at the misaligned joint on the test bench);
* the installed entry point does the same in a separate process;
* wrong arguments exit with status 2 and a message naming the argument, and write nothing;
* ``estimate`` prints and writes the trip's rail defects as the service finds them (issue 23): a 1 mm
  joint is one defect at its height with its size in mm, exactly what ``analyse_trip`` gives on the
  service's default bins (also against a calibrated twin, prepared per trip as the service does);
  a healthy trip has none.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from liftcore.analysis import analyse_trip
from liftcore.analysis_config import AnalysisConfig
from liftcore.calibration.service_trip import prepare_service_trip
from liftcore.calibration.twin_file import Twin
from liftcore.cli import main
from liftcore.monitoring import binning
from liftcore.physics import sensors, twin
from liftcore.physics.params import preset
from liftcore.physics.rails import JointMisalignment
from liftcore.physics.sensors import COMMISSIONING_CHANNELS, SERVICE_CHANNELS, TRUTH
from liftcore.trip.codecs import read_trip, write_trip
from liftcore.trip.triplog import TripLog
from liftcore.trip.validation import validate

BENCH_TRIP = ["simulate", "--preset", "test-bench", "--from-height", "0.4", "--to-height", "2.1",
              "--load", "10", "--fault", "joint:1.25:1.0", "--seed", "1"]


def run_main(argv: list[str]) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = main(argv)
    return status, out.getvalue()


def summary_figures(text: str) -> dict[str, float]:
    """The numbers of the printed one-screen summary."""
    def grab(pattern: str) -> tuple[float, ...]:
        m = re.search(pattern, text)
        assert m, f"summary has no line matching {pattern!r}:\n{text}"
        return tuple(float(g) for g in m.groups())

    (duration,) = grab(r"duration\s+([\d.]+) s")
    (peak,) = grab(r"peak speed\s+([\d.]+) m/s")
    fric_lo, fric_hi = grab(r"cabin friction\s+(-?[\d.]+) \.\. (-?[\d.]+) N")
    change, height = grab(r"largest friction change ([-+][\d.]+) N at height ([\d.]+) m")
    return {"duration": duration, "peak_speed": peak, "friction_lo": fric_lo, "friction_hi": fric_hi,
            "change": change, "change_height": height}


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """The demo bench trip, written once as Parquet and once as CSV (in-process)."""
    out = {}
    for suffix in (".parquet", ".csv"):
        path = tmp_path_factory.mktemp("cli") / f"trip{suffix}"
        status, text = run_main(BENCH_TRIP + ["-o", str(path)])
        out[suffix] = (status, text, path)
    return out


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_simulate_writes_a_valid_log_with_sensors_and_truth(simulated, suffix):
    status, text, path = simulated[suffix]
    assert status == 0
    log = read_trip(path)
    validate(log)
    assert set(SERVICE_CHANNELS) | set(COMMISSIONING_CHANNELS) | set(TRUTH) <= set(log.names)
    m = log.meta
    assert (m.preset, m.mode, m.source, m.load_kg, m.rate_hz) == ("test-bench", "commissioning",
                                                                  "synthetic", 10.0, 1000.0)
    assert m.extra["seed"] == 1
    assert m.extra["faults"][0]["kind"] == "JointMisalignment" and m.extra["faults"][0]["height"] == 1.25
    assert log["true_z_cabin"][0] == pytest.approx(0.4, abs=1e-9)
    assert log["true_z_cabin"][-1] == pytest.approx(2.1, abs=2e-3)
    assert str(path) in text


def test_parquet_and_csv_hold_the_same_trip(simulated):
    a, b = (read_trip(simulated[s][2]) for s in (".parquet", ".csv"))
    assert a.names == b.names
    for name in a.names:  # same seed, same twin: bit-identical columns
        np.testing.assert_array_equal(a[name], b[name])


def test_summary_reports_duration_speed_friction_and_the_joint(simulated):
    status, text, path = simulated[".parquet"]
    s = summary_figures(text)
    log = read_trip(path)
    assert s["duration"] == pytest.approx(log["t"][-1], abs=1e-3)
    assert s["peak_speed"] == pytest.approx(0.5, rel=0.03)  # the bench's rated speed
    true_fric = log["true_f_fric_cabin"]
    assert true_fric.min() - 0.01 <= s["friction_lo"] < s["friction_hi"] <= true_fric.max() + 0.01
    assert s["friction_hi"] < 0  # going up, friction acts downwards
    # issue 2: the change peaks within 5 cm of the misaligned joint at 1.25 m
    assert abs(s["change_height"] - 1.25) < 0.05
    assert abs(s["change"]) > 1.0
    assert "vs fault-free twin" in text


def test_without_a_fault_the_change_is_measured_against_cruise_friction(tmp_path):
    status, text = run_main(["simulate", "--preset", "test-bench", "--from-height", "2.0",
                             "--to-height", "0.5", "-o", str(tmp_path / "down.csv")])
    assert status == 0
    s = summary_figures(text)
    assert "vs median at cruise speed" in text
    assert s["friction_lo"] > 0  # going down, friction acts upwards


def test_service_mode_and_noise_scale_reach_the_log(tmp_path):
    path = tmp_path / "service.parquet"
    status, _ = run_main(["simulate", "--preset", "test-bench", "--from-height", "1.0",
                          "--to-height", "1.6", "--mode", "service", "--noise-scale", "0",
                          "--trip-id", "svc-42", "--rate", "500", "-o", str(path)])
    assert status == 0
    log = read_trip(path)
    validate(log)
    assert log.meta.mode == "service" and log.meta.trip_id == "svc-42" and log.meta.rate_hz == 500.0
    assert not set(COMMISSIONING_CHANNELS) & set(log.names)
    assert np.median(np.diff(log["t"])) == pytest.approx(2e-3)
    assert log.meta.extra["noise"]["i_q"] == 0.0


def test_installed_entry_point_runs_in_its_own_process(tmp_path):
    script = Path(sys.executable).with_name("liftmon")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "liftcore.cli"]
    path = tmp_path / "sub.csv"
    done = subprocess.run(cmd + BENCH_TRIP + ["-o", str(path)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert abs(summary_figures(done.stdout)["change_height"] - 1.25) < 0.05
    validate(read_trip(path))
    # and the module form reports a usage error with status 2
    bad = subprocess.run([sys.executable, "-m", "liftcore.cli", "simulate", "--preset", "penthouse",
                          "--from-height", "1", "--to-height", "2", "-o", str(tmp_path / "x.csv")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "argument --preset: invalid choice: 'penthouse'" in bad.stderr


GOOD = {"--preset": "test-bench", "--from-height": "0.5", "--to-height": "1.5"}


@pytest.mark.parametrize("change,message", [
    ({"--preset": "penthouse"}, r"argument --preset: invalid choice: 'penthouse'"),
    ({"--from-height": "3.0"}, r"from-height 3.0 m is outside the travel 0.35..2.15 m of test-bench"),
    ({"--to-height": "0.1"}, r"to-height 0.1 m is outside the travel 0.35..2.15 m"),
    ({"--from-height": "low"}, r"argument --from-height: invalid float value: 'low'"),
    ({"--fault": "joint:1.25"}, r"argument --fault: bad fault 'joint:1.25': expected joint:HEIGHT:OFFSET_MM"),
    ({"--fault": "joint:1.25:one"}, r"argument --fault: bad fault 'joint:1.25:one': could not convert"),
    ({"--fault": "joint:1.25:1.0:cabin-center"}, r"unknown rail 'cabin-center'"),
    ({"--fault": "joint:3.0:1.0"}, r"lies outside rail 'cabin-right' \(0..2.5 m\)"),
    ({"--load-offset": "0.1"}, r"argument --load-offset: expected X,Y in metres"),
    ({"--load-offset": "0.1,0,0"}, r"argument --load-offset: expected X,Y in metres"),
    ({"--load-offset": "0.5,0"}, r"load offset x=0.5 m lies outside the car"),
    ({"--load": "-5"}, r"argument --load: must be >= 0, got '-5'"),
    ({"--load": "heavy"}, r"argument --load: expected a number, got 'heavy'"),
    ({"--rate": "0"}, r"argument --rate: must be > 0, got '0'"),
    ({"--mode": "debug"}, r"argument --mode: invalid choice: 'debug'"),
    ({"-o": "trip.txt"}, r"-o/--output must end in .parquet or .csv, got '.*trip.txt'"),
])
def test_wrong_arguments_exit_2_naming_the_argument(change, message, tmp_path, capsys):
    args = {**GOOD, "-o": str(tmp_path / "trip.parquet"), **change}
    if change.get("-o"):
        args["-o"] = str(tmp_path / change["-o"])
    argv = ["simulate"] + [s for kv in args.items() for s in kv]
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_missing_required_arguments_exit_2(capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        main(["simulate", "--preset", "test-bench", "-o", str(tmp_path / "x.csv")])
    assert exit_info.value.code == 2
    assert "the following arguments are required: --from-height, --to-height" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main([])
    assert exit_info.value.code == 2


def test_warmup_runs(capsys):
    assert main(["warmup"]) == 0
    assert re.search(r"\btwin\b.* in [\d.]+ s", capsys.readouterr().out)


# --- estimate: the trip's rail defects, as the service finds them (issue 23) ------------------------

BENCH_JOINT_M = 1.25
#: the service's configuration of a bench installation: its default bins (5 cm over the travel) and threshold
BENCH_SERVICE_CONFIG = AnalysisConfig(preset="test-bench", bin_edges=tuple(binning.height_bins(0.35, 2.15, 0.05)))


def bench_trip_file(tmp_path: Path, name: str, faults, load_kg: float | None = 10.0) -> tuple[str, TripLog]:
    """A bench service trip from 0.4 to 2.1 m over ``faults``, written as Parquet: (path, the log as read back).
    ``load_kg`` None: a trip without its load (the service estimates it against a calibrated twin)."""
    truth = twin.simulate_trip(preset("test-bench"), 0.4, 2.1, load_kg=load_kg or 10.0, faults=faults)
    log = sensors.trip_log(truth, trip_id=name, mode="service", seed=1, faults=faults)
    if load_kg is None:
        log = TripLog(log.meta.model_copy(update={"load_kg": None}), dict(log.columns))
    path = tmp_path / f"{name}.parquet"
    write_trip(log, str(path))
    return str(path), read_trip(path)


def estimate_summary_of(argv: list[str]) -> dict:
    status, text = run_main(["estimate", *argv])
    assert status == 0
    return json.loads(text)  # stdout stays one JSON document


def all_defects(analysis) -> list:
    return [d for p in analysis.directions.values() for d in p.defects]


def test_estimate_bins_are_the_services_defaults():
    assert binning.default_bin_width("test-bench") == 0.05
    assert binning.default_bin_width("mid-rise") == 0.25
    assert binning.default_bin_width("another-lift") == 0.1


def test_estimate_gives_a_joints_defect_as_the_service_does(tmp_path):
    path, log = bench_trip_file(tmp_path, "joint", [JointMisalignment(BENCH_JOINT_M, 1.0)])
    out = tmp_path / "est.parquet"
    summary = estimate_summary_of([path, "--preset", "test-bench", "-o", str(out)])
    assert {"kpi", "rmse", "tuning", "smoother"} <= set(summary) and summary["output"] == str(out)  # as before
    section = summary["rail_defects"]
    assert (section["threshold_n"], section["bin_width_m"]) == (10.0, 0.05) and "not_computed" not in section
    (d,) = section["defects"]
    assert d["direction"] == "up" and abs(d["height"] - BENCH_JOINT_M) <= 0.1 and d["joint"] == BENCH_JOINT_M
    assert d["misalignment_mm"] == pytest.approx(1.0, rel=0.3) and d["misalignment_sd_mm"] < 0.3  # the service's
    assert re.fullmatch(r"rail defect at 1\.2\d m \(joint at 1\.25 m, .*\): \+[\d.]+ N .*, ~ [\d.]+ \+- [\d.]+ mm "
                        r"joint misalignment; up", d["description"]), d["description"]
    # exactly the service's analysis of the same trip
    (expected,) = all_defects(analyse_trip(log, BENCH_SERVICE_CONFIG))
    assert (d["height"], d["misalignment_mm"], d["misalignment_sd_mm"], d["size_n"]) == \
        (expected.height, expected.misalignment_mm, expected.misalignment_sd_mm, expected.size_n)
    # the written log carries them too, with the est_* columns
    written = read_trip(out)
    assert written.meta.extra["rail_defects"] == section and written.has("est_f_fric_cabin")
    # a higher threshold than the joint's change: no defect
    higher = estimate_summary_of([path, "--preset", "test-bench", "--threshold-n", "50"])["rail_defects"]
    assert higher["threshold_n"] == 50.0 and higher["defects"] == []
    assert all_defects(analyse_trip(log, BENCH_SERVICE_CONFIG.replace(threshold_n=50.0))) == []


def test_estimate_of_a_healthy_trip_gives_no_defect(tmp_path):
    path, log = bench_trip_file(tmp_path, "healthy", [])
    section = estimate_summary_of([path, "--preset", "test-bench"])["rail_defects"]
    assert section["defects"] == [] and "not_computed" not in section
    assert all_defects(analyse_trip(log, BENCH_SERVICE_CONFIG)) == []


def test_estimate_with_a_calibrated_twin_prepares_the_trip_as_the_service_does(tmp_path):
    """Against a calibrated twin the service tracks the trip's flux linkage and estimates its missing
    load before it analyses: the defects are those of that analysis."""
    p = preset("test-bench")
    calibrated = Twin("test-bench", mu={"cabin-left": (p.cabin_rails.mu_nominal,) * int(p.cabin_rails.n_segments)},
                      calibration={"created": "test", "verdict": {"activate": True, "reasons": []}})
    twin_path = str(tmp_path / "twin.json")
    calibrated.save(twin_path)
    path, log = bench_trip_file(tmp_path, "joint-no-load", [JointMisalignment(BENCH_JOINT_M, 1.0)], load_kg=None)
    summary = estimate_summary_of([path, "--preset", "test-bench", "--twin", twin_path])
    assert "load_estimate" in summary["twin"]  # as before
    section = summary["rail_defects"]
    prepared, trip_twin, info = prepare_service_trip(log, calibrated)
    assert section["trip_twin"]["flux_ratio"] == info["flux"]["flux_ratio"]
    assert section["trip_twin"]["load_estimate"] == info["load_estimate"]
    (expected,) = all_defects(analyse_trip(prepared, trip_twin.configure(BENCH_SERVICE_CONFIG)))
    (d,) = section["defects"]
    assert abs(d["height"] - BENCH_JOINT_M) <= 0.1 and d["misalignment_mm"] == pytest.approx(1.0, rel=0.3)
    assert (d["height"], d["misalignment_mm"]) == (expected.height, expected.misalignment_mm)
