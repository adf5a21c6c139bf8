"""A linear mass-spring-damper written with the model layer: a known-answer system for filters."""

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from liftcore.codegen import numba_code as codegen
from liftcore.codegen.symbolic import ModelBuilder
from liftcore.estimation.kernels import kernel_source

NO_RAILS = (np.zeros((0, 7)), np.zeros((4, 5)))


def oscillator_model():
    m = ModelBuilder("linear-oscillator")
    q, v = m.coordinate("q", m.param("mass"))
    m.potential(m.param("k") * q * q / 2)
    m.damper(q, m.param("c"))
    m.external_force("q", m.input("force"))
    m.output("q", q)
    m.output("acc", m.rate_of("dq"))
    return m.build()


def oscillator_module():
    return codegen.compiled("test-linear-oscillator", oscillator_model, estimation=True, kernels=kernel_source())


def parameters(module, mass=2.0, k=50.0, c=1.5):
    return np.array([{"mass": mass, "k": k, "c": c}[n] for n in module.PARAM_NAMES])


@dataclass(frozen=True)
class OscillatorRun:
    """A simulated run of the oscillator, discretised exactly with a first-order hold (the input is
    linear between samples): x+ = Phi x + Gamma0 u_k + Gamma1 u_k+1, z = C x + D u + noise (sd of R)."""

    module: object
    p: np.ndarray  # the module's parameter vector
    dt: float
    force: np.ndarray  # the input u
    Z: np.ndarray  # (n, 2) measurements: position and acceleration
    Phi: np.ndarray
    Gamma0: np.ndarray
    Gamma1: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Q: np.ndarray
    R: np.ndarray


def oscillator_run(n=3000, dt=1e-3, seed=5, Q=np.diag([1e-9, 1e-5]), R=np.diag([1e-6, 2.5e-3]),
                   process_noise=True, mass=2.0, k=50.0, c=1.5) -> OscillatorRun:
    """omega = 5 rad/s: |A| Ts = 5e-3 at 1 kHz, far inside the EKF's Taylor polynomial's accuracy.
    With ``process_noise`` the state is pushed by noise of covariance Q each step."""
    module = oscillator_module()
    p = parameters(module, mass, k, c)
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    force = 3.0 * np.sin(2.0 * t) + 0.5 * np.sign(np.sin(7.0 * t))
    A = np.array([[0.0, 1.0], [-k / mass, -c / mass]])
    B = np.array([[0.0], [1.0 / mass]])
    C = np.array([[1.0, 0.0], [-k / mass, -c / mass]])
    D = np.array([0.0, 1.0 / mass])
    aug = np.zeros((4, 4))
    aug[:2, :2], aug[:2, 2:3], aug[2:3, 3:4] = A * dt, B * dt, np.eye(1)
    E = scipy.linalg.expm(aug)
    Phi, G1, G2 = E[:2, :2], E[:2, 2:3], E[:2, 3:4]
    Gamma0, Gamma1 = (G1 - G2)[:, 0], G2[:, 0]
    x = np.array([0.1, 0.0])
    ys = []
    for i in range(n):
        ys.append(C @ x + D * force[i] + rng.normal(0, np.sqrt(np.diag(R))))
        if i < n - 1:
            x = Phi @ x + Gamma0 * force[i] + Gamma1 * force[i + 1]
            if process_noise:
                x = x + rng.normal(0, np.sqrt(np.diag(Q)))
    return OscillatorRun(module, p, dt, force, np.array(ys), Phi, Gamma0, Gamma1, C, D, Q, R)
