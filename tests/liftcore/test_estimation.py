"""The EKF against independent references and the paper's finding on a misaligned joint.

* on a linear model it equals the plain Kalman filter (exact first-order-hold discretisation);
* on x5np + y6 the compiled whole-trip kernel equals filterpy's ExtendedKalmanFilter driven step
  by step with the same model functions;
* on a test-bench trip with a misaligned joint at 1.25 m it tracks the true cabin friction and its
  deviation from the fault-free twin peaks at the joint.
"""

import numpy as np
import pytest
import scipy.linalg
from filterpy.kalman import ExtendedKalmanFilter

from liftcore import estimation, models, sensors, twin
from liftcore.models import ModelError
from liftcore.params import preset
from liftcore.rails import JointMisalignment

from .linear_model import NO_RAILS, oscillator_module, parameters


@pytest.fixture(scope="module")
def bench():
    return preset("test-bench")


# --- linear model: EKF == Kalman filter --------------------------------------------------------------

def test_ekf_on_a_linear_model_equals_the_kalman_filter():
    module = oscillator_module()
    mass, k, c = 2.0, 50.0, 1.5  # omega = 5 rad/s: |A| Ts = 5e-3, far inside T4's accuracy
    p = parameters(module, mass, k, c)
    dt, n = 1e-3, 3000
    rng = np.random.default_rng(7)
    t = np.arange(n) * dt
    force = 3.0 * np.sin(2.0 * t) + 0.5 * np.sign(np.sin(7.0 * t))
    A = np.array([[0.0, 1.0], [-k / mass, -c / mass]])
    B = np.array([[0.0], [1.0 / mass]])
    C = np.array([[1.0, 0.0], [-k / mass, -c / mass]])
    D = np.array([[0.0], [1.0 / mass]])
    # truth: exact first-order-hold discretisation (the input is linear between samples)
    aug = np.zeros((4, 4))
    aug[:2, :2], aug[:2, 2:3], aug[2:3, 3:4] = A * dt, B * dt, np.eye(1)
    E = scipy.linalg.expm(aug)
    Phi, G1, G2 = E[:2, :2], E[:2, 2:3], E[:2, 3:4]
    Gamma0, Gamma1 = G1 - G2, G2  # x+ = Phi x + Gamma0 u_k + Gamma1 u_k+1
    x = np.array([0.1, 0.0])
    ys = []
    for i in range(n):
        ys.append(C @ x + D[:, 0] * force[i] + rng.normal(0, [1e-3, 5e-2]))
        if i < n - 1:
            x = Phi @ x + Gamma0[:, 0] * force[i] + Gamma1[:, 0] * force[i + 1]
    Z = np.array(ys) - 0.0
    Q = np.diag([1e-10, 1e-6])
    R = np.diag([1e-6, 2.5e-3])
    x0, P0 = np.array([0.0, 0.0]), np.diag([1e-2, 1e-2])
    # plain Kalman filter
    xk, Pk = x0.copy(), P0.copy()
    ref = [xk.copy()]
    for i in range(1, n):
        xk = Phi @ xk + Gamma0[:, 0] * force[i - 1] + Gamma1[:, 0] * force[i]
        Pk = Phi @ Pk @ Phi.T + Q
        S = C @ Pk @ C.T + R
        K = np.linalg.solve(S, C @ Pk).T
        xk = xk + K @ (Z[i] - C @ xk - D[:, 0] * force[i])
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


# --- x5np + y6: compiled kernel == filterpy ------------------------------------------------------------

@pytest.fixture(scope="module")
def faulty_trip(bench):
    result = twin.simulate_trip(bench, 0.35, 2.15, load_kg=10.0, faults=[JointMisalignment(1.25, 1.0)])
    return result, sensors.trip_log(result, trip_id="joint-1mm", mode="service", seed=11)


def test_compiled_kernel_equals_filterpy_on_x5np_y6(bench, faulty_trip):
    result, log = faulty_trip
    model = models.build_model("x5np")
    ours = estimation.run_ekf(model, "y6", log, bench, twin_result=result, n_sub=2)
    # drive filterpy with the same model functions, step by step
    mod = model.module
    rows = model.sensor_rows("y6")
    inputs = estimation.model_inputs(model, log, bench, result)
    U = np.column_stack([inputs[u] for u in model.input_names])
    Z = np.column_stack([log[c] for c in rows.channels])
    p = model.parameters(twin.parameter_values(bench, 10.0))
    Q, R, P0 = estimation.Tuning().matrices(model, rows.channels, sensors.default_noise("test-bench"))
    x0 = ours.states[0]
    nx, dt, n_sub = model.n_states, 1.0 / log.meta.rate_hz, 2
    ekf = ExtendedKalmanFilter(dim_x=nx, dim_z=len(rows.channels))
    ekf.x, ekf.P, ekf.Q, ekf.R = x0.copy(), P0.copy(), Q, R
    buf = [np.empty(nx) for _ in range(5)]
    A, F, M, T = (np.empty((nx, nx)) for _ in range(4))
    ua = np.empty(U.shape[1])
    X = [x0.copy()]
    n = 1500  # 1.5 s: standstill, jerk, acceleration and cruise
    for k in range(1, n):
        mod.transition(ekf.x, U[k - 1], dt, n_sub, p, *NO_RAILS, A, F, M, T)
        ekf.F = F.copy()
        prior = np.empty(nx)
        mod.predict_state(ekf.x, U, k - 1, dt, n_sub, p, *NO_RAILS, prior, *buf, ua)
        ekf.predict_x = lambda u=0, prior=prior: setattr(ekf, "x", prior.copy())
        ekf.predict()

        def hjac(x, k=k):
            return model.H(x, U[k], p, "y6")

        def hx(x, k=k):
            return model.h(x, U[k], p, "y6")

        ekf.update(Z[k], HJacobian=hjac, Hx=hx)
        X.append(ekf.x.copy())
    X = np.array(X)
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
