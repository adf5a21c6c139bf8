"""Model mismatch: seeded, documented draws of a real lift around its model."""

import dataclasses
import math

import numpy as np
import pytest

from liftcore.physics import mismatch as mm
from liftcore.physics.params import preset
from liftcore.study.selection import StudyCondition


def test_scale_zero_is_the_exact_model():
    model = preset("test-bench")
    none = mm.Mismatch.parse("none")
    assert not none.active and none.label == "none"
    assert none.lift(model) == model
    assert none.sensor_errors() == {}
    assert all(d == 0.0 for _, d in none.draws())


def test_draws_are_seeded_and_within_their_tolerances():
    a, b, c = mm.Mismatch(1.0, seed=7), mm.Mismatch(1.0, seed=7), mm.Mismatch(1.0, seed=8)
    assert a.draws() == b.draws()
    assert a.draws() != c.draws()
    for t, d in mm.Mismatch(0.5, seed=3).draws():
        assert abs(d) <= 0.5 * t.tol
        assert t.group in mm.GROUPS and t.reason
    # every parameter target names a real field of the preset
    model = preset("test-bench")
    for t in mm.TOLERANCES:
        if not t.is_sensor:
            sub, name = t.target.split(".")
            assert isinstance(getattr(getattr(model, sub), name), float)


def test_lift_applies_the_relative_deviations():
    model = preset("test-bench")
    m = mm.Mismatch(1.0, seed=2)
    lift = m.lift(model)
    for t, d in m.draws():
        if not t.is_sensor:
            sub, name = t.target.split(".")
            assert getattr(getattr(lift, sub), name) == pytest.approx(getattr(getattr(model, sub), name) * (1 + d))
    assert lift.cabin_shoes == model.cabin_shoes and lift.cabin_rails == model.cabin_rails  # friction exact


def test_an_ablation_keeps_the_other_groups_draws():
    full = dict((t.target, d) for t, d in mm.Mismatch(1.0, seed=5).draws())
    rope = dict((t.target, d) for t, d in mm.Mismatch(1.0, seed=5, groups=("rope",)).draws())
    for t in mm.TOLERANCES:
        assert rope[t.target] == (full[t.target] if t.group == "rope" else 0.0)


def test_sensor_errors_apply_to_the_log_and_leave_the_truth():
    from liftcore.physics.sensors import trip_log
    from liftcore.physics.twin import simulate_trip

    run = simulate_trip(preset("test-bench"), 0.4, 0.5, rate_hz=200.0, t_before=0.05, t_after=0.05)
    log = trip_log(run, trip_id="t", mode="commissioning", seed=1)
    m = mm.Mismatch(1.0, seed=4, groups=("sensors",))
    bad = m.apply_to_log(log)
    errors = m.sensor_errors()
    assert set(errors) == {"i_q", "i_d", "v_q", "v_d", "f_support", "f_rope_cabin", "a_cabin", "z_cabin"}
    for ch, (g, o) in errors.items():
        np.testing.assert_allclose(bad[ch], g * np.asarray(log[ch]) + o)
    for ch in ("phi", "alpha", "w_ref", "true_f_fric_cabin"):
        np.testing.assert_array_equal(bad[ch], log[ch])
    assert bad.meta.extra["sensor_errors"]["f_support"]["gain"] == errors["f_support"][0]


def test_parse_rejects_bad_specs_by_name():
    assert mm.Mismatch.parse("nominal").scale == 1.0
    assert mm.Mismatch.parse("0.5", seed=3, groups="rope,drive").groups == ("rope", "drive")
    with pytest.raises(ValueError, match="none, nominal or a tolerance scale"):
        mm.Mismatch.parse("large")
    with pytest.raises(ValueError, match="unknown mismatch group"):
        mm.Mismatch.parse("nominal", groups="rope,gearbox")
    with pytest.raises(ValueError, match=">= 0"):
        mm.Mismatch(-1.0)


def test_stiff_frame_keeps_the_damping_ratios():
    base = preset("test-bench")
    stiff = mm.stiff_frame(base, 20.0)
    a, b = base.machine, stiff.machine
    assert b.support_stiffness == 20 * a.support_stiffness and b.rocking_stiffness == 20 * a.rocking_stiffness

    def zeta(c, k, m):
        return c / (2 * math.sqrt(k * m))

    assert zeta(b.support_damping, b.support_stiffness, b.mass) == pytest.approx(
        zeta(a.support_damping, a.support_stiffness, a.mass))
    assert zeta(b.rocking_damping, b.rocking_stiffness, b.rocking_inertia) == pytest.approx(
        zeta(a.rocking_damping, a.rocking_stiffness, a.rocking_inertia))


def test_condition_separates_the_model_from_the_lift():
    c = StudyCondition("test-bench", frame="stiff", mismatch=mm.Mismatch(1.0, seed=1))
    assert c.model_params() == mm.stiff_frame(preset("test-bench"))
    assert c.lift_params() != c.model_params()
    d = c.to_dict()
    assert d["frame"] == "stiff" and d["mismatch"]["scale"] == 1.0 and len(d["mismatch"]["draws"]) == len(mm.TOLERANCES)
    assert "stiff" in d["label"] and "seed 1" in d["label"]
    with pytest.raises(ValueError, match="unknown machine frame"):
        StudyCondition("test-bench", frame="wobbly")
    assert dataclasses.replace(c, mismatch=mm.Mismatch()).lift_params() == c.model_params()
