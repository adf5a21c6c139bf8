"""Defects located on the rail and sized by the twin's own response (liftcore.monitoring.defect_size, analysis).

Known answers: the trips are the twin's with JointMisalignment faults of known height and size, so a
defect's height, joint and misalignment are checked against what was put on the rail. On the
mid-rise lift the mapping and the fit are checked on the true friction channel (independently of
the estimator); on the test bench through the real estimator (x5np + y6).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from liftcore import analysis
from liftcore.estimation import ekf
from liftcore.monitoring import binning
from liftcore.physics import params, rails, sensors, twin

RATE_HZ = 500.0


@functools.cache
def _log(preset: str, h0: float, h1: float, joints: tuple, load: float):
    """A service trip log with JointMisalignment(height, mm, rail) faults."""
    p = params.preset(preset)
    faults = [rails.JointMisalignment(h, mm, rail) for h, mm, rail in joints]
    res = twin.simulate_trip(p, h0, h1, load_kg=load, faults=faults, rate_hz=RATE_HZ)
    return sensors.trip_log(res, trip_id="t", mode="service", seed=3, faults=faults)


def _on_true_friction(preset, h0, h1, joints, load, threshold=10.0):
    log = _log(preset, h0, h1, joints, load)
    p = params.preset(preset)
    healthy = ekf.twin_for_log(log, p)
    edges = binning.height_bins(p.motion.lowest, p.motion.highest, 0.25 if preset == "mid-rise" else 0.05)
    a = analysis.analyse_friction(np.asarray(log["true_z_cabin"]), np.asarray(log["true_v_cabin"]),
                                  np.asarray(log["true_f_fric_cabin"]), healthy, edges, threshold_n=threshold)
    (direction, profiles), = a.directions.items()
    return direction, profiles


def _matches(defects, joints, tol_m):
    """Each joint's defect (the nearest one), checked to be within tol_m."""
    assert len(defects) == len(joints), [(d.height, d.size_n) for d in defects]
    out = []
    for h, mm, _ in joints:
        d = min(defects, key=lambda d: abs(d.height - h))
        assert abs(d.height - h) <= tol_m, (d.height, h)
        out.append((d, mm))
    return out


def test_twin_response_is_linear_in_size_for_a_rail_standing_in_and_saturates_standing_away():
    from liftcore.monitoring.defect_size import misalignment_response

    p = params.preset("mid-rise")
    healthy = twin.simulate_trip(p, 3.0, 19.0, load_kg=200.0, rate_hz=200.0)
    peak = {mm: float(np.max(np.abs(misalignment_response(healthy, [rails.JointMisalignment(15.0, mm)]))))
            for mm in (0.5, 1.0, 2.0, 3.0, -1.0, -2.0)}
    for mm in (0.5, 2.0, 3.0):  # standing in: the pads compress further, linearly
        assert peak[mm] == pytest.approx(mm * peak[1.0], rel=0.02)
    # mu_eq k_head = 0.15 * 5e5 N/m: 75 N per mm at each shoe level
    assert peak[1.0] == pytest.approx(0.15 * 5e5 * 1e-3, rel=0.03)
    # standing away: the pads unload until they lift off; 2 mm does what 1 mm does, about 2 mu N0
    assert peak[-2.0] == pytest.approx(peak[-1.0], rel=0.05)
    assert peak[-1.0] == pytest.approx(2 * 0.15 * 60.0, rel=0.1)


def _whole_run_response(healthy, faults):
    """The reference: the whole trip run again on the faulty rails, minus the healthy run."""
    faulty = rails.RailSet.for_lift(healthy.params, faults)
    run = twin.run(healthy.params, healthy.w_ref, healthy.rate_hz, float(healthy.state("z_c")[0]),
                   load_kg=healthy.load_kg, load_offset=healthy.load_offset, rails=faulty)
    return run.outputs["f_fric_cabin"] - healthy.outputs["f_fric_cabin"]


@pytest.mark.parametrize("preset, h0, h1, joints", [
    ("mid-rise", 1.5, 21.5, ((11.0, 1.0, "cabin-left"),)),  # the middle of the travel
    ("mid-rise", 21.5, 1.5, ((0.4, 1.0, "cabin-right"),)),  # a shoe reaches it only at the end
    ("mid-rise", 1.5, 21.5, ((0.4, 1.0, "cabin-right"), (9.0, 0.8, "cabin-left"))),  # a shoe on it at rest
    ("test-bench", 0.35, 2.15, ((1.25, 1.0, "cabin-left"), (1.5, 0.5, "cabin-right"))),  # overlapping windows
    ("high-rise", 61.5, 1.5, ((31.5, 1.5, "cabin-right"),)),
])
def test_windowed_response_is_the_whole_runs(preset, h0, h1, joints):
    """misalignment_response simulates only while a shoe can feel a fault; the whole trip re-run on
    the faulty rails is the reference (a fault at rest under a shoe moves the start's equilibrium)."""
    from liftcore.monitoring.defect_size import misalignment_response

    p = params.preset(preset)
    healthy = twin.simulate_trip(p, h0, h1, load_kg=0.4 * p.motion.rated_load, rate_hz=RATE_HZ)
    faults = [rails.JointMisalignment(h, mm, rail) for h, mm, rail in joints]
    want = _whole_run_response(healthy, faults)
    got = misalignment_response(healthy, faults)
    assert np.max(np.abs(want)) > 10.0
    assert np.max(np.abs(got - want)) <= 1e-4 * np.max(np.abs(want))


def test_a_fault_no_shoe_reaches_has_no_response_and_costs_no_run(monkeypatch):
    from liftcore.monitoring import defect_size

    p = params.preset("mid-rise")
    healthy = twin.simulate_trip(p, 1.5, 8.0, load_kg=300.0, rate_hz=RATE_HZ)
    monkeypatch.setattr(defect_size._twin, "rerun", lambda *a, **k: pytest.fail("no window to run"))
    got = defect_size.misalignment_response(healthy, [rails.JointMisalignment(20.0, 2.0, "cabin-left")])
    assert not np.any(got)
    assert not np.any(_whole_run_response(healthy, [rails.JointMisalignment(20.0, 2.0, "cabin-left")]))


def test_twin_rerun_from_a_recorded_state_continues_the_run():
    p = params.preset("mid-rise")
    run = twin.simulate_trip(p, 1.5, 21.5, load_kg=300.0, rate_hz=1000.0)
    part = twin.rerun(run, 8000, 9000, run.rails)
    for name in ("f_fric_cabin", "z_cabin", "f_rope_cabin"):
        scale = max(1.0, float(np.max(np.abs(run.outputs[name][8000:9000]))))
        assert np.max(np.abs(part[name] - run.outputs[name][8000:9000])) <= 1e-9 * scale, name
    with pytest.raises(ValueError, match="outside the trip"):
        twin.rerun(run, 9000, 8000, run.rails)


@pytest.mark.parametrize("lift", ["mid-rise", "goods", "drawn-mid-rise"])
def test_the_cabin_rails_mirror_each_other_with_the_load_centred(lift):
    """One template serves both rails only when the trip is mirror-symmetric: the load centred between
    the rails, their mu alike, no fault on either; an off-centre load breaks it."""
    from liftcore.monitoring.defect_size import mirror_symmetric, misalignment_response
    from liftcore.physics.mismatch import DrawnLift

    p = DrawnLift.draw("mid-rise", 11).params if lift.startswith("drawn") else params.preset(lift)
    m = p.motion
    w = twin.speed_reference(p, m.lowest, m.highest, RATE_HZ)
    h = 0.5 * (m.lowest + m.highest)
    for offset, symmetric in (((0.0, 0.0), True), ((0.0, 0.15), True), ((0.15, 0.0), False)):
        healthy = twin.run(p, w, RATE_HZ, m.lowest, load_kg=0.5 * m.rated_load, load_offset=offset)
        assert mirror_symmetric(healthy) is symmetric
        left, right = (misalignment_response(healthy, [rails.JointMisalignment(h, 1.0, r)])
                       for r in ("cabin-left", "cabin-right"))
        diff = float(np.max(np.abs(left - right)))
        if symmetric:
            assert diff <= 1e-6 * float(np.max(np.abs(left)))
        else:
            assert diff > 1e-3
    mu = rails.RailSet.for_lift(p).segment_mu("cabin-left")
    uneven = rails.RailSet.for_lift(p, mu={"cabin-left": tuple(1.1 * v for v in mu)})
    assert not mirror_symmetric(twin.run(p, w, RATE_HZ, m.lowest, load_kg=100.0, rails=uneven))


MID_RISE = [  # (from, to, joints (height, mm, rail), load kg)
    (2.0, 20.0, ((15.0, 1.5, "cabin-right"),), 200.0),
    (20.0, 2.0, ((5.0, 2.5, "cabin-right"),), 0.0),
    (3.0, 21.0, ((10.0, 3.0, "cabin-left"),), 500.0),
    (21.0, 2.5, ((5.0, 1.0, "cabin-left"), (15.0, 3.0, "cabin-left")), 400.0),  # two joints on one rail
    (2.0, 16.0, ((7.7, 2.0, "cabin-right"),), 630.0),  # a kink between joints, fully loaded
]


@pytest.mark.parametrize("h0, h1, joints, load", MID_RISE)
def test_mid_rise_true_friction_one_defect_per_joint_at_its_height_and_size(h0, h1, joints, load):
    direction, prof = _on_true_friction("mid-rise", h0, h1, joints, load)
    assert direction == ("up" if h1 > h0 else "down")
    # on car height a joint is two humps 2 x 1.4 m apart, nothing at the joint itself ...
    centres = binning.bin_centres(binning.height_bins(1.5, 21.5, 0.25))
    car_peak = centres[np.nanargmax(np.abs(prof.deviation))]
    assert min(abs(car_peak - h) for h, _, _ in joints) > 1.0
    # ... on rail height one defect per joint, within 0.3 m, its size within 30 %
    for d, mm in _matches(prof.defects, joints, 0.3):
        assert d.size_n > 0 and d.directions == (direction,)
        assert d.misalignment_mm == pytest.approx(mm, rel=0.3)
        assert d.misalignment_sd_mm is not None and d.misalignment_sd_mm < 0.3 * mm
        assert d.rail_side is None  # a centred car: either cabin rail gives the same friction


def test_mid_rise_rail_standing_away_is_located_but_its_size_withheld():
    joints = ((10.0, -1.5, "cabin-right"),)
    _, prof = _on_true_friction("mid-rise", 3.0, 18.0, joints, 300.0)
    ((d, _),) = _matches(prof.defects, joints, 0.5)
    assert d.size_n < 0  # less friction: the pads unload
    assert d.misalignment_mm is None and "lift off" in d.fit_note


BENCH = [
    (0.4, 2.1, ((1.25, 1.0, "cabin-right"),), 10.0),
    (2.1, 0.4, ((0.625, 2.5, "cabin-right"),), 0.0),
    (0.4, 2.1, ((0.625, 1.5, "cabin-left"), (1.875, 3.0, "cabin-left")), 15.0),  # two joints on one rail
    (2.1, 0.4, ((1.25, 2.0, "cabin-left"), (1.875, 1.2, "cabin-left")), 20.0),
]


@pytest.mark.parametrize("h0, h1, joints, load", BENCH)
def test_bench_estimate_one_defect_per_joint_at_its_height_and_size(h0, h1, joints, load):
    p = params.preset("test-bench")
    log = _log("test-bench", h0, h1, joints, load)
    cfg = {"preset": "test-bench", "alarms": {"threshold_n": 5.0},
           "bin_edges": binning.height_bins(p.motion.lowest, p.motion.highest, 0.05).tolist()}
    a = analysis.analyse_trip(log, cfg)
    (direction, prof), = a.directions.items()
    assert direction == ("up" if h1 > h0 else "down")
    for d, mm in _matches(prof.defects, joints, 0.10):
        assert d.joint == min(p.cabin_rails.joints, key=lambda j: abs(j - d.height))
        assert d.misalignment_mm == pytest.approx(mm, rel=0.3)
    assert a.meta["shoe_offsets"] == [-0.12, 0.12]


def test_size_on_a_baseline_change_reads_the_template_back():
    """``template_fit.size_on``: a change that is 0.8 x the stored 1 mm template plus noise is 0.8 mm within its sd;
    the template survives the stored form; too few valued bins give no size."""
    import dataclasses as dc

    from liftcore.monitoring import rail_defects, template_fit

    template = tuple(float(v) for v in 25.0 * np.exp(-0.5 * ((np.arange(15) - 7) / 2.0) ** 2))
    d = dc.replace(rail_defects.Defect(1.25, 1.1, 1.4, 25, 20.0, 1.25, 1, ("up",)), template_bin=18, template=template)
    again = rail_defects.Defect.from_dict(d.to_dict())
    assert again.template == template and again.template_bin == 18
    rng = np.random.default_rng(4)
    change = np.full(60, np.nan)
    change[18:33] = 0.8 * np.array(template) + rng.normal(0, 0.5, 15)
    mm, sd = template_fit.size_on(again.template_bin, again.template, change)
    assert abs(mm - 0.8) < 3 * sd and sd < 0.05
    sparse = np.full(60, np.nan)
    sparse[20:22] = 10.0
    assert template_fit.size_on(again.template_bin, again.template, sparse) is None
    assert template_fit.size_on(18, None, change) is None


def test_a_counterweight_joint_shows_as_a_cabin_defect_at_its_mirror_height():
    """The README's claim on counterweight rails: the drive signals carry both bodies' guide friction as
    one sum, so 1 mm at a counterweight joint is found, sized like a cabin one, at the car height where
    the counterweight passes it (the bodies' heights add up to the lowest plus the highest landing)."""
    from liftcore.analysis_config import AnalysisConfig
    from liftcore.physics.rails import JointMisalignment

    p = params.preset("mid-rise")
    m = p.motion
    edges = tuple(binning.height_bins(m.lowest, m.highest, binning.bin_width(p)))
    joint = p.cabin_rails.joints[len(p.cabin_rails.joints) // 2]
    found = {}
    for rail in ("cw-right", "cabin-right"):
        res = twin.simulate_trip(p, m.lowest, m.highest, load_kg=0.3 * m.rated_load, rate_hz=500.0,
                                 faults=[JointMisalignment(joint, 1.0, rail)])
        a = analysis.analyse_trip(sensors.trip_log(res, trip_id="cw-probe", seed=1), AnalysisConfig("mid-rise", edges))
        found[rail] = max(a.directions["up"].defects, key=lambda d: abs(d.size_n))
    mirror = m.lowest + m.highest - joint
    assert abs(found["cw-right"].height - mirror) < 0.3 and abs(found["cabin-right"].height - joint) < 0.3
    assert found["cw-right"].misalignment_mm == pytest.approx(found["cabin-right"].misalignment_mm, rel=0.25)


@pytest.mark.parametrize("preset", ["mid-rise", "goods"])
def test_drive_signals_cannot_tell_the_rail_when_the_load_position_is_unknown(preset):
    """Why the rail side is "undetermined": a joint on the left rail with the load 0.2 m towards the
    right is, in every service channel, the same trip as that joint on the right rail with the load
    0.2 m towards the left (the lift's mirror image), and the trip log does not say where the load stood."""
    p = params.preset(preset)
    m = p.motion
    w = twin.speed_reference(p, m.lowest, m.highest, RATE_HZ)
    h = 0.5 * (m.lowest + m.highest)

    def trip(rail, x):
        return twin.run(p, w, RATE_HZ, m.lowest, load_kg=0.5 * m.rated_load, load_offset=(x, 0.0),
                        rails=rails.RailSet.for_lift(p, [rails.JointMisalignment(h, 1.0, rail)]))

    a, b, same_side = trip("cabin-left", 0.2), trip("cabin-right", -0.2), trip("cabin-right", 0.2)
    for channel in sensors.SERVICE_CHANNELS:
        scale = float(np.ptp(a.outputs[channel]))
        assert np.max(np.abs(a.outputs[channel] - b.outputs[channel])) <= 1e-9 * scale, channel
    # the load's side does matter once it is known: the two rails' joints differ at the same load
    assert np.max(np.abs(a.outputs["f_fric_cabin"] - same_side.outputs["f_fric_cabin"])) > 0.1


def test_only_defects_that_depart_from_the_learned_normal_are_sized():
    """``AnalysisConfig.sizing_gate``: against a baseline learned on healthy trips of the same lift, a
    trip's over-threshold bins that are the lift's normal (at both ends of the travel, where the start
    and stop carry what the twin has wrong about the drive: here the magnet's temperature, which
    drifts over the trips) are kept as defects without a size, and a joint that moved is sized as it
    is without the gate."""
    from liftcore.analysis_config import SizingGate
    from liftcore.monitoring import baseline as lb
    from liftcore.monitoring import coverage
    from liftcore.physics import trip_patterns
    from liftcore.physics.mismatch import DrawnLift, Mismatch

    p = params.preset("mid-rise")
    m = p.motion
    lift = DrawnLift("mid-rise", 3, p, Mismatch(scale=0.0, seed=3), {}, (), np.random.default_rng(3))
    edges = binning.height_bins(m.lowest, m.highest, binning.bin_width(p))
    cfg = {"preset": "mid-rise", "bin_edges": edges.tolist()}
    limits = coverage.MotionLimits.of(p)
    rule = lb.BaselineRule()

    def trip(k, faults=()):  # full travel up, light loads: the ends' transients are largest
        plan = trip_patterns.TripPlan("full", m.lowest, m.highest, 0.05 + 0.01 * (k % 3), 0.0, 500 + k, floors=1)
        return trip_patterns.trip_log(lift, plan, k, faults=faults, rate_hz=1000.0)

    rows = []
    for k in range(rule.learn_trips + 2):
        prof = analysis.analyse_trip(trip(k), cfg).directions["up"]
        rows.append(coverage.cells_to_judge(prof.deviation, coverage.motion_of(prof, limits, edges)))
    learned = lb.learn(rows, edges, rule).to_dict()
    gate = SizingGate(z=2.0, min_change_n=rule.min_change_n,
                      baselines={"up": {k: learned[k] for k in ("edges", "centre", "spread", "slope", "count")}})
    log = trip(rule.learn_trips + 2, (rails.JointMisalignment(10.0, 1.0, "cabin-right"),))
    plain = analysis.analyse_trip(log, cfg).directions["up"]
    gated = analysis.analyse_trip(log, {**cfg, "sizing_gate": gate.to_dict()}).directions["up"]
    np.testing.assert_array_equal(gated.deviation, plain.deviation)  # the gate changes no KPI
    assert [(d.height_lo, d.height_hi) for d in gated.defects] == [(d.height_lo, d.height_hi) for d in plain.defects]
    (joint,) = [d for d in gated.defects if abs(d.height - 10.0) < 0.3]
    (same,) = [d for d in plain.defects if abs(d.height - 10.0) < 0.3]
    assert joint.misalignment_mm == pytest.approx(1.0, rel=0.3)
    assert joint.misalignment_mm == pytest.approx(same.misalignment_mm, rel=0.05)
    normal = [d for d in gated.defects if d is not joint]
    assert normal, [(d.height, d.size_n) for d in plain.defects]  # the gate must have something to pass over
    assert all(d.misalignment_mm is None and d.fit_note == analysis.WITHIN_NORMAL_NOTE for d in normal)
    travel = (m.lowest - p.cabin.shoe_half_spacing, m.highest + p.cabin.shoe_half_spacing)
    assert all(min(abs(d.height - h) for h in travel) < 1.0 for d in normal)  # at the ends of the travel
