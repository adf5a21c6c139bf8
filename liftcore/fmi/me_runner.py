"""A trip run as Model Exchange, integrated by liftmon's own fixed-step rule with the inputs set at
every stage (as the native twin is), the step chosen from the FMU's Jacobian, state events
handled at the end of the step they occur in."""

from __future__ import annotations

import ctypes
import math
from typing import TYPE_CHECKING

import numpy as np

from liftcore.fmi.calls import RawCalls, ptr, vrs
from liftcore.fmi.mapping import METHOD_STAGES, FMUImportError
from liftcore.physics import twin as native

if TYPE_CHECKING:  # type-only: the twin runs this module
    from liftcore.fmi.twin import FMUTwin


def jacobian(ft: FMUTwin, fmu, x, nx) -> np.ndarray:
    """df/dx at the FMU's current point: directional derivatives if provided, else differences."""
    md = ft.md
    c = fmu.component
    J = np.empty((nx, nx))
    ders = md.derivatives
    if md.modelExchange.providesDirectionalDerivative:
        unknown = vrs([d.variable.valueReference for d in ders])
        seed = np.zeros(1)
        seed[0] = 1.0
        col = np.empty(nx)
        for j, d in enumerate(ders):
            known = vrs([d.variable.derivative.valueReference])
            fmu.fmi2GetDirectionalDerivative(c, unknown, nx, known, 1, ptr(seed), ptr(col))
            J[:, j] = col
        return J
    f0 = np.empty(nx)
    f1 = np.empty(nx)
    nominal = np.ones(nx)
    try:
        fmu.fmi2GetNominalsOfContinuousStates(c, ptr(nominal), nx)
    except Exception:
        pass
    fmu.fmi2SetContinuousStates(c, ptr(x), nx)
    fmu.fmi2GetDerivatives(c, ptr(f0), nx)
    xp = x.copy()
    for j in range(nx):
        h = 1e-7 * max(abs(x[j]), abs(nominal[j]), 1e-6)
        xp[j] = x[j] + h
        fmu.fmi2SetContinuousStates(c, ptr(xp), nx)
        fmu.fmi2GetDerivatives(c, ptr(f1), nx)
        J[:, j] = (f1 - f0) / h
        xp[j] = x[j]
    fmu.fmi2SetContinuousStates(c, ptr(x), nx)
    return J

def me_steps(ft: FMUTwin, fmu, x, nx, rate_hz) -> tuple[str, int, np.ndarray | None]:
    """Integration method and internal steps per sample (module docstring)."""
    method = ft.mapping.method
    eig = None
    if ft.mapping.step is not None:
        n_sub = max(1, int(math.ceil((1.0 / rate_hz) / ft.mapping.step - 1e-9)))
        return method or native.METHOD, n_sub, None
    if nx == 0:
        return method or native.METHOD, 1, None
    eig = np.linalg.eigvals(jacobian(ft, fmu, x, nx))
    if not np.all(np.isfinite(eig)):
        raise FMUImportError("the FMU's Jacobian at its start is not finite: cannot choose a step "
                             "(give solver.step in the mapping)")
    scale = max(1.0, float(np.max(np.abs(eig))))
    eig = np.where(np.abs(eig) < 1e-9 * scale, 0.0, eig)  # integrators (positions): exactly 0
    if not np.any(eig):  # nothing but integrators: the twin's floor on the internal rate
        return method or native.METHOD, native.substeps(rate_hz, 1e-300), eig
    if method is not None:
        candidates = [method]
    else:  # the native twin's AB2 if some step makes it stable; undamped modes need RK4
        candidates = [native.METHOD, "rk4"]
    for m in candidates:
        try:
            return m, native.twin_substeps(rate_hz, eig, m), eig
        except RuntimeError:
            continue
    # a growing mode: no step is stable; resolve the others and let the model grow
    m = candidates[-1]
    return m, native.twin_substeps(rate_hz, eig[eig.real <= 0] if np.any(eig.real <= 0) else np.zeros(1), m), eig

def run_me(ft: FMUTwin, U, series, rate_hz, scalars):
    fmu = ft.instantiate("me", scalars, 0.0)
    md = ft.md
    c = fmu.component
    n, nu = U.shape
    nx = md.numberOfContinuousStates
    nz = md.numberOfEventIndicators
    dt = 1.0 / rate_hz
    in_vr = vrs([b.vr for b in series])
    out_vr = vrs([b.vr for b in ft.outputs])
    ny = len(ft.outputs)
    from fmpy.fmi2 import fmi2EventInfo, fmi2True

    info_ev = fmi2EventInfo()
    enter_event = ctypes.c_int(0)
    terminate = ctypes.c_int(0)
    x = np.empty(max(nx, 1))  # (one element if there are no states: C arrays are never empty)
    xt = np.empty_like(x)
    k1, k2, k3, k4, f_prev = (np.empty_like(x) for _ in range(5))
    u = np.empty(max(nu, 1))
    y = np.empty(max(ny, 1))
    z = np.empty(max(nz, 1))
    z_prev = np.empty_like(z)
    Y = np.empty((n, ny))
    X = np.empty((n, nx))
    events = 0

    def event_iteration(enter=True):
        if enter:  # (after initialization an FMU is in event mode already)
            fmu.fmi2EnterEventMode(c)
        info_ev.newDiscreteStatesNeeded = fmi2True
        while info_ev.newDiscreteStatesNeeded:
            fmu.fmi2NewDiscreteStates(c, ctypes.byref(info_ev))
            if info_ev.terminateSimulation:
                raise FMUImportError("the FMU asked to terminate the simulation")
        fmu.fmi2EnterContinuousTimeMode(c)
        if nx:
            fmu.fmi2GetContinuousStates(c, ptr(x), nx)

    def set_u(kk, a):
        if nu:
            u[:nu] = U[kk] + (U[kk + 1] - U[kk]) * a if a else U[kk]
            fmu.fmi2SetReal(c, in_vr, nu, ptr(u))

    k = 0
    try:
        set_u(0, 0.0)
        event_iteration(enter=False)
        next_time = info_ev.nextEventTime if info_ev.nextEventTimeDefined else math.inf
        if nx:
            fmu.fmi2GetContinuousStates(c, ptr(x), nx)
        method, n_sub, eig = me_steps(ft, fmu, x[:nx].copy(), nx, rate_hz)
        fmu = RawCalls(fmu)
        stages = METHOD_STAGES[method]
        h = dt / n_sub
        if nz:
            fmu.fmi2GetEventIndicators(c, ptr(z_prev), nz)
        if ny:
            fmu.fmi2GetReal(c, out_vr, ny, ptr(y))
        Y[0] = y[:ny]
        X[0] = x[:nx]
        first = True
        # without event indicators, time events or a need for completedIntegratorStep, the
        # end of a step is the start of the next (same time, input and states): the FMU is
        # told so only when something reads it there (the outputs at a sample)
        quiet = bool(md.modelExchange.completedIntegratorStepNotNeeded) and nz == 0
        px, pxt, pk1, pk2, pk3, pk4 = (ptr(a) for a in (x, xt, k1, k2, k3, k4))
        set_time, set_x, get_dx = fmu.fmi2SetTime, fmu.fmi2SetContinuousStates, fmu.fmi2GetDerivatives

        def f(tt, pin, pout):  # f(t, x) into pout, through prepared pointers
            set_time(c, tt)
            set_x(c, pin, nx)
            get_dx(c, pout, nx)

        for k in range(n - 1):
            for s in range(n_sub):
                t0 = k * dt + s * h
                if nx:
                    set_u(k, s / n_sub)
                    f(t0, px, pk1)
                    if stages == 1 and not first:
                        x += h * (1.5 * k1 - 0.5 * f_prev)
                        f_prev[:] = k1
                    else:
                        np.multiply(k1, 0.5 * h, out=xt)
                        xt += x
                        set_u(k, (s + 0.5) / n_sub)
                        f(t0 + 0.5 * h, pxt, pk2)
                        if stages <= 2:
                            f_prev[:] = k1
                            x += h * k2
                        else:
                            np.multiply(k2, 0.5 * h, out=xt)
                            xt += x
                            f(t0 + 0.5 * h, pxt, pk3)
                            np.multiply(k3, h, out=xt)
                            xt += x
                            set_u(k, (s + 1.0) / n_sub)
                            f(t0 + h, pxt, pk4)
                            x += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                    first = False
                t1 = t0 + h
                if quiet and t1 < next_time - 1e-12 and s + 1 < n_sub:
                    continue
                fmu.fmi2SetTime(c, t1)
                set_u(k, (s + 1.0) / n_sub) if s + 1 < n_sub else set_u(k + 1, 0.0)
                if nx:
                    set_x(c, px, nx)
                if quiet and t1 < next_time - 1e-12:
                    continue
                fmu.fmi2CompletedIntegratorStep(c, fmi2True, ctypes.byref(enter_event), ctypes.byref(terminate))
                if terminate.value:
                    raise FMUImportError(f"the FMU asked to terminate the simulation at t = {t1:.4g} s")
                crossed = False
                if nz:
                    fmu.fmi2GetEventIndicators(c, ptr(z), nz)
                    crossed = bool(np.any(np.signbit(z[:nz]) != np.signbit(z_prev[:nz])))
                if crossed or enter_event.value or t1 >= next_time - 1e-12:
                    event_iteration()  # state and time events, located to the step's end
                    events += 1
                    first = True  # AB2's history is void across an event
                    next_time = info_ev.nextEventTime if info_ev.nextEventTimeDefined else math.inf
                    if nz:
                        fmu.fmi2GetEventIndicators(c, ptr(z), nz)
                if nz:
                    z_prev[:nz] = z[:nz]
            if ny:
                fmu.fmi2GetReal(c, out_vr, ny, ptr(y))
            Y[k + 1] = y[:ny]
            X[k + 1] = x[:nx]
            if nx and not np.all(np.isfinite(x[:nx])):
                raise FMUImportError(f"the FMU's states stopped being finite at t = {(k + 1) * dt:.4g} s "
                                     f"(step {h:.3g} s by {method}; give a smaller solver.step)")
    except FMUImportError:
        raise
    except Exception as exc:
        raise ft.fail(f"at t = {k * dt:.4g} s (Model Exchange)", exc) from None
    finally:
        ft.free(fmu._fmu if isinstance(fmu, RawCalls) else fmu)
    names = tuple(d.variable.derivative.name for d in md.derivatives)
    return Y, {"method": method, "n_sub": n_sub, "internal_rate_hz": rate_hz * n_sub, "events": events,
               "eigenvalues": eig, "state_names": names}, X
