"""The partial derivatives of a model, as C for ``fmi2GetDirectionalDerivative`` and as the
dependency lists of the FMU's ModelStructure.

Both come from the same symbolic Jacobians (sympy differentiation of :mod:`liftcore.physics.equations`),
so what the FMU declares (which unknown depends on which known) and what it computes agree by
construction:

* ``Jfx = df/dx``, ``Jfu = df/du``: the state derivatives against states and inputs;
* ``Yx = dy/dx``, ``Yu = dy/du``, ``Ydx = dy/d(dx)``: the outputs' partials. Some outputs are
  accelerations (they reference dx), so the total ``dy/dx = Yx + Ydx Jfx`` (and likewise for u)
  is formed in C from these, not expanded symbolically: that keeps the generated code the size of
  the Jacobians, not of their product.

The C function (``P = prefix``) is
``void P_jacobians(double t, const double *x, const double *u, const double *p, const double *FT,
const double *MT, double *Jfx, double *Jfu, double *Yx, double *Yu, double *Ydx)``, every matrix
dense and row-major, zeroed first (only structural nonzeros are written).
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
import sys
import tempfile
from dataclasses import dataclass

import numpy as np
import sympy as sp
from sympy.printing.c import C99CodePrinter

from liftcore.codegen import c_code as ccode
from liftcore.codegen import numba_code as codegen
from liftcore.codegen.symbolic import RailMu, RailOffset, SymbolicModel


class _Printer(ccode._CPrinter):
    """c_code's printer; powers it does not special-case go to sympy's C99 printer directly (its
    ``rational`` keyword is not accepted by every sympy version's C89 base)."""

    def _print_Pow(self, expr, rational=False):  # noqa: N802 (sympy's naming)
        base, e = expr.args
        if (e.is_Integer and 1 < abs(int(e)) <= 4) or e in (-1, sp.Rational(1, 2), sp.Rational(-1, 2)):
            return super()._print_Pow(expr)
        return C99CodePrinter._print_Pow(self, expr)


def _jacobian(rows: list[sp.Expr], cols: list[sp.Symbol]) -> list[list[sp.Expr]]:
    """d rows / d cols, differentiating only where the column's symbol occurs (sympy's
    Matrix.jacobian on the twin takes three times as long)."""
    out = []
    for e in rows:
        e = sp.sympify(e)
        fs = e.free_symbols
        out.append([e.diff(s) if s in fs else sp.Integer(0) for s in cols])
    return out


@dataclass(frozen=True)
class Structure:
    """The model's partial derivatives as C, and who depends on what (boolean patterns and sets)."""

    c_source: str
    deriv_x: np.ndarray  # (nx, nx): der(x_i) depends on x_j
    deriv_u: np.ndarray  # (nx, nu)
    out_x: np.ndarray  # (ny, nx), directly or through dx
    out_u: np.ndarray  # (ny, nu)
    deriv_reads: list[dict]  # per state derivative: {"params": [...], "fault_table": bool, "mu_rails": [...]}
    out_reads: list[dict]  # per output, including what its dx terms read

    def to_json(self) -> dict:
        return {"c_source": self.c_source, "deriv_x": self.deriv_x.tolist(), "deriv_u": self.deriv_u.tolist(),
                "out_x": self.out_x.tolist(), "out_u": self.out_u.tolist(),
                "deriv_reads": self.deriv_reads, "out_reads": self.out_reads}

    @classmethod
    def from_json(cls, d: dict, nx: int, nu: int, ny: int) -> "Structure":
        def arr(v, shape):
            return np.array(v, dtype=bool).reshape(shape)
        return cls(d["c_source"], arr(d["deriv_x"], (nx, nx)), arr(d["deriv_u"], (nx, nu)),
                   arr(d["out_x"], (ny, nx)), arr(d["out_u"], (ny, nu)), d["deriv_reads"], d["out_reads"])


def _reads(model: SymbolicModel, e) -> dict:
    """What an expression reads besides states and inputs: model parameters (indices), the fault
    table (any rail-offset term reads all of it: a row's rail is itself a parameter) and the mu
    rows of which rails."""
    index = {s: i for i, s in enumerate(model.params)}
    e = sp.sympify(e)
    return {"params": sorted(index[s] for s in e.free_symbols if s in index),
            "fault_table": bool(e.atoms(RailOffset)),
            "mu_rails": sorted({int(a.args[0]) for a in e.atoms(RailMu)})}


def _merge(*reads: dict) -> dict:
    return {"params": sorted(set().union(*(r["params"] for r in reads))),
            "fault_table": any(r["fault_table"] for r in reads),
            "mu_rails": sorted(set().union(*(r["mu_rails"] for r in reads)))}


def build_structure(model: SymbolicModel, prefix: str = "liftmon") -> Structure:
    """Differentiate, print the C of ``P_jacobians`` and collect the dependencies (uncached)."""
    nx, nu, ny = model.n_states, len(model.inputs), len(model.outputs)
    mats = {"Jfx": _jacobian(model.f, model.states), "Jfu": _jacobian(model.f, model.inputs),
            "Yx": _jacobian(model.outputs, model.states), "Yu": _jacobian(model.outputs, model.inputs),
            "Ydx": _jacobian(model.outputs, model.dx)}
    shapes = {"Jfx": (nx, nx), "Jfu": (nx, nu), "Yx": (ny, nx), "Yu": (ny, nu), "Ydx": (ny, nx)}
    pat = {k: np.array([[e != 0 for e in row] for row in m], dtype=bool).reshape(shapes[k]) for k, m in mats.items()}
    ydx = pat["Ydx"].astype(int)
    out_x = pat["Yx"] | ((ydx @ pat["Jfx"].astype(int)) > 0)
    out_u = pat["Yu"] | ((ydx @ pat["Jfu"].astype(int)) > 0)
    deriv_reads = [_reads(model, e) for e in model.f]
    out_reads = [_merge(_reads(model, e), *(deriv_reads[j] for j in np.flatnonzero(pat["Ydx"][i])))
                 for i, e in enumerate(model.outputs)]

    names: dict[str, str] = {}
    for kind, symbols in (("x", model.states), ("dx", model.dx), ("u", model.inputs), ("p", model.params)):
        for i, s in enumerate(symbols):
            names[s.name] = f"{kind}[{i}]"
    pr = _Printer(names, prefix)
    exprs, targets, zero = [], [], []
    for k, m in mats.items():
        cols = shapes[k][1]
        zero.append(f"    for (i = 0; i < {shapes[k][0] * cols}; ++i) {k}[i] = 0.0;")
        for i, row in enumerate(m):
            for j, e in enumerate(row):
                if e != 0:
                    exprs.append(e)
                    targets.append(f"{k}[{i * cols + j}]")
    source = "\n".join([
        "/* partial derivatives (liftcore.fmi.structure): Jfx = df/dx, Jfu = df/du, Yx = dy/dx, Yu = dy/du,",
        "   Ydx = dy/d(dx); dense, row-major */",
        f"void {prefix}_jacobians(double t, const double *x, const double *u, const double *p, const double *FT,",
        "        const double *MT, double *Jfx, double *Jfu, double *Yx, double *Yu, double *Ydx)",
        "{",
        "    int i;",
        "    (void)t; (void)x; (void)u; (void)p; (void)FT; (void)MT;",
        *zero,
        "    {",
        ccode._body(pr, exprs, targets, indent="        ") if exprs else "",
        "    }",
        "}",
        "",
    ])
    return Structure(source, pat["Jfx"], pat["Jfu"], out_x, out_u, deriv_reads, out_reads)


def structure(model: SymbolicModel, tag: str, prefix: str = "liftmon") -> Structure:
    """:func:`build_structure`, cached on disk by a hash of the equation sources (as the numba code
    is), of this module and of the C printer: differentiating the twin takes ~15 s."""
    h = hashlib.sha256()
    h.update(codegen.source_key(f"fmi-structure-{tag}-{prefix}").encode())
    for mod in (sys.modules[__name__], ccode):
        h.update(inspect.getsource(mod).encode())
    path = codegen.cache_dir().parent / "fmu" / f"structure-{tag}-{h.hexdigest()[:20]}.json"
    nx, nu, ny = model.n_states, len(model.inputs), len(model.outputs)
    if path.exists():
        try:
            return Structure.from_json(json.loads(path.read_text()), nx, nu, ny)
        except (ValueError, KeyError):
            pass  # a damaged cache entry is rebuilt
    st = build_structure(model, prefix)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(st.to_json(), fh)
    os.replace(tmp, path)  # atomic for concurrent exports
    return st
