"""Generate compiled (numba) code from a :class:`~liftcore.symbolic.SymbolicModel`.

The generated module has, for one model:

``rhs(t, x, u, p, FT, MT, dx)``          state derivatives f(x, u)
``jac(t, x, u, p, FT, MT, J)``           exact Jacobian df/dx (dense, row-major)
``outputs(t, x, u, p, FT, MT, dx, y)``   sensor and ground-truth outputs (may use dx)
``energy(t, x, u, p, FT, MT, e)``        stored energy, input power, loss power
``hx(t, x, u, p, FT, MT, y)``, ``hjac(t, x, u, p, FT, MT, H)``   (estimation models)
    outputs as explicit functions of (x, u) (derivatives substituted) and their Jacobian
``ekf_run(...)``                          (estimation models) the whole-trip EKF, see ``_EKF``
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
            # parenthesised as a whole: the Mul printer treats a Pow as one factor (y/x**2)
            b = self.parenthesize(base, 100)
            return "(" + "*".join([b] * int(e)) + ")"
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


_EKF = '''
@njit(cache=True, error_model="numpy")
def predict_state(x, U, k, dt, n_sub, p, FT, MT, out, k1, k2, k3, k4, xt, ua):
    """RK4 over one sample interval [k, k+1] (inputs linear in between), as the twin integrates."""
    nx = x.shape[0]
    h = dt / n_sub
    for i in range(nx):
        out[i] = x[i]
    for s in range(n_sub):
        t0 = k * dt + s * h
        _input_at(U, k, s / n_sub, ua)
        rhs(t0, out, ua, p, FT, MT, k1)
        for i in range(nx):
            xt[i] = out[i] + 0.5 * h * k1[i]
        _input_at(U, k, (s + 0.5) / n_sub, ua)
        rhs(t0 + 0.5 * h, xt, ua, p, FT, MT, k2)
        for i in range(nx):
            xt[i] = out[i] + 0.5 * h * k2[i]
        rhs(t0 + 0.5 * h, xt, ua, p, FT, MT, k3)
        for i in range(nx):
            xt[i] = out[i] + h * k3[i]
        _input_at(U, k, (s + 1.0) / n_sub, ua)
        rhs(t0 + h, xt, ua, p, FT, MT, k4)
        for i in range(nx):
            out[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(cache=True, error_model="numpy")
def _matmul(A, B, out):
    n, m = A.shape
    q = B.shape[1]
    for i in range(n):
        for j in range(q):
            out[i, j] = 0.0
        for l in range(m):
            a = A[i, l]
            if a != 0.0:
                for j in range(q):
                    out[i, j] += a * B[l, j]


@njit(cache=True, error_model="numpy")
def transition(x, u, dt, n_sub, p, FT, MT, A, F, M, T):
    """F ~ expm(A dt) with A = df/dx(x, u): the 4th-order Taylor polynomial of expm(A h), h = dt/n_sub,
    raised to the n_sub-th power. This is exactly the transition matrix of the RK4 predictor for a
    linear model; for ||A h|| <= 1 it differs from expm(A h) by at most ||A h||^5 / 120 * e^||A h||.
    """
    n = x.shape[0]
    jac(0.0, x, u, p, FT, MT, A)
    h = dt / n_sub
    # Horner: M = I + Z/4; M = I + Z/3 M; M = I + Z/2 M; M = I + Z M, with Z = A h
    for i in range(n):
        for j in range(n):
            M[i, j] = A[i, j] * h / 4.0
        M[i, i] += 1.0
    for c in (3.0, 2.0, 1.0):
        _matmul(A, M, T)
        for i in range(n):
            for j in range(n):
                M[i, j] = T[i, j] * h / c
            M[i, i] += 1.0
    for i in range(n):
        for j in range(n):
            F[i, j] = M[i, j]
    for _ in range(n_sub - 1):
        _matmul(F, M, T)
        for i in range(n):
            for j in range(n):
                F[i, j] = T[i, j]


@njit(cache=True, error_model="numpy")
def ekf_run(x0, P0, U, Z, sel, Q, R, dt, n_sub, p, FT, MT, X, Pd, NU, NIS):
    """The EKF of the paper's Algorithm 1 over a whole trip.

    Sample 0 holds the initial estimate (x0, P0); each later sample k predicts from k-1 (RK4 on f,
    P = F P F' + Q with F from ``transition``) and updates with the measured outputs Z[k] of the
    output rows ``sel``: S = H P H' + R, K = P H' S^-1 through a Cholesky solve (never an
    inverse), x += K nu, and the Joseph form P = (I-KH) P (I-KH)' + K R K', kept symmetric.
    Records the posterior states X, diag(P) Pd, innovations NU and normalized innovation squared NIS.
    """
    nx = x0.shape[0]
    n = U.shape[0]
    m = sel.shape[0]
    ny = len(OUTPUT_NAMES)
    x = x0.copy()
    xp = np.empty(nx)
    P = P0.copy()
    A = np.empty((nx, nx))
    F = np.empty((nx, nx))
    M = np.empty((nx, nx))
    T = np.empty((nx, nx))
    k1 = np.empty(nx)
    k2 = np.empty(nx)
    k3 = np.empty(nx)
    k4 = np.empty(nx)
    xt = np.empty(nx)
    ua = np.empty(U.shape[1])
    yall = np.empty(ny)
    Hall = np.empty((ny, nx))
    H = np.empty((m, nx))
    PHt = np.empty((nx, m))
    S = np.empty((m, m))
    L = np.empty((m, m))
    K = np.empty((nx, m))
    W = np.empty((m, nx))
    nu = np.empty(m)
    w = np.empty(m)
    IKH = np.empty((nx, nx))
    for i in range(nx):
        X[0, i] = x[i]
        Pd[0, i] = P[i, i]
    for j in range(m):
        NU[0, j] = 0.0
    NIS[0] = 0.0
    for k in range(1, n):
        # --- predict
        _input_at(U, k - 1, 0.0, ua)
        transition(x, ua, dt, n_sub, p, FT, MT, A, F, M, T)
        predict_state(x, U, k - 1, dt, n_sub, p, FT, MT, xp, k1, k2, k3, k4, xt, ua)
        _matmul(F, P, T)
        for i in range(nx):
            for j in range(nx):
                acc = Q[i, j]
                for l in range(nx):
                    acc += T[i, l] * F[j, l]
                P[i, j] = acc
        # --- update
        t1 = k * dt
        hx(t1, xp, U[k], p, FT, MT, yall)
        hjac(t1, xp, U[k], p, FT, MT, Hall)
        for a in range(m):
            nu[a] = Z[k, a] - yall[sel[a]]
            for i in range(nx):
                H[a, i] = Hall[sel[a], i]
        for i in range(nx):
            for a in range(m):
                acc = 0.0
                for l in range(nx):
                    acc += P[i, l] * H[a, l]
                PHt[i, a] = acc
        for a in range(m):
            for b in range(m):
                acc = R[a, b]
                for l in range(nx):
                    acc += H[a, l] * PHt[l, b]
                S[a, b] = acc
        # Cholesky S = L L'
        for a in range(m):
            for b in range(a + 1):
                acc = S[a, b]
                for l in range(b):
                    acc -= L[a, l] * L[b, l]
                if a == b:
                    L[a, a] = math.sqrt(acc)
                else:
                    L[a, b] = acc / L[b, b]
            for b in range(a + 1, m):
                L[a, b] = 0.0
        # K' = S^-1 (P H')' : forward then backward substitution, column by column
        for i in range(nx):
            for a in range(m):
                acc = PHt[i, a]
                for l in range(a):
                    acc -= L[a, l] * W[l, i]
                W[a, i] = acc / L[a, a]
            for a in range(m - 1, -1, -1):
                acc = W[a, i]
                for l in range(a + 1, m):
                    acc -= L[l, a] * K[i, l]
                K[i, a] = acc / L[a, a]
        # NIS = nu' S^-1 nu = |L^-1 nu|^2
        nis = 0.0
        for a in range(m):
            acc = nu[a]
            for l in range(a):
                acc -= L[a, l] * w[l]
            w[a] = acc / L[a, a]
            nis += w[a] * w[a]
        for i in range(nx):
            acc = xp[i]
            for a in range(m):
                acc += K[i, a] * nu[a]
            x[i] = acc
        # Joseph form: P = (I - K H) P (I - K H)' + K R K'
        for i in range(nx):
            for j in range(nx):
                acc = 0.0
                for a in range(m):
                    acc -= K[i, a] * H[a, j]
                IKH[i, j] = acc
            IKH[i, i] += 1.0
        _matmul(IKH, P, T)
        for i in range(nx):
            for j in range(i + 1):
                acc = 0.0
                for l in range(nx):
                    acc += T[i, l] * IKH[j, l]
                for a in range(m):
                    kr = 0.0
                    for b in range(m):
                        kr += K[i, b] * R[b, a]
                    acc += kr * K[j, a]
                P[i, j] = acc
                P[j, i] = acc
        for i in range(nx):
            X[k, i] = x[i]
            Pd[k, i] = P[i, i]
        for a in range(m):
            NU[k, a] = nu[a]
        NIS[k] = nis
'''


def generate_source(model: SymbolicModel, with_jacobian: bool = True, estimation: bool = False) -> str:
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
    if estimation:
        subs = dict(zip(model.dx, model.f))
        h = [sp.sympify(e).xreplace(subs) for e in model.outputs]
        hm = sp.Matrix(h).jacobian(sp.Matrix(model.states))
        entries = [(i, j, hm[i, j]) for i in range(hm.rows) for j in range(hm.cols) if hm[i, j] != 0]
        parts += [
            dec,
            "def hx(t, x, u, p, FT, MT, y):",
            _body(pr, h, [f"y[{i}]" for i in range(len(h))]),
            "",
            dec,
            "def hjac(t, x, u, p, FT, MT, H):",
            "    H[:, :] = 0.0",
            _body(pr, [e for _, _, e in entries], [f"H[{i}, {j}]" for i, j, _ in entries]),
            "",
        ]
    parts.append(_SIMULATE)
    if estimation:
        parts.append(_EKF)
    return "\n".join(parts) + "\n"


_LOADED: dict[str, ModuleType] = {}


def compiled(tag: str, build, with_jacobian: bool = True, estimation: bool = False,
             key_extra: str = "") -> ModuleType:
    """Import (generating on first use) the compiled module of the model ``build()`` returns.

    ``tag`` identifies the model configuration; generated code is reused while the equation
    sources (and ``key_extra``: the source of any transformation ``build`` applies) are unchanged.
    """
    key = f"{tag}-{source_key(tag + str(with_jacobian) + str(estimation) + key_extra)}"
    if key in _LOADED:
        return _LOADED[key]
    modname = "liftmon_gen_" + key.replace("-", "_")
    path = cache_dir() / f"{modname}.py"
    if not path.exists():
        source = generate_source(build(), with_jacobian=with_jacobian, estimation=estimation)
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
