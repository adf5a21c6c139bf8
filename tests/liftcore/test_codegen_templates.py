"""The generated code's fixed parts are template files, and the numba and C printers share the rules
that decide the order of floating-point operations."""

from pathlib import Path

import sympy as sp

import liftcore.codegen as codegen_pkg
from liftcore.codegen import c_code, numba_code
from liftcore.codegen.templates import fill

CODEGEN = Path(codegen_pkg.__file__).parent


def test_every_numba_template_is_part_of_the_code_cache_key():
    templates = {p.name for p in CODEGEN.glob("*.py.in")}
    assert "simulate_kernel.py.in" in templates
    keyed = {Path(s).name for s in numba_code._SOURCES}
    assert templates <= keyed
    assert all((CODEGEN.parent / s).is_file() for s in numba_code._SOURCES)


def test_the_c_rail_functions_take_the_prefix_everywhere():
    src = fill("rails.c.in", P="lm")
    assert "$" not in src and "{P}" not in src
    assert "double lm_rail_offset(const double *FT" in src and "double lm_rail_mu(const double *MT" in src
    assert "lm_FT_ROWS" in src and "lm_MT_COLS" in src and "lm_cos2_bell(" in src


def test_numba_and_c_print_powers_alike():
    x, y, z, w = sp.symbols("x y z w")
    names = {"x": "x[0]", "y": "x[1]", "z": "u[0]", "w": "p[2]"}
    exprs = [x**3 / y**2 + 1 / z, (x + y) ** 4 * w**-3, x**2 * y**-1, x**-4 - z**5]
    numba = numba_code._EKFPrinter(names)
    c = c_code._CPrinter(names, "liftmon")
    for e in exprs[:3]:
        assert numba.doprint(e) == c.doprint(e), e
    # a power outside the shared rules falls back to each language's own power
    assert "**" in numba.doprint(exprs[3]) and "pow(" in c.doprint(exprs[3])
    assert numba.doprint(x**-4).replace(" ", "") == c.doprint(x**-4).replace(" ", "") == "(1.0/(x[0]*x[0]*x[0]*x[0]))"
    # the simulation printer keeps x**-2 as a power (numba evaluates it as a reciprocal product)
    assert numba_code._NumbaPrinter(names).doprint(x**-2) == "x[0]**(-2)"
    assert numba_code._NumbaPrinter(names).doprint(x**2 / y) == "(x[0]*x[0])/x[1]"
