"""The learned baseline: robust centre and spread per bin, slow adaptation that does not absorb a defect,
and alarm rules in spreads (known answers on synthetic deviations with known statistics)."""

from __future__ import annotations

import numpy as np
import pytest

from liftcore.monitoring import alarm_rules, baseline
from liftcore.monitoring.baseline import BaselineRule

EDGES = np.linspace(0.0, 2.0, 41)
NB = EDGES.size - 1


def _healthy(rng, n, centre, sigma):
    return centre + sigma * rng.standard_normal((n, NB))


def test_learns_median_and_sigma_robustly():
    rng = np.random.default_rng(1)
    centre = np.linspace(-5, 5, NB)
    sigma = np.linspace(1.0, 3.0, NB)
    d = _healthy(rng, 400, centre, sigma)
    d[7] += 500.0  # one wild trip (a bad log) must not move a robust estimate
    b = baseline.learn(d, EDGES, BaselineRule(learn_trips=400, spread_floor_n=0.01))
    assert not b.learning
    # the median's standard error is 1.2533 sigma / sqrt(n); 4 of them bound every bin
    assert np.all(np.abs(b.centre - centre) < 4 * 1.2533 * sigma / np.sqrt(400))
    np.testing.assert_allclose(b.spread, sigma, rtol=0.15)


def test_spread_floor_and_bins_learn_on_their_own():
    rule = BaselineRule(learn_trips=5, spread_floor_n=0.5)
    b = baseline.empty(EDGES)
    row = np.full(NB, 2.0)
    row[NB // 2:] = np.nan  # these trips only travel the lower half
    for _ in range(5):
        b = baseline.update(b, row, rule)
    assert b.learned[: NB // 2].all() and not b.learned[NB // 2:].any()
    assert not b.learning  # every bin travelled so far is learned
    np.testing.assert_allclose(b.spread[: NB // 2], 0.5)  # identical trips: the floor, not 0
    full = np.full(NB, 2.0)
    for i in range(4):
        b = baseline.update(b, full, rule)
        assert b.learning
    b = baseline.update(b, full, rule)
    assert not b.learning and b.learned.all()
    restored = baseline.Baseline.from_dict(b.to_dict())
    np.testing.assert_array_equal(restored.centre, b.centre)
    np.testing.assert_array_equal(restored.count, b.count)


def test_adapts_to_slow_drift_but_not_to_a_defect():
    rng = np.random.default_rng(2)
    rule = BaselineRule(learn_trips=10, spread_floor_n=0.1, adapt_weight=0.05)
    b = baseline.learn(_healthy(rng, 10, 0.0, 1.0), EDGES, rule)
    defect = np.zeros(NB)
    defect[20:23] = 10.0  # 10 spreads at three bins
    for t in range(200):
        drift = 0.01 * t  # 2 spreads over 200 trips: seasons, rope stretch
        b = baseline.update(b, drift + defect * (t >= 100) + rng.standard_normal(NB), rule)
    healthy_bins = np.r_[0:20, 23:NB]
    assert np.median(b.centre[healthy_bins]) == pytest.approx(2.0, abs=0.5)  # followed the drift
    assert np.all(b.centre[20:23] < 1.5 + 0.5)  # the defect was not learned away
    z = b.standardize(2.0 + defect + rng.standard_normal(NB))
    assert np.all(z[20:23] > 5)


def test_no_false_alarm_in_healthy_trips_and_a_step_found_within_five():
    rng = np.random.default_rng(3)
    rule = BaselineRule()
    sigma = rng.uniform(0.5, 4.0, NB)
    centre = rng.uniform(-20, 20, NB)  # each lift its own normal profile
    b = baseline.learn(_healthy(rng, rule.learn_trips, centre, sigma), EDGES, rule)
    zs = []
    for _ in range(50):
        d = centre + sigma * rng.standard_normal(NB)
        zs.append(b.standardize(d))
        alarms = alarm_rules.evaluate_alarms(np.array(zs[-50:]), EDGES, threshold=rule.z_threshold, k=rule.k, n=rule.n,
                                     cusum_slack=rule.cusum_slack, cusum_limit=rule.cusum_limit)
        assert alarms == []
        b = baseline.update(b, d, rule)
    for t in range(5):
        d = centre + sigma * rng.standard_normal(NB)
        d[12] += 8 * sigma[12]
        zs.append(b.standardize(d))
        alarms = alarm_rules.evaluate_alarms(np.array(zs[-50:]), EDGES, threshold=rule.z_threshold, k=rule.k, n=rule.n,
                                     cusum_slack=rule.cusum_slack, cusum_limit=rule.cusum_limit)
        if alarms:
            break
    assert alarms and {a.bin_index for a in alarms} == {12}


@pytest.mark.parametrize("change,field", [
    ({"k": 6, "n": 5}, "k"), ({"spread_floor_n": 0.0}, "spread_floor_n"), ({"z_threshold": 0}, "z_threshold"),
    ({"learn_trips": 2}, "learn_trips"), ({"cusum_limit": None}, "cusum_limit"),
])
def test_rules_that_cannot_work_are_named(change, field):
    assert field in {p["field"] for p in BaselineRule(**change).problems()}
    assert BaselineRule().problems() == []


def test_a_trips_level_is_taken_out_against_the_baseline_and_a_wide_defect_stays():
    # the analysis's own load level, fitted against zero on a structured profile, leaves a wide
    # defect's pull on every other bin (-3.4 N on a drawn bench lift: 7 spreads at the floor); the
    # level against the baseline gives the defect's bins no weight, so only the defect stands out
    rng = np.random.default_rng(4)
    rule = BaselineRule()
    centre = rng.uniform(-5, 5, NB)
    sigma = np.full(NB, 0.3)
    b = baseline.learn(_healthy(rng, rule.learn_trips, centre, sigma), EDGES, rule)
    defect = np.zeros(NB)
    defect[10:24] = 27.0 * np.exp(-0.5 * ((np.arange(10, 24) - 17) / 3.0) ** 2)  # 14 of the bins
    d = centre + defect - 3.4 + sigma * rng.standard_normal(NB)
    assert b.level(d) == pytest.approx(-3.4, abs=0.2)
    z = b.z(d)
    outside = np.r_[0:10, 24:NB]
    assert np.max(np.abs(z[outside])) < 4 and z[17] > 40
    assert np.max(np.abs(b.standardize(d)[outside])) > rule.z_threshold  # what the rules read before
    # rows: one level per trip; a healthy trip's is its noise
    both = b.level(np.vstack([d, centre + sigma * rng.standard_normal(NB)]))
    assert both.shape == (2,) and abs(both[1]) < 0.2


def test_the_spread_sees_a_sub_population_but_not_one_bad_log():
    rng = np.random.default_rng(11)
    # six trips agree within 0.3 N, four sit 4 N above: the MAD alone learns the six (0.3 N), and the
    # four would stand out by 13 spreads on every trip like theirs
    mixed = np.r_[0.3 * rng.standard_normal(6), 4.0 + 0.3 * rng.standard_normal(4)]
    assert baseline.robust_spread(mixed) > 1.5
    assert baseline.MAD_TO_SIGMA * np.median(np.abs(mixed - np.median(mixed))) < 1.0  # what the MAD alone learns
    # normal scatter with one wild value (a bad log): the spread stays the scatter's
    for n in (10, 40, 400):
        r = rng.standard_normal(n)
        r[0] = 500.0
        assert 0.6 < baseline.robust_spread(r) < 1.5, n
    big = rng.standard_normal(100_000)
    assert baseline.robust_spread(big) == pytest.approx(1.0, rel=0.02)  # a sigma of normal scatter


def test_a_cell_that_learned_an_implausibly_small_spread_is_judged_against_the_lifts_own():
    """Ten values give a spread uncertain by about a third: over many cells of the same true scatter
    some learn far less. The pooled floor (half the class's median learned spread) keeps those cells
    from reading a few true sigmas as seven learned spreads; cells that learned their spread honestly
    are judged against it unchanged."""
    rng = np.random.default_rng(7)
    sigma = 2.0
    rule = BaselineRule(learn_trips=10, spread_floor_n=0.5)
    b = baseline.learn(_healthy(rng, 10, 0.0, sigma), EDGES, rule)
    median = float(np.median(b.spread))
    assert 0.7 * sigma < median < 1.3 * sigma
    floor = baseline.POOLED_SPREAD_FRACTION * median
    np.testing.assert_array_equal(b.judged_spread, np.maximum(b.spread, floor))
    # one cell learned 0.6 N (the rule's floor lets it): a 3-sigma deviation there is 10 learned spreads
    spread = b.spread.copy()
    spread[5] = 0.6
    low = baseline.Baseline(b.edges, b.centre, spread, b.count, b.slope)
    dev = low.centre.copy()
    dev[5] += 3 * sigma
    assert (dev[5] - low.centre[5]) / spread[5] > rule.z_threshold
    floor = baseline.POOLED_SPREAD_FRACTION * float(np.median(spread))
    assert low.standardize(dev)[5] == pytest.approx(3 * sigma / floor)
    assert low.standardize(dev)[5] < rule.z_threshold
    # too few learned cells in the class to pool: the learned spread is used
    few = baseline.Baseline(b.edges, np.where(np.arange(NB) < 5, b.centre, np.nan),
                            np.where(np.arange(NB) < 5, spread, np.nan), b.count, b.slope)
    np.testing.assert_array_equal(few.judged_spread[:5], few.spread[:5])
