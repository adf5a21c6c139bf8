"""Coverage-aware alarms (issue 23): each bin judged against the trips that passed it the same way, the
bins a trip started or stopped in left out, a place few trips pass judged on its own visits, one wild
trip never an alarm, and one change one defect (no ghost a shoe spacing away). Known answers on
synthetic deviations, and on the twin's own kinematics."""

from __future__ import annotations

import numpy as np
import pytest

from liftcore.monitoring import baseline as lb
from liftcore.monitoring import coverage, rail_defects
from liftcore.monitoring.rail_mapping import shoe_design_matrix
from liftcore.physics.params import preset

LIMITS = coverage.MotionLimits(rated_speed=1.0, rated_acceleration=0.8)
EDGES = np.linspace(0.0, 10.0, 41)  # 0.25 m bins
NB = EDGES.size - 1
N_CLASSES = len(coverage.MOTION_CLASSES)


def test_bins_are_classed_by_how_the_car_passed_them_and_the_start_and_stop_bins_are_left_out():
    count = np.array([0, 5, 40, 40, 40, 40, 40, 40, 3, 0])
    speed = np.array([np.nan, 0.1, 0.5, 0.98, 1.0, 1.0, 0.4, 0.9, 0.1, np.nan])
    acc = np.array([np.nan, 0.5, 0.7, 0.05, 0.0, 0.0, 0.0, -0.6, -0.3, np.nan])
    m = coverage.bin_motion(count, speed, acc, LIMITS)
    c = coverage
    assert m.tolist() == [c.NOT_TRAVELLED, c.PARTIAL, c.ACCELERATING, c.CRUISE, c.CRUISE, c.CRUISE, c.SLOW,
                          c.DECELERATING, c.PARTIAL, c.NOT_TRAVELLED]
    assert not coverage.says_nothing(m)
    s = coverage.summary(m, np.arange(11.0))
    assert s["judged_bins"] == 6 and s["start_stop_bins"] == 2 and s["car_range_m"] == [1.0, 9.0]
    assert s["by_motion"] == {name: 0 for name in coverage.MOTION_CLASSES} | {
        "cruise": 3, "accelerating": 1, "decelerating": 1, "slow": 1}
    # an analysis that recorded no kinematics: the interior bins count as passed at speed
    old = coverage.bin_motion(count, None, None, LIMITS)
    assert old.tolist() == [c.NOT_TRAVELLED, c.PARTIAL] + [c.CRUISE] * 6 + [c.PARTIAL, c.NOT_TRAVELLED]


def test_a_relevelling_move_covers_too_little_to_judge():
    count = np.zeros(NB)
    count[12:14] = [30, 12]  # 3 cm, across a bin edge
    m = coverage.bin_motion(count, np.full(NB, 0.02), np.full(NB, 0.1), LIMITS)
    assert coverage.says_nothing(m) and coverage.summary(m, EDGES)["too_short_to_judge"]
    assert np.isnan(coverage.cells_to_judge(np.full(NB, 5.0), m)).all()


def test_the_twins_own_trips_classify_their_ramps_and_cruise():
    from liftcore.physics import twin

    p = preset("mid-rise")
    rate = 100.0
    res = twin.run(p, twin.speed_reference(p, 1.5, 21.5, rate), rate, 1.5)
    z, v, a = res.outputs["z_cabin"], res.outputs["v_cabin"], res.outputs["a_cabin"]
    from liftcore.monitoring.trip_result import analyse_profiles

    up = analyse_profiles(z, v, np.zeros_like(z), np.zeros_like(z), EDGES * 2.2, a=a).directions["up"]
    m = coverage.motion_of(up, coverage.MotionLimits.of(p))
    judged = m[m >= 0]
    # a full-travel ride: speeding up, then at speed, then slowing down, each in one piece
    runs = [int(k) for i, k in enumerate(judged) if i == 0 or k != judged[i - 1]]
    assert runs[0] in (coverage.SLOW, coverage.ACCELERATING) and coverage.CRUISE in runs
    assert runs.index(coverage.ACCELERATING) < runs.index(coverage.CRUISE) < runs.index(coverage.DECELERATING)
    assert (m == coverage.CRUISE).sum() > 0.6 * (m >= 0).sum()


def _trip(rng, motion, accel_offset, sigma=0.5):
    """A healthy trip's deviation: a normal profile, plus ``accel_offset`` N where the car accelerates."""
    d = 2.0 * np.sin(np.arange(NB)) + sigma * rng.standard_normal(NB)
    d[motion == coverage.ACCELERATING] += accel_offset
    return coverage.cells_to_judge(d, motion)


def _motion(start: int, stop: int, accelerating: int = 0) -> np.ndarray:
    m = np.full(NB, coverage.NOT_TRAVELLED)
    m[start:stop] = coverage.CRUISE
    m[start + 1:start + 1 + accelerating] = coverage.ACCELERATING
    m[start], m[stop - 1] = coverage.PARTIAL, coverage.PARTIAL
    return m


def test_a_bin_is_judged_against_the_trips_that_passed_it_the_same_way():
    # trips from the bottom landing accelerate through bins 11-14, where a trip passing at speed does
    # not: what the model gets wrong about inertia, 12 N there. One cell per bin (how the baseline
    # learned before) learns the mixture: a spread of several N there, blind to a change of that
    # size. A cell per way of passing learns each at its noise, and raises nothing.
    rng = np.random.default_rng(5)
    rule = lb.BaselineRule()
    starting, passing = _motion(10, 40, accelerating=4), _motion(0, 40)
    b = lb.empty(EDGES, N_CLASSES)
    one = lb.empty(EDGES)
    found = []
    for k in range(80):
        motion = passing if k % 3 else starting
        cells = _trip(rng, motion, 12.0)
        found += lb.find_changes(b, cells, 0.5, rule, (-1.4, 1.4), rail_defects.RailLayout(0.0, 5.0, 2), "up", k)
        b = lb.update(b, cells, rule, 0.5, k)
        one = lb.update(one, coverage.bin_values(cells, NB), rule, 0.5, k)  # the same values, one cell per bin
    assert found == [] and not b.learning
    ramp = slice(11, 15)
    cruise, accelerating = (b.spread[k * NB:(k + 1) * NB][ramp] for k in (coverage.CRUISE, coverage.ACCELERATING))
    assert np.all(cruise < 1.0) and np.all(accelerating < 1.0)
    assert np.all(one.spread[ramp] > 3.0), one.spread[ramp]


def test_a_place_few_trips_pass_is_judged_on_its_own_visits():
    # the top floor: one trip in four goes there. A step of 10 spreads at bins 36-37 after learning:
    # the direction's last 5 trips never hold 3 that went there, the bin's last 5 visits do.
    rng = np.random.default_rng(6)
    rule = lb.BaselineRule(cusum_slack=None, cusum_limit=None)  # the k-of-n rule alone
    low, high = _motion(0, 30), _motion(0, 40)
    b = lb.empty(EDGES, N_CLASSES)
    visits, first = 0, None
    layout = rail_defects.RailLayout(0.0, 5.0, 2)
    for k in range(200):
        goes_up = k % 4 == 0
        motion = high if goes_up else low
        d = 0.5 * rng.standard_normal(NB)
        if k >= 100:
            d[36:38] += 5.0 * (coverage.judged(motion)[36:38])
        cells = coverage.cells_to_judge(d, motion)
        hits = lb.find_changes(b, cells, 0.5, rule, (-0.3, 0.3), layout, "up", k)
        if k < 100:
            assert hits == [], f"healthy trip {k}"
        visits += k >= 100 and goes_up
        if hits and first is None:
            first = visits
        b = lb.update(b, cells, rule, 0.5, k)
    assert first == rule.k


def test_one_wild_trip_never_fires_the_cusum_alone():
    rng = np.random.default_rng(7)
    motion = _motion(0, 40)
    layout = rail_defects.RailLayout(0.0, 5.0, 2)
    for clip, fires in ((18.0, False), (None, True)):
        rule = lb.BaselineRule(cusum_clip=clip)
        b = lb.learn([coverage.cells_to_judge(0.5 * rng.standard_normal(NB), motion) for _ in range(12)], EDGES, rule)
        wild = 0.5 * rng.standard_normal(NB)
        wild[20] += 500.0  # a bad log: 1000 spreads at one bin, once
        hits = lb.find_changes(b, coverage.cells_to_judge(wild, motion), 0.5, rule, (-0.3, 0.3), layout, "up", 99)
        assert bool(hits) is fires


@pytest.mark.parametrize("top", [20, 26, 31])
def test_one_change_one_defect_where_a_trip_ends_inside_a_joints_reach(top):
    # mid-rise geometry on 0.25 m bins: shoe levels at +-1.4 m, a joint's reach +-1.25 m. A joint at
    # 5 m; the trips stop short of where the lower shoe level would pass it, so one shoe level alone
    # sees part of its reach: the mapping may leave a lobe a shoe spacing away. One defect, at the joint,
    # or none until a trip passes it (where the trips end within its reach, the change is not placed:
    # an alarm there would be a bracket's reach off); then one, at the joint.
    rng = np.random.default_rng(8)
    rule = lb.BaselineRule()
    edges = np.linspace(0.0, 10.0, 41)
    offsets = (-1.4, 1.4)
    layout = rail_defects.RailLayout(0.0, 5.0, 2, reach=1.25)
    motion = _motion(0, top)
    rail_edges = np.linspace(-1.5, 11.5, 53)
    centres = 0.5 * (rail_edges[1:] + rail_edges[:-1])
    joint = np.clip(1.0 - np.abs(centres - 5.0) / 1.25, 0.0, None) * 30.0  # N per shoe level
    car = 0.5 * (edges[1:] + edges[:-1])
    signature = shoe_design_matrix(car, offsets, rail_edges) @ joint
    b = lb.learn([coverage.cells_to_judge(0.5 * rng.standard_normal(NB), motion) for _ in range(12)], edges, rule)
    findings = []
    findings = []
    for k in range(8):
        d = signature + 0.5 * rng.standard_normal(NB)
        cells = coverage.cells_to_judge(d, motion if k < 4 else _motion(0, 40))
        findings = lb.find_changes(b, cells, 0.5, rule, offsets, layout, "up", 100 + k)
        b = lb.update(b, cells, rule, 0.5, 100 + k)
        assert len(findings) <= 1 and all(abs(f.defect.height - 5.0) <= 0.5 for f in findings), \
            [(f.defect.height, f.defect.size_n) for f in findings]
        if findings:
            break
    assert len(findings) == 1 and k <= 5
    assert set(findings[0].trips) <= set(range(100, 108)) and findings[0].visits >= 1


def test_a_baseline_stored_before_cells_becomes_the_cruise_cells():
    rng = np.random.default_rng(9)
    rule = lb.BaselineRule()
    old = lb.learn(rng.standard_normal((12, NB)), EDGES, rule)
    stored = old.to_dict()
    stored.pop("pending"), stored.pop("classes")
    stored["history"], stored["history_load"] = [], []
    b = lb.Baseline.from_dict(stored, N_CLASSES)
    assert b.n_classes == N_CLASSES and b.centre.size == N_CLASSES * NB
    np.testing.assert_array_equal(b.centre[:NB], old.centre)
    assert not b.learned[NB:].any() and not b.learning
    again = lb.Baseline.from_dict(b.to_dict())
    np.testing.assert_array_equal(again.centre, b.centre)
    np.testing.assert_array_equal(again.recent, b.recent)


def test_a_relevelling_move_is_analysed_and_labelled_too_short_to_judge():
    from liftcore.analysis import analyse_trip
    from liftcore.calibration.twin_file import nominal_twin
    from liftcore.monitoring import binning
    from liftcore.physics import sensors, twin
    from liftcore.physics.trip_patterns import TripPlan, speed_reference

    p = preset("test-bench")
    rate = 500.0
    full, relevel = TripPlan("full", 0.35, 2.15, 0.3, 0.0, 1), TripPlan("relevel", 1.22, 1.25, 0.3, 0.0, 2)
    edges = binning.height_bins(p.motion.lowest, p.motion.highest, 0.05)
    cfg = nominal_twin("test-bench").analysis_config(edges)
    out = {}
    for plan in (full, relevel):
        res = twin.run(p, speed_reference(p, plan, rate), rate, plan.h0, load_kg=6.0)
        out[plan.pattern] = analyse_trip(sensors.trip_log(res, trip_id=plan.pattern, mode="service", seed=3), cfg)
    short = out["relevel"].meta["coverage"]["up"]
    assert short["too_short_to_judge"] and short["judged_bins"] < coverage.MIN_JUDGED_BINS
    ride = out["full"].meta["coverage"]["up"]
    assert not ride["too_short_to_judge"] and ride["by_motion"]["cruise"] > 10 and ride["start_stop_bins"] == 2
    # the bench's whole travel (1.8 m) is shorter than 4 ramp lengths (0.5 m each): its ramps are run_4's
    assert ride["by_motion"]["accelerating_run_4"] > 0 and ride["by_motion"]["decelerating_run_4"] > 0


def test_a_change_too_small_to_act_on_raises_nothing():
    # a steady bin (the spread at its floor, 0.5 N) that drifts by 1.5 N for 40 trips (a baseline that
    # lags a season) gathers a CUSUM over its limit: 1 N of friction per shoe level is no defect
    rng = np.random.default_rng(10)
    motion = _motion(0, 40)
    layout = rail_defects.RailLayout(0.0, 5.0, 2, reach=0.3)
    for floor, fires in ((2.0, False), (0.0, True)):
        rule = lb.BaselineRule(min_change_n=floor, adapt_weight=0.0)
        b = lb.learn([coverage.cells_to_judge(0.1 * rng.standard_normal(NB), motion) for _ in range(12)], EDGES, rule)
        hits = []
        for k in range(40):
            d = 0.1 * rng.standard_normal(NB)
            d[18:21] += 1.5
            cells = coverage.cells_to_judge(d, motion)
            hits += lb.find_changes(b, cells, 0.5, rule, (-0.3, 0.3), layout, "up", k)
            b = lb.update(b, cells, rule, 0.5, k)
        assert bool(hits) is fires
