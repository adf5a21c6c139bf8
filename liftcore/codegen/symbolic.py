"""A small model-definition layer over sympy: the lift's equations are written once, here-through.

Components add *elements* to a :class:`ModelBuilder`; the builder assembles the equations of motion
and the energy bookkeeping. From one assembled :class:`SymbolicModel` we generate the compiled
simulator (``liftcore.codegen.numba_code``), exact Jacobians, reduced models (groups switched off at build
time), and later C code for FMUs.

Mechanics is written in generalized coordinates q with a constant, diagonal mass matrix (rigid
bodies at their centres of mass, small rotations). Every element is energy-consistent by
construction:

* ``spring(delta, force, energy)``: a displacement ``delta(q)`` with a force law and its potential;
  generalized force ``-force * d delta/dq`` (the gradient of the potential);
* ``potential(V)``: any potential ``V(q)``; generalized force ``-dV/dq``;
* ``damper(delta, c)``: Rayleigh dissipation ``c/2 * (d delta/dt)²``;
* ``load(F, velocity)``: a force along a kinematic velocity ``v(q, dq)`` linear in dq (friction,
  motor torque); generalized force ``F * dv/d(dq)``, power ``F * v``.

So the power balance ``P_in = dE/dt + P_loss`` holds exactly for the continuous model; the tests
integrate it along a trip to check the implementation and the integrator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import sympy as sp

Tag = str | tuple[str, ...] | None  # name(s) under which a generalized force is also collected


class RailOffset(sp.Function):
    """Lateral deviation of a rail at a height: ``RailOffset(rail, axis, der, h)`` (compiled kernel)."""

    nargs = 4

    def fdiff(self, argindex: int = 4):
        if argindex != 4:
            raise sp.ArgumentIndexError(self, argindex)
        rail, axis, der, h = self.args
        return RailOffset(rail, axis, der + 1, h)


class RailMu(sp.Function):
    """Equivalent friction coefficient of a rail at a height: ``RailMu(rail, der, h)``."""

    nargs = 3

    def fdiff(self, argindex: int = 3):
        if argindex != 3:
            raise sp.ArgumentIndexError(self, argindex)
        rail, der, h = self.args
        return RailMu(rail, der + 1, h)


def smooth_max0(g, s):
    """max(g, 0) smoothed over a width s: (g + sqrt(g² + s²)) / 2."""
    return (g + sp.sqrt(g * g + s * s)) / 2


def smooth_max0_energy(g, k, s):
    """Potential of a face whose force is smooth_max0(N0 + k*delta): integral over delta."""
    r = sp.sqrt(g * g + s * s)
    return (g * g / 2 + g * r / 2 + s * s / 2 * sp.asinh(g / s)) / (2 * k)


def smooth_contact(g, s):
    """Smooth 0..1 contact indicator matching smooth_max0: d smooth_max0 / dg."""
    return (1 + g / sp.sqrt(g * g + s * s)) / 2


@dataclass
class Coordinate:
    name: str
    q: sp.Symbol
    v: sp.Symbol
    inertia: sp.Expr
    rate_name: str


@dataclass
class SymbolicModel:
    """An assembled model: states, inputs, parameters, f(x, u, p), outputs and energy terms."""

    name: str
    state_names: list[str]
    states: list[sp.Symbol]
    input_names: list[str]
    inputs: list[sp.Symbol]
    param_names: list[str]
    params: list[sp.Symbol]
    f: list[sp.Expr]
    output_names: list[str]
    outputs: list[sp.Expr]  # may reference dx symbols (time derivatives of the states)
    dx: list[sp.Symbol]
    stored_energy: sp.Expr
    input_power: sp.Expr
    loss_power: sp.Expr
    meta: dict = field(default_factory=dict)

    @property
    def n_states(self) -> int:
        return len(self.states)


class ModelBuilder:
    """Collects coordinates, first-order states, elements and outputs; ``build()`` assembles."""

    def __init__(self, name: str):
        self.name = name
        self._coords: list[Coordinate] = []
        self._first: dict[str, sp.Symbol] = {}
        self._first_rhs: dict[str, sp.Expr] = {}
        self._inputs: dict[str, sp.Symbol] = {}
        self._params: dict[str, sp.Symbol] = {}
        self._forces: dict[str, sp.Expr] = {}
        self._tagged: dict[str, dict[str, sp.Expr]] = {}
        self._outputs: dict[str, sp.Expr] = {}
        self.stored = sp.Integer(0)
        self.loss = sp.Integer(0)
        self.input_power = sp.Integer(0)
        self._order: list[str] | None = None

    # --- declarations ----------------------------------------------------------------------------
    def param(self, name: str) -> sp.Symbol:
        if name not in self._params:
            self._params[name] = sp.Symbol(f"p_{name}", real=True)
        return self._params[name]

    def input(self, name: str) -> sp.Symbol:
        if name not in self._inputs:
            self._inputs[name] = sp.Symbol(f"u_{name}", real=True)
        return self._inputs[name]

    def coordinate(self, name: str, inertia: sp.Expr, rate_name: str | None = None):
        """A mechanical coordinate with its rate state; adds its kinetic energy."""
        q = sp.Symbol(f"x_{name}", real=True)
        rate = rate_name or f"d{name}"
        v = sp.Symbol(f"x_{rate}", real=True)
        self._coords.append(Coordinate(name, q, v, inertia, rate))
        self._forces[name] = sp.Integer(0)
        self.stored += inertia * v * v / 2
        return q, v

    def state(self, name: str) -> sp.Symbol:
        """A first-order state (current, controller integrator); set its rhs with ``rhs``."""
        s = sp.Symbol(f"x_{name}", real=True)
        self._first[name] = s
        return s

    def rhs(self, name: str, expr: sp.Expr) -> None:
        self._first_rhs[name] = expr

    def coord(self, name: str) -> Coordinate:
        for c in self._coords:
            if c.name == name:
                return c
        raise KeyError(name)

    def has(self, name: str) -> bool:
        return any(c.name == name for c in self._coords) or name in self._first

    # --- elements --------------------------------------------------------------------------------
    def _add(self, coord: str, expr: sp.Expr, tag: Tag) -> None:
        """Add a generalized force; ``tag`` names (one or several) collect it for outputs."""
        self._forces[coord] += expr
        for t in (tag,) if isinstance(tag, str) else (tag or ()):
            bucket = self._tagged.setdefault(t, {})
            bucket[coord] = bucket.get(coord, sp.Integer(0)) + expr

    def _grad(self, expr: sp.Expr) -> dict[str, sp.Expr]:
        return {c.name: sp.diff(expr, c.q) for c in self._coords if expr.has(c.q)}

    def spring(self, delta: sp.Expr, force: sp.Expr, energy: sp.Expr, tag: Tag = None) -> None:
        for name, d in self._grad(delta).items():
            self._add(name, -force * d, tag)
        self.stored += energy

    def potential(self, V: sp.Expr, tag: Tag = None) -> None:
        for name, d in self._grad(V).items():
            self._add(name, -d, tag)
        self.stored += V

    def time_derivative(self, expr: sp.Expr) -> sp.Expr:
        """d expr/dt for an expression of the coordinates (chain rule through their rates)."""
        return sum((d * self.coord(n).v for n, d in self._grad(expr).items()), sp.Integer(0))

    def damper(self, delta: sp.Expr, c: sp.Expr, tag: Tag = None) -> sp.Expr:
        grad = self._grad(delta)
        rate = self.time_derivative(delta)
        for name, d in grad.items():
            self._add(name, -c * rate * d, tag)
        self.loss += c * rate * rate
        return rate

    def load(self, F: sp.Expr, velocity: sp.Expr, tag: Tag = None, dissipative: bool = True) -> None:
        """A force F along ``velocity`` (linear in the coordinate rates).

        ``dissipative=False`` marks an internal energy conversion (motor torque) whose power is
        already accounted on the other side (electrical input minus copper and magnetic terms).
        """
        for c in self._coords:
            d = sp.diff(velocity, c.v)
            if d != 0:
                self._add(c.name, F * d, tag)
        if dissipative:
            self.loss += -F * velocity

    def external_force(self, coord: str, F: sp.Expr, tag: Tag = None) -> None:
        """A force from outside the model (an input such as an estimated friction) on one coordinate."""
        self._add(coord, F, tag)
        self.input_power += F * self.coord(coord).v

    def output(self, name: str, expr: sp.Expr) -> None:
        self._outputs[name] = expr

    def tagged_force(self, tag: str, coord: str) -> sp.Expr:
        return self._tagged.get(tag, {}).get(coord, sp.Integer(0))

    def rate_of(self, name: str) -> sp.Symbol:
        """The symbol of d(state)/dt, usable in outputs (for example an acceleration)."""
        return sp.Symbol(f"dx_{name}", real=True)

    def order(self, names: list[str]) -> None:
        """Fix the state order (default: coordinates, their rates, then first-order states)."""
        self._order = list(names)

    # --- assembly --------------------------------------------------------------------------------
    def build(self, **meta) -> SymbolicModel:
        missing = set(self._first) - set(self._first_rhs)
        if missing:
            raise ValueError(f"{self.name}: first-order states without an equation: {sorted(missing)}")
        rhs: dict[str, sp.Expr] = {}
        sym: dict[str, sp.Symbol] = {}
        for c in self._coords:
            rhs[c.name] = c.v
            rhs[c.rate_name] = self._forces[c.name] / c.inertia
            sym[c.name] = c.q
            sym[c.rate_name] = c.v
        for n, s in self._first.items():
            rhs[n] = self._first_rhs[n]
            sym[n] = s
        default = [c.name for c in self._coords] + [c.rate_name for c in self._coords] + list(self._first)
        names = self._order or default
        if sorted(names) != sorted(default):
            raise ValueError(f"{self.name}: state order {names} does not match states {default}")
        dx = [sp.Symbol(f"dx_{n}", real=True) for n in names]
        return SymbolicModel(
            name=self.name,
            state_names=names,
            states=[sym[n] for n in names],
            input_names=list(self._inputs),
            inputs=list(self._inputs.values()),
            param_names=list(self._params),
            params=list(self._params.values()),
            f=[rhs[n] for n in names],
            output_names=list(self._outputs),
            outputs=list(self._outputs.values()),
            dx=dx,
            stored_energy=self.stored,
            input_power=self.input_power,
            loss_power=self.loss,
            meta=meta,
        )
