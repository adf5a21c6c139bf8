"""The estimation model family, generated from the twin's own component equations.

Groups (the paper's Table 2) are switched on and off when a model is built
(:func:`build_model`); the equations come from :func:`liftcore.physics.equations.lift_model`, so there is
no second hand-written copy of the physics. A switched-off group gets an explicit substitute:

==========  =============================================  =========================================
group       on                                             off
==========  =============================================  =========================================
a control   FOC PI states x_s, x_q, x_d; input w_ref        drive voltages v_q, v_d become inputs
b machine 1 PMSM currents i_q, i_d                         (c) i_q only, i_d = 0 (ideal d-axis loop),
c machine 2 PMSM current i_q (i_d = 0)                     or neither: the torque is an input from
                                                           the measured currents
d pulley v. machine-set vertical vibration z_m             rigid support
e vertical  cabin/cw heights and elastic ropes             rigid coupling z_c = r*phi
f pulley    sheave phi, omega                              (always on)
g/h         cabin/cw friction as unknown input (state)     a known or virtual input (from the twin)
i torque    drive torque as unknown input (state)          the PMSM's electromagnetic torque
==========  =============================================  =========================================

Unknown inputs are added by :func:`augment` (the paper's eq. 2-3): an input becomes a random-walk
state with zero drift. Models are immutable; their compiled code (rhs, exact Jacobians, outputs h,
output Jacobian, the whole-trip EKF kernel) is generated once and cached on disk.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from types import ModuleType
from typing import Iterable, Literal

import numpy as np
import sympy as sp

from liftcore.codegen import numba_code as codegen
from liftcore.codegen.symbolic import SymbolicModel
from liftcore.estimation.kernels import kernel_source
from liftcore.physics.equations import LiftModelConfig, lift_model
from liftcore.physics.sensors import SENSOR_GROUPS, SENSOR_SETS

GROUPS: dict[str, str] = {
    "a": "control (x_s, x_q, x_d)",
    "b": "machine 1 (i_q, i_d)",
    "c": "machine 2 (i_q)",
    "d": "pulley vibration (z_p, v_p)",
    "e": "vertical dynamics (z_c, v_c, z_cw, v_cw)",
    "f": "pulley rotation (phi, omega)",
    "g": "cabin friction F_fric^c (unknown input)",
    "h": "counterweight friction F_fric^cw (unknown input)",
    "i": "machine torque tau (unknown input)",
}

#: Table 2, plus the paper's selected model "x5 without the pulley states" (Table 4: 12 states).
CATALOGUE: dict[str, str] = {
    "x1": "abdefgh", "x2": "bdefgh", "x3": "befgh", "x4": "cefgh", "x5": "abdefg", "x6": "bdefg",
    "x7": "befg", "x8": "cefg", "x9": "abfi", "x10": "bfi", "x11": "cfi", "x12": "defg", "x13": "efg",
    "x5np": "abefg",
}

#: The unknown input each augmenting group turns into a state.
UNKNOWN_INPUTS = {"g": "f_fric_c", "h": "f_fric_cw", "i": "tau"}

#: Which model group a sensor channel needs (the paper's exclusion rule: a sensor of a phenomenon
#: the model neglects is not offered).
CHANNEL_NEEDS = {
    "f_support": "e", "f_rope_cabin": "e", "a_cabin": "e", "z_cabin": "e",
    "alpha": "f", "phi": "f", "i_q": "b or c", "v_q": "b or c", "i_d": "b", "v_d": "b",
}


class ModelError(ValueError):
    """A model that cannot be built (bad groups) or a sensor set that does not apply to it."""


def _parse_groups(groups: str | Iterable[str]) -> frozenset[str]:
    gs = frozenset(groups.replace(",", "") if isinstance(groups, str) else groups)
    unknown = gs - set(GROUPS)
    if unknown:
        raise ModelError(f"unknown model group(s) {sorted(unknown)}; groups are {', '.join(GROUPS)}")
    if "f" not in gs:
        raise ModelError("every model needs group f (pulley rotation)")
    if {"b", "c"} <= gs:
        raise ModelError("groups b (machine 1) and c (machine 2) exclude each other")
    if "d" in gs and "e" not in gs:
        raise ModelError("group d (pulley vibration) needs group e (vertical dynamics)")
    if "a" in gs and not gs & {"b", "c"}:
        raise ModelError("group a (control) needs a machine model, group b or c")
    if "a" in gs and "c" in gs:
        raise ModelError("group a (control) with group c is not supported: the d-axis PI needs i_d (group b)")
    if "i" in gs and not gs & {"b", "c"}:
        raise ModelError("group i (torque as unknown input) needs a machine model, group b or c")
    return gs


def config_for(groups: frozenset[str], name: str) -> LiftModelConfig:
    """The equations' build switches for a set of groups."""
    motor: Literal["dq", "q", "torque-input"] = "dq" if "b" in groups else "q" if "c" in groups else "torque-input"
    return LiftModelConfig(
        name=name, lateral=False, vertical="e" in groups, cabin_friction="input",
        cw_friction="input", machine_set="vertical" if "d" in groups else "rigid", motor=motor,
        controller="a" in groups, torque_input="i" in groups)


def augment(model: SymbolicModel, inputs: Iterable[str], name: str | None = None) -> SymbolicModel:
    """Unknown-input augmentation (eq. 2-3): the named inputs become random-walk states.

    x_aug = [x; u_unknown], f_aug = [f(x, u); 0], so A* = [[df/dx, df/du], [0, 0]].
    """
    inputs = list(inputs)
    missing = [u for u in inputs if u not in model.input_names]
    if missing:
        raise ModelError(f"model {model.name} has no input(s) {missing} to augment")
    new_states = [sp.Symbol(f"x_{u}", real=True) for u in inputs]
    subs = {model.inputs[model.input_names.index(u)]: s for u, s in zip(inputs, new_states)}
    keep = [i for i, n in enumerate(model.input_names) if n not in inputs]

    def sub(e):
        return sp.sympify(e).xreplace(subs)

    return SymbolicModel(
        name=name or model.name,
        state_names=model.state_names + inputs,
        states=model.states + new_states,
        input_names=[model.input_names[i] for i in keep],
        inputs=[model.inputs[i] for i in keep],
        param_names=model.param_names,
        params=model.params,
        f=[sub(e) for e in model.f] + [sp.Integer(0)] * len(inputs),
        output_names=model.output_names,
        outputs=[sub(e) for e in model.outputs],
        dx=model.dx + [sp.Symbol(f"dx_{u}", real=True) for u in inputs],
        stored_energy=sub(model.stored_energy),
        input_power=sub(model.input_power),
        loss_power=sub(model.loss_power),
        meta={**model.meta, "augmented": inputs},
    )


@dataclass(frozen=True)
class SensorRows:
    """How a sensor set maps onto a model: measured channels (rows of h) and channels used as inputs."""

    sensor_set: str
    channels: tuple[str, ...]  # measured, in h-row order
    rows: np.ndarray  # indices into the model's outputs
    input_channels: tuple[str, ...]  # log channels the model takes as inputs (voltages without group a)


@dataclass(frozen=True)
class Model:
    """An estimation model: names, groups and the compiled f, df/dx, h, dh/dx and EKF kernel."""

    name: str
    groups: frozenset[str]
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    unknown_inputs: tuple[str, ...]
    param_names: tuple[str, ...]
    config: LiftModelConfig
    _module: ModuleType = field(repr=False, compare=False)

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def module(self) -> ModuleType:
        return self._module

    def index(self, state: str) -> int:
        return self.state_names.index(state)

    def describe(self) -> str:
        return f"{self.name} (groups {','.join(sorted(self.groups))}, {self.n_states} states)"

    # --- sensors -----------------------------------------------------------------------------------
    def sensor_rows(self, sensor_set: str) -> SensorRows:
        """Rows of h for a sensor set; raises :class:`ModelError` naming the missing group."""
        if sensor_set not in SENSOR_SETS:
            raise ModelError(f"unknown sensor set {sensor_set!r}; choose y1..y18")
        channels: list[str] = []
        inputs: list[str] = []
        for g in SENSOR_SETS[sensor_set]:
            for ch in SENSOR_GROUPS[g]:
                if ch in channels or ch in inputs:
                    continue
                need = CHANNEL_NEEDS[ch]
                if ch in self.input_names:
                    inputs.append(ch)
                elif ch in self.output_names and (need != "e" or "e" in self.groups):
                    channels.append(ch)
                else:
                    raise ModelError(
                        f"sensor set {sensor_set} reads {ch} (sensor group {g}), which needs model "
                        f"group {need} ({GROUPS[need[0]] if len(need) == 1 else 'a machine model'}); "
                        f"model {self.describe()} does not have it")
        if not channels:
            raise ModelError(f"sensor set {sensor_set} leaves model {self.name} nothing to measure")
        voltages = [v for v in ("v_q", "v_d") if v in self.input_names and v not in inputs]
        if voltages:
            raise ModelError(
                f"model {self.describe()} takes the drive voltages {', '.join(voltages)} as inputs "
                f"(it has no group a, control), which needs group a or the machine sensors G/H; "
                f"sensor set {sensor_set} does not read them")
        rows = np.array([self.output_names.index(c) for c in channels], dtype=np.int64)
        return SensorRows(sensor_set, tuple(channels), rows, tuple(inputs))

    def applies(self, sensor_set: str) -> bool:
        try:
            self.sensor_rows(sensor_set)
        except ModelError:
            return False
        return True

    # --- numerics (plain numpy interface over the compiled functions) -------------------------------
    def _args(self, x, u, p, tables):
        FT, MT = tables if tables is not None else _NO_RAILS
        return (0.0, np.asarray(x, float), np.asarray(u, float), np.asarray(p, float), FT, MT)

    def f(self, x, u, p, tables=None) -> np.ndarray:
        out = np.empty(self.n_states)
        self._module.rhs(*self._args(x, u, p, tables), out)
        return out

    def A(self, x, u, p, tables=None) -> np.ndarray:
        out = np.empty((self.n_states, self.n_states))
        self._module.jac(*self._args(x, u, p, tables), out)
        return out

    def h(self, x, u, p, sensor_set: str | None = None, tables=None) -> np.ndarray:
        out = np.empty(len(self.output_names))
        self._module.hx(*self._args(x, u, p, tables), out)
        return out if sensor_set is None else out[self.sensor_rows(sensor_set).rows]

    def H(self, x, u, p, sensor_set: str | None = None, tables=None) -> np.ndarray:
        out = np.empty((len(self.output_names), self.n_states))
        self._module.hjac(*self._args(x, u, p, tables), out)
        return out if sensor_set is None else out[self.sensor_rows(sensor_set).rows]

    def parameters(self, values: dict[str, float]) -> np.ndarray:
        """The parameter vector from a name -> value map (``liftcore.physics.twin.parameter_values``)."""
        missing = [n for n in self.param_names if n not in values]
        if missing:
            raise ModelError(f"no value for parameter(s) {missing} of model {self.name}")
        return np.array([values[n] for n in self.param_names], dtype=np.float64)


_NO_RAILS = (np.zeros((0, 7)), np.zeros((4, 5)))


def symbolic_model(groups: str | Iterable[str], name: str | None = None) -> SymbolicModel:
    """The symbolic model of a group set (before compilation), augmented with its unknown inputs."""
    gs = _parse_groups(groups)
    label = name or "".join(sorted(gs))
    base = lift_model(config_for(gs, label))
    unknown = [UNKNOWN_INPUTS[g] for g in "ghi" if g in gs]
    return augment(base, unknown, name=label)


_BUILT: dict[tuple[str, frozenset[str]], Model] = {}
# the generated code depends on these transformations too (not on the rest of this module)
_TRANSFORM_SOURCE = "".join(inspect.getsource(f) for f in (config_for, augment, symbolic_model))


def build_model(groups: str | Iterable[str], name: str | None = None) -> Model:
    """Build (or fetch from cache) the model of a set of groups, e.g. ``build_model("abefg")``.

    ``groups`` may also name a catalogue entry: ``build_model("x5np")``.
    """
    if isinstance(groups, str) and groups in CATALOGUE:
        name, groups = name or groups, CATALOGUE[groups]
    gs = _parse_groups(groups)
    label = name or "".join(sorted(gs))
    key = (label, gs)
    if key in _BUILT:
        return _BUILT[key]
    tag = "model-" + "".join(sorted(gs))
    module = codegen.compiled(tag, lambda: symbolic_model(gs, label), with_jacobian=True, estimation=True,
                              key_extra=_TRANSFORM_SOURCE, kernels=kernel_source())
    model = Model(
        name=label, groups=gs, state_names=tuple(module.STATE_NAMES),
        input_names=tuple(module.INPUT_NAMES), output_names=tuple(module.OUTPUT_NAMES),
        unknown_inputs=tuple(UNKNOWN_INPUTS[g] for g in "ghi" if g in gs),
        param_names=tuple(module.PARAM_NAMES), config=config_for(gs, label), _module=module)
    _BUILT[key] = model
    return model


def catalogue() -> dict[str, Model]:
    """Every catalogue model, built."""
    return {name: build_model(name) for name in CATALOGUE}
