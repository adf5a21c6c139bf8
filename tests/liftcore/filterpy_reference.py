"""filterpy's ExtendedKalmanFilter driven step by step with a model's own compiled functions.

The independent reference for the whole-trip kernel (tests/liftcore/test_estimation.py) and for
its benchmark (benchmarks/bench_ekf.py): our code supplies F, the predicted state, h and H; the
covariance prediction and the update are filterpy's own.
"""

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from .linear_model import NO_RAILS


def run_filterpy(model, sensor_set, x0, P0, Q, R, U, Z, p, dt, n_sub, n, drift=None):
    """Posterior states of samples 0..n-1 (sample 0 is the initial estimate x0). ``drift`` (n x nx,
    optional): a known increment added to the predicted state of each sample (the twin prior's)."""
    mod = model.module
    nx = x0.size
    ekf = ExtendedKalmanFilter(dim_x=nx, dim_z=Z.shape[1])
    ekf.x, ekf.P, ekf.Q, ekf.R = x0.copy(), P0.copy(), Q, R
    buf = [np.empty(nx) for _ in range(5)]
    q = mod.ekf_params(p)  # the EKF functions' parameters
    a = np.empty(mod.JAC_NNZ)
    F, M = np.empty((nx, nx)), np.empty((nx, nx))
    ua = np.empty(U.shape[1])
    X = [x0.copy()]
    for k in range(1, n):
        mod.transition(ekf.x, U[k - 1], dt, n_sub, q, *NO_RAILS, a, F, M)
        ekf.F = F.copy()
        prior = np.empty(nx)
        mod.predict_state(ekf.x, U, k - 1, dt, n_sub, q, *NO_RAILS, prior, *buf, ua)
        if drift is not None:
            prior += drift[k]
        ekf.predict_x = lambda u=0, prior=prior: setattr(ekf, "x", prior.copy())
        ekf.predict()

        def hjac(x, k=k):
            return model.H(x, U[k], p, sensor_set)

        def hx(x, k=k):
            return model.h(x, U[k], p, sensor_set)

        ekf.update(Z[k], HJacobian=hjac, Hx=hx)
        X.append(ekf.x.copy())
    return np.array(X)
