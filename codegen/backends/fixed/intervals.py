"""Interval arithmetic: the value range of every signal, and of a SymPy expression over the
ranges of its symbols."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import sympy as sp


@dataclass(frozen=True)
class Interval:
    lo: float
    hi: float

    @property
    def mag(self) -> float:
        return max(abs(self.lo), abs(self.hi))

    def __add__(self, o: "Interval") -> "Interval":
        return Interval(self.lo + o.lo, self.hi + o.hi)

    def __neg__(self) -> "Interval":
        return Interval(-self.hi, -self.lo)

    def __mul__(self, o: "Interval") -> "Interval":
        p = [self.lo * o.lo, self.lo * o.hi, self.hi * o.lo, self.hi * o.hi]
        p = [0.0 if v != v else v for v in p]  # 0 * inf: 0 (an unbounded factor times zero)
        return Interval(min(p), max(p))

    def hull(self, o: "Interval") -> "Interval":
        return Interval(min(self.lo, o.lo), max(self.hi, o.hi))

    def abs(self) -> "Interval":
        if self.lo >= 0:
            return self
        if self.hi <= 0:
            return -self
        return Interval(0.0, self.mag)

    def scaled(self, factor: float) -> "Interval":
        return Interval(self.lo * factor if self.lo < 0 else self.lo,
                        self.hi * factor if self.hi > 0 else self.hi)

    def contains(self, lo: float, hi: float, tol: float = 1e-12) -> bool:
        slack = tol * max(1.0, self.mag)
        return self.lo - slack <= lo and hi <= self.hi + slack


def interval_of(expr: sp.Basic, env: Mapping[str, Interval]) -> Interval | None:
    """Interval of a SymPy expression; None for a boolean."""
    if isinstance(expr, sp.logic.boolalg.Boolean) and not isinstance(expr, sp.Symbol):
        return None
    if isinstance(expr, sp.Symbol):
        return env.get(expr.name)
    if expr.is_Number:
        v = float(expr)
        return Interval(v, v)
    if expr.is_Add:
        out = Interval(0.0, 0.0)
        for a in expr.args:
            out = out + interval_of(a, env)
        return out
    if expr.is_Mul:
        out = Interval(1.0, 1.0)
        for a in expr.args:
            out = out * interval_of(a, env)
        return out
    if isinstance(expr, sp.Pow) and expr.exp.is_Integer and expr.exp > 0:
        out = Interval(1.0, 1.0)
        for _ in range(int(expr.exp)):
            out = out * interval_of(expr.base, env)
        return out
    if isinstance(expr, sp.Abs):
        return interval_of(expr.args[0], env).abs()
    if isinstance(expr, sp.sign):
        iv = interval_of(expr.args[0], env)
        return Interval(-1.0 if iv.lo < 0 else 0.0, 1.0 if iv.hi > 0 else 0.0)
    if isinstance(expr, (sp.Min, sp.Max)):
        ivs = [interval_of(a, env) for a in expr.args]
        pick = min if isinstance(expr, sp.Min) else max
        return Interval(pick(i.lo for i in ivs), pick(i.hi for i in ivs))
    if isinstance(expr, sp.Piecewise):
        out = None
        for e, _ in expr.args:
            iv = interval_of(e, env)
            out = iv if out is None else out.hull(iv)
        return out
    raise ValueError(f"no interval rule for {expr}")
