"""C99 expression printer of the floating-point back ends (``codegen.backends.floating``).

Derived from SymPy's :class:`~sympy.printing.c.C99CodePrinter` through its type table and
``_print_X`` methods; the back end gives the type and the literal format. What changes
against the stock printer:

- symbols print as the C access the context gives them (``in->theta``, ``st->z``, ``p->c3``,
  or a local name); an unknown symbol is an error, never a silent name;
- ``Abs``, ``Min``, ``Max`` and ``sign`` call small static inline helpers of the generated file
  (``<prefix>_abs`` ...) instead of ``<math.h>`` functions, so the drop needs no libm;
- integer powers are repeated products (no ``pow``), negative powers are refused (the step has
  no division; divisions live in coefficients computed at generation time);
- numbers are the back end's literals, with the suffix of the type (``2.0f`` for float32), so
  float32 code never promotes to double;
- ``Piecewise`` prints as a one-line conditional expression.
"""
from __future__ import annotations

from typing import Mapping

import sympy as sp
from sympy.codegen import ast
from sympy.printing.c import C99CodePrinter


class ControllerPrinter(C99CodePrinter):
    """Prints step expressions for one float back end with a fixed symbol -> C text map."""

    def __init__(self, backend, symbols: Mapping[str, str], helper_prefix: str):
        super().__init__({"type_aliases": {ast.real: getattr(ast, backend.sympy_type)}})
        self.literal = backend.literal
        self.ctype = backend.ctype
        self.symbol_map = dict(symbols)
        self.helper = helper_prefix

    # -- atoms --------------------------------------------------------------------------
    def _print_Symbol(self, expr):
        try:
            return self.symbol_map[expr.name]
        except KeyError:
            raise ValueError(f"symbol '{expr.name}' has no C binding") from None

    def _print_Integer(self, expr):
        return self.literal(int(expr))

    def _print_Float(self, expr):
        return self.literal(float(expr))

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

    # The symmetric clamp Min(Max(u, -L), L), when it prints as min(L, max(-L, u)), calls
    # <prefix>_clamp(u, L) instead: one test |u| > L in the common case, the two comparisons
    # only when it holds. The helper's comment in the template says why its value is that of
    # min(L, max(-L, u)) for every u and L; another nesting (the order of the printed
    # arguments) is printed as it is, since min and max are not symmetric in a NaN.
    clamp_helper = True

    def _clamp(self, expr):
        if not (self.clamp_helper and isinstance(expr, sp.Min) and len(expr.args) == 2):
            return None
        lim, inner = sorted(expr.args, key=sp.default_sort_key)
        if not (isinstance(inner, sp.Max) and len(inner.args) == 2):
            return None
        neg, u = sorted(inner.args, key=sp.default_sort_key)
        if sp.expand(neg + lim) != 0:
            return None
        return f"{self.helper}_clamp({self._print(u)}, {self._print(lim)})"

    def _print_Min(self, expr):
        clamp = self._clamp(expr)
        if clamp is not None:
            return clamp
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



class CommissioningPrinter(ControllerPrinter):
    """Prints the coefficient expressions of ``<c>_params_compute()`` (run at commissioning,
    not in the step): the same printer, in double, with divisions (rationals and negative
    integer powers) allowed."""

    clamp_helper = False  # the step's helpers are not in the parameters' file

    def _print_Rational(self, expr):
        return f"({self.literal(float(expr.p))} / {self.literal(float(expr.q))})"

    def _print_Pow(self, expr):
        base, exp = expr.as_base_exp()
        if exp.is_Integer and int(exp) < 0:
            return f"({self.literal(1.0)} / ({self._print(base ** (-exp))}))"
        if exp.is_Integer and int(exp) > 4:
            b = self.parenthesize(base, sp.printing.precedence.PRECEDENCE["Mul"])
            return "*".join([b] * int(exp))
        return super()._print_Pow(expr)
