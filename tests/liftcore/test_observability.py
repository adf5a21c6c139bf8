"""PBH test against the Kalman rank test and hand-made systems with known unobservable modes."""

import numpy as np
import pytest

from liftcore.estimation import family as models
from liftcore.estimation.observability import observability_rank, pbh, pbh_along
from liftcore.estimation.tuning import reduced_truth
from liftcore.physics import twin
from liftcore.physics.params import preset


def test_double_integrator_with_position_is_observable():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    C = np.array([[1.0, 0.0]])
    r = pbh(A, C, ["pos", "vel"])
    assert r.observable and r.observability_rank == 2
    assert np.isfinite(r.worst_condition)
    # velocity alone loses the position: rank drops at s = 0, and the position is named
    r = pbh(A, np.array([[0.0, 1.0]]), ["pos", "vel"])
    assert not r.observable and r.observability_rank == 1
    (mode,) = r.unobservable()
    assert mode.eigenvalue == 0 and mode.dominant_states[0] == "pos"


def test_decoupled_unmeasured_mode_is_named():
    A = np.diag([-1.0, -3.0, -7.0])
    C = np.array([[1.0, 1.0, 0.0]])
    r = pbh(A, C, ["a", "b", "hidden"])
    bad = r.unobservable()
    assert len(bad) == 1 and bad[0].eigenvalue == pytest.approx(-7.0)
    assert bad[0].dominant_states[0] == "hidden"


@pytest.mark.parametrize("seed", range(12))
def test_pbh_agrees_with_the_kalman_rank_test(seed):
    rng = np.random.default_rng(seed)
    n, m = 5, 2
    A = rng.normal(size=(n, n))
    C = rng.normal(size=(m, n))
    if seed % 2:  # make one mode unobservable: in modal coordinates a column of C is zero
        V = rng.normal(size=(n, n))
        lam = np.diag(rng.normal(size=n))
        A = V @ lam @ np.linalg.inv(V)
        Cm = rng.normal(size=(m, n))
        Cm[:, 0] = 0.0
        C = Cm @ np.linalg.inv(V)
    r = pbh(A, C)
    assert r.observable == (observability_rank(A, C, rtol=1e-9) == n)


def test_scaling_does_not_change_rank_and_inputs_are_checked():
    A = np.array([[0.0, 1.0], [-4.0, -0.1]])
    C = np.array([[1.0, 0.0]])
    assert pbh(A, C, state_scale=[1e3, 1e-2], output_scale=[5.0]).observable
    with pytest.raises(ValueError, match="C has the wrong number of columns"):
        pbh(A, np.ones((1, 3)))
    with pytest.raises(ValueError, match="state_names has 1 names for 2 states"):
        pbh(A, C, ["x"])


def test_pbh_along_a_lift_trip():
    params = preset("test-bench")
    r = twin.simulate_trip(params, 0.5, 1.8, load_kg=10.0)
    p_values = twin.parameter_values(params, 10.0)
    out = {}
    for name, s in (("x5np", "y6"), ("x1", "y6"), ("x1", "y2")):
        model = models.build_model(name)
        X = reduced_truth(model, r)
        inputs = {"w_ref": r.w_ref, "f_fric_cw": r.outputs["f_fric_cw"]}
        U = np.column_stack([inputs[u] for u in model.input_names])
        scale = np.maximum(np.abs(X).max(axis=0), 1e-9)
        out[(name, s)] = pbh_along(model, s, X, U, model.parameters(p_values), r.t, n_points=6,
                                   state_scale=scale)
    # the tension sensor separates cabin and counterweight friction: better conditioned than y6
    assert out[("x1", "y2")].worst_condition < out[("x1", "y6")].worst_condition
    # estimating both frictions from the drive alone: the weak direction is the frictions'
    assert {"f_fric_c", "f_fric_cw"} & set(out[("x1", "y6")].worst.worst.dominant_states)
