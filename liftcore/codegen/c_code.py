"""Generate C99 code from a :class:`~liftcore.codegen.symbolic.SymbolicModel` (for FMUs).

The same equations, the same common-subexpression elimination (``sympy.cse`` with the arguments
:mod:`liftcore.codegen.numba_code` uses) and the same printing of powers as the numba code, so the C functions
agree with the compiled simulator to rounding. The generated translation unit has, with
``P = prefix``:

``void P_rhs(double t, const double *x, const double *u, const double *p, const double *FT,
             const double *MT, double *dx)``
    state derivatives f(x, u)
``void P_outputs(double t, const double *x, const double *u, const double *p, const double *FT,
                 const double *MT, const double *dx, double *y)``
    the model's outputs (dx from ``P_rhs``: some outputs are accelerations)
``double P_rail_offset(const double *FT, int rail, int axis, int der, double h)``,
``double P_rail_mu(const double *MT, int rail, int der, double h)``
    :func:`liftcore.physics.rails.rail_offset` and :func:`liftcore.physics.rails.rail_mu`, ported line for line

``FT`` and ``MT`` are :meth:`liftcore.physics.rails.RailSet.tables` as row-major arrays of a size fixed
when the code is generated: ``P_FT_ROWS`` fault rows of 7 (unused rows have rail -1, which no
shoe reads, so they add nothing), and the 4 mu rows of ``P_MT_COLS`` columns. Use
:func:`pad_fault_table` to bring a RailSet's fault table to that size.

Sizes are macros (``P_NX``, ``P_NU``, ``P_NP``, ``P_NY``, ``P_FT_ROWS``, ``P_MT_COLS``), the
names of the array slots are listed in C comments; :class:`CModel` carries both on the Python side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sympy as sp
from sympy.printing.c import C99CodePrinter

from liftcore.codegen.symbolic import SymbolicModel

FAULT_COLUMNS = 7  # rail, axis, kind, h_start, h_end, magnitude, width (liftcore.physics.rails)
N_RAILS = 4


class _CPrinter(C99CodePrinter):
    """sympy's C99 printer with the model's symbols mapped to array slots and the rail functions.

    Powers are printed as :class:`liftcore.codegen.numba_code._NumbaPrinter` prints them and numba evaluates
    them (small integer powers as products, a negative one as a reciprocal of the product), so the
    two codes round alike.
    """

    def __init__(self, names: dict[str, str], prefix: str):
        super().__init__()
        self._names = names
        self._prefix = prefix

    def _print_Symbol(self, expr):  # noqa: N802 (sympy's naming)
        return self._names.get(expr.name, expr.name)

    def _print_RailOffset(self, expr):  # noqa: N802
        rail, axis, der, h = expr.args
        return f"{self._prefix}_rail_offset(FT, {int(rail)}, {int(axis)}, {int(der)}, {self._print(h)})"

    def _print_RailMu(self, expr):  # noqa: N802
        rail, der, h = expr.args
        return f"{self._prefix}_rail_mu(MT, {int(rail)}, {int(der)}, {self._print(h)})"

    def _print_Pow(self, expr, rational=False):  # noqa: N802
        base, e = expr.args
        b = self.parenthesize(base, 100)
        if e.is_Integer and 1 < int(e) <= 4:
            return "(" + "*".join([b] * int(e)) + ")"
        if e == -1:
            return f"1.0/{b}"
        if e.is_Integer and -4 <= int(e) <= -2:
            return "(1.0/(" + "*".join([b] * -int(e)) + "))"
        if e == sp.Rational(1, 2):
            return f"sqrt({self._print(base)})"
        if e == sp.Rational(-1, 2):
            return f"(1.0/sqrt({self._print(base)}))"
        return super()._print_Pow(expr, rational=rational)


def _body(printer: _CPrinter, exprs: list[sp.Expr], targets: list[str], indent: str = "    ") -> str:
    """CSE (as :mod:`liftcore.codegen.numba_code` does it) and print ``const double c = ...; target = ...;``."""
    replacements, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("c_"), order="none")
    lines = [f"{indent}const double {printer.doprint(s)} = {printer.doprint(v)};" for s, v in replacements]
    lines += [f"{indent}{t} = {printer.doprint(e)};" for t, e in zip(targets, reduced)]
    return "\n".join(lines)


# liftcore.physics.rails.rail_offset / rail_mu in C: same loops, same order of operations
_RAILS_C = r"""
static double {P}_cos2_bell(double u, int der)
{{
    /* cos^2(pi u / 2) on |u| < 1 (0 outside) and its first two derivatives in u */
    if (u <= -1.0 || u >= 1.0) return 0.0;
    const double a = 0.5 * M_PI;
    if (der == 0) {{
        const double c = cos(a * u);
        return c * c;
    }}
    if (der == 1) return -a * sin(2.0 * a * u);
    return -2.0 * a * a * cos(2.0 * a * u);
}}

double {P}_rail_offset(const double *FT, int rail, int axis, int der, double h)
{{
    /* deviation of a rail (der 0), its slope (1) or curvature (2); FT: {P}_FT_ROWS rows of 7 */
    double total = 0.0;
    for (int i = 0; i < {P}_FT_ROWS; ++i) {{
        const double *row = FT + 7 * i;
        if (row[0] != rail || row[1] != axis) continue;
        const double h0 = row[3], h1 = row[4], mag = row[5], w = row[6];
        if (h <= h0 - w || h >= h1 + w) continue;  /* outside its support, as in rails.py */
        double scale = 1.0;
        for (int k = 0; k < der; ++k) scale /= w;
        if (row[2] == 0.0) {{  /* bell: joint misalignment, bump */
            total += mag * scale * {P}_cos2_bell((h - h0) / w, der);
        }} else {{  /* plateau: narrowing */
            if (h < h0) total += mag * scale * {P}_cos2_bell((h - h0) / w, der);
            else if (h > h1) total += mag * scale * {P}_cos2_bell((h - h1) / w, der);
            else if (der == 0) total += mag;
        }}
    }}
    return total;
}}

double {P}_rail_mu(const double *MT, int rail, int der, double h)
{{
    /* mu_eq of a rail (der 0) or its height derivative (1); MT: 4 rows of {P}_MT_COLS */
    const double *row = MT + {P}_MT_COLS * rail;
    const double bottom = row[0], length = row[1], blend = row[3];
    const int n = (int)row[2];
    const double s = (h - bottom) / length;
    int k = (int)floor(s);
    if (k < 0) k = 0;
    if (k > n - 1) k = n - 1;
    double value = row[4 + k];
    double slope = 0.0;
    /* nearest joint below and above: blend between neighbouring segments inside +-blend */
    for (int j = k; j <= k + 1; ++j) {{
        if (j < 1 || j > n - 1) continue;
        const double hj = bottom + j * length;
        const double d = h - hj;
        if (-blend < d && d < blend) {{
            const double lo = row[4 + j - 1], hi = row[4 + j];
            const double x = 0.5 * (d / blend + 1.0);
            const double step = x * x * (3.0 - 2.0 * x);
            value = lo + (hi - lo) * step;
            slope = (hi - lo) * 6.0 * x * (1.0 - x) * 0.5 / blend;
        }}
    }}
    return der == 0 ? value : slope;
}}
"""


@dataclass(frozen=True)
class CModel:
    """Generated C source of one model and the layout of its arrays."""

    name: str
    prefix: str
    source: str
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    param_names: tuple[str, ...]  # without sympy's p_ prefix, in p's order
    output_names: tuple[str, ...]
    ft_rows: int
    mt_cols: int

    @property
    def n_states(self) -> int:
        return len(self.state_names)


def generate_c(model: SymbolicModel, *, ft_rows: int, mt_cols: int, prefix: str = "liftmon") -> CModel:
    """C99 source of ``model``'s rhs, outputs and rail functions (see the module docstring).

    ``ft_rows``: fault rows the code reads (faults beyond it cannot be set); ``mt_cols``: columns of
    the mu table, 4 + the most segments of any rail.
    """
    if ft_rows < 1 or mt_cols < 5:
        raise ValueError(f"need ft_rows >= 1 and mt_cols >= 5, got {ft_rows}, {mt_cols}")
    if not prefix.isidentifier():
        raise ValueError(f"prefix must be a C identifier, got {prefix!r}")
    names: dict[str, str] = {}
    for kind, symbols in (("x", model.states), ("dx", model.dx), ("u", model.inputs), ("p", model.params)):
        for i, s in enumerate(symbols):
            names[s.name] = f"{kind}[{i}]"
    pr = _CPrinter(names, prefix)
    P = prefix
    param_names = tuple(s.name.removeprefix("p_") for s in model.params)

    def listing(title, items):
        return [f"/* {title}: " + ", ".join(f"{i} {n}" for i, n in enumerate(items)) + " */"]

    parts = [
        f"/* Generated by liftcore.codegen.c_code from model {model.name!r}. Do not edit. */",
        "#define _USE_MATH_DEFINES",
        "#include <math.h>",
        "#ifndef M_PI",
        "#define M_PI 3.14159265358979323846",
        "#endif",
        "",
        f"#define {P}_NX {model.n_states}",
        f"#define {P}_NU {len(model.inputs)}",
        f"#define {P}_NP {len(model.params)}",
        f"#define {P}_NY {len(model.outputs)}",
        f"#define {P}_FT_ROWS {int(ft_rows)}",
        f"#define {P}_MT_COLS {int(mt_cols)}",
        *listing("states x", model.state_names),
        *listing("inputs u", model.input_names),
        *listing("parameters p", param_names),
        *listing("outputs y", model.output_names),
        _RAILS_C.format(P=P),
        f"void {P}_rhs(double t, const double *x, const double *u, const double *p, const double *FT,",
        "        const double *MT, double *dx)",
        "{",
        "    (void)t; (void)u; (void)FT; (void)MT;",
        _body(pr, list(model.f), [f"dx[{i}]" for i in range(model.n_states)]),
        "}",
        "",
        f"void {P}_outputs(double t, const double *x, const double *u, const double *p, const double *FT,",
        "        const double *MT, const double *dx, double *y)",
        "{",
        "    (void)t; (void)x; (void)u; (void)p; (void)FT; (void)MT; (void)dx;",
        _body(pr, list(model.outputs), [f"y[{i}]" for i in range(len(model.outputs))]),
        "}",
        "",
    ]
    return CModel(name=model.name, prefix=P, source="\n".join(parts), state_names=tuple(model.state_names),
                  input_names=tuple(model.input_names), param_names=param_names,
                  output_names=tuple(model.output_names), ft_rows=int(ft_rows), mt_cols=int(mt_cols))


def pad_fault_table(FT: np.ndarray, rows: int) -> np.ndarray:
    """A RailSet fault table padded to ``rows`` rows with unused rows (rail -1, width 1)."""
    FT = np.asarray(FT, dtype=np.float64).reshape(-1, FAULT_COLUMNS)
    if FT.shape[0] > rows:
        raise ValueError(f"{FT.shape[0]} rail faults do not fit a table of {rows} rows")
    out = np.zeros((rows, FAULT_COLUMNS))
    out[:, 0] = -1.0
    out[:, 6] = 1.0
    out[:FT.shape[0]] = FT
    return out


def pad_mu_table(MT: np.ndarray, cols: int) -> np.ndarray:
    """A RailSet mu table widened to ``cols`` columns (zeros: segments no rail has)."""
    MT = np.asarray(MT, dtype=np.float64)
    if MT.shape[0] != N_RAILS or MT.shape[1] > cols:
        raise ValueError(f"mu table of shape {MT.shape} does not fit ({N_RAILS}, {cols})")
    out = np.zeros((N_RAILS, cols))
    out[:, :MT.shape[1]] = MT
    return out
