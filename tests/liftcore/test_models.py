"""The estimation model family: Table 2 state counts, exact Jacobians, sensor sets, substitutes."""

import numpy as np
import pytest

from liftcore.estimation import family as models
from liftcore.estimation.family import CATALOGUE, ModelError, build_model
from liftcore.physics import twin
from liftcore.physics.params import preset
from liftcore.physics.sensors import SENSOR_SETS

# The paper's Table 2 (groups) and the states each group adds: a 3, b 2, c 1, d 2, e 4, f 2, g/h/i 1.
TABLE2 = {
    "x1": ("abdefgh", 15), "x2": ("bdefgh", 12), "x3": ("befgh", 10), "x4": ("cefgh", 9),
    "x5": ("abdefg", 14), "x6": ("bdefg", 11), "x7": ("befg", 9), "x8": ("cefg", 8),
    "x9": ("abfi", 8), "x10": ("bfi", 5), "x11": ("cfi", 4), "x12": ("defg", 9), "x13": ("efg", 7),
    "x5np": ("abefg", 12),
}
# Table 4: the states of the selected model x5np
TABLE4_STATES = {"z_c", "dz_c", "z_cw", "dz_cw", "phi", "omega", "i_q", "i_d", "x_q", "x_d", "x_s",
                 "f_fric_c"}


@pytest.fixture(scope="module")
def family():
    return models.catalogue()


@pytest.fixture(scope="module")
def operating_point():
    """Parameters and a moving state of the test bench, from a twin trip."""
    params = preset("test-bench")
    values = twin.parameter_values(params, 10.0)
    r = twin.simulate_trip(params, 0.5, 1.8, load_kg=10.0)
    k = int(np.argmax(np.abs(r.outputs["a_cabin"])))  # accelerating: every term is active
    return values, r, k


def test_catalogue_matches_table2(family):
    assert set(CATALOGUE) == set(TABLE2)
    for name, (groups, n_states) in TABLE2.items():
        assert CATALOGUE[name] == groups
        assert family[name].n_states == n_states, name


def test_x5np_has_the_states_of_table4(family):
    assert set(family["x5np"].state_names) == TABLE4_STATES
    assert set(family["x5np"].input_names) == {"w_ref", "f_fric_cw"}  # Table 4: inputs W_ref, F_cw


def _state_from_twin(model, r, k):
    """The reduced model's state matching the twin's at sample k.

    A reduced model without the machine set's rocking (or without its vertical motion) carries the
    sheave centre's displacement in its sheave angle: phi_red = phi + s_m / r, so the ropes'
    stretch is the same.
    """
    names = model.state_names
    x = np.zeros(len(names))
    values = twin.parameter_values(r.params, r.load_kg)
    s_m = values["e_s"] * r.state("alpha_m")[k] + (0 if "d" in model.groups else r.state("z_m")[k])
    ds_m = values["e_s"] * r.state("dalpha_m")[k] + (0 if "d" in model.groups else r.state("dz_m")[k])
    for i, s in enumerate(names):
        if s in r.state_names:
            x[i] = r.state(s)[k]
        elif s == "f_fric_c":
            x[i] = r.outputs["f_fric_cabin"][k]
        elif s == "f_fric_cw":
            x[i] = r.outputs["f_fric_cw"][k]
        elif s == "tau":
            x[i] = r.outputs["torque"][k]
    x[names.index("phi")] += s_m / values["r"]
    x[names.index("omega")] += ds_m / values["r"]
    return x


def _inputs(model, r, k):
    src = {"w_ref": r.w_ref[k], "f_fric_cw": r.outputs["f_fric_cw"][k], "f_fric_c": r.outputs["f_fric_cabin"][k],
           "v_q": r.outputs["v_q"][k], "v_d": r.outputs["v_d"][k], "tau": r.outputs["torque"][k]}
    return np.array([src[u] for u in model.input_names])


def _fd(fun, x, eps=1e-6):
    f0 = fun(x)
    J = np.empty((f0.size, x.size))
    for j in range(x.size):
        h = eps * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        J[:, j] = (fun(xp) - fun(xm)) / (2 * h)
    return J


@pytest.mark.parametrize("name", sorted(TABLE2))
def test_jacobians_match_finite_differences(family, operating_point, name):
    values, r, k = operating_point
    model = family[name]
    p = model.parameters(values)
    x, u = _state_from_twin(model, r, k), _inputs(model, r, k)
    for exact, fun in ((model.A(x, u, p), lambda z: model.f(z, u, p)),
                       (model.H(x, u, p), lambda z: model.h(z, u, p))):
        approx = _fd(fun, x)
        scale = np.abs(exact).max(axis=1, keepdims=True) + 1e-9
        assert np.max(np.abs(exact - approx) / scale) < 1e-5, name


def test_reduced_model_agrees_with_the_twin_it_was_generated_from(family, operating_point):
    """Fed the twin's own state and friction, x5np's vertical accelerations match the twin's."""
    values, r, k = operating_point
    model = family["x5np"]
    p = model.parameters(values)
    x, u = _state_from_twin(model, r, k), _inputs(model, r, k)
    dx = model.f(x, u, p)
    a_twin = r.outputs["a_cabin"][k]
    assert dx[model.index("dz_c")] == pytest.approx(a_twin, rel=0.02)
    y = dict(zip(model.output_names, model.h(x, u, p)))
    assert y["f_rope_cabin"] == pytest.approx(r.outputs["f_rope_cabin"][k], rel=1e-3)
    assert y["v_q"] == pytest.approx(r.outputs["v_q"][k], rel=1e-3)


def test_every_applicable_pair_produces_a_working_h(family, operating_point):
    values, r, k = operating_point
    applicable = 0
    for name, model in family.items():
        p = model.parameters(values)
        x, u = _state_from_twin(model, r, k), _inputs(model, r, k)
        for s in SENSOR_SETS:
            if not model.applies(s):
                with pytest.raises(ModelError, match="needs model group|nothing to measure|needs group a or the machine sensors"):
                    model.sensor_rows(s)
                continue
            rows = model.sensor_rows(s)
            y, H = model.h(x, u, p, s), model.H(x, u, p, s)
            assert y.shape == (len(rows.channels),) and H.shape == (len(rows.channels), model.n_states)
            assert np.all(np.isfinite(y)) and np.all(np.isfinite(H))
            assert np.all(np.any(H != 0, axis=1)), f"{name}/{s}: a channel that sees no state"
            applicable += 1
    assert applicable > 100


def test_exclusion_rule(family):
    # no vertical dynamics: no cabin sensors, no rope/support force
    for s in ("y1", "y2", "y4", "y5", "y7"):
        assert not family["x9"].applies(s)
    with pytest.raises(ModelError, match=r"a_cabin \(sensor group D\).*group e \(vertical dynamics"):
        family["x9"].sensor_rows("y4")
    # machine 2 has no d axis: G (i_d, v_d) is not offered, H is
    with pytest.raises(ModelError, match="i_d .*group b"):
        family["x8"].sensor_rows("y6")
    assert family["x8"].applies("y13")
    # no machine model: currents and voltages are not offered (they feed the torque input)
    assert not family["x13"].applies("y6") and family["x13"].applies("y18")
    # without the controller the drive voltages are inputs, currents are measured
    rows = family["x7"].sensor_rows("y6")
    assert rows.input_channels == ("v_q", "v_d") and "v_q" not in rows.channels


def test_substitutes_of_switched_off_groups(family):
    assert "z_c" not in family["x9"].state_names  # rigid coupling
    assert {"f_fric_c", "f_fric_cw"} <= set(family["x9"].input_names)  # virtual inputs
    assert "tau" in family["x9"].state_names  # group i: unknown torque
    assert "tau" in family["x13"].input_names  # torque from the measured currents
    assert "i_d" not in family["x8"].state_names  # ideal d-axis current loop
    assert "z_m" in family["x5"].state_names and "z_m" not in family["x5np"].state_names


def test_augmentation_is_a_model_transformation():
    base = models.lift_model(models.config_for(frozenset("abefg"), "base"))
    aug = models.augment(base, ["f_fric_c"])
    assert aug.state_names == base.state_names + ["f_fric_c"]
    assert "f_fric_c" not in aug.input_names and aug.f[-1] == 0
    with pytest.raises(ModelError, match="no input"):
        models.augment(base, ["nonsense"])


@pytest.mark.parametrize("groups,match", [
    ("abe", "needs group f"), ("bcef", "exclude each other"), ("bdf", "needs group e"),
    ("af", "needs a machine model"), ("abzf", "unknown model group"),
])
def test_bad_groups_are_rejected_by_name(groups, match):
    with pytest.raises(ModelError, match=match):
        build_model(groups)


def test_unknown_sensor_set(family):
    with pytest.raises(ModelError, match="unknown sensor set 'y42'"):
        family["x5np"].sensor_rows("y42")
