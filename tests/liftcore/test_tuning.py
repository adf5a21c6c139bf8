"""Automatic Q tuning: the procedure recovers a known process-noise level on a linear system."""

import numpy as np
import pytest
import scipy.linalg

from liftcore.estimation import family as models
from liftcore.estimation import tuning
from liftcore.estimation.tuning import covariance_mismatch, q0, sweep

from .linear_model import NO_RAILS, oscillator_module, parameters


class _Run:
    def __init__(self, states, variances):
        self.states, self.variances = states, variances


def test_mismatch_is_zero_when_variances_match_and_grows_with_their_ratio():
    rng = np.random.default_rng(0)
    truth = np.zeros((20000, 2))
    err = rng.normal(0, [1.0, 3.0], size=truth.shape)
    mask = np.ones(len(truth), bool)
    good = _Run(err, np.tile([1.0, 9.0], (len(truth), 1)))
    off = _Run(err, np.tile([100.0, 9.0], (len(truth), 1)))
    assert covariance_mismatch(good, truth, mask) < 0.02
    assert covariance_mismatch(off, truth, mask) == pytest.approx(1.0, abs=0.02)


def test_q0_is_one_percent_of_each_magnitude():
    model = models.build_model("x5np")
    truth = np.tile(np.arange(1.0, model.n_states + 1.0), (3, 1))
    truth[1] *= -2.0  # the largest magnitude counts, whatever its sign
    q = q0(model, truth)
    for i, s in enumerate(model.state_names):
        assert q[s] == pytest.approx((0.01 * 2.0 * (i + 1)) ** 2)
    with pytest.raises(ValueError, match="Q0 basis"):
        q0(model, truth, "nonsense")


def test_sweep_recovers_the_true_process_noise_of_a_linear_system():
    """Simulate with process noise Q_true = 1e-2 * Q0; the sweep must pick epsilon ~ 1e-2."""
    module = oscillator_module()
    mass, k, c = 2.0, 50.0, 1.5
    p = parameters(module, mass, k, c)
    dt, n = 1e-3, 20000
    A = np.array([[0.0, 1.0], [-k / mass, -c / mass]])
    C = np.array([[1.0, 0.0], [-k / mass, -c / mass]])
    Phi = scipy.linalg.expm(A * dt)
    Q0 = np.diag([1e-8, 1e-4])
    Q_true = 1e-2 * Q0
    R = np.diag([1e-6, 1e-2])
    rng = np.random.default_rng(3)
    x = np.zeros(2)
    X, Z = np.empty((n, 2)), np.empty((n, 2))
    for i in range(n):
        X[i] = x
        Z[i] = C @ x + rng.multivariate_normal(np.zeros(2), R)
        x = Phi @ x + rng.multivariate_normal(np.zeros(2), Q_true)
    U = np.zeros((n, 1))

    def run(eps):
        out = _Run(np.empty((n, 2)), np.empty((n, 2)))
        NU, NIS = np.empty((n, 2)), np.empty(n)
        module.ekf_run(np.zeros(2), np.diag([1e-6, 1e-4]), U, Z, np.array([0, 1]), eps * Q0, R, dt, 1,
                       p, *NO_RAILS, out.states, out.variances, NU, NIS)
        return out

    grid = np.logspace(-5, 1, 13)
    mask = np.arange(n) > 2000  # after the initial transient
    eps, scores, _ = sweep(run, X, mask, grid)
    assert 10 ** -2.5 <= eps <= 10 ** -1.5, (eps, scores)
    assert np.argmin(scores) == list(grid).index(eps)
