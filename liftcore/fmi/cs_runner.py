"""A trip run as Co-Simulation: ``fmi2DoStep`` over each log interval, the inputs' slopes passed by
``fmi2SetRealInputDerivatives`` where the FMU can interpolate inputs."""

from __future__ import annotations

import ctypes
from typing import TYPE_CHECKING

import numpy as np

from liftcore.fmi.calls import RawCalls, ptr, vrs
from liftcore.fmi.mapping import FMUImportError

if TYPE_CHECKING:  # type-only: the twin runs this module
    from liftcore.fmi.twin import FMUTwin


def run_cs(ft: FMUTwin, U, series, rate_hz, scalars):
    fmu = ft.instantiate("cs", scalars, 0.0)
    n, nu = U.shape
    dt = 1.0 / rate_hz
    out_vr = vrs([b.vr for b in ft.outputs])
    in_vr = vrs([b.vr for b in series])
    ny = len(ft.outputs)
    Y = np.empty((n, ny))
    y = np.empty(max(ny, 1))
    u = np.empty(max(nu, 1))
    du = np.empty(max(nu, 1))
    order = (ctypes.c_int32 * max(nu, 1))(*([1] * max(nu, 1)))
    interpolate = bool(ft.md.coSimulation.canInterpolateInputs) and nu > 0
    c = fmu.component
    fmu = RawCalls(fmu)
    k = 0
    pu, pdu, py = ptr(u), ptr(du), ptr(y)
    set_real, set_der, do_step, get_real = (fmu.fmi2SetReal, fmu.fmi2SetRealInputDerivatives, fmu.fmi2DoStep,
                                            fmu.fmi2GetReal)
    slopes = np.diff(U, axis=0) * rate_hz if nu else U
    try:
        if nu:
            u[:nu] = U[0]
            set_real(c, in_vr, nu, pu)
        if ny:
            get_real(c, out_vr, ny, py)
        Y[0] = y[:ny]
        for k in range(n - 1):
            if nu:
                u[:nu] = U[k]
                set_real(c, in_vr, nu, pu)
                if interpolate:
                    du[:nu] = slopes[k]
                    set_der(c, in_vr, nu, order, pdu)
            do_step(c, k * dt, dt, 1)
            if ny:
                get_real(c, out_vr, ny, py)
            Y[k + 1] = y[:ny]
    except FMUImportError:
        raise
    except Exception as exc:
        raise ft.fail(f"at t = {k * dt if n > 1 else 0.0:.4g} s (Co-Simulation)", exc) from None
    finally:
        ft.free(fmu._fmu)
    # the FMU steps internally as it likes: what liftmon knows is its communication rate
    return Y, {"interpolated_inputs": interpolate, "internal_rate_hz": rate_hz}
