"""The growth forecast against closed forms: exact series give their model and the limit's crossing
in closed form; noise, an outlier and a change of load mix do not invent growth or move the date."""

from __future__ import annotations

import numpy as np
import pytest

from liftcore.monitoring import forecast as fc


def test_exact_linear_series_gives_the_closed_form_crossing():
    t = np.arange(10, 40, dtype=float)
    f = fc.forecast(t, 0.3 + 0.02 * t, 1.5)
    assert f.model == "linear" and f.due == pytest.approx(60.0, abs=1e-6)
    assert f.rate_mm == pytest.approx(0.02) and f.size_mm == pytest.approx(0.3 + 0.02 * 39)


def test_exact_accelerating_series_gives_the_larger_root():
    t = np.arange(0, 30, dtype=float)
    f = fc.forecast(t, 0.2 + 0.001 * t ** 2, 1.5)
    assert f.model == "accelerating" and f.due == pytest.approx(np.sqrt(1.3 / 0.001), rel=1e-6)


def test_steady_defect_is_no_growth_and_due_when_first_seen_over_the_limit():
    rng = np.random.default_rng(3)
    t = np.arange(50, 90, dtype=float)
    under = fc.forecast(t, 1.0 + rng.normal(0, 0.05, t.size), 1.5)
    assert under.model == "none" and under.due is None and under.due_hi is None
    over = fc.forecast(t, 1.8 + rng.normal(0, 0.05, t.size), 1.5)
    assert over.model == "none" and over.due == 50.0 and over.reached


def test_noise_seldom_reads_as_growth():
    chose = []
    for seed in range(200):
        rng = np.random.default_rng(seed)
        t = np.arange(30, dtype=float)
        chose.append(fc.forecast(t, 0.8 + rng.normal(0, 0.1, t.size), 1.5).model)
    assert chose.count("none") >= 0.9 * len(chose), {m: chose.count(m) for m in fc.MODELS}


def test_one_wild_trip_does_not_move_the_date():
    rng = np.random.default_rng(7)
    t = np.arange(40, dtype=float)
    y = 0.4 + 0.01 * t + rng.normal(0, 0.03, t.size)
    clean = fc.forecast(t, y, 1.5).due
    y[20] += 2.0  # one trip sized 2 mm too big
    wild = fc.forecast(t, y, 1.5)
    assert wild.model == "linear" and abs(wild.due - clean) < 3.0 and abs(clean - 110.0) < 8.0


def test_a_change_of_load_mix_is_not_growth():
    rng = np.random.default_rng(11)
    t = np.arange(60, dtype=float)
    load = np.where(t < 30, rng.uniform(0.0, 0.4, t.size), rng.uniform(0.5, 1.0, t.size))
    y = 0.9 + 0.4 * (load - 0.5) + rng.normal(0, 0.03, t.size)  # the size fit leans on the load
    assert fc.forecast(t, y, 1.5).model == "linear"  # without the loads: a week of heavy trips is a trend
    f = fc.forecast(t, y, 1.5, load=load)
    assert f.model == "none" and f.due is None


def test_interval_covers_the_true_crossing():
    hits, n = 0, 100
    for seed in range(n):
        rng = np.random.default_rng(100 + seed)
        t = np.arange(20, 80, dtype=float)
        f = fc.forecast(t, 0.2 + 0.009 * t + rng.normal(0, 0.08, t.size), 1.5, seed=seed)
        true = (1.5 - 0.2) / 0.009
        hits += f.due_lo is not None and f.due_hi is not None and f.due_lo <= true <= f.due_hi
    assert hits >= 0.8 * n, hits  # a 90 % interval


def test_bad_limit_and_empty_series_are_refused():
    with pytest.raises(ValueError, match="limit"):
        fc.forecast([0, 1], [0.1, 0.2], 0.0)
    with pytest.raises(ValueError, match="no finite"):
        fc.forecast([0.0], [np.nan], 1.5)
