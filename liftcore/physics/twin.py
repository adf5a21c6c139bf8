"""The high-fidelity digital twin: every Table 1 state, compiled fixed-step simulation.

The equations are those of :mod:`liftcore.physics.equations` with every component on (:data:`TWIN`),
compiled by :mod:`liftcore.codegen.numba_code`. A trip starts from the static equilibrium at its start height
(holding torque from the speed loop's integrator, brake released) and is driven by the speed
reference ``w_ref`` sampled at the log rate (linear between samples, as a drive's reference is).

The integrator is fixed-step: the two-step Adams-Bashforth rule (AB2) by default, the explicit
midpoint rule or RK4 on request (``method=``). The internal step is chosen from the model's modes
at the start equilibrium: the largest ``h <= min(1/2000 s, STEP_FACTOR / |lambda|max)``, an
integer fraction of the output interval, that resolves every oscillatory mode with at least ~25
steps per period (OSCILLATION_RESOLUTION) and at which every eigenvalue lambda, enlarged by
STABILITY_MARGIN, is inside the method's region of absolute stability (:func:`amplification`).

Why AB2: the 2 kHz floor on the step already resolves every mode of the twin (h |lambda| <= 0.63
on both presets), so the accuracy a higher order buys is unusable: on the benchmark trip RK4 is
within 1e-8 of Radau, the midpoint rule 4e-6, AB2 1e-5, all far inside the 1e-3 the twin's
comparisons need (tests, ``benchmarks/run.py twin``). AB2 is second order at one right-hand side
per step (the midpoint rule needs two, RK4 four), which is why real-time simulators use it. What it
gives up is stability region: on the real axis only -1 < h lambda < 0, and, like the midpoint
rule's, it excludes the imaginary axis. Hence the step check above is on the whole spectrum, not its
radius: a faster or lightly damped mode (a stiffer installation) gets a smaller step, not a
divergence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import ModuleType
from typing import Sequence, cast

import numpy as np

from liftcore.codegen import numba_code as codegen
from liftcore.physics.equations import TWIN, lift_model
from liftcore.physics.params import G as GRAVITY
from liftcore.physics.params import LiftParams
from liftcore.physics.rails import Fault, RailSet

# Upper bound on |lambda|max * h, whatever the method's stability: at 1.0 the fastest mode (the
# well-damped current loop) is resolved to a few per cent per step and hardly excited.
STEP_FACTOR = 1.0
MIN_INTERNAL_RATE = 2000.0  # Hz
METHOD = "ab2"  # the default integrator (module docstring)
# h |lambda| for the fastest oscillatory mode: 0.25 is 25 steps per period, where a second-order
# method's phase error is ~1e-3 per period. The rail faults excite these modes (the rope and drive
# modes of the stiff test bench at ~100 Hz); the well-damped real ones (the current loop) only
# need to be stable. On the mid-rise lift the 2 kHz floor already gives 0.16.
OSCILLATION_RESOLUTION = 0.25
# The spectrum is taken at the start equilibrium; along a trip the rope lengths, the contact
# stiffnesses and the operating point move it. Each eigenvalue is enlarged by this factor before
# the stability check, so the chosen step keeps a margin for that drift.
STABILITY_MARGIN = 1.5


def compiled_twin() -> ModuleType:
    """The compiled twin module (generated and compiled on first use, then cached on disk)."""
    return codegen.compiled("twin", lambda: lift_model(TWIN), with_jacobian=True)


def warmup() -> None:
    """Generate and compile the twin (and run a tiny simulation so numba's cache is populated)."""
    from liftcore.physics.params import preset
    simulate_trip(preset("test-bench"), 0.4, 0.45, rate_hz=200.0, t_before=0.05, t_after=0.05)


# --- parameters -------------------------------------------------------------------------------------

def parameter_values(params: LiftParams, load_kg: float = 0.0,
                     load_offset: tuple[float, float] = (0.0, 0.0)) -> dict[str, float]:
    """Numeric values of every twin parameter for a lift carrying ``load_kg`` at ``load_offset``.

    The load is a point mass at (x, y) = load_offset on the car floor, at ``params.load_height``
    above the guide reference point; it moves the cabin's centre of mass and adds inertia by the
    parallel-axis theorem.
    """
    if load_kg < 0 or not math.isfinite(load_kg):
        raise ValueError(f"load must be a finite mass >= 0 kg, got {load_kg!r}")
    ox, oy = load_offset
    c, w = params.cabin, params.counterweight
    for k, (o, lim) in enumerate(((ox, c.half_gauge), (oy, c.half_gauge))):
        if abs(o) >= lim:
            raise ValueError(f"load offset {'xy'[k]}={o} m lies outside the car (|offset| < {lim} m)")
    m_c = c.mass + load_kg
    ex, ey = load_kg * ox / m_c, load_kg * oy / m_c
    ez = (c.mass * c.com_height + load_kg * params.load_height) / m_c
    # parallel-axis: car about its own centre of mass at (0, 0, com_height), load as a point mass
    car = np.array([0.0, 0.0, c.com_height])
    load = np.array([ox, oy, params.load_height])
    com = np.array([ex, ey, ez])

    def shift(mass, at, axis):
        d = at - com
        d[axis] = 0.0
        return mass * float(d @ d)

    inertia = [getattr(c, f"inertia_{a}") + shift(c.mass, car, i) + shift(load_kg, load, i)
               for i, a in enumerate("xyz")]
    values: dict[str, float] = {
        "m_c": m_c, "ex_c": ex, "ey_c": ey, "ez_c": ez, "hitch_c": c.hitch_height,
        "Ix_c": inertia[0], "Iy_c": inertia[1], "Iz_c": inertia[2],
        "m_cw": w.mass, "ex_cw": 0.0, "ey_cw": 0.0, "ez_cw": w.com_height, "hitch_cw": w.hitch_height,
        "Ix_cw": w.inertia_x, "Iy_cw": w.inertia_y, "Iz_cw": w.inertia_z,
    }
    for s, body, shoes in (("c", c, params.cabin_shoes), ("cw", w, params.counterweight_shoes)):
        values.update({
            f"gauge_{s}": body.half_gauge, f"shoe_half_{s}": body.shoe_half_spacing,
            f"k_head_{s}": shoes.stiffness_head, f"k_blade_{s}": shoes.stiffness_blade,
            f"n0_head_{s}": shoes.preload_head, f"n0_blade_{s}": shoes.preload_blade,
            f"c_head_{s}": shoes.damping_head, f"c_blade_{s}": shoes.damping_blade,
            f"smooth_{s}": shoes.contact_smoothing, f"vslide_{s}": shoes.sliding_velocity_scale,
        })
    m, r, mo, ct = params.machine, params.rope, params.motor, params.controller
    values.update({
        "m_m": m.mass, "k_m": m.support_stiffness, "c_m": m.support_damping,
        "J_m": m.rocking_inertia, "k_am": m.rocking_stiffness, "c_am": m.rocking_damping,
        "e_s": m.sheave_offset, "J_r": m.rotor_inertia, "b_r": m.bearing_damping,
        # written in body travel (see liftcore.physics.equations): a side's n falls in series
        # stretch n times the body's travel, so its stiffness against that travel is n^2 times the
        # rope's, i.e. EA n times and the terminations n^2 times
        "r": r.car_radius, "H_s": r.sheave_height, "EA": r.roping * r.axial_stiffness,
        "k_hitch": r.roping ** 2 * r.hitch_stiffness, "tau_rope": r.damping_ratio_time,
        "n_rope": float(r.roping),
        "mp_c": r.pulley_inertia_cabin / r.pulley_radius ** 2,
        "mp_cw": r.pulley_inertia_cw / r.pulley_radius ** 2,
        "cp_c": r.pulley_damping_cabin / r.pulley_radius ** 2,
        "cp_cw": r.pulley_damping_cw / r.pulley_radius ** 2,
        "H_sum": params.motion.lowest + params.motion.highest,
        "pole_pairs": mo.pole_pairs, "psi": mo.flux_linkage, "R_s": mo.resistance,
        "L_d": mo.inductance_d, "L_q": mo.inductance_q,
        "kp_w": ct.speed_kp, "ki_w": ct.speed_ki, "kp_i": ct.current_kp, "ki_i": ct.current_ki,
    })
    return values


def parameter_vector(module: ModuleType, values: dict[str, float]) -> np.ndarray:
    missing = [n for n in module.PARAM_NAMES if n not in values]
    if missing:
        raise KeyError(f"no value for model parameter(s) {missing}")
    return np.array([values[n] for n in module.PARAM_NAMES], dtype=np.float64)


# --- equilibrium and step size ----------------------------------------------------------------------

def equilibrium(module: ModuleType, p: np.ndarray, FT: np.ndarray, MT: np.ndarray, height: float,
                values: dict[str, float], tol: float = 1e-8) -> np.ndarray:
    """Static equilibrium at cabin height ``height`` with zero speed reference.

    Solves f(x, 0) = 0 by Newton's method with the exact Jacobian, with z_c held at ``height``.
    At rest the speed integrator's equation (w_ref - omega = 0) repeats the sheave's (omega = 0),
    so it is dropped, leaving a square system in the other states (phi free: the rope stretch
    makes r*phi differ from the height).
    """
    names = list(module.STATE_NAMES)
    iz, iphi = names.index("z_c"), names.index("phi")
    n = len(names)
    unknowns = [i for i in range(n) if i != iz]
    equations = [i for i in range(n) if i != names.index("x_s")]
    x = np.zeros(n)
    k_c = 1.0 / ((values["H_s"] - height - values["hitch_c"]) / values["EA"] + 1.0 / values["k_hitch"])
    x[iz] = height
    x[iphi] = (height + values["m_c"] * GRAVITY / k_c) / values["r"]
    x[names.index("z_cw")] = values["H_sum"] - height
    u = np.zeros(len(module.INPUT_NAMES))
    f = np.empty(n)
    J = np.empty((n, n))
    for _ in range(50):
        module.rhs(0.0, x, u, p, FT, MT, f)
        if np.max(np.abs(f)) < tol:
            break
        module.jac(0.0, x, u, p, FT, MT, J)
        step = np.linalg.solve(J[np.ix_(equations, unknowns)], -f[equations])
        x[unknowns] += step
        # a stiff lift's residual floors at its forces' round-off: converged when Newton's step has
        if np.max(np.abs(step)) < 1e-13 * max(1.0, float(np.max(np.abs(x)))):
            break
    else:
        raise RuntimeError(f"no static equilibrium found at height {height} m (residual {np.max(np.abs(f)):.3g})")
    module.rhs(0.0, x, u, p, FT, MT, f)
    return x


def modes(module: ModuleType, x: np.ndarray, p: np.ndarray, FT: np.ndarray, MT: np.ndarray) -> np.ndarray:
    """Eigenvalues of the Jacobian at x, zero speed reference (rad/s)."""
    n = x.size
    J = np.empty((n, n))
    module.jac(0.0, x, np.zeros(len(module.INPUT_NAMES)), p, FT, MT, J)
    return np.linalg.eigvals(J)


# name -> the code simulate takes, which is also the right-hand sides per step (and, for the
# one-step methods, the order)
METHODS = {"ab2": 1, "midpoint": 2, "rk4": 4}


def amplification(method: str, z: np.ndarray) -> np.ndarray:
    """Largest |root| of the method's linear-test recursion at z = h lambda (<= 1: stable).

    One-step methods: |R(z)|, R the sum of z^k/k! up to the order (midpoint 2, RK4 4). AB2:
    x[n+1] = x[n] + z (3/2 x[n] - 1/2 x[n-1]), whose roots solve r^2 - (1 + 3z/2) r + z/2 = 0.
    """
    if method not in METHODS:
        raise ValueError(f"unknown integration method {method!r}; choose one of {sorted(METHODS)}")
    z = np.asarray(z, dtype=complex)
    if method == "ab2":
        b = 1.0 + 1.5 * z
        disc = np.sqrt(b * b - 2.0 * z)
        return np.maximum(np.abs(0.5 * (b + disc)), np.abs(0.5 * (b - disc)))
    term, total = np.ones_like(z), np.ones_like(z)
    for k in range(1, METHODS[method] + 1):
        term = term * z / k
        total = total + term
    return np.abs(total)


def substeps(rate_hz: float, lam_max: float, step_factor: float = STEP_FACTOR) -> int:
    """Internal steps per output sample: h <= min(1/2000 s, step_factor/|lambda|max)."""
    h_max = min(1.0 / MIN_INTERNAL_RATE, step_factor / lam_max)
    return max(1, int(math.ceil((1.0 / rate_hz) / h_max - 1e-9)))


def twin_substeps(rate_hz: float, eigenvalues: np.ndarray, method: str = METHOD,
                  step_factor: float = STEP_FACTOR, margin: float = STABILITY_MARGIN,
                  resolution: float = OSCILLATION_RESOLUTION) -> int:
    """Internal steps per output sample for the twin's integrator ``method``: the fewest at which
    h obeys :func:`substeps`, ``h |lambda| <= resolution`` for every oscillatory mode
    (|Im lambda| > |Re lambda|) and every ``margin * lambda * h`` is in the stability region."""
    lam = np.asarray(eigenvalues, dtype=complex)
    n_sub = substeps(rate_hz, float(np.max(np.abs(lam))), step_factor)
    oscillatory = np.abs(lam[np.abs(lam.imag) > np.abs(lam.real)])
    if oscillatory.size:
        n_sub = max(n_sub, int(math.ceil(float(np.max(oscillatory)) / (rate_hz * resolution) - 1e-9)))
    for _ in range(10_000):
        h = 1.0 / (rate_hz * n_sub)
        if np.all(amplification(method, margin * lam * h) <= 1.0):
            return n_sub
        n_sub += 1
    raise RuntimeError("no stable internal step found: the model has a growing mode "
                       f"(largest Re lambda {float(np.max(lam.real)):.3g} 1/s)")


# --- simulation ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TwinResult:
    """One simulated trip: states and outputs at the log rate, plus what produced them."""

    t: np.ndarray
    w_ref: np.ndarray
    states: np.ndarray  # (n, n_states)
    outputs: dict[str, np.ndarray]
    state_names: tuple[str, ...]
    params: LiftParams
    rails: RailSet | None  # None from an FMU's run (its rails are inside it)
    load_kg: float
    load_offset: tuple[float, float]
    rate_hz: float
    internal_rate_hz: float
    energy: np.ndarray | None = None  # columns: stored, integrated input, integrated loss
    info: dict = field(default_factory=dict)

    def state(self, name: str) -> np.ndarray:
        return self.states[:, self.state_names.index(name)]

    @property
    def height(self) -> np.ndarray:
        return self.outputs["z_cabin"]


def _prepare(params, w_ref, rate_hz, start_height, load_kg, load_offset, rails):
    """Checked inputs, parameter vector, rail tables and the start equilibrium of one trip."""
    w_ref = np.ascontiguousarray(w_ref, dtype=np.float64)
    if w_ref.ndim != 1 or w_ref.size < 2 or not np.all(np.isfinite(w_ref)):
        raise ValueError("w_ref must be a finite 1-D array of at least 2 samples")
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
    lo, hi = params.motion.lowest, params.motion.highest
    if not (lo - 1e-9 <= start_height <= hi + 1e-9):
        raise ValueError(f"start height {start_height} m is outside the travel {lo}..{hi} m of {params.name}")
    rails = rails or RailSet.for_lift(params)
    module = compiled_twin()
    values = parameter_values(params, load_kg, load_offset)
    p = parameter_vector(module, values)
    FT, MT = rails.tables()
    x0 = equilibrium(module, p, FT, MT, start_height, values)
    return w_ref, rails, module, p, FT, MT, x0


def _pair(load_offset: Sequence[float]) -> tuple[float, float]:
    """The load offset as a tuple (a caller may pass a list); parameter_values has unpacked it into two."""
    return cast(tuple[float, float], tuple(load_offset))


def _output_buffer(module: ModuleType, n: int) -> np.ndarray:
    """(n, n_outputs) view of an (n_outputs, n) array: simulate writes a sample's outputs as a
    row, and each output's series is a contiguous row of the base, handed out without a copy."""
    return np.empty((len(module.OUTPUT_NAMES), n)).T


def run(params: LiftParams, w_ref: np.ndarray, rate_hz: float, start_height: float, *,
        load_kg: float = 0.0, load_offset: tuple[float, float] = (0.0, 0.0),
        rails: RailSet | None = None, with_energy: bool = False,
        step_factor: float = STEP_FACTOR, method: str = METHOD) -> TwinResult:
    """Run the twin with a sampled speed reference (rad/s of the sheave) from ``start_height``.

    ``method`` is the integrator (see the module docstring): "ab2" (default), "midpoint", "rk4".
    """
    w_ref, rails, module, p, FT, MT, x0 = _prepare(params, w_ref, rate_hz, start_height, load_kg,
                                                   load_offset, rails)
    eigenvalues = modes(module, x0, p, FT, MT)
    lam = float(np.max(np.abs(eigenvalues)))
    n_sub = twin_substeps(rate_hz, eigenvalues, method, step_factor)
    n = w_ref.size
    U = w_ref.reshape(n, 1)
    X = np.empty((n, x0.size))
    Y = _output_buffer(module, n)
    E = np.empty((n, 3)) if with_energy else np.empty((1, 3))
    done = module.simulate(x0, U, 1.0 / rate_hz, n_sub, METHODS[method], p, FT, MT, with_energy, X, Y, E)
    if done < n:
        raise FloatingPointError(f"twin simulation diverged (non-finite states at t = {(done - 1) / rate_hz:.4g} s)")
    return TwinResult(
        t=np.arange(n) / rate_hz, w_ref=w_ref, states=X,
        outputs=dict(zip(module.OUTPUT_NAMES, Y.T)),
        state_names=tuple(module.STATE_NAMES), params=params, rails=rails, load_kg=load_kg,
        load_offset=_pair(load_offset), rate_hz=rate_hz, internal_rate_hz=rate_hz * n_sub,
        energy=E if with_energy else None,
        info={"lambda_max": lam, "eigenvalues": eigenvalues, "x0": x0, "n_sub": n_sub, "method": method,
              # one f per stage, the first stage of each sample's first step
              # being the f computed with that sample's outputs
              "rhs_calls": (n - 1) * (n_sub * METHODS[method] - 1) + n})


def rerun(result: TwinResult, start: int, stop: int, rails: RailSet) -> dict[str, np.ndarray]:
    """The outputs of samples ``start .. stop - 1`` of ``result``'s trip re-run on ``rails`` from its
    recorded state at ``start`` (same inputs, parameters, step and integrator).

    Where ``rails`` differ from ``result``'s only at heights no shoe reaches before ``start``, this is
    the trip's run on ``rails`` over those samples, and costs their share of a whole run: a fault's
    response (:func:`liftcore.monitoring.defect_size.misalignment_response`) is simulated only while
    it can act. The restart's only difference is AB2's history: its first step is a midpoint step
    (measured on the mid-rise at 1 kHz: the friction identical, the height 4e-13 m apart).
    """
    if result.rails is None:
        raise ValueError("rerun needs a native twin's run (an FMU's states are not the native model's)")
    n = result.w_ref.size
    if not 0 <= start < stop <= n:
        raise ValueError(f"rerun: samples {start}..{stop} outside the trip's 0..{n}")
    module = compiled_twin()
    p = parameter_vector(module, parameter_values(result.params, result.load_kg, result.load_offset))
    FT, MT = rails.tables()
    m = stop - start
    X = np.empty((m, result.states.shape[1]))
    Y = _output_buffer(module, m)
    done = module.simulate(np.array(result.states[start]), np.ascontiguousarray(result.w_ref[start:stop]).reshape(m, 1),
                           1.0 / result.rate_hz, int(result.info["n_sub"]), METHODS[result.info["method"]],
                           p, FT, MT, False, X, Y, np.empty((1, 3)))
    if done < m:
        raise FloatingPointError(f"twin simulation diverged (non-finite states at t = "
                                 f"{(start + done - 1) / result.rate_hz:.4g} s)")
    return dict(zip(module.OUTPUT_NAMES, Y.T))


def speed_reference(params: LiftParams, h0: float, h1: float, rate_hz: float,
                    t_before: float = 0.5, t_after: float = 0.5) -> np.ndarray:
    """Sheave speed reference (rad/s) of a jerk-limited ride from h0 to h1, sampled at rate_hz."""
    from liftcore.physics.profiles import MotionLimits, jerk_limited_profile

    lo, hi = params.motion.lowest, params.motion.highest
    for name, h in (("from-height", h0), ("to-height", h1)):
        if not (lo - 1e-9 <= h <= hi + 1e-9):
            raise ValueError(f"{name} {h} m is outside the travel {lo}..{hi} m of {params.name}")
    mo = params.motion
    profile = jerk_limited_profile(h0, h1, MotionLimits(mo.rated_speed, mo.acceleration, mo.jerk),
                                   t_before=t_before, t_after=t_after)
    _, _, v, _ = profile.sample(rate_hz)
    return v / params.rope.car_radius


def simulate_trip(params: LiftParams, h0: float, h1: float, *, load_kg: float = 0.0,
                  load_offset: tuple[float, float] = (0.0, 0.0), faults: Sequence[Fault] = (),
                  rate_hz: float = 1000.0, t_before: float = 0.5, t_after: float = 0.5,
                  with_energy: bool = False, rails: RailSet | None = None) -> TwinResult:
    """Simulate one trip from h0 to h1 (heights of the cabin's guide reference point)."""
    w_ref = speed_reference(params, h0, h1, rate_hz, t_before, t_after)
    rails = rails or RailSet.for_lift(params, faults)
    return run(params, w_ref, rate_hz, h0, load_kg=load_kg, load_offset=load_offset, rails=rails,
               with_energy=with_energy)


def run_scipy(params: LiftParams, w_ref: np.ndarray, rate_hz: float, start_height: float, *,
              load_kg: float = 0.0, load_offset: tuple[float, float] = (0.0, 0.0),
              rails: RailSet | None = None, method: str = "Radau", rtol: float = 1e-8,
              atol: float = 1e-10, use_jacobian: bool = True) -> TwinResult:
    """Reference solution of the same right-hand side with ``scipy.integrate.solve_ivp``.

    Used by the accuracy tests and the benchmark; the speed reference is interpolated linearly
    between samples exactly as the compiled simulator does.
    """
    from scipy.integrate import solve_ivp

    w_ref, rails, module, p, FT, MT, x0 = _prepare(params, w_ref, rate_hz, start_height, load_kg,
                                                   load_offset, rails)
    n = w_ref.size
    t_eval = np.arange(n) / rate_hz
    u = np.empty(1)
    q = module.sim_params(p)  # the f that simulate integrates, called from Python

    def wref_at(t):
        return np.interp(t, t_eval, w_ref)

    def f(t, x):
        u[0] = wref_at(t)
        dx = np.empty_like(x)
        module.sim_rhs(t, x, u, q, FT, MT, dx)
        return dx

    def jac(t, x):
        u[0] = wref_at(t)
        J = np.empty((x.size, x.size))
        module.jac(t, x, u, p, FT, MT, J)
        return J

    kwargs = {"jac": jac} if use_jacobian and method in ("Radau", "BDF", "LSODA") else {}
    sol = solve_ivp(f, (0.0, t_eval[-1]), x0, method=method, t_eval=t_eval, rtol=rtol, atol=atol,
                    **kwargs)
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    X = sol.y.T.copy()
    Y = _output_buffer(module, n)  # the layout simulate fills: the same compiled specialisation
    dx = np.empty(x0.size)
    for k in range(n):
        u[0] = w_ref[k]
        module.sim_rhs_outputs(t_eval[k], X[k], u, q, FT, MT, dx, Y[k])
    return TwinResult(
        t=t_eval, w_ref=w_ref, states=X,
        outputs=dict(zip(module.OUTPUT_NAMES, Y.T)),
        state_names=tuple(module.STATE_NAMES), params=params, rails=rails, load_kg=load_kg,
        load_offset=_pair(load_offset), rate_hz=rate_hz, internal_rate_hz=float("nan"),
        info={"nfev": sol.nfev, "njev": getattr(sol, "njev", 0), "method": method})
