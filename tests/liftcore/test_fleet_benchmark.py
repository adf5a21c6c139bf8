"""The fleet false-alarm benchmark's own arithmetic (benchmarks/fleet_alarms.py, issue 23): the exact
confidence bounds it reports, and the trip patterns it and the HTTP tests plan
(liftcore.physics.trip_patterns). The benchmark itself is not run here."""

import dataclasses
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from liftcore.physics import params, trip_patterns

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


@pytest.fixture(scope="module")
def fleet():
    saved = dict(os.environ)  # the benchmark modules set the thread pools to one thread: not for the suite
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import fleet_alarms
    finally:
        sys.path.remove(str(BENCHMARKS))
        os.environ.clear()
        os.environ.update(saved)
    return fleet_alarms


def test_zero_events_in_n_trips_bound_the_rate_at_three_over_n(fleet):
    assert fleet.poisson_upper_bound(0, 10_000) * 10_000 == pytest.approx(2.9957, abs=1e-4)
    assert fleet.poisson_upper_bound(1, 1000) * 1000 == pytest.approx(4.7439, abs=1e-4)
    assert fleet.poisson_upper_bound(3, 1000) > fleet.poisson_upper_bound(2, 1000) > 2 / 1000
    lo, hi = fleet.binomial_bounds(0, 100)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.05 ** (1 / 100))  # exact for zero successes
    lo, hi = fleet.binomial_bounds(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.05 ** (1 / 10))


@pytest.mark.parametrize("name", ["test-bench", "mid-rise"])
def test_planned_trips_stay_in_the_travel_and_their_speed_reference_ends_where_planned(fleet, name):
    from liftcore.physics.params import preset

    p = preset(name)
    stops = trip_patterns.landings(p)
    assert stops[0] == p.motion.lowest and stops[-1] == p.motion.highest and len(stops) == trip_patterns.FLOORS[name] + 1
    plans = trip_patterns.plan_trips(np.random.default_rng([7, 1]), 300, p, stops, trip_patterns.DEFAULT_MIX)
    again = trip_patterns.plan_trips(np.random.default_rng([7, 1]), 300, p, stops, trip_patterns.DEFAULT_MIX)
    assert plans == again  # deterministic from the seed
    assert {t.pattern for t in plans} == set(trip_patterns.PATTERNS)
    for t in plans:
        assert p.motion.lowest <= min(t.h0, t.h1) and max(t.h0, t.h1) <= p.motion.highest and t.h0 != t.h1
        assert 0.0 <= t.load_fraction <= 1.0
        if t.pattern == "relevel":
            assert 0.01 <= abs(t.h1 - t.h0) <= 0.04 and np.any(np.isclose(stops, t.h1))
        else:
            assert np.any(np.isclose(stops, t.h0)) and np.any(np.isclose(stops, t.h1))
        if t.pattern == "interrupted":
            assert min(t.h0, t.h1) < t.stop_at < max(t.h0, t.h1) and t.floors >= 2
    for t in [next(t for t in plans if t.pattern == k) for k in ("interrupted", "inspection", "relevel")]:
        w = trip_patterns.speed_reference(p, t)
        v = w * p.rope.car_radius
        assert t.h0 + v.sum() / trip_patterns.RATE_HZ == pytest.approx(t.h1, abs=2e-3)
        assert v[0] == 0.0 and v[-1] == 0.0
        if t.pattern == "inspection":
            assert np.abs(v).max() <= trip_patterns.INSPECTION_SPEED * p.motion.rated_speed + 1e-9
        if t.pattern == "interrupted":  # at rest between the two legs for the stop's time, at its height
            moving = np.flatnonzero(v != 0.0)
            gaps = np.diff(moving)
            k = int(np.argmax(gaps))
            assert gaps[k] >= t.stop_s * trip_patterns.RATE_HZ
            assert t.h0 + v[:moving[k] + 1].sum() / trip_patterns.RATE_HZ == pytest.approx(t.stop_at, abs=2e-3)


def test_a_trip_crosses_a_joint_when_a_shoe_level_passes_it(fleet):
    plan = trip_patterns.TripPlan("floor", 4.357, 7.214, 0.3, 0.0, 1, floors=1)
    offsets = (-1.4, 1.4)
    assert trip_patterns.crosses(plan, 5.0, offsets) and trip_patterns.crosses(plan, 8.6, offsets)
    assert not trip_patterns.crosses(plan, 10.0, offsets) and not trip_patterns.crosses(plan, 2.9, offsets)
    assert trip_patterns.coverage_ends(plan, offsets) == pytest.approx([2.957, 5.757, 5.814, 8.614])


def test_lifts_argument(fleet):
    assert fleet.parse_lifts("bench:20-22,mid-rise:5,7-8") == [
        ("test-bench", 20), ("test-bench", 21), ("test-bench", 22), ("mid-rise", 5), ("mid-rise", 7), ("mid-rise", 8)]
    with pytest.raises(ValueError):
        fleet.parse_lifts("20-22")
    with pytest.raises(ValueError):
        trip_patterns.parse_mix("floor:1,express:1")


def test_passengers_stand_anywhere_on_the_floor_and_their_mean_is_the_loads_position():
    p = params.preset("mid-rise")
    half = trip_patterns.FLOOR_SHARE * p.cabin.half_gauge
    rng = np.random.default_rng(3)
    assert trip_patterns.passenger_offset(rng, p, 0.0) == (0.0, 0.0)  # an empty car has no load to place
    one = np.array([trip_patterns.passenger_offset(rng, p, 70.0) for _ in range(4000)])
    eight = np.array([trip_patterns.passenger_offset(rng, p, 600.0) for _ in range(4000)])
    assert np.all(np.abs(one) <= half) and np.all(np.abs(eight) <= half)
    # uniform on +-half: sigma half/sqrt(3) for one person, /sqrt(8) for the mean of eight
    np.testing.assert_allclose(one.std(axis=0), half / np.sqrt(3), rtol=0.05)
    np.testing.assert_allclose(eight.std(axis=0), half / np.sqrt(3) / np.sqrt(8), rtol=0.05)
    # placing the loads changes nothing else of the day's plans, and is seeded
    stops = trip_patterns.landings(p)
    plans = trip_patterns.plan_trips(np.random.default_rng(5), 30, p, stops, trip_patterns.DEFAULT_MIX)
    placed = trip_patterns.with_passenger_positions(plans, p, 5)
    assert placed == trip_patterns.with_passenger_positions(plans, p, 5)
    for a, b in zip(plans, placed):
        assert a.load_offset == (0.0, 0.0) and (b.load_offset != (0.0, 0.0)) == (a.load_fraction > 0)
        assert dataclasses.replace(b, load_offset=(0.0, 0.0)) == a


def test_another_estimator_is_part_of_a_state_lines_identity_and_checked_at_start(fleet):
    default = fleet.RunConfig()
    assert "estimator" not in default.to_dict()  # lines measured before the option are still this configuration
    other = dataclasses.replace(default, estimator="x13:y18")
    assert other.to_dict()["estimator"] == "x13:y18"
    assert fleet.RunConfig.from_dict(other.to_dict()) == other
    assert fleet.RunConfig.from_dict(default.to_dict()) == default
    assert fleet.parse_estimator("x13:y18") == ("x13", "y18")
    with pytest.raises(ValueError, match="MODEL:SENSORS"):
        fleet.parse_estimator("x13")
    with pytest.raises(ValueError, match="x13:y6.*machine model"):  # y6 reads the currents, x13 has no machine
        fleet.parse_estimator("x13:y6")
    with pytest.raises(ValueError, match="cabin friction"):
        fleet.parse_estimator("x9:y18")
