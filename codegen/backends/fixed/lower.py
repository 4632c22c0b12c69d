"""Lowering of SymPy assignments to the integer program: the :class:`Lowering` class turns each
expression into nodes with intervals, Q formats, raw ranges and error bounds.

A sum of products is one 64-bit accumulator with one final rounding, its fractional bits
the result's + 32 so that the result is the accumulator's high word; every coefficient is
quantised with the fractional bits that put its product on the accumulator unshifted (see
``Lowering.sum``); a state update ``c*x + ...`` is computed as ``x + delta`` and only the final
32-bit addition saturates. The operations and their semantics are listed in
``codegen.backends.fixed.ir``.
"""
from __future__ import annotations

import hashlib
import math
from typing import Any, Callable, Mapping, Sequence

import sympy as sp

from codegen.backends.fixed.intervals import Interval
from codegen.backends.fixed.ir import Node
from codegen.backends.fixed.qformat import (INT32_MAX, INT32_MIN, MAX_FRAC, frac_for,
                                            frac_for16, quantise, raw_shift)

ACC_BITS = 63  # |accumulator| < 2^63 by construction (checked exactly per sum)
# A coefficient keeps at least this many significant bits (a relative error of 2^-18 = 4e-6,
# far below what any physical parameter is known to): a small term's coefficient is not cut
# to the accumulator's resolution, its product is rounded onto the accumulator instead.
COEF_BITS = 18
# A state update x + delta: delta is computed with up to this many more fractional bits than
# the state before it is rounded to the state's format.
DELTA_BITS = 8
# fixed.coefficient_bits 16: a product coefficient is the int16 that holds the 32-bit choice's
# upper 16 bits (its product lands on the accumulator with the helper's 2^16, unshifted),
# unless that leaves it fewer than this many significant bits (a small term): then it takes
# as many as an int16 holds and its product is rounded onto the accumulator.
COEF16_BITS = 14


def _number_text(n: sp.Number) -> str:
    if n.is_Integer:
        return str(int(n))
    if n.is_Rational:
        return f"{n.p}_{n.q}"
    return repr(float(n)).replace(".", "p").replace("-", "m").replace("+", "")


def coef_name(expr: sp.Expr) -> str:
    """The params field name of a coefficient derived from parameters: the parameter's own
    name, ``neg_<x>`` for -x, ``<x>_m1`` for x - 1, ``<x>_<y>`` for a product (a C
    identifier; a hash of the expression where it has no such form)."""
    if isinstance(expr, sp.Symbol):
        return expr.name
    if expr.could_extract_minus_sign():
        return "neg_" + coef_name(-expr)
    if expr.is_Add:
        num, rest = expr.as_coeff_Add()
        if num != 0 and not rest.is_Add:
            return f"{coef_name(rest)}_{'p' if num > 0 else 'm'}{_number_text(abs(num))}"
    if expr.is_Mul:
        num, rest = expr.as_coeff_Mul()
        if num != 1:
            return f"{coef_name(rest)}_x{_number_text(num)}"
        if all(isinstance(f, sp.Symbol) for f in expr.args):
            return "_".join(f.name for f in sorted(expr.args, key=sp.default_sort_key))
    return "k_" + hashlib.sha256(sp.srepr(expr).encode()).hexdigest()[:8]


def _rmul(a: Node, b: Node) -> tuple[int, int]:
    p = [a.rlo * b.rlo, a.rlo * b.rhi, a.rhi * b.rlo, a.rhi * b.rhi]
    return min(p), max(p)


class Lowering:
    """Turns SymPy assignments into nodes, with intervals, formats and error bounds.

    A parameter or literal is a free coefficient (op ``coef``) until an operation fixes its
    format: in a product its fractional bits are chosen so that the product lands on the
    sum's accumulator without a shift, in a comparison or a clamp it takes the other
    operand's format. Each (parameter, format) pair becomes one field of the parameter
    struct, so the step never shifts a parameter at run time.
    """

    def __init__(self, params: Mapping[str, float], margin: float, prefix: str,
                 shared: dict[tuple, "Node"],
                 exprs: dict[str, sp.Expr] | None = None,
                 span: Callable[[sp.Expr], Interval] | None = None, coef_bits: int = 32):
        self.params = params
        self.coef_bits = coef_bits  # significant bits of a product coefficient: 32 or 16
        # every named coefficient's expression in the parameters (and hoisted coefficients),
        # shared like ``shared``; ``span``: its range over the box of commissioning ranges
        # (its nominal value when no parameter is tuned)
        self.exprs = {} if exprs is None else exprs
        self.span = span
        self.coef_exprs: dict[str, sp.Expr] = {}
        self.margin = margin
        self.nodes: list[Node] = []
        self.memo: dict[Any, str] = {}
        self.symbols: dict[str, str] = {}
        self.prefix = prefix
        self.by_id: dict[str, Node] = {}
        self.shared = shared  # named (param, frac) nodes, shared by the step and the reset
        self.delta_fracs: dict[str, int] = {}  # state update x + delta: the delta's frac

    def add(self, node: Node) -> str:
        self.nodes.append(node)
        self.by_id[node.id] = node
        return node.id

    def new_id(self) -> str:
        return f"{self.prefix}{len(self.nodes)}"

    def n(self, nid: str) -> Node:
        return self.by_id[nid]

    # -- coefficients -------------------------------------------------------------------
    def coef(self, value: float, name: str = "", expr: sp.Expr | None = None) -> str:
        """A free coefficient; ``expr``: what it is in the parameters (a coefficient derived
        from a parameter gets a field name from it, never a literal)."""
        if expr is None:
            expr = sp.Symbol(name, real=True) if name else sp.Float(value)
        if not name and expr.free_symbols:
            name = coef_name(expr)
        if name:
            self.exprs.setdefault(name, expr)
        key = ("coef", name, value)
        if key not in self.memo:
            self.memo[key] = self.add(Node(self.new_id(), "coef", None, Interval(value, value),
                                           name=name))
            self.coef_exprs[self.memo[key]] = expr
        return self.memo[key]

    def coef_expr(self, c: str) -> sp.Expr:
        return self.coef_exprs[c]

    def coef_span(self, c: str) -> Interval:
        """Range of free coefficient ``c`` over the box of commissioning ranges."""
        nc = self.n(c)
        if not nc.name or self.span is None:
            return nc.iv
        span = self.span(self.exprs[nc.name])
        return nc.iv if span.lo == span.hi else span.hull(nc.iv)  # a point: nothing tuned

    def coef_mag(self, c: str) -> float:
        return self.coef_span(c).mag

    def coef_least(self, c: str) -> float:
        """The smallest |value| of ``c`` over the box that its significant bits are counted
        at (its largest where the range holds 0), so that the format does not depend on
        where in the box the nominal value lies."""
        span = self.coef_span(c)
        return min(abs(span.lo), abs(span.hi)) if span.lo > 0 or span.hi < 0 else span.mag

    def operand(self, c: str, frac: int) -> str:
        """Coefficient ``c`` as an operand of a comparison, clamp or selection at ``frac``: the
        negation of a parameter's field is computed from that field in the step (-x of the
        same p->x), so that a symmetric bound stays symmetric whatever the struct holds."""
        e = self.coef_expr(c)
        if e.could_extract_minus_sign() and isinstance(-e, sp.Symbol) and (-e).name in self.params:
            pos = self.coef_at(self.coef(-self.n(c).iv.lo, (-e).name), frac)
            key = ("negate", pos)
            if key not in self.memo:
                x = self.n(pos)
                self.memo[key] = self.add(Node(
                    self.new_id(), "sum", frac, -x.iv, x.err, terms=((-1, pos, None),),
                    acc_frac=frac, sat=False, mag=2**31, rlo=-x.rhi, rhi=-x.rlo))
            return self.memo[key]
        return self.coef_at(c, frac)

    def is_coef(self, nid: str) -> bool:
        return self.n(nid).op == "coef"

    def coef_at(self, c: str, frac: int) -> str:
        """Free coefficient ``c`` quantised with ``frac`` fractional bits (it must fit)."""
        return self._param(c, min(frac, MAX_FRAC), coef16=False)

    def coef16_at(self, c: str, frac: int) -> str:
        """Free coefficient ``c`` of a product as an int16 raw (``Node.coef16``): at ``frac``
        - 16, the upper 16 bits of the 32-bit choice ``frac``, or with the most bits an int16
        holds where that keeps fewer than ``COEF16_BITS`` significant bits."""
        fit = frac_for16(self.coef_mag(c))  # its range over the box of commissioning ranges
        f16 = min(frac - 16, fit)
        least = self.coef_least(c)
        if least != 0.0 and math.log2(least) + f16 < COEF16_BITS:
            f16 = fit
        return self._param(c, f16, coef16=True)

    def _param(self, c: str, frac: int, coef16: bool) -> str:
        """The constant node of coefficient ``nc`` at ``frac``: a named parameter is one node
        per (name, format) shared by the step and the reset (a struct field), a literal one
        per value and format."""
        nc = self.n(c)
        value, name = nc.iv.lo, nc.name
        raw = quantise(value, frac)
        err = abs(raw / 2.0**frac - value)
        tag = (16,) if coef16 else ()
        if name:
            key = (name, frac, *tag)
            if key not in self.shared:
                span = self.coef_span(c)
                if span.lo != span.hi:  # retunable: any value of its range, rounded
                    err = max(err, 2.0 ** -(frac + 1))
                self.shared[key] = Node(f"p->{name}@{frac}{'h' if coef16 else ''}", "param",
                                        frac, span, err=err, name=name, raw=raw,
                                        rlo=quantise(span.lo, frac), rhi=quantise(span.hi, frac),
                                        coef16=coef16)
            node = self.shared[key]
            if node.id not in self.by_id:
                self.add(node)
            return node.id
        key = ("lit16" if coef16 else "lit", value, frac)
        if key not in self.memo:
            self.memo[key] = self.add(Node(self.new_id(), "param", frac, Interval(value, value),
                                           err=err, raw=raw, rlo=raw, rhi=raw, coef16=coef16))
        return self.memo[key]

    def _fit(self, c: str, frac: int) -> str:
        """Coefficient at ``frac`` or, if it does not fit there, at the most bits it fits."""
        return self.coef_at(c, min(frac, frac_for(self.coef_mag(c), 0.0)))

    # -- operations -------------------------------------------------------------------
    def sum(self, terms: Sequence[tuple[int, str, str | None]], name: str = "",
            frac: int | None = None, own: str | None = None, max_frac: int | None = None) -> str:
        """Sum of signed terms (a node, a coefficient times a node, or two nodes), in one
        64-bit accumulator at ``acc_frac`` with one final rounding.

        ``acc_frac`` is the result's frac + 32 where the accumulator bound allows, so the
        result is the high word. Coefficients take the frac that puts their product on the
        accumulator unshifted, unless that leaves them fewer than ``COEF_BITS`` significant
        bits (a term far smaller than the largest one): then the coefficient keeps more bits
        and its product is rounded onto the accumulator. A sum that is not a state update
        gets a format that holds every int32 operand value, so it never saturates.

        ``frac`` given (a state update): the result saturates where some operand values could
        take it out of int32. If the sum holds the state ``own`` itself (x or c*x), it is
        computed as x + delta: delta (with c - 1 for c) is a sum that cannot saturate, rounded
        to the state's frac, and only the final 32-bit addition saturates. ``max_frac`` caps
        the frac an intermediate gets."""
        key = ("sum", tuple(terms), frac, own, max_frac)
        if key in self.memo:
            return self.memo[key]
        # normalise: coefficient first; coefficient products folded
        kinds: list[tuple[int, str | None, str | None]] = []  # (sign, coef, node)
        const = 0.0
        const_expr = sp.S.Zero
        flat = []
        for sign, a, b in terms:  # a node that is itself a sum of nodes: its terms, inline
            na = self.n(a)
            if b is None and na.op == "sum" and all(y is None and not self.is_coef(x)
                                                    for _, x, y in na.src):
                flat.extend((sign * s2, x, None) for s2, x, _ in na.src)
            else:
                flat.append((sign, a, b))
        for sign, a, b in flat:
            if b is not None and self.is_coef(b) and not self.is_coef(a):
                a, b = b, a
            if self.is_coef(a) and (b is None or self.is_coef(b)):
                v = self.n(a).iv.lo * (self.n(b).iv.lo if b is not None else 1.0)
                const += sign * v
                const_expr += sign * self.coef_expr(a) * (self.coef_expr(b) if b is not None
                                                          else 1)
            elif self.is_coef(a):
                kinds.append((sign, a, b))
            else:
                kinds.append((sign, None, a) if b is None else (sign, a, b))
        if not kinds:
            nid = self.coef(const, expr=const_expr if const_expr.free_symbols else None)
            self.memo[key] = nid
            return nid
        if const != 0.0:
            cs = 1 if const > 0 else -1
            kinds.append((cs, self.coef(abs(const), expr=(cs * const_expr
                                                          if const_expr.free_symbols else None)),
                          None))
        iv = Interval(0.0, 0.0)
        bound = 0.0  # largest |value| of the sum for any state bit pattern
        for sign, a, b in kinds:
            if a is None:
                t_iv, t_b = self.n(b).iv, self.n(b).bound()
            elif b is None:
                t_iv, t_b = self.coef_span(a), self.coef_mag(a)
            elif self.is_coef(a):
                t_iv, t_b = self.coef_span(a) * self.n(b).iv, self.coef_mag(a) * self.n(b).bound()
            else:
                t_iv, t_b = self.n(a).iv * self.n(b).iv, self.n(a).bound() * self.n(b).bound()
            iv = iv + (t_iv if sign > 0 else -t_iv)
            bound += t_b
        is_state = frac is not None
        if frac is None:
            frac = frac_for(iv.mag, self.margin)
            if max_frac is not None:
                frac = min(frac, max_frac)

        def sgn_product(a, b):  # x * sgn(y): a negation or nothing, not a multiplication
            return a is not None and b is not None and "sgn" in (self.n(a).op, self.n(b).op)

        products = any(a is not None and b is not None and not sgn_product(a, b)
                       for _, a, b in kinds)
        given = kinds
        while True:
            if products:  # the high word: coefficients get the most bits
                acc = min(frac + 32, int(math.floor(math.log2(2.0**ACC_BITS / bound))) + 1)
            else:  # only nodes and constants: each node rounded to the result's frac (in 32
                # bits), then added exactly, so that the sum stays in 32 bits where it fits
                low = [self._to_high_word(k, frac) for k in given]
                if low != kinds:
                    kinds = low
                    continue
                units = [self.n(b).frac if a is None else (self.n(a).frac or 0) + self.n(b).frac
                         for _, a, b in kinds if a is None or sgn_product(a, b)]
                acc = max([frac, *units])
            while True:
                resolved, mag, lo, hi, shifted = self._resolve(kinds, acc, frac)
                if mag + (1 << max(acc - frac - 1, 0)) < 2**63:
                    break
                acc -= 1
            if products and acc == frac + 32:
                # the result is the accumulator's high word: a node finer than the result is
                # rounded to it first (32-bit), so that every node enters the high word
                # directly instead of through a 64-bit shift
                high = [self._to_high_word(k, frac) for k in given]
                if high != kinds:
                    kinds = high
                    continue
            deficit = self._deficit(kinds, acc) if products and not is_state else 0
            if deficit:  # a coefficient does not fit: a coarser result keeps products exact
                frac -= deficit
                kinds = given
                continue
            s = acc - frac
            rlo, rhi = raw_shift(lo, s), raw_shift(hi, s)
            sat = rlo < INT32_MIN or rhi > INT32_MAX
            if is_state or not sat:
                break
            frac -= 1  # an intermediate is made one bit coarser rather than saturate
        if own is not None and (sat or self._deficit(kinds, acc) > 0):
            nid = self._own_plus_delta(kinds, frac, own)
            if nid is not None:
                self.memo[key] = nid
                return nid
        err = 2.0 ** -(frac + 1) if s > 0 else 0.0
        for (sign, a, b), sh in zip(resolved, shifted):
            na = self.n(a)
            if b is None:
                err += na.err
            else:
                nb = self.n(b)
                err += na.iv.mag * nb.err + nb.iv.mag * na.err + na.err * nb.err
            if sh:
                err += 2.0 ** -(acc + 1)
        nid = self.add(Node(self.new_id(), "sum", frac, iv, err, terms=tuple(resolved),
                            acc_frac=acc, name=name, sat=sat, src=tuple(terms), mag=mag,
                            rlo=max(rlo, INT32_MIN), rhi=min(rhi, INT32_MAX)))
        self.memo[key] = nid
        return nid

    def _deficit(self, kinds, acc: int) -> int:
        """Bits by which the largest coefficient misses the frac that puts its product on the
        accumulator unshifted (it would not fit an int32 there)."""
        out = 0
        for _, a, b in kinds:
            if a is not None and b is not None and self.is_coef(a) and self.n(b).op != "sgn":
                out = max(out, acc - self.n(b).frac - frac_for(self.coef_mag(a), 0.0))
        return out

    def _own_plus_delta(self, kinds, frac: int, own: str) -> str | None:
        rest, found = [], False
        for sign, a, b in kinds:
            if not found and sign > 0 and b == own and a is None:
                found = True
                continue
            if not found and sign > 0 and b == own and a is not None and self.is_coef(a):
                found = True
                c = self.n(a).iv.lo - 1.0
                e = self.coef_expr(a) - 1
                if c != 0.0 or e.free_symbols:
                    rest.append((1, self.coef(c, expr=e if e.free_symbols else None), own))
                continue
            rest.append((sign, b, None) if a is None else (sign, a, b))
        if not found or not rest:
            return None
        delta = self.sum(rest, max_frac=frac + DELTA_BITS)
        if self.n(delta).op == "coef":
            return None
        self.delta_fracs[own] = min(self.delta_fracs.get(own, MAX_FRAC), self.n(delta).frac)
        if self.n(delta).frac > frac:
            delta = self.convert(delta, frac)
        return self.sum([(1, own, None), (1, delta, None)], frac=frac)

    def _to_high_word(self, kind, frac: int):
        sign, a, b = kind
        if a is None and self.n(b).frac > frac:
            return (sign, None, self.at(b, frac))
        if a is not None and b is not None and not self.is_coef(a):
            x, sg = (a, b) if self.n(b).op == "sgn" else (b, a)
            if self.n(sg).op == "sgn" and self.n(x).frac > frac:
                return (sign, self.at(x, frac), sg)
        return kind

    def _resolve(self, kinds, acc: int, frac: int):
        """Terms with their coefficients quantised for accumulator frac ``acc``; the sum of
        the terms' largest magnitudes (no partial sum can exceed it) and the accumulator's
        range, for any state bit pattern; which terms are rounded onto the accumulator."""
        resolved, shifted = [], []
        mag, lo, hi = 0, 0, 0
        for sign, a, b in kinds:
            if a is None:  # a node
                x = self.n(b)
                resolved.append((sign, b, None))
                native, (tlo, thi) = x.frac, (x.rlo, x.rhi)
            elif b is None:  # a constant
                c = self._fit(a, acc)
                resolved.append((sign, c, None))
                native, tlo, thi = self.n(c).frac, self.n(c).rlo, self.n(c).rhi
            elif self.is_coef(a):
                if sign < 0:  # -c * x: the negated coefficient, so that products only add
                    na = self.n(a)
                    a = self.coef(-na.iv.lo, f"neg_{na.name}" if na.name else "",
                                  expr=-self.coef_expr(a))
                    sign = 1
                x = self.n(b)
                v = self.coef_least(a)
                p = min(acc - x.frac, frac_for(self.coef_mag(a), 0.0))
                bits = math.log2(v) + p if v > 0 else float("inf")
                if x.op == "sgn":  # c * sgn(y): c at the result's format (enters like a node)
                    p = min(frac, frac_for(self.coef_mag(a), 0.0))
                elif bits < COEF_BITS:
                    p = min(frac_for(self.coef_mag(a), 0.0), p + math.ceil(COEF_BITS - bits))
                c = (self.coef16_at(a, p) if self.coef_bits == 16 and x.op != "sgn"
                     else self.coef_at(a, p))
                resolved.append((sign, c, b))
                native = self.n(c).frac + x.frac
                tlo, thi = _rmul(self.n(c), x)
            else:
                resolved.append((sign, a, b))
                native = self.n(a).frac + self.n(b).frac
                tlo, thi = _rmul(self.n(a), self.n(b))
            if sign < 0:
                tlo, thi = -thi, -tlo
            tlo, thi = raw_shift(tlo, native - acc), raw_shift(thi, native - acc)
            mag += max(abs(tlo), abs(thi))
            lo, hi = lo + tlo, hi + thi
            shifted.append(native > acc)
        return resolved, mag, lo, hi, shifted

    def convert(self, a: str, frac: int, name: str = "") -> str:
        if self.is_coef(a):
            return self.operand(a, frac)
        na = self.n(a)
        if na.frac == frac:
            return a
        key = ("convert", a, frac)
        if key in self.memo:
            return self.memo[key]
        err = na.err + (2.0 ** -(frac + 1) if frac < na.frac else 0.0)
        rlo, rhi = (max(min(raw_shift(r, na.frac - frac), INT32_MAX), INT32_MIN) for r in (na.rlo, na.rhi))
        nid = self.add(Node(self.new_id(), "convert", frac, na.iv, err, args=(a,), name=name,
                            rlo=rlo, rhi=rhi))
        self.memo[key] = nid
        return nid

    def at(self, a: str, frac: int) -> str:
        """The value of node ``a`` at ``frac``: a sum is recomputed at that frac directly (one
        rounding), a coefficient quantised there, anything else converted."""
        na = self.n(a)
        if na.op == "coef":
            return self.operand(a, frac)
        if na.frac == frac:
            return a
        if na.op == "sum" and na.src and frac <= na.acc_frac:
            return self.sum(na.src, frac=frac)
        return self.convert(a, frac)

    def _pair(self, a: str, b: str) -> tuple[str, str]:
        """A coefficient operand takes the other operand's format."""
        if self.is_coef(a) and not self.is_coef(b):
            a = self.operand(a, self.n(b).frac)
        elif self.is_coef(b) and not self.is_coef(a):
            b = self.operand(b, self.n(a).frac)
        return a, b

    def _raws(self, a: str, frac: int) -> tuple[int, int]:
        """Raw range of node ``a`` aligned (rounding) to a coarser or equal ``frac``."""
        na = self.n(a)
        return raw_shift(na.rlo, na.frac - frac), raw_shift(na.rhi, na.frac - frac)

    def _aligned(self, ids: Sequence[str]) -> tuple[int, float]:
        frac = min(self.n(i).frac for i in ids)
        err = max(self.n(i).err + (2.0 ** -(frac + 1) if self.n(i).frac > frac else 0.0)
                  for i in ids)
        return frac, err

    def minmax(self, op: str, a: str, b: str, frac: int | None = None) -> str:
        pick = min if op == "min" else max
        if self.is_coef(a) and self.is_coef(b):
            e = (sp.Min if op == "min" else sp.Max)(self.coef_expr(a), self.coef_expr(b))
            return self.coef(pick(self.n(a).iv.lo, self.n(b).iv.lo),
                             expr=e if e.free_symbols else None)
        if frac is not None:
            a, b = self.at(a, frac), self.at(b, frac)
        a, b = self._pair(a, b)
        key = (op, a, b)
        if key in self.memo:
            return self.memo[key]
        frac, err = self._aligned((a, b))
        ia, ib = self.n(a).iv, self.n(b).iv
        iv = Interval(pick(ia.lo, ib.lo), pick(ia.hi, ib.hi))
        ra, rb = self._raws(a, frac), self._raws(b, frac)
        nid = self.add(Node(self.new_id(), op, frac, iv, err, args=(a, b),
                            rlo=pick(ra[0], rb[0]), rhi=pick(ra[1], rb[1])))
        self.memo[key] = nid
        return nid

    def unary(self, op: str, a: str) -> str:
        if self.is_coef(a):
            v = self.n(a).iv.lo
            e = (sp.Abs if op == "abs" else sp.sign)(self.coef_expr(a))
            return self.coef(abs(v) if op == "abs" else float((v > 0) - (v < 0)),
                             expr=e if e.free_symbols else None)
        key = (op, a)
        if key in self.memo:
            return self.memo[key]
        na = self.n(a)
        if op == "abs":
            lo = 0 if na.rlo <= 0 <= na.rhi else min(abs(na.rlo), abs(na.rhi))
            node = Node(self.new_id(), "abs", na.frac, na.iv.abs(), na.err, args=(a,),
                        rlo=lo, rhi=min(na.max_raw(), INT32_MAX))
        else:  # sgn
            iv = Interval(-1.0 if na.iv.lo < 0 else 0.0, 1.0 if na.iv.hi > 0 else 0.0)
            node = Node(self.new_id(), "sgn", 0, iv, 0.0, args=(a,), threshold=na.err,
                        rlo=-1 if na.rlo < 0 else 0, rhi=1 if na.rhi > 0 else 0)
        nid = self.add(node)
        self.memo[key] = nid
        return nid

    def compare(self, a: str, b: str, op: str = "gt") -> str:
        """a > b (op "gt") or a == b (op "eq"), both at the coarser of their formats."""
        a, b = self._pair(a, b)
        key = (op, a, b)
        if key in self.memo:
            return self.memo[key]
        frac, err = self._aligned((a, b))
        nid = self.add(Node(self.new_id(), op, None, None, 0.0, args=(a, b),
                            acc_frac=frac, threshold=self.n(a).err + self.n(b).err))
        self.memo[key] = nid
        return nid

    def logic(self, op: str, args: Sequence[str]) -> str:
        """Boolean and / or / not of boolean nodes."""
        key = (op, tuple(args))
        if key in self.memo:
            return self.memo[key]
        nid = self.add(Node(self.new_id(), op, None, None, 0.0, args=tuple(args)))
        self.memo[key] = nid
        return nid

    def select(self, cond: str, a: str, b: str, frac: int | None = None) -> str:
        iv = self.n(a).iv.hull(self.n(b).iv)
        if frac is None:
            fr = [self.n(x).frac for x in (a, b) if not self.is_coef(x)]
            frac = min(frac_for(iv.mag, self.margin), max(fr) if fr else MAX_FRAC)
        a, b = self.at(a, frac), self.at(b, frac)
        key = ("select", cond, a, b)
        if key in self.memo:
            return self.memo[key]
        err = max(self.n(a).err, self.n(b).err)
        ra, rb = self._raws(a, frac), self._raws(b, frac)
        nid = self.add(Node(self.new_id(), "select", frac, iv, err, args=(cond, a, b),
                            rlo=min(ra[0], rb[0]), rhi=max(ra[1], rb[1])))
        self.memo[key] = nid
        return nid

    # -- SymPy -> nodes ---------------------------------------------------------------
    def lower(self, expr: sp.Basic) -> str:
        if isinstance(expr, sp.Symbol):
            if expr.name in self.params:
                return self.coef(self.params[expr.name], expr.name)
            return self.symbols[expr.name]
        if expr.is_Number:
            return self.coef(float(expr))
        if isinstance(expr, sp.logic.boolalg.BooleanAtom):
            raise ValueError("constant condition")
        distributed = self._distributed(expr)
        if distributed is not None:
            return self.lower(distributed)
        if expr.is_Add:
            terms = [self._term(a) for a in expr.args]
            return self.sum(terms)
        if expr.is_Mul:
            return self.sum([self._term(expr)])
        if isinstance(expr, sp.Abs):
            return self.unary("abs", self.lower(expr.args[0]))
        if isinstance(expr, sp.sign):
            nid = self.unary("sgn", self.lower(expr.args[0]))
            self.n(nid).label = self.n(nid).label or f"sgn({sp.sstr(expr.args[0])})"
            return nid
        if isinstance(expr, (sp.Min, sp.Max)):
            ids = [self.lower(a) for a in sorted(expr.args, key=sp.default_sort_key)]
            out = ids[0]
            for i in ids[1:]:
                out = self.minmax("min" if isinstance(expr, sp.Min) else "max", out, i)
            return out
        if isinstance(expr, sp.Piecewise):
            out = self.lower(expr.args[-1].expr)
            for e, c in reversed(expr.args[:-1]):
                out = self.select(self.lower(c), self.lower(e), out)
            return out
        if isinstance(expr, (sp.And, sp.Or)):
            return self.logic("and" if isinstance(expr, sp.And) else "or",
                              [self.lower(a) for a in sorted(expr.args, key=sp.default_sort_key)])
        if isinstance(expr, sp.Not):
            return self.logic("not", [self.lower(expr.args[0])])
        if isinstance(expr, sp.core.relational.StrictGreaterThan):
            nid = self.compare(self.lower(expr.lhs), self.lower(expr.rhs))
        elif isinstance(expr, sp.core.relational.StrictLessThan):
            nid = self.compare(self.lower(expr.rhs), self.lower(expr.lhs))
        elif isinstance(expr, sp.Eq):
            a, b = sorted((expr.lhs, expr.rhs), key=sp.default_sort_key)
            nid = self.compare(self.lower(a), self.lower(b), op="eq")
        else:
            raise ValueError(f"no fixed-point rule for {expr}")
        self.n(nid).label = self.n(nid).label or sp.sstr(expr)
        return nid

    def _constant(self, expr: sp.Basic) -> bool:
        return expr.is_Number or (isinstance(expr, sp.Symbol) and expr.name in self.params)

    def _distributed(self, expr: sp.Basic) -> sp.Basic | None:
        """c * Piecewise(...) with c a product of constants, as Piecewise((c * e_i, cond_i)),
        so that c folds into each branch's coefficients; None for anything else."""
        if not expr.is_Mul:
            return None
        pw = [f for f in expr.args if isinstance(f, sp.Piecewise)]
        rest = [f for f in expr.args if not isinstance(f, sp.Piecewise)]
        if len(pw) != 1 or not all(self._constant(f) for f in rest):
            return None
        k = sp.Mul(*rest)
        return sp.Piecewise(*[(k * e, c) for e, c in pw[0].args])

    def lower_at(self, expr: sp.Basic, frac: int, own: str | None = None) -> str:
        """Lower ``expr`` so that its value comes out at ``frac`` (a state's format): clamps and
        branch selections are done at that frac, sums computed there directly (``own``: the
        state node the expression updates)."""
        if isinstance(expr, sp.Piecewise):
            out = self.lower_at(expr.args[-1].expr, frac, own)
            for e, c in reversed(expr.args[:-1]):
                out = self.select(self.lower(c), self.lower_at(e, frac, own), out, frac=frac)
            return out
        if isinstance(expr, (sp.Min, sp.Max)):
            ids = [self.lower_at(a, frac, own) for a in sorted(expr.args, key=sp.default_sort_key)]
            out = ids[0]
            for i in ids[1:]:
                out = self.minmax("min" if isinstance(expr, sp.Min) else "max", out, i, frac=frac)
            return out
        if expr.is_Add or expr.is_Mul:
            nid = self.lower(expr)
            if self.n(nid).op == "sum":
                return self.sum(self.n(nid).src, frac=frac, own=own)
            return self.at(nid, frac)
        return self.at(self.lower(expr), frac)

    def _term(self, expr: sp.Expr) -> tuple[int, str, str | None]:
        if self._distributed(expr) is not None:
            return (1, self.lower(expr), None)
        coeff, factors = expr.as_coeff_mul()
        sign = 1
        if coeff.is_Number and float(coeff) < 0:
            sign, coeff = -1, -coeff
        value = float(coeff)
        names = []
        ids = []
        expr = coeff
        for f in factors:
            nid = self.lower(f)
            if self.is_coef(nid):
                value *= self.n(nid).iv.lo
                names.append(self.n(nid).name)
                expr = expr * self.coef_expr(nid)
            else:
                ids.append(nid)
        if len(names) == 1 and coeff == 1 and names[0]:
            c = self.coef(value, names[0], expr=expr)  # a named one on its own keeps its name
        else:
            c = self.coef(value, expr=expr if expr.free_symbols else None)
        if value != 1.0 or not ids:
            ids.insert(0, c)
        while len(ids) > 2:
            ids = [self.sum([(1, ids[0], ids[1])])] + ids[2:]
        return (sign, ids[0], ids[1] if len(ids) > 1 else None)
