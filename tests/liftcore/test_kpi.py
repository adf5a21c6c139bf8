"""liftcore.monitoring on known answers."""

import math

import numpy as np
import pytest

from liftcore.monitoring import alarm_rules, binning, rail_defects, rail_mapping, trip_result


def test_height_bins_cover_range():
    e = binning.height_bins(0.35, 2.15, 0.05)
    assert e[0] == 0.35 and e.size == 37
    assert e[-1] == pytest.approx(2.15)
    e2 = binning.height_bins(0.0, 1.0, 0.3)  # 0, .3, .6, .9, 1.2: last bin overhangs
    np.testing.assert_allclose(e2, [0, 0.3, 0.6, 0.9, 1.2])


@pytest.mark.parametrize("args, msg", [((0, 1, 0), "width must be positive"), ((1, 1, 0.1), "must exceed"),
                                       ((0, math.inf, 0.1), "finite")])
def test_height_bins_rejects(args, msg):
    with pytest.raises(ValueError, match=msg):
        binning.height_bins(*args)


def test_binned_mean_known_answer():
    edges = np.array([0.0, 1.0, 2.0, 3.0])
    z = np.array([0.1, 0.5, 1.5, 1.6, 2.9, 3.0, -0.1, 0.2])
    f = np.array([1.0, 3.0, 10.0, 20.0, 7.0, 99.0, 99.0, np.nan])
    mean, count = binning.binned_mean(z, f, edges)
    np.testing.assert_allclose(mean, [2.0, 15.0, 7.0])
    np.testing.assert_array_equal(count, [2, 2, 1])  # 3.0 and -0.1 outside, NaN ignored


def test_binned_mean_empty_bin_is_nan_and_mask():
    edges = np.array([0.0, 1.0, 2.0])
    mean, count = binning.binned_mean([0.5, 0.6], [1.0, 5.0], edges, mask=[True, False])
    assert mean[0] == 1.0 and math.isnan(mean[1])
    np.testing.assert_array_equal(count, [1, 0])


def test_binned_mean_shape_error_names_argument():
    with pytest.raises(ValueError, match="f has 1 samples, expected 2"):
        binning.binned_mean([0.1, 0.2], [1.0], [0, 1])


def test_scalar_kpis_known_answer():
    edges = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    count = np.array([1, 3, 0, 2])
    est = np.array([10.0, 14.0, np.nan, 8.0])
    twin = np.array([10.0, 10.0, np.nan, 10.0])
    k = binning.scalar_kpis(edges, count, est, twin)
    # deviations 0, 4, -, -2 -> rms over 3 bins sqrt((0+16+4)/3); max |dev| 4 at bin centre 1.5
    assert k.rms_deviation == pytest.approx(math.sqrt(20 / 3))
    assert k.max_abs_deviation == 4.0 and k.max_deviation_height == 1.5
    assert k.mean_f_estimated == pytest.approx((10 + 3 * 14 + 2 * 8) / 6)
    assert k.mean_f_twin == pytest.approx(10.0)
    assert k.n_samples == 6 and k.mean_f_measured is None


def test_scalar_kpis_empty():
    k = binning.scalar_kpis([0, 1], [0], [np.nan], [np.nan])
    assert k.rms_deviation is None and k.max_deviation_height is None and k.mean_f_twin is None


def _ride(z0, z1, n, seed=0):
    """A constant-speed ride from z0 to z1 with a friction bump of 5 N around 1.25 m."""
    z = np.linspace(z0, z1, n)
    v = np.full(n, np.sign(z1 - z0) * 0.5)
    twin = np.full(n, 24.0)
    est = twin + 5.0 * np.exp(-(((z - 1.25) / 0.05) ** 2))
    return z, v, est, twin


def test_analyse_profiles_deviation_peaks_at_fault_height():
    edges = binning.height_bins(0.35, 2.15, 0.05)
    z, v, est, twin = _ride(0.4, 2.1, 4000)
    a = trip_result.analyse_profiles(z, v, est, twin, edges)
    assert set(a.directions) == {"up"}
    up = a.directions["up"]
    assert abs(up.kpis.max_deviation_height - 1.25) <= 0.025 + 1e-9  # a bin centre next to the peak
    # mean of 5 exp(-((z - 1.25)/0.05)²) over a half-width bin next to the peak: 5 (√π/2) erf(1)
    assert up.kpis.max_abs_deviation == pytest.approx(5 * math.sqrt(math.pi) / 2 * math.erf(1), rel=5e-3)
    assert up.kpis.mean_f_twin == pytest.approx(24.0)
    d = a.to_dict()
    assert d["directions"]["up"]["deviation"][0] is None  # bin 0.35-0.40 not visited
    back = trip_result.TripAnalysis.from_dict(d)
    assert back.directions["up"].kpis == up.kpis


def test_direction_split_and_standstill_excluded():
    z = np.array([0.5, 0.6, 0.7, 0.7, 0.6])
    v = np.array([0.5, 0.5, 0.0, -0.01, -0.5])
    f = np.ones(5)
    a = trip_result.analyse_profiles(z, v, f, f, [0.0, 1.0])
    assert a.directions["up"].kpis.n_samples == 2
    assert a.directions["down"].kpis.n_samples == 1


def test_from_dict_names_bad_key():
    with pytest.raises(ValueError, match="directions.up.twin has 1 values for 2 bins"):
        trip_result.TripAnalysis.from_dict({"bin_edges": [0, 1, 2], "directions": {
            "up": {"count": [1, 1], "estimated": [1, 2], "twin": [1]}}})
    with pytest.raises(ValueError, match="unknown direction 'sideways'"):
        trip_result.TripAnalysis.from_dict({"bin_edges": [0, 1], "directions": {"sideways": {}}})


def test_k_of_n_known_answer():
    d = np.array([[6, 0, 6], [6, 0, np.nan], [0, 9, 6], [6, 0, 6]], dtype=float)
    # last 3 trips: bin0 hits 2, bin1 hits 1, bin2 hits 2 (NaN does not count)
    np.testing.assert_array_equal(alarm_rules.k_of_n(d, 5.0, 2, 3), [True, False, True])
    np.testing.assert_array_equal(alarm_rules.k_of_n(d, 5.0, 3, 3), [False, False, False])
    np.testing.assert_array_equal(alarm_rules.k_of_n(d, 5.0, 3, 4), [True, False, True])
    with pytest.raises(ValueError, match="k <= n"):
        alarm_rules.k_of_n(d, 5.0, 4, 3)


def test_cusum_known_answer():
    x = np.array([[1.0], [3.0], [np.nan], [3.0], [-1.0]])
    sp, sn, fired = alarm_rules.cusum(x, slack=1.0, limit=3.5)
    # S+: 0, 2, 2, 4, 2 ; S-: 0, 0, 0, 0, 0
    assert sp[0] == 2.0 and sn[0] == 0.0 and not fired[0]
    sp, sn, fired = alarm_rules.cusum(x[:4], slack=1.0, limit=3.5)
    assert sp[0] == 4.0 and fired[0]
    sp, sn, _ = alarm_rules.cusum(-x[:4], slack=1.0, limit=3.5)
    assert sn[0] == 4.0 and sp[0] == 0.0


def test_evaluate_alarms_reports_height():
    edges = np.array([0.0, 0.5, 1.0, 1.5])
    d = np.array([[0, 8, 0], [1, 9, 0], [0, 7, 0]], dtype=float)
    alarms = alarm_rules.evaluate_alarms(d, edges, threshold=5, k=2, n=3, cusum_slack=1.0, cusum_limit=10.0)
    assert [(a.rule, a.bin_index, a.height) for a in alarms] == [("k_of_n", 1, 0.75), ("cusum", 1, 0.75)]
    assert alarms[0].deviation == 7.0 and alarms[0].statistic == 3.0
    assert alarms[1].statistic == pytest.approx(7 + 8 + 6)
    assert alarm_rules.evaluate_alarms(np.empty((0, 3)), edges, threshold=5, k=2, n=3) == []


def test_measured_friction_known_answer():
    # 40 kg hanging still on 40 g of tension: no friction. Accelerating up at 0.5 m/s² needs 40 g + 20 N;
    # with only 40 g + 10 N of tension the rails must push up 10 N (friction along +z while moving down).
    f = binning.measured_friction([40 * binning.G, 40 * binning.G + 10], [0.0, 0.5], 40.0)
    np.testing.assert_allclose(f, [0.0, 10.0], atol=1e-9)
    with pytest.raises(ValueError, match="mass_kg must be positive"):
        binning.measured_friction([1.0], [0.0], 0.0)
    with pytest.raises(ValueError, match="a_cabin has 2 samples, expected 1"):
        binning.measured_friction([1.0], [0.0, 1.0], 1.0)


# --- rail height --------------------------------------------------------------------------------------

def _bell(h, centre, half_width):
    """The cos² kink of a misaligned joint (as liftcore.physics.rails), unit height."""
    u = (np.asarray(h, float) - centre) / half_width
    return np.where(np.abs(u) < 1, np.cos(0.5 * np.pi * u) ** 2, 0.0)


def test_rail_bin_edges_extend_by_whole_bins():
    car = binning.height_bins(1.5, 21.5, 0.25)
    rail = rail_mapping.rail_bin_edges(car, (-1.4, 1.4))  # 1.4 m = 5.6 bins -> 6 bins each side
    assert rail.size == car.size + 12
    np.testing.assert_allclose(rail[6:-6], car)
    assert rail[0] == pytest.approx(1.5 - 1.5) and rail[-1] == pytest.approx(21.5 + 1.5)
    with pytest.raises(ValueError, match="one width"):
        rail_mapping.rail_bin_edges([0.0, 1.0, 3.0], (-0.1, 0.1))
    with pytest.raises(ValueError, match="shoe_offsets"):
        rail_mapping.rail_bin_edges(car, ())


def test_shoe_design_matrix_known_answer():
    rail = np.arange(0.0, 1.01, 0.1)  # centres 0.05 .. 0.95
    # car height 0.5 with levels at -0.22 and +0.3: rail 0.28 (between centres 0.25 and 0.35: 0.7/0.3)
    # and 0.8 (between 0.75 and 0.85: 0.5/0.5)
    A = rail_mapping.shoe_design_matrix([0.5], (-0.22, 0.3), rail).toarray()
    want = np.zeros(10)
    want[2], want[3], want[7], want[8] = 0.7, 0.3, 0.5, 0.5
    np.testing.assert_allclose(A[0], want, atol=1e-12)
    # a level outside the rail bins contributes nothing; beyond the last centre goes to the last bin
    A = rail_mapping.shoe_design_matrix([0.5, 0.97], (0.6, 0.0), rail).toarray()
    np.testing.assert_allclose(A[0].sum(), 1.0)  # 1.1 is off the rail, 0.5 is on it
    assert A[1, 9] == pytest.approx(1.0)  # 0.97 beyond the last centre 0.95; 1.57 off the rail


@pytest.mark.parametrize("spacing, joint, width", [(1.4, 9.3, 0.25), (1.1, 14.6, 0.2), (0.12, 1.21, 0.05)])
def test_map_to_rail_puts_one_joint_at_its_height_without_ghosts(spacing, joint, width):
    """A rail profile r (one kink) seen through two shoe levels gives dev(z) = r(z - s) + r(z + s):
    two humps 2 s apart when the kink is narrower than 2 s. The mapping returns one peak at the joint,
    and nothing elsewhere; the minimum-norm least squares (l1 = 0) does not: it leaves ghosts of
    alternating sign every 2 s, which is why the rail is taken to be healthy almost everywhere."""
    half_width = 0.9 * spacing if spacing > 0.5 else 0.3125
    lo, hi = (1.5, 21.5) if spacing > 0.5 else (0.35, 2.15)
    car = binning.height_bins(lo, hi, width)
    zc = binning.bin_centres(car)
    size = 120.0
    dev = size * (_bell(zc - spacing, joint, half_width) + _bell(zc + spacing, joint, half_width))
    rail = rail_mapping.map_to_rail(car, dev, (-spacing, spacing))
    c = binning.bin_centres(rail.bin_edges)
    r = np.nan_to_num(rail.deviation)
    i = int(np.argmax(np.abs(r)))
    assert abs(c[i] - joint) <= width / 2 + 1e-9
    assert r[i] == pytest.approx(size * _bell(c[i], joint, half_width), rel=0.03)
    far = np.abs(c - joint) > half_width + width
    assert np.max(np.abs(r[far])) < 0.01 * size
    assert rail.fit_rms < 0.01 * size
    if spacing > half_width:
        plain = np.nan_to_num(rail_mapping.map_to_rail(car, dev, (-spacing, spacing), l1=0.0).deviation)
        assert np.max(np.abs(plain[far])) > 0.05 * size  # the ghosts


def test_map_to_rail_empty_and_bad_input():
    car = binning.height_bins(0.0, 1.0, 0.1)
    empty = rail_mapping.map_to_rail(car, np.full(10, np.nan), (-0.1, 0.1))
    assert np.all(np.isnan(empty.deviation)) and empty.fit_rms is None
    with pytest.raises(ValueError, match="deviation has 3 samples, expected 10"):
        rail_mapping.map_to_rail(car, [1.0, 2.0, 3.0], (-0.1, 0.1))
    with pytest.raises(ValueError, match="l1 >= 0 and l2 > 0"):
        rail_mapping.map_to_rail(car, np.zeros(10), (-0.1, 0.1), l2=0.0)


LAYOUT = rail_defects.RailLayout(0.0, 5.0, 5)


def test_rail_layout_joints_and_segments():
    assert LAYOUT.joints == (5.0, 10.0, 15.0, 20.0)
    assert LAYOUT.nearest_joint(12.6) == 15.0 and LAYOUT.nearest_joint(12.4) == 10.0
    assert [LAYOUT.segment(h) for h in (0.1, 4.99, 5.01, 24.9, 30.0, -1.0)] == [1, 1, 2, 5, 5, 1]


def test_find_defects_groups_contiguous_bins_and_splits_two_peaks():
    edges = np.arange(0.0, 3.01, 0.25)  # 12 bins
    # up trip: deviation along -z. A run of bins 2-4 (peak at bin 3) and a run 6-10 with two peaks
    # (bins 7 and 9) and a valley (bin 8, still over the threshold) below half the smaller peak; the
    # valley bin goes with the smaller peak
    dev = -np.array([0, 1, 20, 40, 20, 0, 15, 60, 12, 30, 12, 0], float)
    found = rail_defects.find_defects(edges, dev, np.abs(dev) > 10, LAYOUT, "up")
    assert [(d.height_lo, d.height_hi, d.peak_bin) for d in found] == [(0.5, 1.25, 3), (1.5, 2.0, 7), (2.0, 2.75, 9)]
    # symmetric neighbours: the peak at the bin centre; the size is the resisting friction (+ for more)
    assert found[0].height == pytest.approx(0.875) and found[0].size_n == 40.0
    # parabola through (1.625, 15), (1.875, 60), (2.125, 12): vertex at 1.875 + (15 - 12) / (15 - 120 + 12) / 2 bins
    assert found[1].height == pytest.approx(1.875 + 0.5 * (15 - 12) / (15 - 120 + 12) * 0.25)
    # a shallow dip (bin 8 at 25, over half of 30) does not split
    dev[8] = -25.0
    assert len(rail_defects.find_defects(edges, dev, np.abs(dev) > 10, LAYOUT, "up")) == 2
    assert found[1].joint == 5.0 and found[1].segment == 1 and found[1].directions == ("up",)
    # the same profile on a down trip is less friction, not more
    assert rail_defects.find_defects(edges, dev, np.abs(dev) > 10, LAYOUT, "down")[0].size_n == -40.0


def _defect(h, size, direction, mm=None, sd=None, lo=None, hi=None):
    return rail_defects.Defect(height=h, height_lo=lo if lo is not None else h - 0.5, height_hi=hi if hi is not None else h + 0.5,
                      peak_bin=int(h * 4), size_n=size, joint=LAYOUT.nearest_joint(h), segment=LAYOUT.segment(h),
                      directions=(direction,), misalignment_mm=mm, misalignment_sd_mm=sd)


def test_merge_directions_one_defect_where_up_and_down_agree():
    up = [_defect(10.1, 150.0, "up", 2.1, 0.1), _defect(15.0, 50.0, "up")]
    down = [_defect(9.9, 140.0, "down", 1.9, 0.2), _defect(15.1, -20.0, "down"), _defect(3.0, 30.0, "down")]
    merged = rail_defects.merge_directions(up, down, LAYOUT)
    assert [(d.height, d.directions) for d in merged] == [
        (3.0, ("down",)), (pytest.approx(10.0), ("up", "down")), (15.0, ("up",)), (15.1, ("down",))]
    both = merged[1]
    assert both.size_n == 145.0 and both.joint == 10.0
    # inverse-variance mean: weights 100 and 25
    assert both.misalignment_mm == pytest.approx((100 * 2.1 + 25 * 1.9) / 125)
    assert both.misalignment_sd_mm == pytest.approx(1 / math.sqrt(125))
    text = rail_defects.describe_defect(both)
    assert "10.00 m" in text and "joint at 10.00 m" in text and "+145.0 N" in text and "2.06" in text


def test_merge_nearby_takes_a_joints_lobe_into_its_defect_and_keeps_separate_ones():
    # a lagging estimate splits one joint's change into a main peak and a smaller lobe within a shoe
    # spacing (2.8 m here), and the mapping can leave a ghost of the other sign a spacing away: one
    # defect at the main peak over all their ranges. One more than the resolution away stays its own.
    main = _defect(10.1, 60.0, "up", 1.0, 0.1, lo=9.5, hi=10.5)
    lobe = _defect(8.2, 25.0, "up", 0.3, 0.1, lo=7.9, hi=8.4)
    ghost = _defect(12.85, -30.0, "up", lo=12.75, hi=13.0)
    far = _defect(15.2, 20.0, "up", lo=15.0, hi=15.4)
    merged = rail_defects.merge_nearby([lobe, far, ghost, main], 2.8, LAYOUT)
    assert [(d.height, d.size_n) for d in merged] == [(10.1, 60.0), (15.2, 20.0)]
    one = merged[0]
    assert (one.height_lo, one.height_hi, one.misalignment_mm, one.joint) == (9.5, 10.5, 1.0, 10.0)
    # resolution 0: only overlapping ranges merge (none of these)
    assert len(rail_defects.merge_nearby([lobe, main], 0.0, LAYOUT)) == 2
    # the resolution: the shoe spacing and a car bin (a ghost near the end of the travel lies a
    # whole spacing away, give or take the bin its peak is read on)
    assert rail_defects.mapping_resolution((-1.4, 1.4), 0.25) == pytest.approx(3.05)
    assert rail_defects.mapping_resolution((-0.12, 0.12), np.arange(0.35, 2.16, 0.05)) == pytest.approx(0.29)


def test_merge_directions_with_a_resolution_joins_directions_the_lag_pulls_apart():
    # the estimate lags the car: an up trip sees a joint a little above it, a down trip a little below,
    # and their ranges may not overlap. Within a shoe spacing they are one defect; without the
    # resolution (the default) two.
    up = [_defect(10.3, 50.0, "up", 1.1, 0.2, lo=10.2, hi=10.45)]
    down = [_defect(9.7, 40.0, "down", 0.9, 0.2, lo=9.55, hi=9.8), _defect(9.1, 12.0, "down", lo=9.0, hi=9.2)]
    assert len(rail_defects.merge_directions(up, down, LAYOUT)) == 3
    (one,) = rail_defects.merge_directions(up, down, LAYOUT, resolution=2.8)
    assert one.directions == ("up", "down") and one.height == pytest.approx(10.0)
    assert (one.height_lo, one.height_hi) == (9.55, 10.45) and one.misalignment_mm == pytest.approx(1.0)


def test_trip_analysis_round_trip_keeps_rail_profile_and_defects():
    edges = binning.height_bins(0.35, 2.15, 0.05)
    z, v, est, twin = _ride(0.4, 2.1, 4000)
    a = trip_result.analyse_profiles(z, v, est, twin, edges)
    up = a.directions["up"]
    rail, found = rail_defects.locate_on_rail(edges, up.deviation, (-0.12, 0.12), rail_defects.RailLayout(0.0, 0.625, 4), "up", 1.0)
    import dataclasses
    a = trip_result.TripAnalysis(edges, {"up": dataclasses.replace(up, rail=rail, defects=tuple(found))})
    back = trip_result.TripAnalysis.from_dict(a.to_dict()).directions["up"]
    assert found and back.defects == tuple(found)
    np.testing.assert_array_equal(back.rail.bin_edges, rail.bin_edges)
    np.testing.assert_array_equal(np.isnan(back.rail.deviation), np.isnan(rail.deviation))
    with pytest.raises(ValueError, match="must be binned on car height"):
        d = a.to_dict()
        d["directions"]["up"]["height_basis"] = "rail"
        trip_result.TripAnalysis.from_dict(d)


def test_deviation_noise_estimates_white_noise_under_a_defect():
    rng = np.random.default_rng(4)
    zc = binning.bin_centres(binning.height_bins(1.5, 21.5, 0.05))
    noise = rng.normal(0.0, 2.0, zc.size)
    kink = 150 * (_bell(zc - 1.4, 10.0, 1.25) + _bell(zc + 1.4, 10.0, 1.25))
    assert rail_mapping.deviation_noise(noise + kink) == pytest.approx(2.0, rel=0.15)
    assert rail_mapping.deviation_noise(kink) < 0.05  # a smooth kink alone is not noise
    assert rail_mapping.deviation_noise([1.0, np.nan, 2.0]) == 0.0


@pytest.mark.parametrize("width", [0.25, 0.05, 0.01])
def test_noisy_deviation_gives_one_defect_not_noise_spikes(width):
    """With more rail bins than car bins an exact fit could explain noise by spikes on the rail; the
    noise-scaled L1 weight keeps them under the threshold, and the joint's peak near its size."""
    rng = np.random.default_rng(int(width * 100))
    car = binning.height_bins(1.5, 21.5, width)
    zc = binning.bin_centres(car)
    dev = -120 * (_bell(zc - 1.4, 12.2, 1.25) + _bell(zc + 1.4, 12.2, 1.25)) + rng.normal(0, 3.0, zc.size)
    rail, found = rail_defects.locate_on_rail(car, dev, (-1.4, 1.4), LAYOUT, "up", 10.0)
    (d,) = found
    assert abs(d.height - 12.2) <= 0.3 and d.size_n == pytest.approx(120, rel=0.1)
    assert rail.fit_rms == pytest.approx(3.0, rel=0.5)  # the noise is left in the residual, not fitted


def test_compare_signal_error_is_of_the_measured_rms_and_the_copy_is_downsampled():
    t = np.arange(10_000) / 500.0
    meas = 2.0 * np.sin(2 * np.pi * t)
    c = trip_result.compare_signal("a_cabin", t, meas, 1.05 * meas, max_points=400)
    assert c.error_pct == pytest.approx(5.0, rel=1e-9) and c.rms_error == pytest.approx(0.05 * np.sqrt(2.0), rel=1e-3)
    assert c.t.size == 400 and c.n_samples == 10_000 and c.unit == "m/s²"
    back = trip_result.SignalComparison.from_dict("a_cabin", c.to_dict())
    assert back.error_pct == c.error_pct and np.allclose(back.measured, c.measured)
    with pytest.raises(ValueError, match="signals.a_cabin"):
        trip_result.SignalComparison.from_dict("a_cabin", {**c.to_dict(), "t": [0.0]})


def test_trip_analysis_round_trips_counterweight_friction_and_signals():
    edges = binning.height_bins(0.0, 1.0, 0.25)
    z = np.linspace(0.01, 0.99, 200)
    a = trip_result.analyse_profiles(z, np.full(200, 0.5), -np.full(200, 20.0), -np.full(200, 18.0), edges,
                             f_cw_twin=np.full(200, 7.0))
    assert np.allclose(a.directions["up"].cw_twin, 7.0)
    sig = trip_result.compare_signal("f_rope_cabin", np.arange(200.0), np.full(200, 100.0), np.full(200, 101.0))
    d = trip_result.TripAnalysis(a.bin_edges, a.directions, {}, {"f_rope_cabin": sig}).to_dict()
    back = trip_result.TripAnalysis.from_dict(d)
    assert np.allclose(back.directions["up"].cw_twin, 7.0)
    assert back.signals["f_rope_cabin"].error_pct == pytest.approx(1.0)
    with pytest.raises(ValueError, match="cw_twin has 3 values for 4 bins"):
        d["directions"]["up"]["cw_twin"] = [1.0, 2.0, 3.0]
        trip_result.TripAnalysis.from_dict(d)


def test_rail_mapping_compiled_dense_loop_matches_the_sparse_one(monkeypatch):
    # up to DENSE_RAIL_BINS the FISTA loop runs compiled on a dense A^T A (liftcore.monitoring.kernels);
    # beyond, in numpy on sparse matrices: the same iterations, so the same answer
    edges = binning.height_bins(0.35, 2.15, 0.05)
    c = binning.bin_centres(edges)
    rng = np.random.default_rng(3)
    dev = sum(20.0 * np.exp(-0.5 * ((c - 1.25 - o) / 0.04) ** 2) for o in (-0.12, 0.12)) + rng.normal(0, 1, c.size)
    dev[5] = np.nan
    dense = rail_mapping.map_to_rail(edges, dev, (-0.12, 0.12))
    monkeypatch.setattr(rail_mapping, "DENSE_RAIL_BINS", 0)
    sparse = rail_mapping.map_to_rail(edges, dev, (-0.12, 0.12))
    np.testing.assert_allclose(dense.deviation, sparse.deviation, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(dense.coverage, sparse.coverage)
    assert dense.fit_rms == pytest.approx(sparse.fit_rms, rel=1e-9)
