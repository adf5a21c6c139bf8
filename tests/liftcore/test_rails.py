"""Rails, faults as data and mu_eq(h) (liftcore.physics.rails), against closed forms.

* the compiled kernels ``rail_offset``/``rail_mu`` equal the closed-form shapes: the cos² bell of a
  joint misalignment or bump, the plateau with cos² ramps of a narrowing, piecewise-constant mu_eq
  with a smoothstep blend at each joint;
* their der=1 / der=2 outputs are the derivatives of der=0 (finite differences);
* the shapes are C¹ at the edges of their support (the fixed-step integrator relies on it);
* offsets of several faults superpose; faults on one rail/axis leave the others straight;
* fault specs parse, bad ones and faults outside the rail are rejected with clear messages.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from liftcore.physics.params import preset
from liftcore.physics.rails import (
    RAILS,
    Bump,
    JointMisalignment,
    Narrowing,
    RailSet,
    parse_fault,
    rail_index,
    rail_mu,
    rail_offset,
)


@pytest.fixture(scope="module")
def bench():
    return preset("test-bench")


def cos2_bell(h, centre, half_width):
    """cos²(pi (h - centre) / (2 w)) inside |h - centre| < w, 0 outside."""
    u = (np.asarray(h) - centre) / half_width
    return np.where(np.abs(u) < 1, np.cos(0.5 * np.pi * u) ** 2, 0.0)


def plateau(h, start, end, ramp):
    """1 on [start, end], cos² ramps of length ``ramp`` outside it, 0 beyond."""
    h = np.asarray(h)
    return np.where(h < start, cos2_bell(h, start, ramp), np.where(h > end, cos2_bell(h, end, ramp), 1.0))


def central_difference(f, h, step):
    return (f(h + step) - f(h - step)) / (2 * step)


# --- offset shapes -------------------------------------------------------------------------------

def test_joint_misalignment_is_a_cos2_bell_over_the_bracket_span(bench):
    rails = RailSet.for_lift(bench, [JointMisalignment(1.25, 1.5)])
    w = bench.cabin_rails.bracket_half_span
    h = np.linspace(0.0, 2.5, 1001)
    np.testing.assert_allclose(rails.offset("cabin-right", "x", h), 1.5e-3 * cos2_bell(h, 1.25, w),
                               rtol=1e-13, atol=1e-18)
    assert rails.offset("cabin-right", "x", 1.25)[0] == pytest.approx(1.5e-3, rel=1e-15)
    # an explicit half-width overrides the bracket span
    narrow = RailSet.for_lift(bench, [JointMisalignment(1.25, 1.5, half_width=0.1)])
    np.testing.assert_allclose(narrow.offset("cabin-right", "x", h), 1.5e-3 * cos2_bell(h, 1.25, 0.1),
                               rtol=1e-13, atol=1e-18)


def test_bump_is_a_short_cos2_bell(bench):
    rails = RailSet.for_lift(bench, [Bump(0.9, 0.4, rail="cabin-left", axis="y", half_width=0.05)])
    h = np.linspace(0.7, 1.1, 801)
    np.testing.assert_allclose(rails.offset("cabin-left", "y", h), 0.4e-3 * cos2_bell(h, 0.9, 0.05),
                               rtol=1e-13, atol=1e-18)


def test_narrowing_is_a_plateau_with_cos2_ramps(bench):
    rails = RailSet.for_lift(bench, [Narrowing(1.0, 1.6, 0.8, rail="cabin-left", ramp=0.15)])
    h = np.linspace(0.5, 2.0, 1501)
    expected = 0.8e-3 * plateau(h, 1.0, 1.6, 0.15)
    np.testing.assert_allclose(rails.offset("cabin-left", "x", h), expected, rtol=1e-13, atol=1e-18)
    inside = (h >= 1.0) & (h <= 1.6)
    assert np.all(rails.offset("cabin-left", "x", h[inside]) == 0.8e-3)


def test_the_kernel_itself_matches_the_closed_form(bench):
    # the numba kernel, called directly on the table the twin receives
    rails = RailSet.for_lift(bench, [JointMisalignment(1.25, -2.0, rail="cw-left")])
    faults, _ = rails.tables()
    k = rail_index("cw-left")
    for h in (0.9, 1.1, 1.25, 1.4, 1.6):
        expected = -2e-3 * float(cos2_bell(h, 1.25, bench.counterweight_rails.bracket_half_span))
        assert rail_offset(faults, k, 0, 0, h) == pytest.approx(expected, rel=1e-13, abs=1e-18)
        assert rail_offset(faults, k, 1, 0, h) == 0.0  # other axis
        assert rail_offset(faults, rail_index("cw-right"), 0, 0, h) == 0.0  # other rail


FAULTS = {
    "joint": JointMisalignment(1.25, 1.5),
    "bump": Bump(1.25, 0.4, half_width=0.05),
    "narrowing": Narrowing(1.0, 1.5, 0.8, ramp=0.12),
}


@pytest.mark.parametrize("kind", sorted(FAULTS))
def test_slope_and_curvature_are_the_derivatives_of_the_offset(bench, kind):
    fault = FAULTS[kind]
    rails = RailSet.for_lift(bench, [fault])
    faults, _ = rails.tables()
    k = rail_index(fault.rail)

    def offset(h, der=0):
        return np.array([rail_offset(faults, k, 0, der, v) for v in np.atleast_1d(h)])

    edges = {"joint": (1.25 - 0.3125, 1.25 + 0.3125), "bump": (1.2, 1.3),
             "narrowing": (1.0 - 0.12, 1.0, 1.5, 1.5 + 0.12)}[kind]
    h = np.linspace(0.8, 1.7, 2001)
    # stay clear of the support edges, where the curvature jumps (the shapes are C¹, not C²)
    step = 1e-5
    h = h[np.min(np.abs(h[:, None] - np.array(edges)[None, :]), axis=1) > 10 * step]
    slope, curvature = offset(h, 1), offset(h, 2)
    np.testing.assert_allclose(slope, central_difference(offset, h, step),
                               atol=1e-8 * np.abs(slope).max(), rtol=1e-6)
    np.testing.assert_allclose(curvature, central_difference(lambda v: offset(v, 1), h, step),
                               atol=1e-7 * np.abs(curvature).max(), rtol=1e-5)
    assert np.abs(slope).max() > 0 and np.abs(curvature).max() > 0
    # the closed-form slope of a bell, as a known answer: d/dh cos²(pi u/2) = -(pi/2w) sin(pi u)
    if kind == "joint":
        w = bench.cabin_rails.bracket_half_span
        u = (h - 1.25) / w
        expected = np.where(np.abs(u) < 1, -1.5e-3 * np.pi / (2 * w) * np.sin(np.pi * u), 0.0)
        np.testing.assert_allclose(slope, expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("kind", sorted(FAULTS))
def test_offset_and_slope_are_continuous_at_the_support_edges(bench, kind):
    fault = FAULTS[kind]
    rails = RailSet.for_lift(bench, [fault])
    edges = {"joint": (0.9375, 1.5625), "bump": (1.2, 1.3), "narrowing": (0.88, 1.0, 1.5, 1.62)}[kind]
    eps = 1e-9
    scale = [np.abs(rails.offset("cabin-right", "x", np.linspace(0.5, 2.0, 3001), der)).max()
             for der in (0, 1)]
    for edge in edges:
        for der in (0, 1):
            below, above = rails.offset("cabin-right", "x", [edge - eps, edge + eps], der)
            assert abs(above - below) < 1e-6 * scale[der], (kind, edge, der, below, above)
    # outside the support the rail is exactly straight
    far = np.r_[np.linspace(0.0, min(edges) - 1e-6, 50), np.linspace(max(edges) + 1e-6, 2.5, 50)]
    for der in (0, 1, 2):
        assert np.all(rails.offset("cabin-right", "x", far, der) == 0.0)


def test_offsets_of_several_faults_superpose(bench):
    faults = [JointMisalignment(1.25, 1.0), Bump(1.3, 0.3, half_width=0.04),
              Narrowing(1.1, 1.4, -0.5, ramp=0.1), JointMisalignment(0.625, 0.7)]
    together = RailSet.for_lift(bench, faults)
    h = np.linspace(0.2, 2.3, 701)
    for der in (0, 1, 2):
        total = together.offset("cabin-right", "x", h, der)
        parts = sum(RailSet.for_lift(bench, [f]).offset("cabin-right", "x", h, der) for f in faults)
        np.testing.assert_allclose(total, parts, rtol=1e-12, atol=1e-15 * np.abs(parts).max())
    # faults on other rails/axes do not leak into this one
    others = RailSet.for_lift(bench, faults + [JointMisalignment(1.25, 3.0, rail="cabin-left"),
                                               Bump(1.25, 3.0, axis="y"),
                                               JointMisalignment(1.25, 3.0, rail="cw-right")])
    np.testing.assert_array_equal(others.offset("cabin-right", "x", h), together.offset("cabin-right", "x", h))


def test_healthy_rails_are_straight(bench):
    rails = RailSet.for_lift(bench)
    faults, _ = rails.tables()
    assert faults.shape == (0, 7)
    for rail in RAILS:
        for axis in ("x", "y"):
            assert np.all(rails.offset(rail, axis, np.linspace(0, 2.5, 51)) == 0.0)


# --- mu_eq ----------------------------------------------------------------------------------------

SEGMENT_MU = (0.18, 0.24, 0.20, 0.16)


def test_mu_eq_is_the_segment_value_away_from_joints(bench):
    rails = RailSet.for_lift(bench, mu={"cabin-left": SEGMENT_MU})
    geo = bench.cabin_rails
    blend = rails.mu_blend
    for k, mu in enumerate(SEGMENT_MU):
        lo, hi = geo.bottom + k * geo.segment_length, geo.bottom + (k + 1) * geo.segment_length
        h = np.linspace(lo + (blend if k else 0.0) + 1e-9, hi - (blend if k < 3 else 0.0) - 1e-9, 101)
        assert np.all(rails.mu_eq("cabin-left", h) == mu)
        assert np.all(rails.mu_eq("cabin-left", h, der=1) == 0.0)
    # beyond the ends the end segments' values hold
    assert rails.mu_eq("cabin-left", [-0.1, 2.6]).tolist() == [SEGMENT_MU[0], SEGMENT_MU[-1]]
    # rails not named get the nominal value everywhere
    np.testing.assert_array_equal(rails.mu_eq("cabin-right", np.linspace(0, 2.5, 26)), geo.mu_nominal)


def test_mu_eq_blends_smoothly_across_each_joint(bench):
    rails = RailSet.for_lift(bench, mu={"cabin-left": SEGMENT_MU})
    blend = rails.mu_blend
    for j, hj in enumerate(bench.cabin_rails.joints, start=1):
        lo, hi = SEGMENT_MU[j - 1], SEGMENT_MU[j]
        d = np.linspace(-blend, blend, 401)
        x = 0.5 * (d / blend + 1.0)
        expected = lo + (hi - lo) * x * x * (3.0 - 2.0 * x)  # C¹ smoothstep
        got = rails.mu_eq("cabin-left", hj + d)
        np.testing.assert_allclose(got[1:-1], expected[1:-1], rtol=1e-12)
        assert rails.mu_eq("cabin-left", hj)[0] == pytest.approx(0.5 * (lo + hi), rel=1e-14)
        assert np.all(np.diff(got) * np.sign(hi - lo) >= 0)  # monotone, no overshoot
        # continuity of value and slope at the blend edges
        eps = 1e-10
        for edge in (hj - blend, hj + blend):
            v = rails.mu_eq("cabin-left", [edge - eps, edge + eps])
            s = rails.mu_eq("cabin-left", [edge - eps, edge + eps], der=1)
            assert abs(v[1] - v[0]) < 1e-8 and np.all(np.abs(s) < 1e-6 * abs(hi - lo) / blend)
        # der=1 is the derivative of der=0
        inner = hj + np.linspace(-0.95 * blend, 0.95 * blend, 101)
        fd = central_difference(lambda v: rails.mu_eq("cabin-left", v), inner, 1e-7)
        np.testing.assert_allclose(rails.mu_eq("cabin-left", inner, der=1), fd, rtol=1e-5,
                                   atol=1e-6 * abs(hi - lo) / blend)


def test_mu_kernel_reads_the_table_row_of_its_rail(bench):
    rails = RailSet.for_lift(bench, mu={"cw-right": (0.3, 0.1, 0.3, 0.1)})
    _, mu = rails.tables()
    k = rail_index("cw-right")
    assert rail_mu(mu, k, 0, 0.3) == 0.3 and rail_mu(mu, k, 0, 0.9) == 0.1
    assert rail_mu(mu, rail_index("cw-left"), 0, 0.9) == bench.counterweight_rails.mu_nominal


@pytest.mark.parametrize("mu,message", [
    ({"cabin-left": (0.2, 0.2)}, "rail 'cabin-left' has 4 segments but 2 mu_eq values were given"),
    ({"cabin-left": (0.2, -0.1, 0.2, 0.2)}, r"mu_eq of rail 'cabin-left' must be in \[0, 2\)"),
    ({"cabin-left": (0.2, math.nan, 0.2, 0.2)}, r"mu_eq of rail 'cabin-left' must be in \[0, 2\)"),
    ({"cabin-middle": (0.2,) * 4}, "unknown rail 'cabin-middle'; choose one of cabin-left"),
])
def test_bad_mu_tables_are_rejected(bench, mu, message):
    with pytest.raises(ValueError, match=message):
        RailSet.for_lift(bench, mu=mu)


# --- fault specs ------------------------------------------------------------------------------------

@pytest.mark.parametrize("spec,expected", [
    ("joint:1.25:1.0", JointMisalignment(1.25, 1.0, "cabin-right")),
    ("joint:1.25:-0.5:cabin-left", JointMisalignment(1.25, -0.5, "cabin-left")),
    ("joint:0.625:2:cw-right", JointMisalignment(0.625, 2.0, "cw-right")),
    ("bump:0.9:0.3", Bump(0.9, 0.3, "cabin-right")),
    ("bump:0.9:0.3:cw-left", Bump(0.9, 0.3, "cw-left")),
    ("narrowing:1.0:1.5:0.8", Narrowing(1.0, 1.5, 0.8, "cabin-right")),
    ("narrowing:1.0:1.5:0.8:cabin-left", Narrowing(1.0, 1.5, 0.8, "cabin-left")),
])
def test_parse_fault_reads_every_kind_with_and_without_a_rail(spec, expected, bench):
    fault = parse_fault(spec)
    assert fault == expected
    RailSet.for_lift(bench, [fault])  # and it is a valid fault on the bench


@pytest.mark.parametrize("spec,message", [
    ("joint:1.25", r"bad fault 'joint:1.25': expected joint:HEIGHT:OFFSET_MM\[:RAIL\]"),
    ("joint:1.25:1.0:cabin-left:extra", "bad fault 'joint:1.25:1.0:cabin-left:extra': expected"),
    ("joint:high:1.0", "bad fault 'joint:high:1.0': could not convert string to float: 'high'"),
    ("bump:0.9", "bad fault 'bump:0.9': expected"),
    ("crack:1.0:2.0", "bad fault 'crack:1.0:2.0': expected"),
    ("", "bad fault '': expected"),
    ("narrowing:1.5:1.0:0.8", r"bad fault 'narrowing:1.5:1.0:0.8': narrowing end \(1.0\) must be above its start \(1.5\)"),
    ("narrowing:1.0:1.5", "bad fault 'narrowing:1.0:1.5': expected"),
])
def test_parse_fault_rejects_bad_specs_with_a_clear_message(spec, message):
    with pytest.raises(ValueError, match=message):
        parse_fault(spec)


def test_unknown_rail_or_axis_in_a_fault_is_rejected_by_name(bench):
    # parse_fault defers the rail check to RailSet (the CLI reports it with exit status 2)
    with pytest.raises(ValueError, match="unknown rail 'cabin-center'; choose one of cabin-left, cabin-right, cw-left, cw-right"):
        RailSet.for_lift(bench, [parse_fault("joint:1.25:1.0:cabin-center")])
    with pytest.raises(ValueError, match="unknown axis 'z'"):
        RailSet.for_lift(bench, [JointMisalignment(1.25, 1.0, axis="z")])


@pytest.mark.parametrize("fault", [
    JointMisalignment(2.6, 1.0),
    JointMisalignment(-0.1, 1.0, rail="cw-left"),
    Bump(3.0, 0.5),
    Narrowing(2.0, 2.7, 0.5),
])
def test_faults_outside_the_rail_are_rejected(bench, fault):
    with pytest.raises(ValueError, match=rf"lies outside rail '{fault.rail}' \(0..2.5 m\)"):
        RailSet.for_lift(bench, [fault])


def test_fault_width_must_be_positive(bench):
    with pytest.raises(ValueError, match="width must be > 0"):
        RailSet.for_lift(bench, [Bump(1.0, 0.5, half_width=0.0)])
    with pytest.raises(ValueError, match="width must be > 0"):
        RailSet.for_lift(bench, [Narrowing(1.0, 1.5, 0.5, ramp=-0.1)])


def test_mid_rise_faults_live_on_its_25_m_rails():
    params = preset("mid-rise")
    rails = RailSet.for_lift(params, [JointMisalignment(20.0, 1.0)])
    assert params.cabin_rails.joints == (5.0, 10.0, 15.0, 20.0)
    assert rails.offset("cabin-right", "x", 20.0)[0] == pytest.approx(1e-3)
    with pytest.raises(ValueError, match=r"outside rail 'cabin-right' \(0..25 m\)"):
        RailSet.for_lift(params, [JointMisalignment(26.0, 1.0)])
