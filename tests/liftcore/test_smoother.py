"""The fixed-interval smoother (``rts_smooth`` and ``bf_smooth`` over ``ekf_filter``'s records).

* on a linear model it equals a plain Rauch-Tung-Striebel smoother written here in numpy (exact
  first-order-hold discretisation, the textbook backward pass over stored F, P_k|k and P_k+1|k),
  states to 1e-9 and variances to 1e-7, with and without a known drift of a state; the
  Bryson-Frazier form (states only, no solve) gives the same states;
* the filter part of ``ekf_filter`` is the filter: its posteriors are ``ekf_run``'s, bit for bit;
* ``run_ekf``'s smoother options agree with each other and account the memory they keep.
"""

import numpy as np
import pytest

from liftcore.estimation import ekf as estimation
from liftcore.estimation.family import ModelError
from liftcore.physics import sensors, twin
from liftcore.physics.params import preset

from .linear_model import NO_RAILS, oscillator_run


def _numpy_rts(x0, P0, Phi, Gamma0, Gamma1, C, D, Q, R, force, Z, drift):
    """Kalman filter + textbook RTS: C_k = P_k|k Phi' P_k+1|k^-1 by a linear solve."""
    n = len(Z)
    xf, Pf, xp, Pp = [x0.copy()], [P0.copy()], [x0.copy()], [P0.copy()]
    x, P = x0.copy(), P0.copy()
    for i in range(1, n):
        x = Phi @ x + Gamma0 * force[i - 1] + Gamma1 * force[i] + drift[i]
        P = Phi @ P @ Phi.T + Q
        xp.append(x.copy())
        Pp.append(P.copy())
        S = C @ P @ C.T + R
        K = np.linalg.solve(S, C @ P).T
        x = x + K @ (Z[i] - C @ x - D * force[i])
        P = (np.eye(2) - K @ C) @ P @ (np.eye(2) - K @ C).T + K @ R @ K.T
        xf.append(x.copy())
        Pf.append(P.copy())
    xs, Ps = [None] * n, [None] * n
    xs[-1], Ps[-1] = xf[-1], Pf[-1]
    for i in range(n - 2, -1, -1):
        G = np.linalg.solve(Pp[i + 1], Phi @ Pf[i]).T  # Pf Phi' Pp^-1 (Pp, Pf symmetric)
        xs[i] = xf[i] + G @ (xs[i + 1] - xp[i + 1])
        Ps[i] = Pf[i] + G @ (Ps[i + 1] - Pp[i + 1]) @ G.T
    return np.array(xf), np.array(xs), np.array([np.diag(P) for P in Ps])


@pytest.mark.parametrize("with_drift", [False, True])
def test_smoother_on_a_linear_model_equals_a_plain_rts_smoother(with_drift):
    run = oscillator_run()
    module, p, dt, force, Z, Q, R = run.module, run.p, run.dt, run.force, run.Z, run.Q, run.R
    n = len(Z)
    x0, P0 = np.array([0.0, 0.0]), np.diag([1e-2, 1e-2])
    drift = np.zeros((n, 2))
    DI, DR = np.zeros(0, np.int64), np.zeros((0, 0))
    if with_drift:  # a known push on the velocity, as the twin's increments push an unknown input
        drift[1:, 1] = 2e-4 * np.cos(np.arange(1, n) * dt * 3.0)
        DI, DR = np.array([1], np.int64), np.ascontiguousarray(drift[:, 1:2])
    ref_f, ref_s, ref_ps = _numpy_rts(x0, P0, run.Phi, run.Gamma0, run.Gamma1, run.C, run.D, Q, R, force, Z, drift)
    X, Pd, NU, NIS = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2)), np.empty(n)
    XP, G, DL, P_end = np.empty((n, 2)), np.empty((n, 2, 2)), np.empty((n, 3)), np.empty((2, 2))
    U = force.reshape(n, 1).copy()
    records = estimation.bf_records(module, n, np.array([0, 1]))
    module.ekf_filter(x0, P0, U, np.ascontiguousarray(Z), np.array([0, 1]), Q, R, dt, 1, p, *NO_RAILS,
                      DI, DR, X, Pd, NU, NIS, XP, G, DL, P_end, *records)
    XS, PS = np.empty((n, 2)), np.empty((n, 2))
    module.rts_smooth(X, XP, G, DL, P_end, XS, PS)
    XB = np.empty((n, 2))
    module.bf_smooth(X, *records, np.array([0, 1]), dt, 1, XB)
    scale = np.max(np.abs(ref_s), axis=0)
    assert np.max(np.abs(X - ref_f) / scale) < 1e-9
    assert np.max(np.abs(XS - ref_s) / scale) < 1e-9
    # the Bryson-Frazier form of the same smoother (no solve): the same states, to the float32 rounding
    # of its covariance records (6e-8 of a correction P mu; the largest, at the start, where P0 is
    # widest, is as large as the state's range)
    assert np.max(np.abs(XB - ref_s) / scale) < 1e-5
    assert np.max(np.abs(XB[n // 10:] - ref_s[n // 10:]) / scale) < 1e-7
    np.testing.assert_allclose(PS, ref_ps, rtol=1e-7)
    # the smoother is not the filter: it uses later samples (its variances are smaller)
    assert np.all(PS[:-1] <= Pd[:-1] * (1 + 1e-12)) and np.mean(PS[: n // 2] / Pd[: n // 2]) < 0.9


def test_filter_with_records_is_the_filter_bit_for_bit():
    run = oscillator_run(n=500)
    module, p, dt, force, Z, Q, R = run.module, run.p, run.dt, run.force, run.Z, run.Q, run.R
    n = len(Z)
    x0, P0 = np.array([0.0, 0.0]), np.diag([1e-2, 1e-2])
    U, Z = force.reshape(n, 1).copy(), np.ascontiguousarray(Z)
    out1 = [np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2)), np.empty(n)]
    out2 = [np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2)), np.empty(n)]
    module.ekf_run(x0, P0, U, Z, np.array([0, 1]), Q, R, dt, 1, p, *NO_RAILS, *out1)
    module.ekf_filter(x0, P0, U, Z, np.array([0, 1]), Q, R, dt, 1, p, *NO_RAILS, np.zeros(0, np.int64),
                      np.zeros((0, 0)), *out2, np.empty((n, 2)), np.empty((n, 2, 2)), np.empty((n, 3)),
                      np.empty((2, 2)), *estimation.bf_records(module, n, np.array([0, 1])))
    for a, b in zip(out1, out2):
        np.testing.assert_array_equal(a, b)


def test_run_ekf_smoother_options_agree_and_account_their_memory():
    bench = preset("test-bench")
    result = twin.simulate_trip(bench, 0.4, 1.2, load_kg=5.0)
    log = sensors.trip_log(result, trip_id="s", mode="service", seed=4)
    states = estimation.run_ekf("x5np", "y6", log, bench, twin_result=result, prior="twin", smoother="states")
    covs = estimation.run_ekf("x5np", "y6", log, bench, twin_result=result, prior="twin", smoother="covariances")
    plain = estimation.run_ekf("x5np", "y6", log, bench, twin_result=result, prior="twin")
    # the states alone come from the Bryson-Frazier form, with variances from the RTS form: one smoother
    scale = np.max(np.abs(covs.smoothed_states), axis=0) + 1e-12
    assert np.max(np.abs(states.smoothed_states - covs.smoothed_states) / scale) < 1e-5
    np.testing.assert_array_equal(states.states, plain.states)
    np.testing.assert_array_equal(covs.states, plain.states)
    n, nx, m = log.n_rows, states.model.n_states, len(states.channels)
    mod = states.model.module
    h_rows = int(np.isin(mod.HJAC_ROWS, states.model.sensor_rows("y6").rows).sum())
    assert states.smoother_bytes == n * (8 * (mod.JAC_NNZ + m * nx + m + h_rows) + 4 * (nx * (nx + 1) // 2))
    assert covs.smoother_bytes == 8 * n * (nx * nx + nx + nx * (nx + 1) // 2)
    assert plain.smoother_bytes == 0 and plain.smoothed_states is None
    assert np.all(covs.smoothed_variances <= covs.variances * (1 + 1e-9) + 1e-30)
    with pytest.raises(ModelError, match="no smoother"):
        plain.smoothed("f_fric_c")
    with pytest.raises(ModelError, match="smoother must be one of"):
        estimation.run_ekf("x5np", "y6", log, bench, twin_result=result, smoother="backwards")
    with pytest.raises(ModelError, match="prior must be"):
        estimation.run_ekf("x5np", "y6", log, bench, twin_result=result, prior="guess")


def test_twin_prior_starts_the_friction_at_the_twins_prediction():
    bench = preset("test-bench")
    result = twin.simulate_trip(bench, 0.4, 1.2, load_kg=5.0)
    log = sensors.trip_log(result, trip_id="s", mode="service", seed=4)
    res = estimation.run_ekf("x5np", "y6", log, bench, twin_result=result, prior="twin")
    pred = result.outputs["f_fric_cabin"]
    assert res.estimate("f_fric_c")[0] == pred[0]
    expected = (estimation.TWIN_FRICTION_UNCERTAINTY * np.max(np.abs(pred))) ** 2
    assert res.variance("f_fric_c")[0] == pytest.approx(expected)
