"""Fixed-point lowering of a discrete system: ranges, Q formats, integer program, error bounds.

Every signal is an ``int32_t`` with its own binary point: value = raw / 2^frac. This module

1. finds the range of every state: the clamp where the law has one; for a linear block
   (prefilter, observer) the exact bounded-input bound of its impulse response, driven by the
   input ranges; for the integrators (integral of e, PID integral term), which no range
   argument bounds on its own, the envelope of the simulated scenarios. Then it checks the
   result against the envelope of the simulated scenarios (every state and every named
   intermediate must lie inside its analysed range);
2. lowers every assignment of the step to integer operations over nodes whose ranges come
   from interval arithmetic; each node gets the most fractional bits that hold its range times
   (1 + margin) in an int32, and an intermediate sum no more than hold every raw value its
   operands can produce for any state bit pattern (``Node.rlo``/``rhi``), so that it never
   saturates; a state gets its delta's format when that is coarser, and a register of an
   input's last value the input's format;
3. bounds the worst-case error of every node against exact arithmetic (quantised inputs,
   states and parameters, and every rounding), valid while no switching quantity (sgn argument,
   comparison) is within its own error bound of the threshold.

Operations (the semantics, shared by the generated C helpers and the Python model):

``sum``
    sum of signed terms, each a node, a coefficient times a node or a product of two nodes,
    accumulated in 64 bits at ``acc_frac``: products are exact (int32 x int32), every term is
    aligned to ``acc_frac`` by a rounding right shift or an exact left shift, the total is
    rounded once to the result's frac. The formats are chosen so that the shifts vanish where
    they can: ``acc_frac`` is the result's frac + 32 (the result is the accumulator's high
    word, one SMULL/SMLAL per product on a Cortex-M3), each coefficient is quantised with the
    frac that puts its product on the accumulator unshifted (one struct field per parameter
    and format, negated where the term is subtracted), and a node finer than the result is
    rounded to it before it enters. No int32 operand values whatever can overflow the
    accumulator (checked exactly per sum): there is no signed overflow for any bit pattern. An
    intermediate gets a format that holds every value the operands can produce, so it never
    saturates; a state update saturates where it must, as x + delta with one saturating
    32-bit addition.
``min``, ``max``, ``gt`` (comparison), ``select``
    operands aligned to the coarser frac (rounding), then compared or chosen.
``abs`` (saturating), ``sgn`` (-1, 0, 1 with frac 0), ``convert`` (rounding, saturating).

Rounding is to nearest, ties toward +infinity: ``floor(x / 2^s + 1/2)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Sequence

import numpy as np
import sympy as sp

from codegen.discrete import DiscreteSystem, selected_symbols

INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)
MAX_FRAC = 62  # fractional bits of a constant at most (small coefficients)
# States whose range only the simulation gives (integrators) get 8x (3 bits) more room than
# their simulated envelope, on top of the margin.
ENVELOPE_HEADROOM = 8.0
ACC_BITS = 63  # |accumulator| < 2^63 by construction (checked exactly per sum)
# A coefficient keeps at least this many significant bits (a relative error of 2^-18 = 4e-6,
# far below what any physical parameter is known to): a small term's coefficient is not cut
# to the accumulator's resolution, its product is rounded onto the accumulator instead.
COEF_BITS = 18
# A state update x + delta: delta is computed with up to this many more fractional bits than
# the state before it is rounded to the state's format.
DELTA_BITS = 8


# -- intervals ------------------------------------------------------------------------------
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


def frac_for(mag: float, margin: float) -> int:
    """Most fractional bits that hold |value| <= mag * (1 + margin) in an int32."""
    m = mag * (1.0 + margin)
    if m <= 0.0:
        return 30
    return int(min(MAX_FRAC, math.floor(math.log2(INT32_MAX / m))))


def quantise(value: float, frac: int) -> int:
    raw = round(value * 2.0**frac)
    if not INT32_MIN <= raw <= INT32_MAX:
        raise ValueError(f"value {value!r} does not fit an int32 with {frac} fractional bits")
    return int(raw)


def format_name(frac: int) -> str:
    return f"Q{31 - frac}.{frac}"


# -- the integer program --------------------------------------------------------------------
@dataclass
class Node:
    id: str
    op: str
    frac: int | None  # None: a boolean (or a free coefficient, op "coef")
    iv: Interval | None
    err: float = 0.0
    args: tuple[str, ...] = ()
    terms: tuple[tuple[int, str, str | None], ...] = ()  # (sign, a, b or None), resolved
    acc_frac: int = 0
    name: str = ""  # input/state/param name, or the assignment it computes
    raw: int = 0  # constants
    threshold: float = 0.0  # switching nodes: the error of the quantity compared
    label: str = ""  # switching nodes: what is compared, for the explain table
    sat: bool = True  # sum: the result may leave int32 (only a state update can)
    src: tuple = ()  # sum: the terms as given (coefficients unresolved), to recompute elsewhere
    # raws this node can take for ANY state bit pattern (inputs are clamped first): what the
    # accumulator sizing and the no-saturation proofs use
    rlo: int = INT32_MIN
    rhi: int = INT32_MAX
    mag: int = 0  # sum: bound on |any partial sum| of the aligned terms

    def bound(self) -> float:
        """Largest |value| this node can stand for, for any state bit pattern."""
        return self.max_raw() / 2.0**self.frac

    def max_raw(self) -> int:
        return max(abs(self.rlo), abs(self.rhi))


@dataclass
class FixedProgram:
    name: str
    margin: float
    inputs: list[dict[str, Any]]  # name, frac, lo_raw, hi_raw, range
    states: list[dict[str, Any]]  # name, frac, range, source, envelope
    params: list[dict[str, Any]]  # name (field), param, frac, raw, value, error
    step: list[Node]
    reset: list[Node]
    outputs: list[dict[str, Any]]  # name, node, frac
    flags: dict[str, str]  # flag name (saturated, encoder_fault, ...) -> node id
    next_state: dict[str, str]  # state -> node id
    reset_state: dict[str, str]
    explain: list[dict[str, Any]] = field(default_factory=list)

    def node(self, nid: str) -> Node:
        return self._index[nid]

    def index(self) -> None:
        self._index = {n.id: n for n in (*self.step, *self.reset)}


def _shift(x: int, s: int) -> int:
    """Raw x moved s bits to the right (rounding) or -s bits to the left (exact)."""
    return (x + (1 << (s - 1))) >> s if s > 0 else x << -s


def _rmul(a: Node, b: Node) -> tuple[int, int]:
    p = [a.rlo * b.rlo, a.rlo * b.rhi, a.rhi * b.rlo, a.rhi * b.rhi]
    return min(p), max(p)


class _Lowering:
    """Turns SymPy assignments into nodes, with intervals, formats and error bounds.

    A parameter or literal is a free coefficient (op ``coef``) until an operation fixes its
    format: in a product its fractional bits are chosen so that the product lands on the
    sum's accumulator without a shift, in a comparison or a clamp it takes the other
    operand's format. Each (parameter, format) pair becomes one field of the parameter
    struct, so the step never shifts a parameter at run time.
    """

    def __init__(self, params: Mapping[str, float], margin: float, prefix: str,
                 shared: dict[tuple[str, int], "Node"]):
        self.params = params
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
    def coef(self, value: float, name: str = "") -> str:
        key = ("coef", name, value)
        if key not in self.memo:
            self.memo[key] = self.add(Node(self.new_id(), "coef", None, Interval(value, value),
                                           name=name))
        return self.memo[key]

    def is_coef(self, nid: str) -> bool:
        return self.n(nid).op == "coef"

    def coef_at(self, c: str, frac: int) -> str:
        """Free coefficient ``c`` quantised with ``frac`` fractional bits (it must fit)."""
        nc = self.n(c)
        value, name = nc.iv.lo, nc.name
        frac = min(frac, MAX_FRAC)
        raw = quantise(value, frac)
        err = abs(raw / 2.0**frac - value)
        if name:
            key = (name, frac)
            if key not in self.shared:
                self.shared[key] = Node(f"p->{name}@{frac}", "param", frac, Interval(value, value),
                                        err=err, name=name, raw=raw, rlo=raw, rhi=raw)
            node = self.shared[key]
            if node.id not in self.by_id:
                self.add(node)
            return node.id
        key = ("lit", value, frac)
        if key not in self.memo:
            self.memo[key] = self.add(Node(self.new_id(), "param", frac, Interval(value, value),
                                           err=err, raw=raw, rlo=raw, rhi=raw))
        return self.memo[key]

    def _fit(self, c: str, frac: int) -> str:
        """Coefficient at ``frac`` or, if it does not fit there, at the most bits it fits."""
        v = abs(self.n(c).iv.lo)
        return self.coef_at(c, min(frac, frac_for(v, 0.0)))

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
            elif self.is_coef(a):
                kinds.append((sign, a, b))
            else:
                kinds.append((sign, None, a) if b is None else (sign, a, b))
        if not kinds:
            nid = self.coef(const)
            self.memo[key] = nid
            return nid
        if const != 0.0:
            kinds.append((1 if const > 0 else -1, self.coef(abs(const)), None))
        iv = Interval(0.0, 0.0)
        bound = 0.0  # largest |value| of the sum for any state bit pattern
        for sign, a, b in kinds:
            if a is None:
                t_iv, t_b = self.n(b).iv, self.n(b).bound()
            elif b is None:
                t_iv, t_b = self.n(a).iv, abs(self.n(a).iv.lo)
            elif self.is_coef(a):
                t_iv, t_b = self.n(a).iv * self.n(b).iv, abs(self.n(a).iv.lo) * self.n(b).bound()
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
            rlo, rhi = _shift(lo, s), _shift(hi, s)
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
                v = abs(self.n(a).iv.lo)
                out = max(out, acc - self.n(b).frac - frac_for(v, 0.0))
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
                if c != 0.0:
                    rest.append((1 if c > 0 else -1, self.coef(abs(c)), own))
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
                native, tlo = self.n(c).frac, self.n(c).raw
                thi = tlo
            elif self.is_coef(a):
                if sign < 0:  # -c * x: the negated coefficient, so that products only add
                    na = self.n(a)
                    a = self.coef(-na.iv.lo, f"neg_{na.name}" if na.name else "")
                    sign = 1
                x = self.n(b)
                v = abs(self.n(a).iv.lo)
                p = min(acc - x.frac, frac_for(v, 0.0))
                bits = math.log2(v) + p if v > 0 else float("inf")
                if x.op == "sgn":  # c * sgn(y): c at the result's format (enters like a node)
                    p = min(frac, frac_for(v, 0.0))
                elif bits < COEF_BITS:
                    p = min(frac_for(v, 0.0), p + math.ceil(COEF_BITS - bits))
                c = self.coef_at(a, p)
                resolved.append((sign, c, b))
                native = self.n(c).frac + x.frac
                tlo, thi = _rmul(self.n(c), x)
            else:
                resolved.append((sign, a, b))
                native = self.n(a).frac + self.n(b).frac
                tlo, thi = _rmul(self.n(a), self.n(b))
            if sign < 0:
                tlo, thi = -thi, -tlo
            tlo, thi = _shift(tlo, native - acc), _shift(thi, native - acc)
            mag += max(abs(tlo), abs(thi))
            lo, hi = lo + tlo, hi + thi
            shifted.append(native > acc)
        return resolved, mag, lo, hi, shifted

    def convert(self, a: str, frac: int, name: str = "") -> str:
        if self.is_coef(a):
            return self.coef_at(a, frac)
        na = self.n(a)
        if na.frac == frac:
            return a
        key = ("convert", a, frac)
        if key in self.memo:
            return self.memo[key]
        err = na.err + (2.0 ** -(frac + 1) if frac < na.frac else 0.0)
        rlo, rhi = (max(min(_shift(r, na.frac - frac), INT32_MAX), INT32_MIN) for r in (na.rlo, na.rhi))
        nid = self.add(Node(self.new_id(), "convert", frac, na.iv, err, args=(a,), name=name,
                            rlo=rlo, rhi=rhi))
        self.memo[key] = nid
        return nid

    def at(self, a: str, frac: int) -> str:
        """The value of node ``a`` at ``frac``: a sum is recomputed at that frac directly (one
        rounding), a coefficient quantised there, anything else converted."""
        na = self.n(a)
        if na.op == "coef":
            return self.coef_at(a, frac)
        if na.frac == frac:
            return a
        if na.op == "sum" and frac <= na.acc_frac:
            return self.sum(na.src, frac=frac)
        return self.convert(a, frac)

    def _pair(self, a: str, b: str) -> tuple[str, str]:
        """A coefficient operand takes the other operand's format."""
        if self.is_coef(a) and not self.is_coef(b):
            a = self.coef_at(a, self.n(b).frac)
        elif self.is_coef(b) and not self.is_coef(a):
            b = self.coef_at(b, self.n(a).frac)
        return a, b

    def _raws(self, a: str, frac: int) -> tuple[int, int]:
        """Raw range of node ``a`` aligned (rounding) to a coarser or equal ``frac``."""
        na = self.n(a)
        return _shift(na.rlo, na.frac - frac), _shift(na.rhi, na.frac - frac)

    def _aligned(self, ids: Sequence[str]) -> tuple[int, float]:
        frac = min(self.n(i).frac for i in ids)
        err = max(self.n(i).err + (2.0 ** -(frac + 1) if self.n(i).frac > frac else 0.0)
                  for i in ids)
        return frac, err

    def minmax(self, op: str, a: str, b: str, frac: int | None = None) -> str:
        pick = min if op == "min" else max
        if self.is_coef(a) and self.is_coef(b):
            return self.coef(pick(self.n(a).iv.lo, self.n(b).iv.lo))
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
            return self.coef(abs(v) if op == "abs" else float((v > 0) - (v < 0)))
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
        for f in factors:
            nid = self.lower(f)
            if self.is_coef(nid):
                value *= self.n(nid).iv.lo
                names.append(self.n(nid).name)
            else:
                ids.append(nid)
        if len(names) == 1 and coeff == 1 and names[0]:
            c = self.coef(value, names[0])  # a named parameter on its own keeps its name
        else:
            c = self.coef(value)
        if value != 1.0 or not ids:
            ids.insert(0, c)
        while len(ids) > 2:
            ids = [self.sum([(1, ids[0], ids[1])])] + ids[2:]
        return (sign, ids[0], ids[1] if len(ids) > 1 else None)


def _copied_input(expr: sp.Basic | None, state: str, input_frac: Mapping[str, int]) -> str | None:
    """The one input a state copies, if its update only selects between itself and that input
    (a last-value or anchor register), else None."""
    names = selected_symbols(expr) if expr is not None else None
    sources = (names or set()) - {state}
    if len(sources) == 1 and next(iter(sources)) in input_frac:
        return next(iter(sources))
    return None


def _strip_freeze(expr: sp.Basic, state: str) -> sp.Basic:
    """The update branch of Piecewise((x, frozen), (update, True))."""
    if isinstance(expr, sp.Piecewise) and len(expr.args) == 2:
        (e0, _), (e1, c1) = expr.args
        if isinstance(e0, sp.Symbol) and e0.name == state and c1 == sp.true:
            return e1
    return expr


def _bibo(J: np.ndarray, g: list[Interval], x0: list[Interval], steps: int = 200_000) -> list[Interval]:
    """Reachable box of x+ = J x + g, g in a box, x(0) in a box (J stable)."""
    n = len(g)
    gc = np.array([(i.lo + i.hi) / 2 for i in g])
    gr = np.array([(i.hi - i.lo) / 2 for i in g])
    xc = np.array([(i.lo + i.hi) / 2 for i in x0])
    xr = np.array([(i.hi - i.lo) / 2 for i in x0])
    lo, hi = np.full(n, np.inf), np.full(n, -np.inf)
    P = np.eye(n)
    forced_c = np.zeros(n)  # sum J^k gc
    forced_r = np.zeros(n)  # sum |J^k| gr
    for _ in range(steps):
        c = P @ xc + forced_c
        r = np.abs(P) @ xr + forced_r
        lo, hi = np.minimum(lo, c - r), np.maximum(hi, c + r)
        forced_c = forced_c + P @ gc
        forced_r = forced_r + np.abs(P) @ gr
        P = J @ P
        if np.max(np.abs(P)) < 1e-15:
            c, r = forced_c, forced_r
            lo, hi = np.minimum(lo, c - r), np.maximum(hi, c + r)
            break
    else:
        raise ValueError("block does not settle: not bounded-input bounded-output")
    return [Interval(float(a), float(b)) for a, b in zip(lo, hi)]


def state_ranges(system: DiscreteSystem, values: Mapping[str, float],
                 input_ranges: Mapping[str, Interval],
                 envelope: Mapping[str, Interval]) -> dict[str, tuple[Interval, str]]:
    """Range and its source ("clamp", "bounded-input bound", "simulated envelope") per state."""
    coeffs = system.coefficient_values(values)
    known = {**values, **coeffs}
    env: dict[str, Interval] = {k: Interval(v, v) for k, v in known.items()}
    env.update(input_ranges)
    out: dict[str, tuple[Interval, str]] = {}
    step = dict((s.name, e) for s, e in system.step)
    states = [s.name for s in system.states]
    for s in states:  # provisional: the envelope
        env[s] = envelope[s]
    # named locals get intervals as they come; state-dependent ones are refined below
    def refresh_locals():
        for sym, e in system.step:
            iv = interval_of(e, env)
            if iv is not None:
                env[sym.name] = iv

    refresh_locals()
    # a reset may put a state anywhere its reset expression reaches over the input ranges
    start = {sym.name: interval_of(e, env).hull(envelope[sym.name]) for sym, e in system.reset}
    done: set[str] = set()
    blocks: dict[str, list[str]] = {}
    for law in system.continuous.states:
        blocks.setdefault(law.block or law.signal.name, []).append(law.signal.name)
    for law in system.continuous.states:
        if law.clamp is not None:
            lo = float(law.clamp[0].subs({sp.Symbol(k, real=True): v for k, v in known.items()}))
            hi = float(law.clamp[1].subs({sp.Symbol(k, real=True): v for k, v in known.items()}))
            out[law.signal.name] = (Interval(lo, hi), "clamp")
            env[law.signal.name] = Interval(lo, hi)
            done.add(law.signal.name)
    for members in blocks.values():
        if any(m in done for m in members):
            continue
        syms = [sp.Symbol(m, real=True) for m in members]
        upd = [_strip_freeze(step[f"{m}_next"], m) for m in members]
        subs = {sp.Symbol(k, real=True): v for k, v in known.items()}
        try:
            J = np.array([[float(sp.diff(u, x).subs(subs)) for x in syms] for u in upd])
            linear = all(not sp.diff(u, x, 2).has(*syms) for u in upd for x in syms)
        except TypeError:
            linear = False
        if linear and np.max(np.abs(np.linalg.eigvals(J))) < 1.0 - 1e-9:
            g = [interval_of(sp.expand(u - sum(sp.diff(u, x) * x for x in syms)), env)
                 for u in upd]
            x0 = [start[m] for m in members]
            for m, iv in zip(members, _bibo(J, g, x0)):
                out[m] = (iv.hull(start[m]), "bounded-input bound")
                env[m] = out[m][0]
        else:
            for m in members:
                iv = envelope[m].scaled(ENVELOPE_HEADROOM).hull(start[m])
                out[m] = (iv, f"simulated envelope x{ENVELOPE_HEADROOM:g}")
        refresh_locals()
    return out


def build_program(system: DiscreteSystem, values: Mapping[str, float],
                  input_ranges: Mapping[str, Interval], envelope: Mapping[str, Interval],
                  margin: float) -> FixedProgram:
    coeffs = system.coefficient_values(values)
    known = {**values, **coeffs}
    ranges = state_ranges(system, values, input_ranges, envelope)
    used: set[str] = set()
    for _, e in (*system.step, *system.reset):
        used |= {s.name for s in e.free_symbols}

    pvalues = {name: v for name, v in known.items() if name in used}
    shared: dict[tuple[str, int], Node] = {}

    def start(prefix: str) -> _Lowering:
        return _Lowering(pvalues, margin, prefix, shared)

    inputs = []
    for s in system.inputs:
        iv = input_ranges[s.name]
        frac = frac_for(iv.mag, 0.0)
        inputs.append({"name": s.name, "unit": s.unit, "doc": s.doc, "frac": frac,
                       "range": iv, "lo_raw": quantise(iv.lo, frac), "hi_raw": quantise(iv.hi, frac)})

    def add_inputs(low: _Lowering) -> None:
        for i in inputs:
            nid = low.add(Node(f"in_{i['name']}", "input", i["frac"], i["range"],
                               err=2.0 ** -(i["frac"] + 1), name=i["name"],
                               rlo=i["lo_raw"], rhi=i["hi_raw"]))
            low.symbols[i["name"]] = nid

    step = {sym.name: e for sym, e in system.step}
    input_frac = {i["name"]: i["frac"] for i in inputs}
    # A state updated as x + delta never uses bits finer than its delta: when the delta comes
    # out coarser (its coefficient cannot reach the state's resolution), the state takes the
    # delta's format and the program is lowered again, so the update is one 32-bit addition.
    frac_cap: dict[str, int] = {}
    for _ in range(4):
        states = []
        for s in system.states:
            iv, source = ranges[s.name]
            frac = min(frac_for(iv.mag, margin), frac_cap.get(s.name, MAX_FRAC))
            copied = _copied_input(step.get(f"{s.name}_next"), s.name, input_frac)
            if copied is not None:  # it only ever holds an input's value: the input's format
                frac = input_frac[copied]
            states.append({"name": s.name, "unit": s.unit, "doc": s.doc, "frac": frac, "range": iv,
                           "source": source, "envelope": envelope[s.name], "copies": copied})
        state_frac = {s["name"]: s["frac"] for s in states}

        low = start("t")
        add_inputs(low)
        for s in states:
            nid = low.add(Node(f"st->{s['name']}", "state", s["frac"], s["range"],
                               err=2.0 ** -(s["frac"] + 1), name=s["name"]))
            low.symbols[s["name"]] = nid
        outputs, next_state, flags = [], {}, {}
        out_names = {o.name for o in system.outputs}
        flag_names = {f.name for f in system.flags}
        for sym, expr in system.step:
            name = sym.name
            if name.endswith("_next") and name[:-5] in state_frac:
                st = name[:-5]
                nid = low.lower_at(expr, state_frac[st], own=f"st->{st}")
                next_state[st] = nid
            else:
                nid = low.lower(expr)
                if name in out_names:
                    outputs.append({"name": name[2:], "node": nid})
                if name in flag_names:
                    flags[name[2:]] = nid
            low.symbols[name] = nid
        step_nodes = low.nodes

        rlow = start("r")
        add_inputs(rlow)
        reset_state = {}
        for sym, expr in system.reset:
            frac = state_frac[sym.name]
            nid = rlow.lower_at(expr, frac)
            reset_state[sym.name] = nid
        coarser = {k[4:]: v for k, v in low.delta_fracs.items() if v < state_frac[k[4:]]}
        if not coarser:
            break
        frac_cap.update(coarser)
    step_roots = [o["node"] for o in outputs] + list(next_state.values()) + list(flags.values())
    step_live = _live(step_nodes, step_roots)
    reset_live = _live(rlow.nodes, reset_state.values())
    # one parameter field per (parameter, format) in use: the plain name if it has one format
    # in the order the step first reads them (then the reset), so that neighbouring loads can
    # pair (LDRD) and the struct reads like the step
    in_use = []
    roots = [n for n in (*step_live, *reset_live)
             if n.id in (*step_roots, *reset_state.values())]
    for n in _reads(step_live) + _reads(reset_live) + roots:
        if n.op == "param" and n.name and (n.name, n.frac) not in in_use:
            in_use.append((n.name, n.frac))
    count: dict[str, int] = {}
    for name, _ in in_use:
        count[name] = count.get(name, 0) + 1
    rename, params = {}, []
    for name, frac in in_use:
        node = shared[(name, frac)]
        fname = name if count[name] == 1 else f"{name}_q{frac}"
        rename[node.id] = f"p->{fname}"
        params.append({"name": fname, "frac": frac, "raw": node.raw,
                       "param": f"-{name[4:]}" if name.startswith("neg_") else name,
                       "value": node.iv.lo, "error": node.err})
    step_live = _renamed(step_live, rename)
    reset_live = _renamed(reset_live, rename)
    r = lambda nid: rename.get(nid, nid)  # noqa: E731
    outputs = [{**o, "node": r(o["node"])} for o in outputs]
    flags = {k: r(v) for k, v in flags.items()}
    next_state = {k: r(v) for k, v in next_state.items()}
    reset_state = {k: r(v) for k, v in reset_state.items()}
    prog = FixedProgram(system.name, margin, inputs, states, params, step_live, reset_live,
                        [], flags, next_state, reset_state)
    prog.index()
    for o in outputs:
        node = prog.node(o["node"])
        sig = next(s for s in system.outputs if s.name == f"y_{o['name']}")
        prog.outputs.append({"name": o["name"], "node": o["node"], "frac": node.frac,
                             "unit": sig.unit, "doc": sig.doc, "range": node.iv,
                             "error": node.err})
    _check_envelope(prog, envelope)
    prog.explain = _explain(prog)
    return prog


def _check_envelope(prog: FixedProgram, envelope: Mapping[str, Interval]) -> None:
    """Every simulated state and output lies inside its analysed range."""
    for s in prog.states:
        e = envelope[s["name"]]
        if not s["range"].contains(e.lo, e.hi):
            raise ValueError(f"{prog.name}: state {s['name']}: simulated [{e.lo:g}, {e.hi:g}] "
                             f"outside the analysed range [{s['range'].lo:g}, {s['range'].hi:g}]")
    for o in prog.outputs:
        e = envelope.get(f"y_{o['name']}")
        if e is not None and not o["range"].contains(e.lo, e.hi):
            raise ValueError(f"{prog.name}: output {o['name']}: simulated [{e.lo:g}, {e.hi:g}] "
                             f"outside the analysed range [{o['range'].lo:g}, {o['range'].hi:g}]")


def check_increments(prog: FixedProgram, increments: Mapping[str, float],
                     min_lsb: float = 16.0) -> list[dict[str, Any]]:
    """Accumulating states: the smallest meaningful increment per step must be at least
    ``min_lsb`` resolution steps of the state's format, or the integration stalls."""
    rows = []
    for s in prog.states:
        if s["name"] not in increments:
            continue
        inc, lsb = increments[s["name"]], 2.0 ** -s["frac"]
        rows.append({"state": s["name"], "increment": inc, "lsb": lsb, "ratio": inc / lsb})
        if inc < min_lsb * lsb:
            raise ValueError(f"{prog.name}: state {s['name']}: smallest meaningful increment "
                             f"{inc:g} is below {min_lsb:g} LSB ({lsb:g}) of {format_name(s['frac'])}")
    return rows


def _live(nodes: list[Node], roots) -> list[Node]:
    """The nodes the roots depend on, in order (inputs and states always kept)."""
    by_id = {n.id: n for n in nodes}
    keep: set[str] = set()
    todo = list(roots)
    while todo:
        nid = todo.pop()
        if nid in keep:
            continue
        keep.add(nid)
        n = by_id[nid]
        todo.extend(n.args)
        for _, a, b in n.terms:
            todo.append(a)
            if b is not None:
                todo.append(b)
    return [n for n in nodes if n.id in keep or n.op in ("input", "state")]


def _reads(nodes: list[Node]) -> list[Node]:
    """The nodes in the order the program reads them (operands of each node, in turn)."""
    by_id = {n.id: n for n in nodes}
    out = []
    for n in nodes:
        for a in (*n.args, *(x for _, a, b in n.terms for x in (a, b) if x is not None)):
            out.append(by_id[a])
    return out


def _renamed(nodes: list[Node], rename: Mapping[str, str]) -> list[Node]:
    r = lambda nid: rename.get(nid, nid)  # noqa: E731
    return [replace(n, id=r(n.id), args=tuple(r(a) for a in n.args),
                                terms=tuple((s, r(a), None if b is None else r(b))
                                            for s, a, b in n.terms))
            for n in nodes]


def _explain(prog: FixedProgram) -> list[dict[str, Any]]:
    rows = []
    for i in prog.inputs:
        rows.append({"signal": f"in.{i['name']}", "range": i["range"], "frac": i["frac"],
                     "error": 2.0 ** -(i["frac"] + 1), "source": "declared"})
    for s in prog.states:
        rows.append({"signal": f"state.{s['name']}", "range": s["range"], "frac": s["frac"],
                     "error": prog.node(prog.next_state[s["name"]]).err, "source": s["source"]})
    for o in prog.outputs:
        rows.append({"signal": f"out.{o['name']}", "range": o["range"], "frac": o["frac"],
                     "error": o["error"], "source": "interval arithmetic"})
    for n in prog.step:
        if n.op in ("sgn", "gt", "eq"):
            rows.append({"signal": f"switch {n.label}", "range": None, "frac": None,
                         "error": n.threshold, "source": "branch may differ within this"})
    return rows


def explain_text(prog: FixedProgram, increments: Sequence[Mapping[str, Any]] = ()) -> str:
    lines = [f"{prog.name}: fixed point, int32, margin {prog.margin * 100:g} %",
             f"  {'signal':<22}{'range':>28}  {'format':>9} {'resolution':>11} {'worst error':>12}  source"]
    for r in prog.explain:
        if r["frac"] is None:
            lines.append(f"  {r['signal']:<22}{'':>28}  {'':>9} {'':>11} {r['error']:>12.3g}  {r['source']}")
            continue
        rng = f"[{r['range'].lo:.4g}, {r['range'].hi:.4g}]"
        lines.append(f"  {r['signal']:<22}{rng:>28}  {format_name(r['frac']):>9} "
                     f"{2.0 ** -r['frac']:>11.3g} {r['error']:>12.3g}  {r['source']}")
    for r in increments:
        lines.append(f"  accumulator {r['state']}: smallest meaningful increment {r['increment']:.3g} "
                     f"= {r['ratio']:.3g} LSB")
    return "\n".join(lines)
