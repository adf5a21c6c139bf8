"""Lift types from their datasheets (issue 24, first part): the derived parameters with their sources,
the presets as datasheets (the mid-rise's twin reproduced within 1 %, the bench's parameters exactly),
and bad datasheets refused naming the field."""

from __future__ import annotations

import copy
import dataclasses
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from liftcore.physics import datasheet as ds
from liftcore.physics import twin
from liftcore.physics.params import preset


def _sheet(name: str) -> dict:
    return tomllib.loads((ds.LIFT_TYPES_DIR / f"{name}.toml").read_text())


def _flat(params) -> dict[str, float]:
    out = {"load_height": params.load_height}
    for f in dataclasses.fields(params):
        sub = getattr(params, f.name)
        if dataclasses.is_dataclass(sub):
            out.update({f"{f.name}.{g.name}": getattr(sub, g.name) for g in dataclasses.fields(sub)})
    return out


def test_every_parameter_has_a_source_and_the_bench_datasheet_is_the_preset():
    lift = ds.builtin("test-bench")
    flat = _flat(lift.params)
    assert set(lift.sources) == set(flat)  # every parameter of the set says where it came from
    assert {s.kind for s in lift.sources.values()} <= {"datasheet", "derived", "typical", "override"}
    assert all(s.how for s in lift.sources.values())
    for key, value in _flat(preset("test-bench")).items():
        assert flat[key] == pytest.approx(value, rel=1e-12), key
    assert lift.sources["rope.axial_stiffness"].kind == "override"
    assert lift.sources["counterweight.mass"].kind == "derived"  # 30 + 50 % of 20 kg: the preset's 40


def test_the_mid_rise_datasheet_reproduces_the_presets_twin_within_one_percent():
    lift = ds.builtin("mid-rise")
    assert all(s.kind != "override" for s in lift.sources.values())  # a datasheet, nothing set by hand
    p = preset("mid-rise")
    for h0, h1, load in ((1.5, 21.5, 300.0), (18.643, 4.357, 630.0)):
        a = twin.simulate_trip(p, h0, h1, load_kg=load, rate_hz=250.0)
        b = twin.simulate_trip(lift.params, h0, h1, load_kg=load, rate_hz=250.0)
        for channel in ("f_rope_cabin", "a_cabin", "f_fric_cabin"):
            x, y = a.outputs[channel], b.outputs[channel]
            assert np.sqrt(np.mean((x - y) ** 2)) < 0.01 * np.sqrt(np.mean(x ** 2)), channel


def _refused(sheet: dict, field: str, *words: str) -> None:
    with pytest.raises(ds.DatasheetError) as info:
        ds.derive(sheet)
    assert info.value.field == field, str(info.value)
    for w in words:
        assert w in str(info.value), str(info.value)


def _with(name: str, section: str, key: str, value) -> dict:
    sheet = copy.deepcopy(_sheet(name))
    if value is None:
        del sheet[section][key]
    else:
        sheet.setdefault(section, {})[key] = value
    return sheet


def test_unit_slips_missing_and_unknown_fields_are_refused_naming_the_field():
    _refused(_with("mid-rise", "ride", "rated_speed_m_s", 60), "ride.rated_speed_m_s", "m/min", "60 m/min = 1 m/s")
    _refused(_with("mid-rise", "suspension", "rope_diameter_m", 8), "suspension.rope_diameter_m", "mm")
    _refused(_with("mid-rise", "car", "mass_kg", None), "car.mass_kg", "missing")
    _refused(_with("mid-rise", "car", "colour", "red"), "car.colour", "unknown field")
    _refused(_with("mid-rise", "car", "mass_kg", "700 kg"), "car.mass_kg", "must be a number")
    _refused(_with("mid-rise", "suspension", "ropes", 6.5), "suspension.ropes", "whole number")
    _refused(_with("mid-rise", "travel", "landings_m", [1.5, 10.0, 7.0]), "travel.landings_m", "rise")
    _refused(_with("mid-rise", "overrides", "motor", {"flux": 1.0}), "overrides.motor.flux", "unknown parameter")
    _refused({**_sheet("mid-rise"), "version": 2}, "version")
    _refused({**_sheet("mid-rise"), "format": "other"}, "format")
    with pytest.raises(ds.DatasheetError, match="not a TOML datasheet"):
        ds.load(_write(b"car = {mass_kg = 700"))


def test_what_liftmon_does_not_model_or_a_lift_cannot_have_is_refused_with_the_reason():
    _refused(_with("mid-rise", "suspension", "car_pulleys", 2), "suspension.car_pulleys", "1:1 lift has no pulleys")
    _refused(_with("mid-rise", "guides", "shoe", "roller"), "guides.shoe", "not modelled")


def test_inconsistent_datasheets_are_refused_naming_the_numbers():
    # a 540 N m machine on a 0.32 m sheave holds 315 kg out of balance with room to spare; 100 N m does not
    _refused(_with("mid-rise", "machine", "rated_torque_n_m", 100), "machine.rated_torque_n_m", "cannot move")
    # three 5 m sections end at 15 m, the top landing is at 21.5 m
    _refused(_with("mid-rise", "rails", "segments", 3), "rails.segments", "15 m")
    # a sheave 15 m up leaves the counterweight 12.8 m to travel the car's 20 m
    _refused(_with("mid-rise", "overrides", "rope", {"sheave_height": 15.0}), "travel.landings_m", "cannot pass")


def _write(data: bytes):
    import tempfile
    from pathlib import Path

    f = tempfile.NamedTemporaryFile(suffix=".toml", delete=False)
    f.write(data)
    f.close()
    return Path(f.name)


def test_lift_check_prints_the_derived_parameters_and_refuses_a_bad_file(tmp_path):
    ok = subprocess.run([sys.executable, "-m", "liftcore.cli", "lift", "check", "--builtin", "mid-rise"],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert "controller.speed_kp" in ok.stdout and "derived" in ok.stdout and "car.mass_kg" in ok.stdout
    bad = tmp_path / "fast.toml"
    bad.write_text((ds.LIFT_TYPES_DIR / "mid-rise.toml").read_text().replace("rated_speed_m_s = 1.0",
                                                                             "rated_speed_m_s = 60"))
    out = subprocess.run([sys.executable, "-m", "liftcore.cli", "lift", "check", str(bad)],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "ride.rated_speed_m_s" in out.stderr and "m/min" in out.stderr


def test_a_lift_type_no_preset_describes_rides_its_travel_at_its_rated_speed():
    # 40 m, 1.6 m/s, 1000 kg, eight ropes, a 900 N m machine without catalogue R, L or rotor inertia:
    # everything else derived or typical. The derived speed loop tracks the profile to the landing.
    sheet = _sheet("mid-rise")
    sheet["name"] = "tower-40"
    sheet["travel"]["landings_m"] = [1.5 + 4.0 * k for k in range(11)]
    sheet["ride"]["rated_speed_m_s"] = 1.6
    sheet["car"] |= {"rated_load_kg": 1000, "mass_kg": 1100}
    sheet["suspension"]["ropes"] = 8
    sheet["machine"] = {"type": "gearless-pmsm", "pole_pairs": 10, "rated_torque_n_m": 900, "rated_current_a": 60}
    lift = ds.derive(sheet)
    assert lift.sources["motor.resistance"].kind == "typical" and lift.params.rope.sheave_height > 41.5
    up = twin.simulate_trip(lift.params, 1.5, 41.5, load_kg=500.0, rate_hz=250.0)
    assert abs(up.outputs["v_cabin"].max() - 1.6) < 0.03 and abs(up.outputs["z_cabin"][-1] - 41.5) < 0.05
    down = twin.simulate_trip(lift.params, 25.5, 21.5, rate_hz=250.0)
    assert abs(down.outputs["z_cabin"][-1] - 21.5) < 0.02


@pytest.mark.parametrize("name", ds.builtin_names())
def test_every_shipped_lift_type_is_a_preset_that_rides_its_travel(name):
    """Each shipped datasheet (issue 24: the two presets and the low-rise 2:1 MRL, the 60 m high-rise
    and the 2:1 goods lift) derives with every parameter sourced, is a preset, and its derived drive
    carries the rated load over the whole travel at rated speed, to its landing."""
    lift = ds.builtin(name)
    params = preset(name)
    assert params.name == name and set(lift.sources) >= {f"rope.{f}" for f in ("roping", "pulley_radius")}
    assert lift.landings[0] == params.motion.lowest and lift.landings[-1] == params.motion.highest
    m = params.motion
    up = twin.simulate_trip(params, m.lowest, m.highest, load_kg=m.rated_load, rate_hz=250.0)
    assert abs(up.outputs["v_cabin"].max() - m.rated_speed) < 0.02 * m.rated_speed
    # within the ropes' stretch: the encoder stops the sheave, the car hangs on a shorter rope up there
    assert abs(up.outputs["z_cabin"][-1] - m.highest) < 0.05
    # the rated load's steady climb needs about the rated current (a machine is sized for it)
    cruise = (np.abs(up.outputs["v_cabin"]) > 0.95 * m.rated_speed) & (np.abs(up.outputs["a_cabin"]) < 0.05)
    if name != "test-bench":
        sheet = _sheet(name)
        assert np.max(np.abs(up.outputs["i_q"][cruise])) < 1.15 * sheet["machine"]["rated_current_a"]


def test_a_two_to_one_lift_needs_half_the_torque_of_its_one_to_one_twin():
    # the mid-rise's 540 N m machine holds its 1:1 lift; a 300 N m one cannot, but can roped 2:1
    weak = _with("mid-rise", "machine", "rated_torque_n_m", 300)
    _refused(weak, "machine.rated_torque_n_m", "cannot move")
    weak["suspension"]["roping"] = "2:1"
    lift = ds.derive(weak)
    assert lift.params.rope.car_radius == pytest.approx(0.08)
    assert lift.sources["rope.pulley_radius"].how.startswith("40 rope diameters")
    assert lift.params.rope.pulley_inertia_cabin == pytest.approx(2 * lift.params.rope.pulley_inertia_cw)
