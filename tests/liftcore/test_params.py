"""Lift parameter sets (liftcore.physics.params): documented, validated, immutable, and plausible.

* both presets build, and every field of every parameter group carries a unit and a doc;
* ``with_overrides`` changes single fields and rejects unknown groups/fields by name;
* non-positive or non-finite values are rejected, naming the field;
* preset geometry matches issue 2 (bench: 2.5 m rail, 1.8 m travel, joint at 1.25 m; mid-rise:
  630 kg, 1.0 m/s, 20 m travel, 5 m segments; counterweight = car + half the rated load);
* physics: the bench's first vertical rope mode lies in the paper's 10-30 Hz over the travel.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from liftcore.physics.params import (
    PRESETS,
    BodyParams,
    LiftParams,
    MotorParams,
    RailGeometry,
    field_info,
    preset,
)

PRESET_NAMES = ("test-bench", "mid-rise")


def groups(params: LiftParams) -> dict[str, object]:
    """The parameter groups (sub-dataclasses) of a lift, by field name."""
    return {f.name: getattr(params, f.name) for f in dataclasses.fields(params)
            if dataclasses.is_dataclass(getattr(params, f.name))}


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_build_and_are_immutable(name):
    params = preset(name)
    assert isinstance(params, LiftParams) and params.name == name
    assert len(groups(params)) == 11
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.motor.resistance = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.name = "other"  # type: ignore[misc]
    # each call builds a fresh, equal object: no shared mutable preset state
    assert preset(name) == params


def test_registry_lists_exactly_the_two_presets_and_names_unknown_ones():
    assert set(PRESETS) == set(PRESET_NAMES)
    with pytest.raises(KeyError, match="unknown preset 'penthouse'.*mid-rise.*test-bench"):
        preset("penthouse")


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_every_field_of_every_group_has_a_unit_and_a_doc(name):
    for group, sub in groups(preset(name)).items():
        info = field_info(sub)
        assert info, group
        for field_name, (unit, doc) in info.items():
            assert unit.strip(), f"{group}.{field_name} has no unit"
            assert len(doc.split()) >= 2, f"{group}.{field_name} has no one-line doc: {doc!r}"
            assert "\n" not in doc, f"{group}.{field_name}: the doc should be one line"


def test_field_info_works_on_classes_and_instances():
    assert field_info(MotorParams) == field_info(MotorParams())
    assert field_info(MotorParams)["resistance"] == ("Ohm", "stator phase resistance")


def test_lift_level_parameters_have_a_unit_and_a_doc():
    unit, doc = field_info(LiftParams)["load_height"]
    assert unit == "m" and len(doc.split()) >= 2


def test_with_overrides_changes_only_the_named_fields():
    base = preset("test-bench")
    changed = base.with_overrides({"motor": {"resistance": 0.6}, "cabin": {"mass": 35.0}})
    assert changed.motor.resistance == 0.6 and changed.cabin.mass == 35.0
    assert changed.motor.flux_linkage == base.motor.flux_linkage
    assert changed.counterweight == base.counterweight and changed.rope == base.rope
    assert base.motor.resistance == 0.5  # the original is untouched
    assert base.with_overrides({}) == base


@pytest.mark.parametrize("overrides,message", [
    ({"gearbox": {"ratio": 2.0}}, "unknown parameter group 'gearbox'"),
    ({"name": {}}, "unknown parameter group 'name'"),
    ({"load_height": {}}, "unknown parameter group 'load_height'"),
    ({"motor": {"resistance": 0.6, "colour": 1.0}}, r"unknown parameter\(s\) \['colour'\] in group 'motor'"),
])
def test_with_overrides_rejects_unknown_groups_and_fields_by_name(overrides, message):
    with pytest.raises(KeyError, match=message):
        preset("mid-rise").with_overrides(overrides)


@pytest.mark.parametrize("group,field_name,value,message", [
    ("motor", "resistance", 0.0, r"MotorParams\.resistance must be > 0 \(Ohm\), got 0\.0"),
    ("cabin", "mass", -30.0, r"BodyParams\.mass must be > 0 \(kg\)"),
    ("rope", "axial_stiffness", math.nan, r"RopeParams\.axial_stiffness must be finite, got nan"),
    ("machine", "rotor_inertia", math.inf, r"MachineSetParams\.rotor_inertia must be finite, got inf"),
    ("cabin_shoes", "preload_head", -math.inf, r"ShoeParams\.preload_head must be finite"),
    ("controller", "speed_kp", -1.0, r"ControllerParams\.speed_kp must be > 0"),
    ("cabin_rails", "segment_length", 0.0, r"RailGeometry\.segment_length must be > 0 \(m\)"),
    ("motion", "rated_speed", -1.0, r"MotionParams\.rated_speed must be > 0 \(m/s\)"),
])
def test_non_positive_or_non_finite_values_are_rejected_naming_the_field(group, field_name, value, message):
    with pytest.raises(ValueError, match=message):
        preset("test-bench").with_overrides({group: {field_name: value}})


def test_fields_that_may_be_zero_or_negative_are_accepted():
    # a centre of mass below the guide reference point and rails starting below the landing
    # are legitimate; they must still be finite
    BodyParams(com_height=-0.1)
    RailGeometry(bottom=-0.5)
    with pytest.raises(ValueError, match=r"BodyParams\.com_height must be finite"):
        BodyParams(com_height=math.nan)


def test_test_bench_geometry_matches_issue_2():
    b = preset("test-bench")
    rails = b.cabin_rails
    assert rails.top - rails.bottom == pytest.approx(2.5, abs=0.1)  # "about 2.5 m high"
    assert b.motion.highest - b.motion.lowest == pytest.approx(1.8, abs=0.1)  # "about 1.8 m of travel"
    assert any(abs(j - 1.25) < 1e-12 for j in rails.joints)  # "one joint at 1.25 m"
    assert len(rails.joints) == int(rails.n_segments) - 1
    np.testing.assert_allclose(np.diff((rails.bottom, *rails.joints, rails.top)), rails.segment_length)
    _check_travel_fits_the_shaft(b)


def test_mid_rise_matches_issue_2():
    m = preset("mid-rise")
    assert m.motion.rated_load == 630.0
    assert m.motion.rated_speed == 1.0
    assert m.motion.highest - m.motion.lowest == pytest.approx(20.0, abs=1.0)
    assert m.cabin_rails.segment_length == 5.0 and m.counterweight_rails.segment_length == 5.0
    _check_travel_fits_the_shaft(m)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_counterweight_balances_car_plus_half_the_rated_load(name):
    params = preset(name)
    balance = params.cabin.mass + 0.5 * params.motion.rated_load
    assert params.counterweight.mass == pytest.approx(balance, rel=0.05)


def _check_travel_fits_the_shaft(params: LiftParams) -> None:
    """Over the whole travel both bodies' shoes stay on their rails and the hitches below the sheave."""
    lo, hi = params.motion.lowest, params.motion.highest
    assert lo < hi
    h_sum = lo + hi  # 1:1 roping: z_cw = lowest + highest - z_cabin
    for body, rails, heights in ((params.cabin, params.cabin_rails, (lo, hi)),
                                 (params.counterweight, params.counterweight_rails, (h_sum - hi, h_sum - lo))):
        assert rails.bottom <= heights[0] - body.shoe_half_spacing
        assert heights[1] + body.shoe_half_spacing <= rails.top
        assert heights[1] + body.hitch_height < params.rope.sheave_height


def span_stiffness(params: LiftParams, span: np.ndarray) -> np.ndarray:
    """k(L) = 1 / (L/EA + 1/k_hitch) of one rope side."""
    return 1.0 / (span / params.rope.axial_stiffness + 1.0 / params.rope.hitch_stiffness)


def test_first_vertical_rope_mode_of_the_bench_is_10_to_30_hz_over_the_travel():
    # Paper, section 4: "the first vertical vibration mode of the cable (10-30 Hz in the current
    # case)". With the sheave held by the speed loop each side is a mass on a rope spring; the
    # first mode is the lower of the two sides' frequencies sqrt(k(L)/m) / 2 pi.
    b = preset("test-bench")
    h = np.linspace(b.motion.lowest, b.motion.highest, 181)
    z_cw = b.motion.lowest + b.motion.highest - h
    span_c = b.rope.sheave_height - h - b.cabin.hitch_height
    span_cw = b.rope.sheave_height - z_cw - b.counterweight.hitch_height
    assert np.all(span_c > 0) and np.all(span_cw > 0)
    f_cw = np.sqrt(span_stiffness(b, span_cw) / b.counterweight.mass) / (2 * np.pi)
    for load in (0.0, 0.5 * b.motion.rated_load, b.motion.rated_load):
        f_c = np.sqrt(span_stiffness(b, span_c) / (b.cabin.mass + load)) / (2 * np.pi)
        first = np.minimum(f_c, f_cw)
        assert 10.0 <= first.min() and first.max() <= 30.0, (load, first.min(), first.max())
        # the mode really moves with the height (the rope shortens): not a constant in disguise
        assert first.max() - first.min() > 2.0
    # with the rated load the cabin side alone stays inside the band too
    f_c_loaded = np.sqrt(span_stiffness(b, span_c) / (b.cabin.mass + b.motion.rated_load)) / (2 * np.pi)
    assert 10.0 <= f_c_loaded.min() and f_c_loaded.max() <= 30.0
