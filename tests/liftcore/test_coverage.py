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
    assert set(coverage.MOTION_LABELS) == set(coverage.MOTION_CLASSES)  # every class has its words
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


def _ramp_motion(first: int, last: int, ramp_bins: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """count, speed and acceleration of a trip over bins first..last (0.25 m bins of :data:`EDGES`):
    ``ramp_bins`` bins speeding up after the start bin and slowing down before the stop bin."""
    count, speed, acc = np.zeros(NB), np.full(NB, np.nan), np.full(NB, np.nan)
    count[first:last + 1] = 40
    speed[first:last + 1] = 1.0
    acc[first:last + 1] = 0.0
    acc[first:first + 1 + ramp_bins] = 0.7
    acc[last - ramp_bins:last + 1] = -0.7
    return count, speed, acc


@pytest.mark.parametrize("first, last, accelerating, decelerating", [
    # 1.5 m (1.2 ramp lengths of 1.25 m): the decelerating bins 7-8 are 0.88 and 1.12 m from the start
    # (under one ramp length), the accelerating bins 5-6 1.12 and 0.88 m from the stop
    (4, 9, "accelerating_run_1", "decelerating_run_1"),
    # 3 m: the ramp bins are 2.1-2.6 m (1.7-2.1 ramp lengths) from the far end: run_2 and run_4
    (0, 11, "accelerating_run_2", "decelerating_run_4"),
    # the whole 10 m: more than 4 ramp lengths, the ramps of a long run
    (0, 39, "accelerating", "decelerating"),
])
def test_ramp_bins_are_classed_by_the_length_of_their_run(first, last, accelerating, decelerating):
    # known answer: each ramp bin's class from its distance to the far end of the run, in ramp lengths
    count, speed, acc = _ramp_motion(first, last)
    m = coverage.bin_motion(count, speed, acc, LIMITS, EDGES)
    centres = 0.5 * (EDGES[1:] + EDGES[:-1])
    ramp = LIMITS.rated_speed ** 2 / LIMITS.rated_acceleration
    for i in np.flatnonzero(m >= 0):
        far = max(centres[i] - EDGES[first], EDGES[last + 1] - centres[i]) / ramp
        band = "" if far >= 4 else "_run_1" if far < 1 else "_run_2" if far < 2 else "_run_4"
        kind = "accelerating" if acc[i] > 0 else "decelerating" if acc[i] < 0 else "cruise"
        assert coverage.MOTION_CLASSES[m[i]] == (kind if kind == "cruise" else kind + band), (i, far)
    names = {coverage.MOTION_CLASSES[k] for k in m[m >= 0]}
    assert accelerating in names and decelerating in names
    # without the bins' edges every ramp bin is in a long run's class, as before
    old = coverage.bin_motion(count, speed, acc, LIMITS)
    assert set(old[old >= 0]) <= {coverage.CRUISE, coverage.ACCELERATING, coverage.DECELERATING}


def _two_directions(rng, rule, motion):
    return {d: lb.learn([coverage.cells_to_judge(0.5 * rng.standard_normal(NB), motion) for _ in range(12)],
                        EDGES, rule) for d in ("up", "down")}


@pytest.mark.parametrize("other_sign, fires", [(1, True), (-1, False), (0, False)])
def test_a_joint_each_direction_has_seen_twice_is_found_once(other_sign, fires):
    # two visits per direction at z ~ 12: the CUSUM gathers 2 x (12 - 2) = 20 of its 30 in each, and
    # k of n has 2 of 3. Alone, neither direction fires; together they have seen the joint four times.
    # The resisting friction's change has one sign in both directions (the car-height deviation's
    # sign flips with the direction of travel): a change of the other sign, or none, confirms nothing.
    rng = np.random.default_rng(11)
    rule = lb.BaselineRule()
    motion = _motion(0, 40)
    layout = rail_defects.RailLayout(0.0, 5.0, 2, reach=0.5)
    offsets = (-0.3, 0.3)
    bases = _two_directions(rng, rule, motion)
    step = np.zeros(NB)
    step[18:22] = 6.0  # N, 12 spreads of the 0.5 N floor
    resist = {"up": -1.0, "down": 1.0}  # rail_defects.RESISTANCE_SIGN
    k, alone, together = 100, [], []
    for visit in range(2):
        for d in ("up", "down"):
            sign = resist[d] * (1 if d == "up" else other_sign)
            cells = coverage.cells_to_judge(sign * step + 0.3 * rng.standard_normal(NB), motion)
            other = "down" if d == "up" else "up"
            ev = lb.evidence(bases[other], None, None, rule, other)
            alone += lb.find_changes(bases[d], cells, 0.5, rule, offsets, layout, d, k)
            together += [(d, f) for f in lb.find_changes(bases[d], cells, 0.5, rule, offsets, layout, d, k, other=ev)]
            bases[d] = lb.update(bases[d], cells, rule, 0.5, k)
            k += 1
    assert alone == []
    assert bool(together) is fires
    if fires:
        merged = rail_defects.merge_directions([f.defect for d, f in together if d == "up"][-1:],
                                               [f.defect for d, f in together if d == "down"][-1:], layout, 0.85)
        assert len(merged) == 1 and abs(merged[0].height - 5.0) <= 0.5
        assert all("both_directions" in f.rules for _, f in together)


def test_a_short_trips_level_is_not_taken_out():
    # a trip's level is a robust mean over its bins; over a short trip's few bins a joint's change
    # is most of them, and the level would take it in. Fewer than LEVEL_MIN_BINS learned bins: none.
    rng = np.random.default_rng(12)
    rule = lb.BaselineRule()
    b = lb.learn([0.3 * rng.standard_normal(NB) for _ in range(12)], EDGES, rule)
    for n_bins, level in ((lb.LEVEL_MIN_BINS - 1, 0.0), (lb.LEVEL_MIN_BINS + 10, 3.0)):
        d = np.full(NB, np.nan)
        d[:n_bins] = 3.0 + 0.1 * rng.standard_normal(n_bins)
        assert float(b.level(d)) == pytest.approx(level, abs=0.3)
