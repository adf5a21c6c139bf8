"""The EKF against independent references and the paper's finding on a misaligned joint.

* on a linear model it equals the plain Kalman filter (exact first-order-hold discretisation);
* its vector products are the scalar loops they unroll, bit for bit, and its F is the scaled and
  squared Taylor polynomial, within the error bound its docstring states;
* on x5np + y6 the compiled whole-trip kernel equals filterpy's ExtendedKalmanFilter driven step
  by step with the same model functions;
* on a test-bench trip with a misaligned joint at 1.25 m it tracks the true cabin friction and its
  deviation from the fault-free twin peaks at the joint.
"""

import numpy as np
import pytest
import scipy.linalg

from liftcore.codegen import numba_code as codegen
from liftcore.estimation import ekf as estimation
from liftcore.estimation import family as models
from liftcore.estimation.family import ModelError
from liftcore.physics import sensors, twin
from liftcore.physics.params import preset
from liftcore.physics.rails import JointMisalignment

from .filterpy_reference import run_filterpy
from .linear_model import NO_RAILS, oscillator_run


@pytest.fixture(scope="module")
def bench():
    return preset("test-bench")


# --- linear model: EKF == Kalman filter --------------------------------------------------------------

def test_ekf_on_a_linear_model_equals_the_kalman_filter():
    run = oscillator_run(n=3000, seed=7, Q=np.diag([1e-10, 1e-6]), process_noise=False)
    module, p, dt, force, Z, Q, R = run.module, run.p, run.dt, run.force, run.Z, run.Q, run.R
    Phi, Gamma0, Gamma1, C, D = run.Phi, run.Gamma0, run.Gamma1, run.C, run.D
    n = len(Z)
    x0, P0 = np.array([0.0, 0.0]), np.diag([1e-2, 1e-2])
    # plain Kalman filter
    xk, Pk = x0.copy(), P0.copy()
    ref = [xk.copy()]
    for i in range(1, n):
        xk = Phi @ xk + Gamma0 * force[i - 1] + Gamma1 * force[i]
        Pk = Phi @ Pk @ Phi.T + Q
        S = C @ Pk @ C.T + R
        K = np.linalg.solve(S, C @ Pk).T
        xk = xk + K @ (Z[i] - C @ xk - D * force[i])
        Pk = (np.eye(2) - K @ C) @ Pk @ (np.eye(2) - K @ C).T + K @ R @ K.T
        ref.append(xk.copy())
    ref = np.array(ref)
    X, Pd = np.empty((n, 2)), np.empty((n, 2))
    NU, NIS = np.empty((n, 2)), np.empty(n)
    U = force.reshape(n, 1).copy()
    module.ekf_run(x0, P0, U, np.ascontiguousarray(Z), np.array([0, 1]), Q, R, dt, 1, p, *NO_RAILS,
                   X, Pd, NU, NIS)
    scale = np.max(np.abs(ref), axis=0)
    assert np.max(np.abs(X - ref) / scale) < 1e-10
    np.testing.assert_allclose(Pd[-1], np.diag(Pk), rtol=1e-8)


# --- the EKF's vector products --------------------------------------------------------------------

def test_row_combination_is_the_scalar_loop_over_its_pattern():
    from numba import njit

    rng = np.random.default_rng(3)
    n = 5
    rows, cols = np.nonzero(rng.random((n, n)) < 0.4)
    a = rng.normal(size=rows.size)
    A, B, base = (rng.normal(size=(n, n)) for _ in range(3))
    sparse, dense = codegen.sparse_rows(rows, cols, n), codegen.dense_rows(n)
    gram = [[(b, (b, i)) for b in range(3)] for i in range(n)]  # (B[:3]' B[:3]) rows
    step = codegen.row_combination(n, sparse, scale=True, identity=True)
    lower = codegen.row_combination(n, dense, widths=range(1, n + 1), start="base")
    minus = codegen.row_combination(n, gram, start="out", sign=-1)

    @njit
    def run(a, A, B, base, out1, out2, out3):
        step(a, B, out1, 0.25)
        lower(A, B, out2, base)
        minus(B, B, out3)

    def loop(pattern, c, i, w):  # the sum of one row, left to right, elementwise (no FMA)
        acc = np.zeros(w)
        for l, e in pattern[i]:
            acc = acc + c[e] * B[l, :w]
        return acc

    out1, out2, out3 = np.empty((n, n)), np.zeros((n, n)), base.copy()
    run(a, A, B, base, out1, out2, out3)
    for i in range(n):
        np.testing.assert_array_equal(out1[i], 0.25 * loop(sparse, a, i, n) + np.eye(n)[i])
        np.testing.assert_array_equal(out2[i, :i + 1], base[i, :i + 1] + loop(dense, A, i, i + 1))
        np.testing.assert_array_equal(out3[i], base[i] - loop(gram, B, i, n))
    assert not np.triu(out2, 1).any()  # widths: only the lower triangle is written
    np.testing.assert_allclose(out3, base - B[:3].T @ B[:3], rtol=1e-13, atol=1e-13)


# --- the transition matrix: scaled and squared Taylor polynomial, within its error bound ------------

@pytest.fixture(scope="module")
def accelerating_point(bench, faulty_trip):
    """x5np's estimated state and inputs where the cabin accelerates hardest on the faulty trip."""
    result, log = faulty_trip
    model = models.build_model("x5np")
    res = estimation.run_ekf(model, "y6", log, bench, twin_result=result)
    inputs = estimation.model_inputs(model, log, bench, result)
    k = int(np.argmax(np.abs(result.outputs["a_cabin"])))
    u = np.array([inputs[name][k] for name in model.input_names])
    return model, res.states[k], u, model.parameters(twin.parameter_values(bench, 10.0))


@pytest.mark.parametrize("n_sub, squarings", [(1, 0), (2, 1), (3, 2), (4, 2), (5, 3)])
def test_transition_is_the_squared_taylor_polynomial_within_its_bound(accelerating_point, n_sub, squarings):
    model, x, u, p = accelerating_point
    mod = model.module
    assert mod.transition_squarings(n_sub) == squarings
    dt = 1e-3
    a, F, M = np.empty(mod.JAC_NNZ), np.empty((model.n_states,) * 2), np.empty((model.n_states,) * 2)
    mod.transition(x, u, dt, n_sub, mod.ekf_params(p), *NO_RAILS, a, F, M)
    A = model.A(x, u, p)
    n, N = model.n_states, 2 ** squarings
    I, Z = np.eye(n), A * dt / N
    ref = np.linalg.matrix_power(I + Z @ (I + Z / 2 @ (I + Z / 3 @ (I + Z / 4))), N)  # Horner
    np.testing.assert_allclose(F, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    # the docstring's bound, in the eigenbasis: cond(V) max (|lambda| dt)^5 / (120 N^4) e^(|lambda| dt)
    lam, V = np.linalg.eig(A)
    bound = np.linalg.cond(V) * np.max(np.abs(lam * dt) ** 5 / (120 * N ** 4) * np.exp(np.abs(lam) * dt))
    assert np.linalg.norm(F - scipy.linalg.expm(A * dt), 2) <= bound


# --- x5np + y6: compiled kernel == filterpy ------------------------------------------------------------

@pytest.fixture(scope="module")
def faulty_trip(bench):
    result = twin.simulate_trip(bench, 0.35, 2.15, load_kg=10.0, faults=[JointMisalignment(1.25, 1.0)])
    return result, sensors.trip_log(result, trip_id="joint-1mm", mode="service", seed=11)


def _filterpy_problem(model, log, bench, result):
    """What filterpy is driven with for x5np + y6 on the faulty trip: inputs, measurements, parameters
    and run_ekf's default tuning."""
    rows = model.sensor_rows("y6")
    inputs = estimation.model_inputs(model, log, bench, result)
    U = np.column_stack([inputs[u] for u in model.input_names])
    Z = np.column_stack([log[c] for c in rows.channels])
    p = model.parameters(twin.parameter_values(bench, 10.0))
    Q, R, P0 = estimation.Tuning().matrices(model, rows.channels, sensors.default_noise("test-bench"))
    return U, Z, p, Q, R, P0


@pytest.mark.parametrize("n_sub", [1, 2, 3])  # F with 0, 1 and 2 squarings (see transition)
def test_compiled_kernel_equals_filterpy_on_x5np_y6(bench, faulty_trip, n_sub):
    result, log = faulty_trip
    model = models.build_model("x5np")
    ours = estimation.run_ekf(model, "y6", log, bench, twin_result=result, n_sub=n_sub)
    # drive filterpy with the same model functions, step by step
    U, Z, p, Q, R, P0 = _filterpy_problem(model, log, bench, result)
    n = 1500  # 1.5 s: standstill, jerk, acceleration and cruise
    X = run_filterpy(model, "y6", ours.states[0], P0, Q, R, U, Z, p, 1.0 / log.meta.rate_hz, n_sub, n)
    scale = np.maximum(np.max(np.abs(X), axis=0), 1e-6)
    rel = np.max(np.abs(ours.states[:n] - X) / scale)
    assert rel < 1e-8, rel


def test_compiled_kernel_with_the_twin_prior_equals_filterpy(bench, faulty_trip):
    """The production path (unknown input from the twin's prediction, walking about it, P0 the
    twin's uncertainty) against filterpy with the same drift added to its prior."""
    result, log = faulty_trip
    model = models.build_model("x5np")
    ours = estimation.run_ekf(model, "y6", log, bench, twin_result=result, prior="twin", n_sub=2)
    U, Z, p, Q, R, P0 = _filterpy_problem(model, log, bench, result)
    i = model.index("f_fric_c")
    pred = result.outputs["f_fric_cabin"]
    P0[i, i] = estimation.twin_prior_variance("f_fric_c", pred)
    drift = np.zeros((log.n_rows, model.n_states))
    drift[1:, i] = np.diff(pred)
    assert ours.states[0, i] == pred[0]
    n = 1500
    X = run_filterpy(model, "y6", ours.states[0], P0, Q, R, U, Z, p, 1.0 / log.meta.rate_hz, 2, n, drift)
    scale = np.maximum(np.max(np.abs(X), axis=0), 1e-6)
    rel = np.max(np.abs(ours.states[:n] - X) / scale)
    assert rel < 1e-8, rel


# --- the paper's finding: x5np + y6 with the twin's cw friction tracks the cabin friction ------------

def test_x5np_y6_tracks_cabin_friction_and_locates_the_joint(bench, faulty_trip):
    result, log = faulty_trip
    res = estimation.run_ekf("x5np", "y6", log, bench, twin_result=result)
    est, true = res.estimate("f_fric_c"), np.asarray(log["true_f_fric_cabin"])
    moving = np.abs(np.asarray(log["true_v_cabin"])) > 0.05
    rmse = np.sqrt(np.mean((est - true)[moving] ** 2))
    assert rmse < 0.10 * np.ptp(true[moving])
    healthy = twin.simulate_trip(bench, 0.35, 2.15, load_kg=10.0)
    deviation = np.abs(est - healthy.outputs["f_fric_cabin"]) * moving
    k = int(np.argmax(deviation))
    assert abs(res.height[k] - 1.25) < 0.10
    # no alarm where the rail is healthy: far from the joint the deviation stays small
    far = moving & (np.abs(res.height - 1.25) > 0.6)
    assert np.max(deviation[far]) < 0.3 * deviation[k]
    # the filter is consistent: normalized innovations average about the number of channels
    assert 0.2 * len(res.channels) < np.mean(res.nis[moving]) < 5 * len(res.channels)


# --- bad input ---------------------------------------------------------------------------------------

def test_missing_channel_is_named(bench, faulty_trip):
    result, log = faulty_trip
    cols = {k: v for k, v in log.columns.items() if k != "v_d"}
    bad = type(log)(log.meta, cols)
    with pytest.raises(ModelError, match="lacks channel 'v_d'"):
        estimation.run_ekf("x5np", "y6", bad, bench, twin_result=result)


def test_model_sensor_pair_that_does_not_apply_names_the_group(bench, faulty_trip):
    result, log = faulty_trip
    with pytest.raises(ModelError, match=r"a_cabin .*group e \(vertical dynamics"):
        estimation.run_ekf("x9", "y4", log, bench, twin_result=result)


def test_estimate_cw_friction_adds_group_h(bench):
    result = twin.simulate_trip(bench, 0.4, 2.1, load_kg=5.0)
    log = sensors.trip_log(result, trip_id="cw", mode="commissioning", seed=2)
    res = estimation.run_ekf("x5np", "y2", log, bench, cw_friction="estimate")
    assert "f_fric_cw" in res.model.state_names and "h" in res.model.groups


# --- issue 10: the lift's own tuning, the twin prior and the RTS smoother -----------------------------

def _smoothed_run(params, h0, h1, load, faults, seed, noise_scale=1.0):
    from liftcore.analysis import run_estimator

    truth = twin.simulate_trip(params, h0, h1, load_kg=load, faults=faults)
    noise = sensors.default_noise(params).scaled(noise_scale)
    log = sensors.trip_log(truth, trip_id="smoothed", mode="service", seed=seed, noise=noise)
    res, tuned = run_estimator(log, params, "x5np", "y6", "twin", estimation.twin_for_log(log, params))
    return truth, res, tuned


def _errors(truth, est):
    true, v, z = (truth.outputs[k] for k in ("f_fric_cabin", "v_cabin", "z_cabin"))
    moving = np.abs(v) > 0.05 * np.abs(v).max()
    first = moving & (np.abs(z - z[np.argmax(moving)]) < 1.0)  # the first metre of travel
    ptp = np.ptp(true[moving])
    return (np.sqrt(np.mean((est - true)[moving] ** 2)) / ptp, np.sqrt(np.mean((est - true)[first] ** 2)) / ptp,
            estimation.best_shift(est, true, moving, 200))


#: mid-rise trips (up and down, loads, joints, rails) unlike the lift's tuning trips
MID_RISE_TRIPS = [
    (2.0, 18.0, 300.0, [JointMisalignment(10.0, 2.0)]),
    (19.0, 4.0, 500.0, [JointMisalignment(15.0, 1.5)]),
    (6.0, 20.5, 100.0, [JointMisalignment(15.0, 2.5, rail="cabin-left")]),
    (17.0, 2.5, 600.0, [JointMisalignment(5.0, 1.0), JointMisalignment(10.0, 2.0)]),
]


@pytest.mark.parametrize("h0, h1, load, faults", MID_RISE_TRIPS)
def test_mid_rise_smoothed_friction_within_ten_percent_from_the_first_metre(h0, h1, load, faults):
    params = preset("mid-rise")
    truth, res, _ = _smoothed_run(params, h0, h1, load, faults, seed=int(h0 * 10 + h1))
    rmse, rmse_first_metre, _ = _errors(truth, res.smoothed("f_fric_c"))
    assert rmse < 0.10, rmse
    assert rmse_first_metre < 0.10, rmse_first_metre
    # the smoothed height is the one the KPI bins on: as good as the filter's
    assert np.sqrt(np.mean((res.smoothed("z_c") - truth.outputs["z_cabin"]) ** 2)) < 5e-3


#: 2:1 lifts (issue 24): the low-rise machine-room-less lift and the goods lift, up and down, joints
TWO_TO_ONE_TRIPS = [
    ("low-rise-mrl", 2.0, 10.0, 300.0, [JointMisalignment(5.0, 1.5)]),
    ("low-rise-mrl", 10.5, 1.5, 500.0, [JointMisalignment(10.0, 1.0, rail="cabin-left")]),
    ("goods", 2.0, 13.0, 1500.0, [JointMisalignment(10.0, 1.5)]),
]


@pytest.mark.parametrize("name, h0, h1, load, faults", TWO_TO_ONE_TRIPS)
def test_two_to_one_smoothed_friction_as_accurate_as_the_mid_rise(name, h0, h1, load, faults):
    """The same bound as the 1:1 mid-rise's (above): the reduced models are the same equations in the
    car's travel, with the pulleys' inertia and bearing loss; the encoder turns twice per metre."""
    params = preset(name)
    assert params.rope.roping == 2
    truth, res, _ = _smoothed_run(params, h0, h1, load, faults, seed=int(h0 * 10 + h1))
    rmse, rmse_first_metre, _ = _errors(truth, res.smoothed("f_fric_c"))
    assert rmse < 0.10, rmse
    assert rmse_first_metre < 0.10, rmse_first_metre
    assert np.sqrt(np.mean((res.smoothed("z_c") - truth.outputs["z_cabin"]) ** 2)) < 5e-3


@pytest.mark.parametrize("h0, h1, load, faults", [MID_RISE_TRIPS[0], MID_RISE_TRIPS[3]])
def test_mid_rise_smoothed_friction_has_no_lag_the_filters_has(h0, h1, load, faults):
    """Lag is systematic; with the sensors' noise the best-aligning shift of one trip scatters by
    tens of samples either way (the flat minimum of a 3-7 % error), so it is measured noise-free
    (the encoder still quantised): the smoother's best shift is 0 samples, the filter's is not."""
    params = preset("mid-rise")
    truth, res, _ = _smoothed_run(params, h0, h1, load, faults, seed=1, noise_scale=0.0)
    _, _, shift = _errors(truth, res.smoothed("f_fric_c"))
    assert shift == 0
    _, _, filter_shift = _errors(truth, res.estimate("f_fric_c"))
    assert filter_shift > 20  # the causal filter lags (200 samples is the search's edge)


def test_bench_keeps_its_accuracy_with_the_lifts_tuning_and_the_smoother(bench):
    truth, res, tuned = _smoothed_run(bench, 0.35, 2.15, 10.0, [JointMisalignment(1.25, 1.0)], seed=11)
    assert tuned.lift == "test-bench"
    rmse, rmse_first_metre, _ = _errors(truth, res.smoothed("f_fric_c"))
    assert rmse < 0.05 and rmse_first_metre < 0.05, (rmse, rmse_first_metre)
    healthy = twin.simulate_trip(bench, 0.35, 2.15, load_kg=10.0)
    moving = np.abs(truth.outputs["v_cabin"]) > 0.05
    deviation = np.abs(res.smoothed("f_fric_c") - healthy.outputs["f_fric_cabin"]) * moving
    assert abs(res.smoothed("z_c")[int(np.argmax(deviation))] - 1.25) < 0.10
