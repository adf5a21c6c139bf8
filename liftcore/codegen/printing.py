"""What the numba and the C printers share, so that the two codes round alike: the same
common-subexpression elimination, the same mapping of symbols to array slots, the same calls of the
rail functions, and the same printing of powers (small integer powers as products, negative ones as
reciprocals of the product), which decides the order of the floating-point operations.
"""

from __future__ import annotations

import sympy as sp


def cse(exprs: list[sp.Expr]) -> tuple[list[tuple[sp.Symbol, sp.Expr]], list[sp.Expr]]:
    """``sympy.cse`` with the arguments both generators use (numbered ``c_k``, no reordering)."""
    return sp.cse(exprs, symbols=sp.numbered_symbols("c_"), order="none")


def power_as_products(base: str, exponent: sp.Expr, reciprocal_products: bool) -> str | None:
    """``base**exponent`` for a small integer exponent as a product (``(b*b*b)``), -1 as ``1.0/b``
    and, with ``reciprocal_products``, -2..-4 as ``(1.0/(b*b))``; ``None`` for any other exponent.

    ``base`` is already parenthesized: the whole product is, too, because a Mul printer treats a
    Pow as one factor (``y/x**2``)."""
    if not exponent.is_Integer:
        return None
    n = int(exponent)
    if 1 < n <= 4:
        return "(" + "*".join([base] * n) + ")"
    if n == -1:
        return f"1.0/{base}"
    if reciprocal_products and -4 <= n <= -2:
        return "(1.0/(" + "*".join([base] * -n) + "))"
    return None


class SharedRules:
    """Mixin (placed before the sympy printer) with the rules above.

    ``names`` maps a symbol's name to its slot (``x[3]``); ``rail_prefix`` is put before the rail
    functions' names (the C code's ``liftmon_``); ``reciprocal_products`` as in
    :func:`power_as_products`.
    """

    reciprocal_products = False

    def __init__(self, names: dict[str, str], rail_prefix: str = "", settings: dict | None = None):
        super().__init__(settings or {})  # type: ignore[call-arg]  # a mixin: the next class is the sympy printer
        self._names = names
        self._rail_prefix = rail_prefix

    def _print_Symbol(self, expr):  # noqa: N802 (sympy's naming)
        return self._names.get(expr.name, expr.name)

    def _print_RailOffset(self, expr):  # noqa: N802
        rail, axis, der, h = expr.args
        return f"{self._rail_prefix}rail_offset(FT, {int(rail)}, {int(axis)}, {int(der)}, {self._print(h)})"

    def _print_RailMu(self, expr):  # noqa: N802
        rail, der, h = expr.args
        return f"{self._rail_prefix}rail_mu(MT, {int(rail)}, {int(der)}, {self._print(h)})"

    def _print_Pow(self, expr, **kwargs):  # noqa: N802
        base, e = expr.args
        out = power_as_products(self.parenthesize(base, 100), e, self.reciprocal_products)
        return out if out is not None else super()._print_Pow(expr, **kwargs)
