"""A linear mass-spring-damper written with the model layer: a known-answer system for filters."""

import numpy as np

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
