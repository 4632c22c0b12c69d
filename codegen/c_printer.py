"""C99 expression printers for the generated controllers: float32 and float64.

Derived from SymPy's :class:`~sympy.printing.c.C99CodePrinter` through its type table and
``_print_X`` methods. What changes against the stock printer:

- symbols print as the C access the context gives them (``in->theta``, ``st->z``, ``p->c3``,
  or a local name); an unknown symbol is an error, never a silent name;
- ``Abs``, ``Min``, ``Max`` and ``sign`` call small static inline helpers of the generated file
  (``<prefix>_abs`` ...) instead of ``<math.h>`` functions, so the drop needs no libm;
- integer powers are repeated products (no ``pow``), negative powers are refused (the step has
  no division; divisions live in coefficients computed at generation time);
- numbers carry the literal suffix of the type (``2.0f`` for float32), so float32 code never
  promotes to double;
- ``Piecewise`` prints as a one-line conditional expression.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import sympy as sp
from sympy.codegen.ast import float32, float64, real
from sympy.printing.c import C99CodePrinter

NUMERIC_TYPES = {"float32": ("float", float32), "float64": ("double", float64)}


def c_float_literal(value: float, numeric: str) -> str:
    """The shortest literal that reads back as exactly this value in the target type."""
    v = float(value)
    if not np.isfinite(v):
        raise ValueError(f"value {v!r} cannot be written as a C literal: expected a finite number")
    if numeric == "float32":
        f = np.float32(v)
        if not np.isfinite(f):
            raise ValueError(f"value {v!r} overflows float32")
        text = np.format_float_positional(f, unique=True, trim="0") if abs(f) >= 1e-4 and abs(
            f) < 1e7 or f == 0 else np.format_float_scientific(f, unique=True, trim="0")
        suffix = "f"
    else:
        text = repr(v)
        suffix = ""
    if text.endswith("."):
        text += "0"
    if not any(c in text for c in ".eEn"):
        text += ".0"
    return text + suffix


class ControllerPrinter(C99CodePrinter):
    """Prints step expressions for one numeric type with a fixed symbol -> C text map."""

    def __init__(self, numeric: str, symbols: Mapping[str, str], helper_prefix: str):
        if numeric not in NUMERIC_TYPES:
            raise ValueError(f"numeric '{numeric}': expected one of {', '.join(NUMERIC_TYPES)}")
        ctype, ast_type = NUMERIC_TYPES[numeric]
        super().__init__({"type_aliases": {real: ast_type}})
        self.numeric = numeric
        self.ctype = ctype
        self.symbol_map = dict(symbols)
        self.helper = helper_prefix

    # -- atoms --------------------------------------------------------------------------
    def _print_Symbol(self, expr):
        try:
            return self.symbol_map[expr.name]
        except KeyError:
            raise ValueError(f"symbol '{expr.name}' has no C binding") from None

    def _print_Integer(self, expr):
        return c_float_literal(int(expr), self.numeric)

    def _print_Float(self, expr):
        return c_float_literal(float(expr), self.numeric)

    def _print_Rational(self, expr):
        raise ValueError(f"rational {expr} in a step expression: it belongs in a coefficient")

    def _print_BooleanTrue(self, expr):
        return "true"

    def _print_BooleanFalse(self, expr):
        return "false"

    # -- functions ----------------------------------------------------------------------
    def _print_Abs(self, expr):
        return f"{self.helper}_abs({self._print(expr.args[0])})"

    def _print_Mul(self, expr):
        signs = [a for a in expr.args if isinstance(a, sp.sign)]
        if len(signs) == 1:  # y * sign(x): a selection, no multiplication
            rest = sp.Mul(*[a for a in expr.args if a is not signs[0]])
            return f"{self.helper}_mulsgn({self._print(rest)}, {self._print(signs[0].args[0])})"
        return super()._print_Mul(expr)

    def _print_sign(self, expr):
        return f"{self.helper}_sgn({self._print(expr.args[0])})"

    def _nested(self, name: str, args) -> str:
        args = sorted(args, key=sp.default_sort_key)
        text = self._print(args[0])
        for a in args[1:]:
            text = f"{self.helper}_{name}({text}, {self._print(a)})"
        return text

    def _print_Min(self, expr):
        return self._nested("min", expr.args)

    def _print_Max(self, expr):
        return self._nested("max", expr.args)

    def _print_Pow(self, expr):
        base, exp = expr.as_base_exp()
        if exp.is_Integer and 2 <= int(exp) <= 4:
            b = self.parenthesize(base, sp.printing.precedence.PRECEDENCE["Mul"])
            return "*".join([b] * int(exp))
        raise ValueError(f"power {expr} in a step expression: expected an integer exponent 2..4")

    def _print_Piecewise(self, expr):
        if expr.args[-1].cond != sp.true:
            raise ValueError(f"Piecewise without a default branch: {expr}")
        text = self._print(expr.args[-1].expr)
        for e, c in reversed(expr.args[:-1]):
            text = f"(({self._print(c)}) ? ({self._print(e)}) : ({text}))"
        return text

    def _print_Not(self, expr):
        return f"(!{self.parenthesize(expr.args[0], 100)})"


class Float32Printer(ControllerPrinter):
    """float: literals with f, no double anywhere."""

    def __init__(self, symbols: Mapping[str, str], helper_prefix: str):
        super().__init__("float32", symbols, helper_prefix)


class Float64Printer(ControllerPrinter):
    def __init__(self, symbols: Mapping[str, str], helper_prefix: str):
        super().__init__("float64", symbols, helper_prefix)


PRINTERS = {"float32": Float32Printer, "float64": Float64Printer}
