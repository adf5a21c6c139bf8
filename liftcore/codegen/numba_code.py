"""Generate compiled (numba) code from a :class:`~liftcore.codegen.symbolic.SymbolicModel`.

The generated module has, for one model:

``rhs(t, x, u, p, FT, MT, dx)``          state derivatives f(x, u)
``jac(t, x, u, p, FT, MT, J)``           exact Jacobian df/dx (dense, row-major)
``outputs(t, x, u, p, FT, MT, dx, y)``   sensor and ground-truth outputs (may use dx)
``energy(t, x, u, p, FT, MT, e)``        stored energy, input power, loss power
``hx(t, x, u, p, FT, MT, y)``, ``hjac(t, x, u, p, FT, MT, H)``   (estimation models)
    outputs as explicit functions of (x, u) (derivatives substituted) and their Jacobian
``ekf_run(...)``, ``ekf_filter(...)``, ``rts_smooth(...)``   (estimation models) the whole-trip EKF and
    its fixed-interval smoother: kernels the caller hands in as source (``kernels`` of
    :func:`compiled`; the estimation package's templates, :mod:`liftcore.estimation.kernels`);
    its parts ``predict_state``, ``transition`` (F) and ``transition_transposed`` (F') take
    ``q = ekf_params(p)``, the parameters with every parameter-only subexpression of f, h and their
    Jacobians computed once (``rhs_q``, ``hx_q``, ``jac_nz``, ``hjac_nz`` use it; the last two give
    the Jacobians' structural nonzeros, listed in ``JAC_ROWS``/``JAC_COLS``, ``HJAC_ROWS``/...)
``simulate(x0, U, dt, n_sub, method, p, FT, MT, with_energy, X, Y, E)``
    (simulation models) fixed-step integration over a whole trip by AB2, the midpoint rule or
    RK4: inputs U sampled every dt (linear in between), n_sub internal steps per sample,
    states/outputs recorded at every sample; with_energy also integrates input and loss power
    with the method's own weights (for the energy balance). Its parts ``sim_rhs`` and
    ``sim_rhs_outputs`` take ``q = sim_params(p)`` (parameter-only subexpressions computed once).

``FT``/``MT`` are the rail fault and mu tables of :class:`liftcore.physics.rails.RailSet`. Generated
sources live in a cache directory keyed by a hash of the equations' source, so a change to the
equations regenerates them and numba's on-disk cache (``cache=True``) is reused otherwise.

The EKF's matrix products are vector code from :func:`row_combination`, unrolled over the
sparsity patterns of A = df/dx and H = dh/dx (numba does not vectorize 12 x 12 loops by itself).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

from liftcore.codegen.printing import SharedRules, cse
from liftcore.codegen.symbolic import SymbolicModel
from liftcore.codegen.templates import fill
from liftcore.files import atomic_write_text

_LIFTCORE = Path(__file__).resolve().parent.parent
# Everything the generated code is made from or calls: numba's on-disk cache checks only the file
# of the cached function itself, so a change to a callee (rails.py's kernels) must change the key.
# The estimation kernels' templates are appended to every estimation module (``kernels`` of compiled).
_SOURCES = ("codegen/symbolic.py", "physics/equations.py", "codegen/numba_code.py", "codegen/printing.py",
            "codegen/templates.py", "codegen/simulate_kernel.py.in", "physics/rails.py",
            "estimation/ekf_kernel.py.in", "estimation/rts_kernel.py.in")


def cache_dir() -> Path:
    """Where generated modules live: ``$LIFTMON_CACHE_DIR`` or ``~/.cache/liftmon``."""
    root = os.environ.get("LIFTMON_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "liftmon")
    path = Path(root) / "codegen"
    path.mkdir(parents=True, exist_ok=True)
    return path


@functools.cache
def _sources_digest() -> bytes:
    """Hash of the equation sources and sympy's version, read once per process."""
    h = hashlib.sha256()
    for name in _SOURCES:
        h.update((_LIFTCORE / name).read_bytes())
    h.update(sp.__version__.encode())
    return h.digest()


def source_key(tag: str) -> str:
    """Hash of the equation sources, sympy's version and the model tag."""
    return hashlib.sha256(_sources_digest() + tag.encode()).hexdigest()[:16]


class _NumbaPrinter(SharedRules, PythonCodePrinter):
    def __init__(self, names: dict[str, str]):
        super().__init__(names, settings={"standard": "python3"})


class _EKFPrinter(_NumbaPrinter):
    """For the EKF's functions: x**-2 .. x**-4 also as one division (instead of a power call)."""

    reciprocal_products = True


def _body(printer: _NumbaPrinter, exprs: list[sp.Expr], targets: list[str], indent: str = "    ") -> str:
    """CSE a list of expressions and print assignments ``target = expr``."""
    replacements, reduced = cse(exprs)
    lines = [f"{indent}{printer.doprint(sym)} = {printer.doprint(val)}" for sym, val in replacements]
    lines += [f"{indent}{t} = {printer.doprint(e)}" for t, e in zip(targets, reduced)]
    return "\n".join(lines) if lines else f"{indent}pass"


def row_combination(n_cols: int, rows, *, widths=None, scale: bool = False, identity: bool = False,
                    start: str | None = None, sign: int = 1):
    """A numba intrinsic computing, for every row i of ``out``,

        out[i, :w] = start[i, :w] + sign * s * sum(c[e] * B[l, :w] for l, e in rows[i])  (+ e_i)

    in <w x double> vector operations, w = ``widths[i]`` (default ``n_cols``): each output row is
    accumulated in registers and stored once. ``rows`` is fixed when the code is generated (per
    output row, a sequence of (l, e) pairs, e an index into c: an int for a 1-D c, a tuple for a
    2-D one), so a sparse product is unrolled over its pattern and a dense one over (i, l).
    Arguments: ``f(c, B, out)``, then ``base`` if ``start == "base"``, then ``s`` if ``scale``;
    ``start`` None is zero, "out" updates out in place; ``identity`` adds the unit row e_i.

    The sum is accumulated left to right, then scaled, then added (so: no reassociation and no
    fused multiply-add, bitwise the scalar loop in that order). B, out and base are C-contiguous
    2-D float64 arrays with at least n_cols columns and the rows the pattern uses (not checked at
    run time: the EKF allocates them); out must not overlap c, B or base.
    """
    from llvmlite import ir  # type: ignore[import-untyped]  # llvmlite ships no type information
    from numba import types
    from numba.core import cgutils
    from numba.core.errors import TypingError
    from numba.extending import intrinsic

    if start not in (None, "out", "base") or sign not in (1, -1) or (sign == -1 and start is None):
        raise ValueError(f"row_combination: start must be None, 'out' or 'base' and sign +-1 "
                         f"(-1 needs a start), got {start!r}, {sign!r}")
    rows = tuple(tuple((int(l), tuple(int(k) for k in e) if isinstance(e, tuple) else (int(e),))
                       for l, e in r) for r in rows)
    widths = tuple(int(w) for w in widths) if widths is not None else (n_cols,) * len(rows)
    if len(widths) != len(rows) or not all(1 <= w <= n_cols for w in widths):
        raise ValueError("row_combination: one width in 1..n_cols per row")
    c_ndims = {len(e) for r in rows for _, e in r} or {1}
    if len(c_ndims) != 1:
        raise ValueError("row_combination: every coefficient index must have the same length")
    c_ndim = c_ndims.pop()
    dbl = ir.DoubleType()
    i32 = ir.IntType(32)

    def vec(w):
        return ir.VectorType(dbl, w)

    arrays = ("c", "B", "out") + (("base",) if start == "base" else ())

    def check(*arrs):
        for name, arr in zip(arrays, arrs):
            ndim = c_ndim if name == "c" else 2
            if not (isinstance(arr, types.Array) and arr.dtype == types.float64 and arr.ndim == ndim):
                raise TypingError(f"row_combination: {name} must be a {ndim}-D float64 array, got {arr}")
            if name != "c" and arr.layout != "C":
                raise TypingError(f"row_combination: {name} must be C-contiguous, got layout {arr.layout!r}")

    def codegen(context, builder, sig, args):
        na = len(arrays)
        tys = sig.args[:na]
        c, B, out, *base = (context.make_array(t)(context, builder, a) for t, a in zip(tys, args[:na]))
        intp = context.get_value_type(types.intp)

        def row_ptr(k, ary, i, w):
            ptr = cgutils.get_item_pointer(context, builder, tys[k], ary, [intp(i), intp(0)])
            return builder.bitcast(ptr, vec(w).as_pointer())

        def splat(x, w):
            v = builder.insert_element(ir.Constant(vec(w), ir.Undefined), x, i32(0))
            return builder.shuffle_vector(v, ir.Constant(vec(w), ir.Undefined),
                                          ir.Constant(ir.VectorType(i32, w), [0] * w))

        def head(v, w):  # the first w lanes
            if w == n_cols:
                return v
            return builder.shuffle_vector(v, ir.Constant(vec(n_cols), ir.Undefined),
                                          ir.Constant(ir.VectorType(i32, w), list(range(w))))

        # every row of B the pattern uses, loaded before out is written
        b_rows = {l: builder.load(row_ptr(1, B, l, n_cols), align=8)
                  for l in sorted({l for r in rows for l, _ in r})}
        for i, (terms, w) in enumerate(zip(rows, widths)):
            acc = None
            for l, e in terms:
                ce = builder.load(cgutils.get_item_pointer(context, builder, tys[0], c, [intp(k) for k in e]))
                term = builder.fmul(splat(ce, w), head(b_rows[l], w))
                acc = term if acc is None else builder.fadd(acc, term)
            if acc is not None and scale:
                acc = builder.fmul(splat(args[-1], w), acc)
            if identity and i < w:
                unit = ir.Constant(vec(w), [1.0 if j == i else 0.0 for j in range(w)])
                acc = unit if acc is None else builder.fadd(acc, unit)
            if start is not None:
                if acc is None and start == "out":
                    continue
                first = builder.load(row_ptr(2, out, i, w) if start == "out" else row_ptr(3, base[0], i, w),
                                     align=8)
                if acc is not None:
                    acc = builder.fadd(first, acc) if sign == 1 else builder.fsub(first, acc)
                else:
                    acc = first
            elif acc is None:
                acc = ir.Constant(vec(w), [0.0] * w)
            builder.store(acc, row_ptr(2, out, i, w), align=8)
        return context.get_dummy_value()

    n_args = len(arrays) + int(scale)

    def typer(*args):
        check(*args[:len(arrays)])
        if scale and not isinstance(args[-1], types.Float):
            raise TypingError(f"row_combination: s must be a float, got {args[-1]}")
        return types.void(*args[:len(arrays)], *((types.float64,) if scale else ())), codegen

    # numba's intrinsic takes its arity from the signature (so the variants' signatures differ)
    combine: Callable[..., Any]
    if n_args == 3:
        def combine(typingctx, c, B, out):
            return typer(c, B, out)
    elif n_args == 4:
        def combine(typingctx, c, B, out, x):
            return typer(c, B, out, x)
    else:
        def combine(typingctx, c, B, out, x, y):
            return typer(c, B, out, x, y)
    return intrinsic(combine)




# forceinline on the EKF's parts: an njit call that is not inlined passes each array as a struct of
# fields, which costs more than the work in these small functions
def sparse_rows(rows, cols, n_rows: int) -> list[list[tuple[int, int]]]:
    """The pattern of a sparse matrix, given by its nonzeros' (rows, cols), as ``row_combination``
    rows: for each row i the (column, index of the nonzero) pairs."""
    out: list[list[tuple[int, int]]] = [[] for _ in range(n_rows)]
    for e, (i, j) in enumerate(zip(rows, cols)):
        out[int(i)].append((int(j), e))
    return out


def dense_rows(n: int, pattern=None) -> list[list[tuple[int, tuple[int, int]]]]:
    """``row_combination`` rows of a product C B with an n x n coefficient matrix C, skipping the
    entries where the boolean ``pattern`` (default: none) says C is structurally zero."""
    return [[(l, (i, l)) for l in range(n) if pattern is None or pattern[i][l]] for i in range(n)]


def transition_pattern(rows, cols, n: int) -> list[list[bool]]:
    """Where a polynomial in A (T4(A h), its powers, F) can be nonzero: the reflexive transitive
    closure of A's pattern (i reaches j through nonzeros of A)."""
    reach = [[i == j for j in range(n)] for i in range(n)]
    for i, j in zip(rows, cols):
        reach[int(i)][int(j)] = True
    for via in range(n):  # Warshall
        for i in range(n):
            if reach[i][via]:
                reach[i] = [r or v for r, v in zip(reach[i], reach[via])]
    return reach


_EKF_PRODUCTS = """
# the EKF's products as vector code, unrolled over their patterns (liftcore.codegen.numba_code.row_combination)
_EYE = np.eye(NX)
# I + s A' B: the Horner steps of T4(A h)'
_AT_STEP = row_combination(NX, sparse_rows(JAC_COLS, JAC_ROWS, NX), scale=True, identity=True)
# where F, T4(A h) and their powers can be nonzero
_FPAT = transition_pattern(JAC_ROWS, JAC_COLS, NX)
# F' B (the squarings), and F B with F read from F' (F P)
_MFT = row_combination(NX, [[(l, (i, l)) for l in range(NX) if _FPAT[l][i]] for i in range(NX)])
_FP = row_combination(NX, [[(l, (l, i)) for l in range(NX) if _FPAT[i][l]] for i in range(NX)])
# Q + T F' on and below the diagonal: row i of the lower triangle is i + 1 lanes
_FPFT = row_combination(NX, dense_rows(NX), widths=range(1, NX + 1), start="base")
# H P for every output
_HP = row_combination(NX, sparse_rows(HJAC_ROWS, HJAC_COLS, len(OUTPUT_NAMES)))
# P - W' W with the first m rows of W: one per number of measured channels
"""


def _ekf_products(n_outputs: int) -> str:
    """The EKF's products (``_EKF_PRODUCTS``) and ``_subtract_wtw(m, W, P)``, P -= W[:m]' W[:m]."""
    lines = [_EKF_PRODUCTS.strip("\n")]
    lines += [f"_WTW_{m} = row_combination(NX, [[(b, (b, i)) for b in range({m})] for i in range(NX)], "
              f'start="out", sign=-1)' for m in range(1, n_outputs + 1)]
    lines += ["", "", '@njit(cache=True, error_model="numpy", forceinline=True)', "def _subtract_wtw(m, W, P):",
              '    """P -= W[:m]\' W[:m]."""']
    for m in range(1, n_outputs + 1):
        lines += [f"    {'if' if m == 1 else 'elif'} m == {m}:", f"        _WTW_{m}(W, W, P)"]
    return "\n".join(lines + [""])


def _hoist_parameters(expr_lists, params):
    """Replace the maximal parameter-only subexpressions of the expressions by new symbols.

    Returns ({subexpression: symbol}, the expression lists rewritten). A product or sum keeps its
    other factors or terms and has its parameter-only ones grouped into one symbol, so that
    ``x / m`` becomes ``x * q`` with q = 1/m computed once.
    """
    pset = frozenset(params)
    found: dict[sp.Expr, sp.Symbol] = {}

    def name(e):
        if e not in found:
            found[e] = sp.Symbol(f"_q{len(found)}", real=True)
        return found[e]

    def fixed(e):
        return e.free_symbols <= pset

    def visit(e):
        if e.is_Atom:
            return e
        if fixed(e):
            return name(e) if e.free_symbols else e
        if e.is_Add or e.is_Mul:
            const = [a for a in e.args if fixed(a)]
            rest = [visit(a) for a in e.args if not fixed(a)]
            if len(const) > 1 or (const and not const[0].is_Atom):
                group = e.func(*const)
                const = [name(group) if group.free_symbols and not group.is_Atom else group]
            return e.func(*const, *rest)
        return e.func(*[visit(a) for a in e.args])

    rewritten = [[visit(sp.sympify(e)) for e in exprs] for exprs in expr_lists]
    return found, rewritten


def _function(pr: _NumbaPrinter, name: str, signature: str, doc: str, exprs, targets) -> str:
    """Source of ``name(signature)`` assigning the CSE'd ``exprs`` to ``targets``, inlined into its
    callers (an njit call passes every array as a struct of fields: costly at 8 calls a step)."""
    dec = '@njit(cache=True, error_model="numpy", forceinline=True)'
    return "\n".join([dec, f"def {name}({signature}):", f'    """{doc}"""', _body(pr, list(exprs), targets),
                      ""])


def _ekf_params(pr: _NumbaPrinter, derived: list, n_p: int) -> str:
    """``ekf_params(p)``: the EKF functions' q, p followed by the hoisted subexpressions."""
    lines = ['@njit(cache=True, error_model="numpy")', "def ekf_params(p):",
             '    """q of the EKF\'s functions: p, then the parameter-only subexpressions of f, h and their',
             '    Jacobians (``_hoist_parameters``), computed once per trip instead of at every step."""',
             "    q = np.empty(NQ)", f"    q[:{n_p}] = p"]
    if derived:
        lines.append(_body(pr, derived, [f"q[{n_p + k}]" for k in range(len(derived))]))
    return "\n".join(lines + ["    return q", ""])


def _simulation_functions(model: SymbolicModel, names: dict[str, str]) -> str:
    """``sim_params(p)``, ``sim_rhs`` and ``sim_rhs_outputs``: what ``simulate`` calls.

    As for the EKF, the parameter-only subexpressions are computed once per trip (into
    ``q = sim_params(p)``); ``sim_rhs_outputs`` gives f and the outputs, with the state derivatives
    substituted into the outputs, from one CSE, so a recorded sample costs little more than f.
    """
    subs = dict(zip(model.dx, model.f))
    h = [sp.sympify(e).xreplace(subs) for e in model.outputs]
    derived, (fq, hq) = _hoist_parameters([list(model.f), h], model.params)
    n_p = len(model.params)
    qnames = {**names, **{s.name: f"q[{i}]" for i, s in enumerate(model.params)},
              **{s.name: f"q[{n_p + k}]" for k, s in enumerate(derived.values())}}
    qpr = _EKFPrinter(qnames)
    dec = '@njit(cache=True, error_model="numpy")'
    lines = [f"SIM_NQ = {n_p + len(derived)}", "", "", dec, "def sim_params(p):",
             '    """q of sim_rhs and sim_rhs_outputs: p, then its parameter-only subexpressions."""',
             "    q = np.empty(SIM_NQ)", f"    q[:{n_p}] = p"]
    if derived:
        lines.append(_body(_NumbaPrinter(names), list(derived), [f"q[{n_p + k}]" for k in range(len(derived))]))
    lines += ["    return q", "", "", dec, "def sim_rhs(t, x, u, q, FT, MT, dx):",
              '    """f(x, u), q = sim_params(p)."""',
              _body(qpr, fq, [f"dx[{i}]" for i in range(model.n_states)]), "", "", dec,
              "def sim_rhs_outputs(t, x, u, q, FT, MT, dx, y):",
              '    """f(x, u) into dx and the outputs into y, q = sim_params(p)."""',
              _body(qpr, fq + hq, [f"dx[{i}]" for i in range(model.n_states)]
                    + [f"y[{i}]" for i in range(len(hq))]), ""]
    return "\n".join(lines)


def generate_source(model: SymbolicModel, with_jacobian: bool = True, estimation: bool = False,
                    kernels: str = "") -> str:
    """Python source of a numba module for ``model`` (see the module docstring); an estimation
    module ends with ``kernels``, the source of its filter and smoother."""
    if estimation and not kernels.strip():
        raise ValueError("an estimation module needs its kernels' source (liftcore.estimation.kernels)")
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
        f'"""Generated by liftcore.codegen.numba_code from model {model.name!r}. Do not edit."""',
        "import math",
        "import numpy as np",
        "from numba import njit",
        "from liftcore.physics.rails import rail_offset, rail_mu",
        *(["from liftcore.codegen.numba_code import dense_rows, row_combination, sparse_rows, transition_pattern"]
          if estimation else []),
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
        # a simulation module's f is sim_rhs; one copy of the body halves its compile time
        (_body(pr, list(model.f), [f"dx[{i}]" for i in range(model.n_states)]) if estimation
         else "    sim_rhs(t, x, u, sim_params(p), FT, MT, dx)"),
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
        hentries = [(i, j, hm[i, j]) for i in range(hm.rows) for j in range(hm.cols) if hm[i, j] != 0]
        jm = sp.Matrix(model.f).jacobian(sp.Matrix(model.states))
        jentries = [(i, j, jm[i, j]) for i in range(jm.rows) for j in range(jm.cols) if jm[i, j] != 0]
        # the EKF's own f, h and Jacobian nonzeros, with the parameter-only subexpressions hoisted
        # into q = ekf_params(p): no division by a parameter is left in the per-step code
        derived, (fq, jq, hq, hjq) = _hoist_parameters(
            [list(model.f), [e for _, _, e in jentries], h, [e for _, _, e in hentries]], model.params)
        n_p = len(model.params)
        qnames = {**names, **{s.name: f"q[{i}]" for i, s in enumerate(model.params)},
                  **{s.name: f"q[{n_p + k}]" for k, s in enumerate(derived.values())}}
        qpr = _EKFPrinter(qnames)
        parts += [
            dec,
            "def hx(t, x, u, p, FT, MT, y):",
            _body(pr, h, [f"y[{i}]" for i in range(len(h))]),
            "",
            dec,
            "def hjac(t, x, u, p, FT, MT, H):",
            "    H[:, :] = 0.0",
            _body(pr, [e for _, _, e in hentries], [f"H[{i}, {j}]" for i, j, _ in hentries]),
            "",
            "# structural nonzeros of df/dx and dh/dx (row-major), for the EKF's sparse products",
            f"NX = {model.n_states}",
            f"JAC_NNZ = {len(jentries)}",
            f"JAC_ROWS = np.array({[i for i, _, _ in jentries]!r}, dtype=np.int64)",
            f"JAC_COLS = np.array({[j for _, j, _ in jentries]!r}, dtype=np.int64)",
            f"HJAC_NNZ = {len(hentries)}",
            f"HJAC_ROWS = np.array({[i for i, _, _ in hentries]!r}, dtype=np.int64)",
            f"HJAC_COLS = np.array({[j for _, j, _ in hentries]!r}, dtype=np.int64)",
            f"NQ = {n_p + len(derived)}",
            "",
            _ekf_params(pr, list(derived), n_p),
            _function(qpr, "rhs_q", "t, x, u, q, FT, MT, dx", "f(x, u), q = ekf_params(p).",
                      fq, [f"dx[{i}]" for i in range(model.n_states)]),
            _function(qpr, "hx_q", "t, x, u, q, FT, MT, y", "h(x, u), q = ekf_params(p).",
                      hq, [f"y[{i}]" for i in range(len(h))]),
            _function(qpr, "jac_nz", "t, x, u, q, FT, MT, v", "df/dx at (JAC_ROWS, JAC_COLS), q = ekf_params(p).",
                      jq, [f"v[{k}]" for k in range(len(jentries))]),
            _function(qpr, "hjac_nz", "t, x, u, q, FT, MT, v",
                      "dh/dx at (HJAC_ROWS, HJAC_COLS), q = ekf_params(p).",
                      hjq, [f"v[{k}]" for k in range(len(hentries))]),
            _ekf_products(len(model.outputs)),
        ]
    if not estimation:
        parts += [_simulation_functions(model, names), fill("simulate_kernel.py.in")]
    if estimation:
        parts.append(kernels)
    return "\n".join(parts) + "\n"


_LOADED: dict[str, ModuleType] = {}


def compiled(tag: str, build, with_jacobian: bool = True, estimation: bool = False,
             key_extra: str = "", kernels: str = "") -> ModuleType:
    """Import (generating on first use) the compiled module of the model ``build()`` returns.

    ``tag`` identifies the model configuration; generated code is reused while the equation
    sources (and ``key_extra``: the source of any transformation ``build`` applies, and ``kernels``)
    are unchanged.
    """
    key = f"{tag}-{source_key(tag + str(with_jacobian) + str(estimation) + key_extra + kernels)}"
    if key in _LOADED:
        return _LOADED[key]
    modname = "liftmon_gen_" + key.replace("-", "_")
    path = cache_dir() / f"{modname}.py"
    if not path.exists():
        source = generate_source(build(), with_jacobian=with_jacobian, estimation=estimation, kernels=kernels)
        atomic_write_text(path, source)  # a concurrent process never imports a half-written module
    spec = importlib.util.spec_from_file_location(modname, path)
    assert spec is not None and spec.loader is not None  # a path ending in .py always has a spec and a loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[modname] = module
    spec.loader.exec_module(module)
    _LOADED[key] = module
    return module
