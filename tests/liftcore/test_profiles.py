"""Tests of the jerk-limited speed-reference profiles (liftcore.physics.profiles)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from liftcore.physics.profiles import JerkLimitedProfile, MotionLimits, jerk_limited_profile

MID_RISE = MotionLimits(v_max=1.0, a_max=0.8, j_max=1.2)   # v j >= a²: a_max reachable
BENCH = MotionLimits(v_max=0.5, a_max=0.5, j_max=2.0)
SOFT = MotionLimits(v_max=2.0, a_max=2.0, j_max=1.0)       # v j < a²: a_max never reached

CASES = [  # (h0, h1, limits, expected shape)
    (0.0, 20.0, MID_RISE, "cruise"),
    (20.0, 0.0, MID_RISE, "cruise"),
    (0.4, 2.1, BENCH, "cruise"),
    (0.0, 1.0, MID_RISE, "no cruise"),
    (3.0, 2.0, MID_RISE, "no cruise"),
    (0.0, 0.1, MID_RISE, "jerk only"),
    (0.0, 10.0, SOFT, "cruise"),
    (0.0, 1.0, SOFT, "jerk only"),
    (10.0, 10.0 + 1e-6, MID_RISE, "jerk only"),
]
TOL = 1e-12


def ids(case):
    h0, h1, _, shape = case
    return f"{h0}->{h1} {shape}"


def dense_t(p: JerkLimitedProfile, n: int = 20001) -> np.ndarray:
    # A dense grid plus every phase boundary, where extremes of v and a occur.
    return np.union1d(np.linspace(0.0, p.duration, n), [ph.t0 for ph in p.phases] + [p.duration])


@pytest.fixture(params=CASES, ids=[ids(c) for c in CASES])
def case(request):
    h0, h1, limits, shape = request.param
    return jerk_limited_profile(h0, h1, limits), shape


# -- invariants -----------------------------------------------------------------------------------


def tolerances(p: JerkLimitedProfile) -> tuple[float, float, float]:
    """Rounding tolerances for z, v, a.

    Times are absolute, so ``t - t_anchor`` carries an error of about one ulp of the duration;
    through the cubic that becomes ``j * ulp`` in a, ``a * ulp`` in v and ``v * ulp`` in z.
    """
    lim = p.limits
    ulp = 4 * np.spacing(p.duration)
    scale = max(abs(p.h0), abs(p.h1), 1.0)
    return (1e-12 * scale + lim.v_max * ulp, 1e-12 * lim.v_max + lim.a_max * ulp,
            1e-12 * lim.a_max + lim.j_max * ulp)


def check_invariants(p: JerkLimitedProfile) -> None:
    lim = p.limits
    tz, tv, ta = tolerances(p)
    z, v, a, j = p.at(np.array([0.0, p.t_start, p.t_stop, p.duration]))
    # Both ends are exact: the accelerating half is anchored at h0, the decelerating half at h1.
    assert z[0] == p.h0 and z[1] == p.h0
    assert z[2] == p.h1 and z[3] == p.h1
    assert np.all(v == 0.0) and np.all(a == 0.0)

    t = dense_t(p, 4001)
    z, v, a, j = p.at(t)
    assert np.max(np.abs(v)) <= lim.v_max + tv
    assert np.max(np.abs(a)) <= lim.a_max + ta
    assert np.max(np.abs(j)) <= lim.j_max * (1 + 1e-15)
    # Monotone travel: the cabin never moves against the trip direction.
    sg = math.copysign(1.0, p.h1 - p.h0)
    assert np.all(sg * v >= -tv)
    assert np.all(np.diff(sg * z) >= -tz)
    assert p.peak_velocity <= lim.v_max * (1 + 1e-12) and p.peak_acceleration <= lim.a_max * (1 + 1e-12)

    # Continuity of z, v, a at every phase boundary (left piece vs right piece).
    for left, right in zip(p.phases[:-1], p.phases[1:]):
        assert left.t1 == right.t0
        zl, vl, al, _ = left.evaluate(left.t1)
        zr, vr, ar, _ = right.evaluate(right.t0)
        assert abs(zl - zr) <= tz, (left.name, right.name)
        assert abs(vl - vr) <= tv, (left.name, right.name)
        assert abs(al - ar) <= ta, (left.name, right.name)


def test_invariants(case):
    check_invariants(case[0])


@settings(max_examples=150, deadline=None)
@given(h0=st.floats(-10.0, 500.0), travel=st.floats(1e-4, 500.0), up=st.booleans(),
       v=st.floats(0.05, 20.0), a=st.floats(0.05, 5.0), j=st.floats(0.1, 50.0),
       t_before=st.floats(0.0, 2.0), t_after=st.floats(0.0, 2.0))
def test_invariants_property(h0, travel, up, v, a, j, t_before, t_after):
    h1 = h0 + travel if up else h0 - travel
    if h1 == h0:
        return
    p = jerk_limited_profile(h0, h1, MotionLimits(v, a, j), t_before=t_before, t_after=t_after)
    check_invariants(p)
    assert p.t_start == t_before and math.isclose(p.duration - p.t_stop, t_after, abs_tol=1e-9)
    # The travel equals the integral of the velocity over every piece.
    moved = sum(quad(lambda s, ph=ph: float(ph.evaluate(s)[1]), ph.t0, ph.t1)[0] for ph in p.phases)
    assert moved == pytest.approx(h1 - h0, rel=1e-9, abs=1e-12)


# -- shapes ---------------------------------------------------------------------------------------


def test_phase_shapes(case):
    p, shape = case
    lim = p.limits
    if shape == "cruise":
        assert p.t_cruise > 0 and p.peak_velocity == pytest.approx(lim.v_max, rel=1e-12)
    elif shape == "no cruise":
        assert p.t_cruise == 0 and p.t_const_accel > 0
        assert p.peak_velocity < lim.v_max and p.peak_acceleration == pytest.approx(lim.a_max, rel=1e-12)
    else:
        assert p.t_cruise == 0 and p.t_const_accel == 0
        assert p.peak_velocity < lim.v_max and p.peak_acceleration < lim.a_max
    assert p.t_jerk > 0
    assert [ph.name for ph in p.phases] == ["before", "accel_rise", "accel_const", "accel_fall", "cruise",
                                             "decel_rise", "decel_const", "decel_fall", "after"]


def test_long_move_closed_form():
    lim = MID_RISE
    p = jerk_limited_profile(0.0, 20.0, lim, t_before=0.5, t_after=0.7)
    expected = 20.0 / lim.v_max + lim.v_max / lim.a_max + lim.a_max / lim.j_max
    assert p.move_time == pytest.approx(expected, rel=1e-14)
    assert p.duration == pytest.approx(expected + 0.5 + 0.7, rel=1e-14)
    assert p.t_jerk == pytest.approx(lim.a_max / lim.j_max)
    assert p.t_const_accel == pytest.approx(lim.v_max / lim.a_max - lim.a_max / lim.j_max)


def test_short_move_with_constant_acceleration_closed_form():
    # No cruise: D = v_p (a/j + v_p/a), T_move = 2 (a/j + v_p/a).
    lim, d = MID_RISE, 1.0
    p = jerk_limited_profile(0.0, d, lim, t_before=0.0, t_after=0.0)
    vp = p.peak_velocity
    assert d == pytest.approx(vp * (lim.a_max / lim.j_max + vp / lim.a_max), rel=1e-14)
    assert p.duration == pytest.approx(2 * (lim.a_max / lim.j_max + vp / lim.a_max), rel=1e-14)


def test_jerk_only_move_closed_form():
    # Neither cruise nor constant acceleration: D = 2 j T_j³, T_move = 4 T_j.
    lim, d = MID_RISE, 0.1
    p = jerk_limited_profile(0.0, d, lim, t_before=0.0, t_after=0.0)
    tj = (d / (2 * lim.j_max)) ** (1 / 3)
    assert p.t_jerk == pytest.approx(tj, rel=1e-14) and p.duration == pytest.approx(4 * tj, rel=1e-14)
    assert p.peak_acceleration == pytest.approx(lim.j_max * tj, rel=1e-14)


def test_soft_jerk_reaches_v_max_without_a_max():
    # v j < a²: the acceleration peaks at sqrt(v j) < a_max even on a long move.
    p = jerk_limited_profile(0.0, 10.0, SOFT)
    assert p.t_const_accel == 0 and p.peak_acceleration == pytest.approx(math.sqrt(2.0 * 1.0))
    assert p.move_time == pytest.approx(10.0 / 2.0 + 2 * math.sqrt(2.0 / 1.0), rel=1e-14)


def test_boundary_between_cases_is_continuous():
    # Durations are continuous in the travel across the case boundaries.
    lim = MID_RISE
    d_a = 2 * lim.a_max**3 / lim.j_max**2            # a_max just reached
    d_v = lim.v_max * (lim.a_max / lim.j_max + lim.v_max / lim.a_max)  # v_max just reached
    for d in (d_a, d_v):
        below = jerk_limited_profile(0, d * (1 - 1e-9), lim).duration
        above = jerk_limited_profile(0, d * (1 + 1e-9), lim).duration
        assert abs(above - below) < 1e-6


# -- integrals ------------------------------------------------------------------------------------


def test_position_velocity_acceleration_are_integrals_piecewise(case):
    p, _ = case
    for ph in p.phases:
        if ph.duration == 0:
            continue
        z0, v0, a0, _ = ph.evaluate(ph.t0)
        z1, v1, a1, _ = ph.evaluate(ph.t1)
        dz = quad(lambda s: float(p.at(s)[1]), ph.t0, ph.t1, epsabs=1e-15, epsrel=1e-13)[0]
        dv = quad(lambda s: float(p.at(s)[2]), ph.t0, ph.t1, epsabs=1e-15, epsrel=1e-13)[0]
        assert z1 - z0 == pytest.approx(dz, rel=1e-10, abs=1e-13), ph.name
        assert v1 - v0 == pytest.approx(dv, rel=1e-10, abs=1e-13), ph.name
        assert a1 - a0 == pytest.approx(ph.jerk * ph.duration, rel=1e-10, abs=1e-13), ph.name


def test_sampled_velocity_integrates_to_travel(case):
    p, _ = case
    t, z, v, a = p.sample(1000.0)
    travel = p.h1 - p.h0
    assert np.trapezoid(v, t) == pytest.approx(travel, rel=1e-5, abs=1e-9)
    # Cumulative integral of the sampled velocity tracks the sampled position.
    zc = p.h0 + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    assert np.max(np.abs(zc - z)) <= 1e-5 * max(abs(travel), 1e-3)


def test_sample_grid():
    p = jerk_limited_profile(0.4, 2.1, BENCH)
    rate = 1000.0
    t, z, v, a = p.sample(rate)
    assert t[0] == 0.0 and t[-1] >= p.duration and t[-1] - p.duration < 1 / rate
    np.testing.assert_array_equal(t, np.arange(len(t)) / rate)
    assert z[0] == 0.4 and z[-1] == 2.1 and v[-1] == 0.0 and a[-1] == 0.0
    # A duration that is a whole number of samples is not extended by one.
    q = jerk_limited_profile(0.0, 20.0, MotionLimits(1.0, 0.5, 0.5), t_before=0.5, t_after=0.5)
    assert q.duration == pytest.approx(24.0, abs=1e-12)  # 20 + 2 + 1 + dwells
    assert q.sample(100.0).t[-1] == pytest.approx(24.0)
    with pytest.raises(ValueError, match="rate_hz must be > 0"):
        p.sample(0.0)


def test_at_is_vectorised_and_holds_outside():
    p = jerk_limited_profile(1.0, 3.0, BENCH)
    z, v, a, j = p.at(1.2)
    assert np.ndim(z) == 0
    grid = np.linspace(-1.0, p.duration + 1.0, 60).reshape(3, 20)
    zz, vv, aa, jj = p.at(grid)
    assert zz.shape == grid.shape
    np.testing.assert_array_equal(zz.ravel(), p.at(grid.ravel())[0])
    assert p.at(-5.0)[0] == 1.0 and p.at(p.duration + 5.0)[0] == 3.0


# -- symmetry -------------------------------------------------------------------------------------


@pytest.mark.parametrize("lim, d", [(MID_RISE, 20.0), (MID_RISE, 1.0), (MID_RISE, 0.05), (SOFT, 3.0)])
def test_up_and_down_are_mirror_images(lim, d):
    up = jerk_limited_profile(2.0, 2.0 + d, lim)
    down = jerk_limited_profile(2.0 + d, 2.0, lim)
    assert up.duration == down.duration
    t = dense_t(up, 5001)
    zu, vu, au, ju = up.at(t)
    zd, vd, ad, jd = down.at(t)
    np.testing.assert_array_equal(vd, -vu)
    np.testing.assert_array_equal(ad, -au)
    np.testing.assert_array_equal(jd, -ju)
    np.testing.assert_allclose(zd - (2.0 + d), -(zu - 2.0), atol=1e-12)


def test_time_reversal_symmetry():
    # Decelerating half mirrors the accelerating half: v(T - t) = v(t), a(T - t) = -a(t).
    p = jerk_limited_profile(0.0, 1.0, MID_RISE, t_before=0.3, t_after=0.3)
    t = np.linspace(0, p.duration, 2001)
    _, v, a, _ = p.at(t)
    _, vr, ar, _ = p.at(p.duration - t)
    np.testing.assert_allclose(vr, v, atol=1e-12)
    np.testing.assert_allclose(ar, -a, atol=1e-12)


# -- bad input ------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, pattern", [
    (dict(v_max=0.0, a_max=1.0, j_max=1.0), "v_max must be > 0"),
    (dict(v_max=1.0, a_max=-1.0, j_max=1.0), "a_max must be > 0"),
    (dict(v_max=1.0, a_max=1.0, j_max=float("nan")), "j_max must be finite"),
    (dict(v_max=float("inf"), a_max=1.0, j_max=1.0), "v_max must be finite"),
])
def test_bad_limits(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        MotionLimits(**kwargs)


def test_bad_limit_type():
    with pytest.raises(TypeError, match="v_max must be a real number"):
        MotionLimits("fast", 1.0, 1.0)
    with pytest.raises(TypeError, match="limits must be a MotionLimits"):
        jerk_limited_profile(0.0, 1.0, (1.0, 1.0, 1.0))


@pytest.mark.parametrize("args, kwargs, pattern", [
    ((1.0, 1.0), {}, r"h0 == h1 \(both 1\.0\)"),
    ((float("nan"), 1.0), {}, "h0 must be finite"),
    ((0.0, float("inf")), {}, "h1 must be finite"),
    ((0.0, 1.0), dict(t_before=-0.1), "t_before must be >= 0"),
    ((0.0, 1.0), dict(t_after=float("nan")), "t_after must be finite"),
])
def test_bad_profile_arguments(args, kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        jerk_limited_profile(*args, MID_RISE, **kwargs)


def test_profile_is_immutable_and_comparable():
    p = jerk_limited_profile(0.0, 1.0, MID_RISE)
    with pytest.raises(AttributeError):
        p.h1 = 2.0
    assert p == jerk_limited_profile(0.0, 1.0, MID_RISE)
    assert p == JerkLimitedProfile(0.0, 1.0, MID_RISE, 0.5, 0.5)
