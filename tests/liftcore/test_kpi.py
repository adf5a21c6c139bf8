"""liftcore.kpi on known answers."""

import math

import numpy as np
import pytest

from liftcore import kpi


def test_height_bins_cover_range():
    e = kpi.height_bins(0.35, 2.15, 0.05)
    assert e[0] == 0.35 and e.size == 37
    assert e[-1] == pytest.approx(2.15)
    e2 = kpi.height_bins(0.0, 1.0, 0.3)  # 0, .3, .6, .9, 1.2: last bin overhangs
    np.testing.assert_allclose(e2, [0, 0.3, 0.6, 0.9, 1.2])


@pytest.mark.parametrize("args, msg", [((0, 1, 0), "width must be positive"), ((1, 1, 0.1), "must exceed"),
                                       ((0, math.inf, 0.1), "finite")])
def test_height_bins_rejects(args, msg):
    with pytest.raises(ValueError, match=msg):
        kpi.height_bins(*args)


def test_binned_mean_known_answer():
    edges = np.array([0.0, 1.0, 2.0, 3.0])
    z = np.array([0.1, 0.5, 1.5, 1.6, 2.9, 3.0, -0.1, 0.2])
    f = np.array([1.0, 3.0, 10.0, 20.0, 7.0, 99.0, 99.0, np.nan])
    mean, count = kpi.binned_mean(z, f, edges)
    np.testing.assert_allclose(mean, [2.0, 15.0, 7.0])
    np.testing.assert_array_equal(count, [2, 2, 1])  # 3.0 and -0.1 outside, NaN ignored


def test_binned_mean_empty_bin_is_nan_and_mask():
    edges = np.array([0.0, 1.0, 2.0])
    mean, count = kpi.binned_mean([0.5, 0.6], [1.0, 5.0], edges, mask=[True, False])
    assert mean[0] == 1.0 and math.isnan(mean[1])
    np.testing.assert_array_equal(count, [1, 0])


def test_binned_mean_shape_error_names_argument():
    with pytest.raises(ValueError, match="f has 1 samples, expected 2"):
        kpi.binned_mean([0.1, 0.2], [1.0], [0, 1])


def test_scalar_kpis_known_answer():
    edges = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    count = np.array([1, 3, 0, 2])
    est = np.array([10.0, 14.0, np.nan, 8.0])
    twin = np.array([10.0, 10.0, np.nan, 10.0])
    k = kpi.scalar_kpis(edges, count, est, twin)
    # deviations 0, 4, -, -2 -> rms over 3 bins sqrt((0+16+4)/3); max |dev| 4 at bin centre 1.5
    assert k.rms_deviation == pytest.approx(math.sqrt(20 / 3))
    assert k.max_abs_deviation == 4.0 and k.max_deviation_height == 1.5
    assert k.mean_f_estimated == pytest.approx((10 + 3 * 14 + 2 * 8) / 6)
    assert k.mean_f_twin == pytest.approx(10.0)
    assert k.n_samples == 6 and k.mean_f_measured is None


def test_scalar_kpis_empty():
    k = kpi.scalar_kpis([0, 1], [0], [np.nan], [np.nan])
    assert k.rms_deviation is None and k.max_deviation_height is None and k.mean_f_twin is None


def _ride(z0, z1, n, seed=0):
    """A constant-speed ride from z0 to z1 with a friction bump of 5 N around 1.25 m."""
    z = np.linspace(z0, z1, n)
    v = np.full(n, np.sign(z1 - z0) * 0.5)
    twin = np.full(n, 24.0)
    est = twin + 5.0 * np.exp(-(((z - 1.25) / 0.05) ** 2))
    return z, v, est, twin


def test_analyse_profiles_deviation_peaks_at_fault_height():
    edges = kpi.height_bins(0.35, 2.15, 0.05)
    z, v, est, twin = _ride(0.4, 2.1, 4000)
    a = kpi.analyse_profiles(z, v, est, twin, edges)
    assert set(a.directions) == {"up"}
    up = a.directions["up"]
    assert abs(up.kpis.max_deviation_height - 1.25) <= 0.025 + 1e-9  # a bin centre next to the peak
    # mean of 5 exp(-((z - 1.25)/0.05)²) over a half-width bin next to the peak: 5 (√π/2) erf(1)
    assert up.kpis.max_abs_deviation == pytest.approx(5 * math.sqrt(math.pi) / 2 * math.erf(1), rel=5e-3)
    assert up.kpis.mean_f_twin == pytest.approx(24.0)
    d = a.to_dict()
    assert d["directions"]["up"]["deviation"][0] is None  # bin 0.35-0.40 not visited
    back = kpi.TripAnalysis.from_dict(d)
    assert back.directions["up"].kpis == up.kpis


def test_direction_split_and_standstill_excluded():
    z = np.array([0.5, 0.6, 0.7, 0.7, 0.6])
    v = np.array([0.5, 0.5, 0.0, -0.01, -0.5])
    f = np.ones(5)
    a = kpi.analyse_profiles(z, v, f, f, [0.0, 1.0])
    assert a.directions["up"].kpis.n_samples == 2
    assert a.directions["down"].kpis.n_samples == 1


def test_from_dict_names_bad_key():
    with pytest.raises(ValueError, match="directions.up.twin has 1 values for 2 bins"):
        kpi.TripAnalysis.from_dict({"bin_edges": [0, 1, 2], "directions": {
            "up": {"count": [1, 1], "estimated": [1, 2], "twin": [1]}}})
    with pytest.raises(ValueError, match="unknown direction 'sideways'"):
        kpi.TripAnalysis.from_dict({"bin_edges": [0, 1], "directions": {"sideways": {}}})


def test_k_of_n_known_answer():
    d = np.array([[6, 0, 6], [6, 0, np.nan], [0, 9, 6], [6, 0, 6]], dtype=float)
    # last 3 trips: bin0 hits 2, bin1 hits 1, bin2 hits 2 (NaN does not count)
    np.testing.assert_array_equal(kpi.k_of_n(d, 5.0, 2, 3), [True, False, True])
    np.testing.assert_array_equal(kpi.k_of_n(d, 5.0, 3, 3), [False, False, False])
    np.testing.assert_array_equal(kpi.k_of_n(d, 5.0, 3, 4), [True, False, True])
    with pytest.raises(ValueError, match="k <= n"):
        kpi.k_of_n(d, 5.0, 4, 3)


def test_cusum_known_answer():
    x = np.array([[1.0], [3.0], [np.nan], [3.0], [-1.0]])
    sp, sn, fired = kpi.cusum(x, slack=1.0, limit=3.5)
    # S+: 0, 2, 2, 4, 2 ; S-: 0, 0, 0, 0, 0
    assert sp[0] == 2.0 and sn[0] == 0.0 and not fired[0]
    sp, sn, fired = kpi.cusum(x[:4], slack=1.0, limit=3.5)
    assert sp[0] == 4.0 and fired[0]
    sp, sn, _ = kpi.cusum(-x[:4], slack=1.0, limit=3.5)
    assert sn[0] == 4.0 and sp[0] == 0.0


def test_evaluate_alarms_reports_height():
    edges = np.array([0.0, 0.5, 1.0, 1.5])
    d = np.array([[0, 8, 0], [1, 9, 0], [0, 7, 0]], dtype=float)
    alarms = kpi.evaluate_alarms(d, edges, threshold=5, k=2, n=3, cusum_slack=1.0, cusum_limit=10.0)
    assert [(a.rule, a.bin_index, a.height) for a in alarms] == [("k_of_n", 1, 0.75), ("cusum", 1, 0.75)]
    assert alarms[0].deviation == 7.0 and alarms[0].statistic == 3.0
    assert alarms[1].statistic == pytest.approx(7 + 8 + 6)
    assert kpi.evaluate_alarms(np.empty((0, 3)), edges, threshold=5, k=2, n=3) == []


def test_measured_friction_known_answer():
    # 40 kg hanging still on 40 g of tension: no friction. Accelerating up at 0.5 m/s² needs 40 g + 20 N;
    # with only 40 g + 10 N of tension the rails must push up 10 N (friction along +z while moving down).
    f = kpi.measured_friction([40 * kpi.G, 40 * kpi.G + 10], [0.0, 0.5], 40.0)
    np.testing.assert_allclose(f, [0.0, 10.0], atol=1e-9)
    with pytest.raises(ValueError, match="mass_kg must be positive"):
        kpi.measured_friction([1.0], [0.0], 0.0)
    with pytest.raises(ValueError, match="a_cabin has 2 samples, expected 1"):
        kpi.measured_friction([1.0], [0.0, 1.0], 1.0)
