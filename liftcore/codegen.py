"""Generate compiled (numba) code from a :class:`~liftcore.symbolic.SymbolicModel`.

The generated module has, for one model:

``rhs(t, x, u, p, FT, MT, dx)``          state derivatives f(x, u)
``jac(t, x, u, p, FT, MT, J)``           exact Jacobian df/dx (dense, row-major)
``outputs(t, x, u, p, FT, MT, dx, y)``   sensor and ground-truth outputs (may use dx)
``energy(t, x, u, p, FT, MT, e)``        stored energy, input power, loss power
``simulate(x0, U, dt, n_sub, p, FT, MT, with_energy, X, Y, E)``
    fixed-step RK4 over a whole trip: inputs U sampled every dt (linear in between), n_sub
    internal steps per sample, states/outputs recorded at every sample; with_energy also
    integrates input and loss power with the same RK4 weights (for the energy balance).

``FT``/``MT`` are the rail fault and mu tables of :class:`liftcore.rails.RailSet`. Generated
sources live in a cache directory keyed by a hash of the equations' source, so a change to the
equations regenerates them and numba's on-disk cache (``cache=True``) is reused otherwise.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from types import ModuleType

import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

from .symbolic import RailMu, RailOffset, SymbolicModel

_HERE = Path(__file__).resolve().parent
_SOURCES = ("symbolic.py", "equations.py", "codegen.py")


def cache_dir() -> Path:
    """Where generated modules live: ``$LIFTMON_CACHE_DIR`` or ``~/.cache/liftmon``."""
    root = os.environ.get("LIFTMON_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "liftmon")
    path = Path(root) / "codegen"
    path.mkdir(parents=True, exist_ok=True)
    return path


def source_key(tag: str) -> str:
    """Hash of the equation sources, sympy's version and the model tag."""
    h = hashlib.sha256()
    for name in _SOURCES:
        h.update((_HERE / name).read_bytes())
    h.update(sp.__version__.encode())
    h.update(tag.encode())
    return h.hexdigest()[:16]


class _NumbaPrinter(PythonCodePrinter):
    def __init__(self, names: dict[str, str]):
        super().__init__({"standard": "python3"})
        self._names = names

    def _print_Symbol(self, expr):  # noqa: N802 (sympy's naming)
        return self._names.get(expr.name, expr.name)

    def _print_RailOffset(self, expr):  # noqa: N802
        rail, axis, der, h = expr.args
        return f"rail_offset(FT, {int(rail)}, {int(axis)}, {int(der)}, {self._print(h)})"

    def _print_RailMu(self, expr):  # noqa: N802
        rail, der, h = expr.args
        return f"rail_mu(MT, {int(rail)}, {int(der)}, {self._print(h)})"

    def _print_Pow(self, expr, rational=False):  # noqa: N802
        base, e = expr.args
        if e.is_Integer and 1 < int(e) <= 4:
            b = self.parenthesize(base, 100)
            return "*".join([b] * int(e))
        if e == -1:
            return f"1.0/{self.parenthesize(base, 100)}"
        return super()._print_Pow(expr, rational=rational)


def _body(printer: _NumbaPrinter, exprs: list[sp.Expr], targets: list[str], indent: str = "    ") -> str:
    """CSE a list of expressions and print assignments ``target = expr``."""
    replacements, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("c_"), order="none")
    lines = [f"{indent}{printer.doprint(sym)} = {printer.doprint(val)}" for sym, val in replacements]
    lines += [f"{indent}{t} = {printer.doprint(e)}" for t, e in zip(targets, reduced)]
    return "\n".join(lines) if lines else f"{indent}pass"


_SIMULATE = '''
@njit(cache=True, error_model="numpy")
def _input_at(U, k, a, out):
    for j in range(U.shape[1]):
        out[j] = U[k, j] + (U[k + 1, j] - U[k, j]) * a


@njit(cache=True, error_model="numpy")
def simulate(x0, U, dt, n_sub, p, FT, MT, with_energy, X, Y, E):
    nx = x0.shape[0]
    n = U.shape[0]
    x = x0.copy()
    xt = np.empty(nx)
    k1 = np.empty(nx)
    k2 = np.empty(nx)
    k3 = np.empty(nx)
    k4 = np.empty(nx)
    dx = np.empty(nx)
    ua = np.empty(U.shape[1])
    e1 = np.empty(3)
    e2 = np.empty(3)
    e3 = np.empty(3)
    e4 = np.empty(3)
    h = dt / n_sub
    e_in = 0.0
    e_loss = 0.0
    rhs(0.0, x, U[0], p, FT, MT, dx)
    outputs(0.0, x, U[0], p, FT, MT, dx, Y[0])
    X[0, :] = x
    if with_energy:
        energy(0.0, x, U[0], p, FT, MT, e1)
        E[0, 0] = e1[0]
        E[0, 1] = 0.0
        E[0, 2] = 0.0
    for k in range(n - 1):
        for s in range(n_sub):
            t0 = k * dt + s * h
            a0 = s / n_sub
            am = (s + 0.5) / n_sub
            a1 = (s + 1.0) / n_sub
            _input_at(U, k, a0, ua)
            rhs(t0, x, ua, p, FT, MT, k1)
            if with_energy:
                energy(t0, x, ua, p, FT, MT, e1)
            for i in range(nx):
                xt[i] = x[i] + 0.5 * h * k1[i]
            _input_at(U, k, am, ua)
            rhs(t0 + 0.5 * h, xt, ua, p, FT, MT, k2)
            if with_energy:
                energy(t0 + 0.5 * h, xt, ua, p, FT, MT, e2)
            for i in range(nx):
                xt[i] = x[i] + 0.5 * h * k2[i]
            rhs(t0 + 0.5 * h, xt, ua, p, FT, MT, k3)
            if with_energy:
                energy(t0 + 0.5 * h, xt, ua, p, FT, MT, e3)
            for i in range(nx):
                xt[i] = x[i] + h * k3[i]
            _input_at(U, k, a1, ua)
            rhs(t0 + h, xt, ua, p, FT, MT, k4)
            if with_energy:
                energy(t0 + h, xt, ua, p, FT, MT, e4)
                e_in += h / 6.0 * (e1[1] + 2.0 * e2[1] + 2.0 * e3[1] + e4[1])
                e_loss += h / 6.0 * (e1[2] + 2.0 * e2[2] + 2.0 * e3[2] + e4[2])
            for i in range(nx):
                x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        t1 = (k + 1) * dt
        rhs(t1, x, U[k + 1], p, FT, MT, dx)
        outputs(t1, x, U[k + 1], p, FT, MT, dx, Y[k + 1])
        X[k + 1, :] = x
        if with_energy:
            energy(t1, x, U[k + 1], p, FT, MT, e1)
            E[k + 1, 0] = e1[0]
            E[k + 1, 1] = e_in
            E[k + 1, 2] = e_loss
'''


def generate_source(model: SymbolicModel, with_jacobian: bool = True) -> str:
    """Python source of a numba module for ``model`` (see the module docstring)."""
    names: dict[str, str] = {}
    for i, s in enumerate(model.states):
        names[s.name] = f"x[{i}]"
    for i, s in enumerate(model.dx):
        names[s.name] = f"dx[{i}]"
    for i, s in enumerate(model.inputs):
        names[s.name] = f"u[{i}]"
    for i, s in enumerate(model.params):
        names[s.name] = f"p[{i}]"
    pr = _NumbaPrinter(names)
    dec = '@njit(cache=True, error_model="numpy")'
    parts = [
        f'"""Generated by liftcore.codegen from model {model.name!r}. Do not edit."""',
        "import math",
        "import numpy as np",
        "from numba import njit",
        "from liftcore.rails import rail_offset, rail_mu",
        "",
        f"MODEL_NAME = {model.name!r}",
        f"STATE_NAMES = {tuple(model.state_names)!r}",
        f"INPUT_NAMES = {tuple(model.input_names)!r}",
        f"PARAM_NAMES = {tuple(n.removeprefix('p_') for n in (s.name for s in model.params))!r}",
        f"OUTPUT_NAMES = {tuple(model.output_names)!r}",
        f"HAS_JACOBIAN = {with_jacobian!r}",
        "",
        dec,
        "def rhs(t, x, u, p, FT, MT, dx):",
        _body(pr, list(model.f), [f"dx[{i}]" for i in range(model.n_states)]),
        "",
        dec,
        "def outputs(t, x, u, p, FT, MT, dx, y):",
        _body(pr, list(model.outputs), [f"y[{i}]" for i in range(len(model.outputs))]),
        "",
        dec,
        "def energy(t, x, u, p, FT, MT, e):",
        _body(pr, [model.stored_energy, model.input_power, model.loss_power], ["e[0]", "e[1]", "e[2]"]),
        "",
    ]
    if with_jacobian:
        jm = sp.Matrix(model.f).jacobian(sp.Matrix(model.states))
        entries = [(i, j, jm[i, j]) for i in range(jm.rows) for j in range(jm.cols) if jm[i, j] != 0]
        parts += [
            dec,
            "def jac(t, x, u, p, FT, MT, J):",
            "    J[:, :] = 0.0",
            _body(pr, [e for _, _, e in entries], [f"J[{i}, {j}]" for i, j, _ in entries]),
            "",
        ]
    parts.append(_SIMULATE)
    return "\n".join(parts) + "\n"


_LOADED: dict[str, ModuleType] = {}


def compiled(tag: str, build, with_jacobian: bool = True) -> ModuleType:
    """Import (generating on first use) the compiled module of the model ``build()`` returns.

    ``tag`` identifies the model configuration; generated code is reused while the equation
    sources are unchanged.
    """
    key = f"{tag}-{source_key(tag + str(with_jacobian))}"
    if key in _LOADED:
        return _LOADED[key]
    modname = "liftmon_gen_" + key.replace("-", "_")
    path = cache_dir() / f"{modname}.py"
    if not path.exists():
        source = generate_source(build(), with_jacobian=with_jacobian)
        # atomic: a concurrent process never imports a half-written module
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(source)
        os.replace(tmp, path)
    spec = importlib.util.spec_from_file_location(modname, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[modname] = module
    spec.loader.exec_module(module)
    _LOADED[key] = module
    return module
