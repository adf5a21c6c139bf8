"""Calibration of an installation's twin from commissioning trips (liftcore.calibration).

Known answers: synthetic commissioning round trips of a *drawn* lift (every parameter and sensor
within liftcore.physics.mismatch's tolerances) on rails whose true mu_eq differs on every segment
and rail, one segment degraded. The fit must recover what the data identify (each segment's mu_eq,
the mean of its two rails when their normal forces are equal; the force per logged ampere; the
tension cell's gain) within 5 % / a quarter of the torque tolerance, with uncertainties that cover
the error (|error| <= 2 std), and must refuse what they do not identify.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from liftcore.calibration.calibrate import TORQUE_SCALE_TOLERANCE, calibrate
from liftcore.calibration.commissioning import CalibrationError
from liftcore.calibration.load_estimate import estimate_load, load_needs_estimate, with_estimated_load
from liftcore.calibration.service_trip import cruise_friction, trip_twin
from liftcore.calibration.twin_file import Twin, nominal_twin
from liftcore.physics import twin as _twin
from liftcore.physics.commissioning_trips import round_trip_reference, simulate_commissioning
from liftcore.physics.mismatch import Mismatch
from liftcore.physics.params import preset
from liftcore.physics.rails import RailSet

RAILS = ("cabin-left", "cabin-right", "cw-left", "cw-right")


def drawn_installation(name: str, seed: int, degraded: tuple[str, int] = ("cabin-right", 1)):
    """A drawn real lift, its sensors, and true mu_eq: +-25 % per segment and rail, one segment +60 %."""
    model = preset(name)
    mismatch = Mismatch(1.0, seed=seed)
    real = mismatch.lift(model)
    rng = np.random.default_rng(100 + seed)
    n = int(model.cabin_rails.n_segments)
    mu0 = model.cabin_rails.mu_nominal
    mu = {r: list(mu0 * (1 + rng.uniform(-0.25, 0.25, n))) for r in RAILS}
    mu[degraded[0]][degraded[1]] = 1.6 * mu0
    rails = RailSet.for_lift(real, (), {r: tuple(v) for r, v in mu.items()})
    return model, real, mismatch, rails


def commissioning(real, rails, mismatch, loads, **kw):
    return [simulate_commissioning(real, rails, load, trip_id=f"c{k}", mismatch=mismatch, seed=k, **kw)
            for k, load in enumerate(loads)]


@pytest.fixture(scope="module", params=[("test-bench", 4), ("mid-rise", 3)], ids=lambda p: p[0])
def calibrated(request):
    name, seed = request.param
    model, real, mismatch, rails = drawn_installation(name, seed)
    logs = commissioning(real, rails, mismatch, [0.0, model.motion.rated_load])
    return model, real, mismatch, rails, calibrate(logs, name)


def test_recovers_every_passed_segments_mu_within_5_percent(calibrated):
    model, real, mismatch, rails, twin = calibrated
    rec = twin.calibration
    assert rec["verdict"] == {"activate": True, "reasons": []}
    segments = rec["cabin"]["segments"]
    assert all(row["passed"] for row in segments)  # a full round trip passes every segment
    for row in segments:
        j = row["segment"]
        # centred loads: left and right normal forces equal, the segment's mean is what is seen
        assert row["separable"] is False
        truth = 0.5 * (rails.segment_mu("cabin-left")[j] + rails.segment_mu("cabin-right")[j])
        est = row["mean"]
        assert abs(est["value"] / truth - 1) < 0.05, (j, est, truth)
        assert abs(est["value"] - truth) <= 2 * est["std"], (j, est, truth)
        assert twin.mu["cabin-left"][j] == twin.mu["cabin-right"][j] == pytest.approx(est["value"])
    # the counterweight's rails from the drive's torque balance
    for row in rec["drive"]["cw_segments"]:
        j = row["segment"]
        truth = 0.5 * (rails.segment_mu("cw-left")[j] + rails.segment_mu("cw-right")[j])
        assert abs(row["mean"]["value"] / truth - 1) < 0.05, (j, row, truth)
        assert abs(row["mean"]["value"] - truth) <= 2 * row["mean"]["std"]


def test_recovers_the_torque_scale_within_a_quarter_of_its_tolerance(calibrated):
    model, real, mismatch, rails, twin = calibrated
    drive = twin.calibration["drive"]
    current_gain = mismatch.sensor_errors()["i_q"][0]
    # what the data identify: torque per logged ampere, in units of the model's sheave radius
    # (the friction estimate needs the force per ampere, k_tau / r)
    true_force_per_ampere = 1.5 * real.motor.pole_pairs * real.motor.flux_linkage / current_gain / real.rope.car_radius
    kt = drive["torque_per_logged_ampere"]
    est_force_per_ampere = kt["value"] / model.rope.car_radius
    assert abs(est_force_per_ampere / true_force_per_ampere - 1) < TORQUE_SCALE_TOLERANCE / 4
    # the preset was wrong by more than that (else the test proves nothing)
    nominal = 1.5 * model.motor.pole_pairs * model.motor.flux_linkage / model.rope.car_radius
    assert abs(nominal / true_force_per_ampere - 1) > 2 * abs(est_force_per_ampere / true_force_per_ampere - 1)
    # the reported torque scale against the true torque constant over the current gain, within 2 std
    true_kt = 1.5 * real.motor.pole_pairs * real.motor.flux_linkage / current_gain
    assert abs(kt["value"] - true_kt) <= 2 * kt["std"]
    # the tension cell's gain and the bearing losses
    g_t = twin.calibration["cabin"]["tension_gain"]
    assert abs(g_t["value"] - mismatch.sensor_errors()["f_rope_cabin"][0]) <= max(2 * g_t["std"], 2e-4)
    b = drive["bearing_damping"]
    assert abs(b["value"] - real.machine.bearing_damping) <= 2 * b["std"]
    assert b["std"] < 0.1 * real.machine.bearing_damping
    assert twin.overrides["motor"]["flux_linkage"] == pytest.approx(kt["value"] / (1.5 * model.motor.pole_pairs))


def test_calibrated_twin_predicts_the_real_lifts_friction_on_a_new_trip(calibrated):
    """The point of it: on a service trip at another load the calibrated twin's friction is the
    real lift's, where the preset's is off by the mu_eq differences (the degraded segment above all)."""
    model, real, mismatch, rails, twin = calibrated
    load = 0.4 * model.motion.rated_load
    lo, hi = model.motion.lowest, model.motion.highest
    w = _twin.speed_reference(model, hi, lo, 500.0)
    truth = _twin.run(real, w, 500.0, hi, load_kg=load, rails=rails).outputs
    moving = np.abs(truth["v_cabin"]) > 0.2 * model.motion.rated_speed
    err = {}
    for label, tw in (("preset", nominal_twin(model.name)), ("calibrated", twin)):
        pred = _twin.run(tw.params(), w, 500.0, hi, load_kg=load, rails=tw.rails()).outputs
        err[label] = float(np.sqrt(np.mean((pred["f_fric_cabin"] - truth["f_fric_cabin"])[moving] ** 2)))
    mean_friction = float(np.mean(np.abs(truth["f_fric_cabin"][moving])))
    assert err["calibrated"] < 0.02 * mean_friction, (err, mean_friction)
    assert err["preset"] > 5 * err["calibrated"]


def test_twin_file_round_trip(tmp_path, calibrated):
    twin = calibrated[-1]
    path = tmp_path / "twin.json"
    twin.save(str(path))
    again = Twin.load(str(path))
    assert again.mu == twin.mu and again.overrides == twin.overrides and again.preset == twin.preset
    assert again.rails().tables()[1].tolist() == twin.rails().tables()[1].tolist()
    path.write_text('{"format": "something-else"}')
    with pytest.raises(CalibrationError, match="not a liftmon twin file"):
        Twin.load(str(path))


# --- bad input and ill-conditioned fits: test bench, short trips -------------------------------------------

@pytest.fixture(scope="module")
def bench():
    return drawn_installation("test-bench", 6)


def test_a_trip_without_commissioning_channels_is_refused_naming_them(bench):
    model, real, mismatch, rails = bench
    log = commissioning(real, rails, mismatch, [0.0])[0]
    service = type(log)(log.meta, {k: v for k, v in log.columns.items()
                                   if k not in ("f_rope_cabin", "a_cabin", "z_cabin", "f_support")})
    with pytest.raises(CalibrationError) as info:
        calibrate([service, log], "test-bench")
    msg = str(info.value)
    for name in ("f_rope_cabin", "a_cabin", "z_cabin"):
        assert name in msg
    assert "c0" in msg and "commissioning" in msg


def _reasons(twin):
    assert twin.calibration["verdict"]["activate"] is False
    assert not twin.active
    return " | ".join(twin.calibration["verdict"]["reasons"])


def test_one_direction_only_is_reported_and_not_activated(bench):
    model, real, mismatch, rails = bench
    lo, hi = model.motion.lowest, model.motion.highest
    w = _twin.speed_reference(real, lo, hi, 1000.0)
    logs = commissioning(real, rails, mismatch, [0.0, 20.0], w_ref=w, start_height=lo)
    assert "one direction only" in _reasons(calibrate(logs, "test-bench"))


def test_loads_all_alike_are_reported_and_not_activated(bench):
    model, real, mismatch, rails = bench
    logs = commissioning(real, rails, mismatch, [10.0, 10.0])
    reasons = _reasons(calibrate(logs, "test-bench"))
    assert "loads all alike" in reasons
    # an up ride at one load and a down ride at another: the load change is confounded with the
    # friction's change of sign, so this is alike too
    lo, hi = model.motion.lowest, model.motion.highest
    up = simulate_commissioning(real, rails, 0.0, trip_id="u", mismatch=mismatch,
                                    w_ref=_twin.speed_reference(real, lo, hi, 1000.0), start_height=lo)
    down = simulate_commissioning(real, rails, 20.0, trip_id="d", mismatch=mismatch,
                                      w_ref=_twin.speed_reference(real, hi, lo, 1000.0), start_height=hi)
    assert "loads all alike" in _reasons(calibrate([up, down], "test-bench"))


def test_too_little_travel_is_reported_and_segments_not_passed_keep_the_prior(bench):
    model, real, mismatch, rails = bench
    # round trips of 5 cm: no segment is slid over for a quarter of its length
    w = round_trip_reference(real, 1000.0, low=0.40, high=0.45)
    logs = commissioning(real, rails, mismatch, [0.0, 20.0], w_ref=w, start_height=0.40)
    twin = calibrate(logs, "test-bench")
    assert "too little travel" in _reasons(twin)
    # round trips over the lower half: the upper segments are not passed and keep the preset's mu
    w = round_trip_reference(real, 1000.0, low=0.35, high=1.0)
    twin = calibrate(commissioning(real, rails, mismatch, [0.0, 20.0], w_ref=w, start_height=0.35),
                         "test-bench")
    rows = {row["segment"]: row for row in twin.calibration["cabin"]["segments"]}
    assert rows[0]["passed"] and not rows[3]["passed"]
    assert twin.mu["cabin-left"][3] == model.cabin_rails.mu_nominal
    truth0 = 0.5 * (rails.segment_mu("cabin-left")[0] + rails.segment_mu("cabin-right")[0])
    assert abs(rows[0]["mean"]["value"] / truth0 - 1) < 0.05


def test_too_few_trips_is_reported(bench):
    model, real, mismatch, rails = bench
    reasons = _reasons(calibrate(commissioning(real, rails, mismatch, [10.0]), "test-bench"))
    assert "too few trips" in reasons


# --- the load from the holding torque -------------------------------------------------------------------------

def _service_trip(real, rails, mismatch, load, up=True, **meta_update):
    from liftcore.physics.sensors import trip_log
    lo, hi = real.motion.lowest, real.motion.highest
    h0, h1 = (lo, hi) if up else (hi, lo)
    res = _twin.run(real, _twin.speed_reference(real, h0, h1, 1000.0), 1000.0, h0, load_kg=load, rails=rails)
    log = mismatch.apply_to_log(trip_log(res, trip_id="s1", mode="service", seed=11))
    if "extra" in meta_update:
        meta_update["extra"] = {**log.meta.extra, **meta_update["extra"]}
    return type(log)(log.meta.model_copy(update=meta_update), dict(log.columns))


def test_load_from_the_holding_torque(calibrated):
    model, real, mismatch, rails, twin = calibrated
    true_load = 0.37 * model.motion.rated_load
    log = _service_trip(real, rails, mismatch, true_load, up=False, load_kg=None)
    assert load_needs_estimate(log)
    est = estimate_load(log, twin)
    assert est.source == "holding-torque" and est.consistent
    # the twin holds the car without static friction, so the value is the drive's arithmetic; the
    # uncertainty carries the real lift's indeterminate static friction (+- the sliding friction)
    assert abs(est.value - true_load) < 0.005 * model.motion.rated_load
    assert abs(est.value - true_load) <= 2 * est.std
    bound = est.holding["static_friction_bound_N"]
    assert est.std >= math.hypot(bound["cabin"], bound["counterweight"]) / math.sqrt(3) / 9.80665
    assert abs(est.cruise["value"] - true_load) <= 2 * est.cruise["std"]
    # the preset's drive and masses miss it by more (mid-rise: the counterweight's and cabin's
    # masses and the torque constant)
    preset_est = estimate_load(log, nominal_twin(model.name))
    assert abs(preset_est.value - true_load) > abs(est.value - true_load)
    stored = with_estimated_load(log, est)
    assert stored.meta.load_kg == pytest.approx(est.value)
    assert stored.meta.extra["load_estimate"]["std"] == pytest.approx(est.std)


def test_load_from_a_weighing_device_is_combined_with_the_holding_torque(calibrated):
    model, real, mismatch, rails, twin = calibrated
    true_load = 0.6 * model.motion.rated_load
    tol = 0.02 * model.motion.rated_load
    reported = true_load * 1.02
    log = _service_trip(real, rails, mismatch, true_load, load_kg=reported,
                        extra={"load_source": "weighing-device", "load_tolerance_kg": tol})
    assert load_needs_estimate(log)
    est = estimate_load(log, twin)
    assert est.source == "holding-torque+device"
    device_std = tol / math.sqrt(3)
    assert est.std < min(device_std, est.holding["std"])
    w_h, w_d = est.holding["std"] ** -2, device_std ** -2
    assert est.value == pytest.approx((w_h * est.holding["value"] + w_d * reported) / (w_h + w_d))
    bad = _service_trip(real, rails, mismatch, true_load, load_kg=reported, extra={"load_source": "weighing-device"})
    with pytest.raises(CalibrationError, match="load_tolerance_kg"):
        estimate_load(bad, twin)


# --- the command line ---------------------------------------------------------------------------------------

def _run_cli(argv):
    import contextlib
    import io

    from liftcore.cli import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            status = main(argv)
        except SystemExit as exc:
            status = exc.code
    return status, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def bench_files(tmp_path_factory, bench):
    from liftcore.trip.codecs import write_trip
    model, real, mismatch, rails = bench
    d = tmp_path_factory.mktemp("cal")
    paths = []
    for log in commissioning(real, rails, mismatch, [0.0, 20.0]):
        paths.append(str(d / f"{log.meta.trip_id}.parquet"))
        write_trip(log, paths[-1])
    service = _service_trip(real, rails, mismatch, 12.0, load_kg=None)
    write_trip(service, str(d / "service.parquet"))
    return d, paths, str(d / "service.parquet")


def test_cli_calibrate_writes_the_twin_and_prints_the_fit(bench_files, bench):
    import json
    d, paths, _ = bench_files
    out_path = str(d / "twin.json")
    status, out, err = _run_cli(["calibrate", *paths, "--preset", "test-bench", "-o", out_path])
    assert status == 0, err
    assert "verdict: activated" in out and "segment 3: cabin-left" in out
    assert "torque per logged ampere" in out and "+-" in out
    twin = Twin.load(out_path)
    assert twin.active and twin.calibration["verdict"]["activate"]
    status, out, _ = _run_cli(["calibrate", *paths, "--preset", "test-bench", "-o", out_path, "--json"])
    assert status == 0 and json.loads(out)["calibration"]["verdict"]["activate"] is True


def test_cli_calibrate_refuses_bad_and_ill_conditioned_input(bench_files):
    d, paths, service = bench_files
    out_path = str(d / "refused.json")
    status, _, err = _run_cli(["calibrate", service, paths[0], "--preset", "test-bench", "-o", out_path])
    assert status == 2 and "f_rope_cabin" in err and "a_cabin" in err and "z_cabin" in err
    status, out, _ = _run_cli(["calibrate", paths[0], "--preset", "test-bench", "-o", out_path])
    assert status == 1 and "NOT activated" in out and "too few trips" in out
    import os
    assert not os.path.exists(out_path)


def test_cli_estimate_with_the_twin_estimates_a_missing_load(bench_files):
    import json
    d, paths, service = bench_files
    twin_path = str(d / "twin-e.json")
    assert _run_cli(["calibrate", *paths, "--preset", "test-bench", "-o", twin_path])[0] == 0
    status, out, err = _run_cli(["estimate", service, "--preset", "test-bench", "--twin", twin_path])
    assert status == 0, err
    summary = json.loads(out)
    est = summary["twin"]["load_estimate"]
    assert abs(est["value"] - 12.0) < 0.3 and est["source"] == "holding-torque"
    status, _, err = _run_cli(["estimate", service, "--preset", "mid-rise", "--twin", twin_path])
    assert status == 2 and "not --preset 'mid-rise'" in err


def test_cli_whatif_predicts_the_friction_change(bench_files):
    import json
    d, paths, _ = bench_files
    twin_path = str(d / "twin-w.json")
    assert _run_cli(["calibrate", *paths, "--preset", "test-bench", "-o", twin_path])[0] == 0
    twin = Twin.load(twin_path)
    # a new mu_eq on segment 1 (0.625-1.25 m) of the right rail changes friction there only
    new = twin.mu["cabin-right"][1] * 0.5
    status, out, err = _run_cli(["whatif", "--twin", twin_path, "--action", f"mu:cabin-right:1:{new}", "--json"])
    assert status == 0, err
    res = json.loads(out)
    edges = np.array(res["bin_edges_m"])
    centres = 0.5 * (edges[:-1] + edges[1:])
    for d_ in res["directions"].values():
        change = np.array([np.nan if c is None else c for c in d_["change_N"]])
        # the shoes sit 0.12 m above and below the reference point, the bins are 0.1 m wide
        inside = (centres > 0.625 + 0.2) & (centres < 1.25 - 0.2)  # both shoes on segment 1
        outside = (centres < 0.625 - 0.2) | (centres > 1.25 + 0.2)
        assert np.all(np.abs(change[inside]) > 2.0)
        assert np.nanmax(np.abs(change[outside])) < 0.2
    # realigning a diagnosed 1 mm misalignment at 1.25 m removes a peak centred there
    status, out, _ = _run_cli(["whatif", "--twin", twin_path, "--fault", "joint:1.25:1.0",
                               "--action", "realign:1.25", "--json"])
    assert status == 0
    for d_ in json.loads(out)["directions"].values():
        assert abs(d_["max_change_height_m"] - 1.25) < 0.15
        k = int(np.argmin(np.abs(centres - d_["max_change_height_m"])))
        # friction is signed along +z (negative going up): realigning reduces its magnitude
        assert abs(d_["after_N"][k]) < abs(d_["before_N"][k]) - 5.0
    status, _, err = _run_cli(["whatif", "--twin", twin_path, "--action", "realign:1.25"])
    assert status == 2 and "no misaligned joint near 1.25 m" in err
    status, _, err = _run_cli(["whatif", "--twin", twin_path, "--action", "mu:cabin-middle:1:0.2"])
    assert status == 2 and "cabin-middle" in err


def test_identifies_the_machines_voltage_equation_in_logged_units(calibrated):
    """v_log = g_v v and i_log = g_i i: the machine in (logged amperes, volts scaled by
    1 / (g_v g_i)) is a PMSM with flux linkage psi / g_i, resistance R / g_i² and inductances
    L / g_i² (liftcore.calibration.fits.fit_voltage)."""
    model, real, mismatch, rails, twin = calibrated
    errors = mismatch.sensor_errors()
    g_i, g_v = errors["i_q"][0], errors["v_q"][0]
    volt = twin.calibration["drive"]["voltage"]
    s = volt["voltage_scale"]
    assert abs(s["value"] * g_v * g_i - 1) < 0.003 and abs(s["value"] - 1 / (g_v * g_i)) <= 2 * s["std"]
    assert twin.channel_gains == {"v_q": s["value"], "v_d": s["value"]}
    r = volt["resistance"]
    assert abs(r["value"] / (real.motor.resistance / g_i ** 2) - 1) < 0.01
    assert abs(r["value"] - real.motor.resistance / g_i ** 2) <= 2 * r["std"] + 1e-3 * r["value"]
    lq = volt["inductance_q"]
    assert abs(lq["value"] / (real.motor.inductance_q / g_i ** 2) - 1) < 0.03
    assert twin.overrides["motor"]["resistance"] == pytest.approx(r["value"])


def test_holding_torque_reference_removes_the_torque_scale_from_the_load_imbalance():
    """Design 1 of the issue: with the flux linkage 3 % off, the absolute-torque cruise friction is
    off by ~3 % of the force the motor carries (load imbalance plus friction); referenced to the
    holding torque only by ~3 % of the friction and losses (the synthetic car is held without
    static friction)."""
    model = preset("test-bench")
    real = model.with_overrides({"motor": {"flux_linkage": model.motor.flux_linkage * 1.03}})
    rails = RailSet.for_lift(real)
    from liftcore.physics.sensors import trip_log
    lo, hi = model.motion.lowest, model.motion.highest
    res = _twin.run(real, _twin.speed_reference(real, lo, hi, 1000.0), 1000.0, lo, load_kg=0.0, rails=rails)
    log = trip_log(res, trip_id="s", mode="service", seed=3)
    cruise = np.abs(res.outputs["v_cabin"]) > 0.9 * model.motion.rated_speed
    truth = float(np.mean(res.outputs["f_fric_cabin"][cruise]))
    preset_twin = nominal_twin("test-bench")
    absolute = cruise_friction(log, preset_twin, "absolute")["friction_N"] - truth
    holding = cruise_friction(log, preset_twin, "holding")["friction_N"] - truth
    # the scale error times the force the motor carries at cruise (imbalance, frictions, losses)
    force = float(np.mean(res.outputs["torque"][cruise])) / model.rope.car_radius
    hold = float(np.mean(res.outputs["torque"][:400])) / model.rope.car_radius  # before the ride
    assert abs(absolute) == pytest.approx((1 - 1 / 1.03) * abs(force), rel=0.1)
    # referenced: only what the motor carries beyond the holding force (friction and losses)
    assert abs(holding) == pytest.approx((1 - 1 / 1.03) * abs(force - hold), rel=0.15)
    # the exact twin: both are the true friction
    exact = cruise_friction(trip_log(_twin.run(model, res.w_ref, 1000.0, lo, rails=RailSet.for_lift(model)),
                                         trip_id="e", mode="service", seed=3), preset_twin, "absolute")
    assert abs(exact["friction_N"] - truth) < 0.5


def test_trip_twin_follows_the_magnets_temperature_from_the_back_emf(calibrated):
    """A trip 10 K warmer (flux linkage -1 %): the trip's twin gets the flux linkage 1 % lower,
    from the back-EMF alone (load and friction do not enter)."""
    model, real, mismatch, rails, twin = calibrated
    warm = real.with_overrides({"motor": {"flux_linkage": real.motor.flux_linkage * 0.99}})
    for load in (0.0, model.motion.rated_load):
        log = _service_trip(warm, rails, mismatch, load, up=load == 0.0)
        trip, info = trip_twin(log, twin)
        assert info["flux_ratio"] == pytest.approx(0.99, abs=1e-3)
        assert trip.overrides["motor"]["flux_linkage"] == pytest.approx(
            twin.overrides["motor"]["flux_linkage"] * info["flux_ratio"])
        assert trip.mu == twin.mu and trip.channel_gains == twin.channel_gains


def test_a_segment_the_travel_ends_within_keeps_its_prior_instead_of_refusing_the_calibration():
    """Issue 24: the low-rise lift's top landing is 0.5 m into its third rail section, whose mu_eq
    its top shoes see over 1.85 m of 5 m at the end of each up trip; on this drawn lift that fit is
    not precise. The section keeps the prior, says why, and the calibration of the rest activates."""
    from liftcore.physics.mismatch import DrawnLift

    lift = DrawnLift.draw("low-rise-mrl", 43)
    twin = calibrate(lift.commissioning(), "low-rise-mrl")
    assert twin.calibration["verdict"] == {"activate": True, "reasons": []}
    rows = twin.calibration["cabin"]["segments"]
    assert [r.get("identified", True) for r in rows] == [True, True, False]
    assert rows[2]["note"].startswith("an end of the travel")
    prior = nominal_twin("low-rise-mrl").rails().segment_mu("cabin-left")[2]
    assert twin.mu["cabin-left"][2] == twin.mu["cabin-right"][2] == prior
    assert twin.mu["cabin-left"][1] != prior  # the sections it crosses are fitted
