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


# --- tuning per lift -----------------------------------------------------------------------------------

def test_lift_tuning_is_derived_per_parameter_set_and_cached(tmp_path, monkeypatch):
    from liftcore.physics.params import preset

    (tmp_path / "tuning").mkdir()
    monkeypatch.setattr(tuning, "tuning_cache_dir", lambda: tmp_path / "tuning")  # not the code cache
    monkeypatch.setattr(tuning, "_MEMO", {})
    bench = preset("test-bench")
    # the key follows every parameter (an installation's own twin) and the estimator's choice
    key = tuning.tuning_key(bench, "x5np", "y6", "twin", 1000.0)
    heavier = bench.with_overrides({"cabin": {"mass": bench.cabin.mass * 1.1}})
    assert tuning.tuning_key(heavier, "x5np", "y6", "twin", 1000.0) != key
    assert tuning.tuning_key(bench, "x5np", "y2", "twin", 1000.0) != key
    assert tuning.tuning_key(bench, "x5np", "y6", "twin", 500.0) != key
    assert tuning.tuning_key(preset("test-bench"), "x5np", "y6", "twin", 1000.0) == key

    from liftcore.progress import reporting

    heard: list[tuple[str, int, int]] = []
    with reporting(lambda stage, done, total: heard.append((stage, done, total))):
        first = tuning.lift_tuning(bench)
    # the first tuning says where it stands, step by step to its bounded end (the trips, both grids)
    total = len(tuning.tuning_trips(bench)) + len(first.epsilon_grid) + len(first.unknown_input_grid)
    assert [h[1] for h in heard] == list(range(total + 1)) and {h[2] for h in heard} == {total}
    assert {h[0] for h in heard} == {tuning.TUNING_STAGE}
    key = tuning.tuning_key(tuning.tuning_params(bench), "x5np", "y6", "twin", 1000.0)  # on the flux grid
    assert first.key == key and not first.cached
    stored = tmp_path / "tuning" / f"{key}.json"
    assert stored.exists() and not list((tmp_path / "tuning").glob("*.tmp"))  # written atomically
    # stage 1 is Figure 4's argmin; stage 2 each unknown input's RMSE argmin on its own grid
    assert first.epsilon == first.epsilon_grid[int(np.argmin(first.epsilon_mismatch))]
    scores = first.unknown_input_rmse["f_fric_c"]
    assert first.unknown_input_q["f_fric_c"] == first.unknown_input_grid[int(np.argmin(scores))]
    assert first.q["f_fric_c"] == first.unknown_input_q["f_fric_c"]
    # an interior minimum: the grid brackets the choice (too little noise lags, too much is noisy)
    assert 0 < int(np.argmin(scores)) < len(scores) - 1
    monkeypatch.setattr(tuning, "_MEMO", {})
    heard.clear()
    with reporting(lambda stage, done, total: heard.append((stage, done, total))):
        again = tuning.lift_tuning(bench)
    assert heard == []  # from the cache: no long stage
    assert again.cached and again.q == first.q and again.unknown_input_rmse == first.unknown_input_rmse
    assert "f_fric_c" in again.summary()["unknown_input_q"]


def test_lift_tuning_differs_between_presets():
    """No constant tuned on one lift serves another: the presets' friction noise differs."""
    from liftcore.physics.params import preset

    bench, mid = tuning.lift_tuning(preset("test-bench")), tuning.lift_tuning(preset("mid-rise"))
    assert bench.key != mid.key
    ratio = mid.unknown_input_q["f_fric_c"] / bench.unknown_input_q["f_fric_c"]
    assert ratio > 3.0, (bench.unknown_input_q, mid.unknown_input_q)
    # the tuning trips are the lift's own: inside its travel, at its joints
    for h0, h1, load, faults in tuning.tuning_trips(preset("mid-rise")):
        assert 1.5 < min(h0, h1) < max(h0, h1) < 21.5 and faults
        assert all(f.height in preset("mid-rise").cabin_rails.joints for f in faults)


def test_trips_whose_flux_linkage_differs_by_a_fraction_of_a_per_cent_share_one_tuning(tmp_path, monkeypatch):
    # each service trip's twin carries its own flux linkage (from its back-EMF): a tuning per trip
    # was most of a trip's analysis. The tuning's choices are decades apart: the same at the
    # flux linkage on the 0.5 % grid as at the trip's own (known answer: derived at both).
    from liftcore.physics.params import preset

    (tmp_path / "tuning").mkdir()
    monkeypatch.setattr(tuning, "tuning_cache_dir", lambda: tmp_path / "tuning")
    monkeypatch.setattr(tuning, "_MEMO", {})
    bench = preset("test-bench")
    psi = bench.motor.flux_linkage
    on_grid = tuning.tuning_params(bench).motor.flux_linkage
    assert abs(on_grid / psi - 1) <= 0.5 * tuning.TUNING_FLUX_STEP + 1e-12
    warm, cool = (bench.with_overrides({"motor": {"flux_linkage": on_grid * f}}) for f in (1.0012, 0.9989))
    far = bench.with_overrides({"motor": {"flux_linkage": on_grid * 1.02}})
    a, b = tuning.lift_tuning(warm), tuning.lift_tuning(cool)
    assert a.key == b.key and b is a and len(list((tmp_path / "tuning").glob("*.json"))) == 1  # derived once
    assert tuning.lift_tuning(far).key != a.key
    exact = tuning.derive_lift_tuning(warm)
    assert exact.q == a.q and exact.epsilon == a.epsilon and exact.unknown_input_q == a.unknown_input_q
