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
   (1 + margin) in an int32;
3. bounds the worst-case error of every node against exact arithmetic (quantised inputs,
   states and parameters, and every rounding), valid while no switching quantity (sgn argument,
   comparison) is within its own error bound of the threshold.

Operations (the semantics, shared by the generated C helpers and the Python model):

``sum``
    sum of signed terms, each a node or a product of two nodes, accumulated in 64 bits at
    ``acc_frac``: products are exact (int32 x int32), every term is aligned to ``acc_frac`` by a
    rounding right shift or an exact left shift, the total is rounded to the result's frac and
    saturated to int32. ``acc_frac`` is chosen so that no int32 operand values whatever can
    overflow the accumulator: there is no signed overflow for any bit pattern.
``min``, ``max``, ``gt`` (comparison), ``select``
    operands aligned to the coarser frac (rounding), then compared or chosen.
``abs`` (saturating), ``sgn`` (-1, 0, 1 with frac 0), ``convert`` (rounding, saturating).

Rounding is to nearest, ties toward +infinity: ``floor(x / 2^s + 1/2)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import sympy as sp

from codegen.discrete import DiscreteSystem

INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)
MAX_FRAC = 62  # fractional bits of a constant at most (small coefficients)
# States whose range only the simulation gives (integrators) get 8x (3 bits) more room than
# their simulated envelope, on top of the margin.
ENVELOPE_HEADROOM = 8.0
ACC_BITS = 62  # |accumulator| < 2^62 by construction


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
    frac: int | None  # None: a boolean
    iv: Interval | None
    err: float = 0.0
    args: tuple[str, ...] = ()
    terms: tuple[tuple[int, str, str | None], ...] = ()  # (sign, a, b or None)
    acc_frac: int = 0
    name: str = ""  # input/state/param name, or the assignment it computes
    raw: int = 0  # constants
    threshold: float = 0.0  # switching nodes: the error of the quantity compared
    label: str = ""  # switching nodes: what is compared, for the explain table

    def bound(self) -> float:
        """Largest |value| any int32 raw of this node can stand for."""
        if self.op == "param":
            return abs(self.raw) / 2.0**self.frac
        return 2.0 ** (31 - self.frac)


@dataclass
class FixedProgram:
    name: str
    margin: float
    inputs: list[dict[str, Any]]  # name, frac, lo_raw, hi_raw, range
    states: list[dict[str, Any]]  # name, frac, range, source, envelope
    params: list[dict[str, Any]]  # name, frac, raw, value, error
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


class _Lowering:
    """Turns SymPy assignments into nodes, with intervals, formats and error bounds."""

    def __init__(self, prog_params: dict[str, dict[str, Any]], margin: float, prefix: str):
        self.params = prog_params
        self.margin = margin
        self.nodes: list[Node] = []
        self.memo: dict[Any, str] = {}
        self.symbols: dict[str, str] = {}
        self.prefix = prefix
        self.by_id: dict[str, Node] = {}

    def add(self, node: Node) -> str:
        self.nodes.append(node)
        self.by_id[node.id] = node
        return node.id

    def new_id(self) -> str:
        return f"{self.prefix}{len(self.nodes)}"

    def const(self, value: float, frac_hint: int | None = None) -> str:
        key = ("const", value, frac_hint)
        if key in self.memo:
            return self.memo[key]
        frac = frac_for(abs(value), 0.0) if frac_hint is None else frac_hint
        raw = quantise(value, frac)
        nid = self.add(Node(self.new_id(), "param", frac, Interval(value, value),
                            err=abs(raw / 2.0**frac - value), name="", raw=raw))
        self.memo[key] = nid
        return nid

    def n(self, nid: str) -> Node:
        return self.by_id[nid]

    # -- operations -------------------------------------------------------------------
    def sum(self, terms: Sequence[tuple[int, str, str | None]], name: str = "",
            frac: int | None = None) -> str:
        key = ("sum", tuple(terms), frac)
        if key in self.memo:
            return self.memo[key]
        iv = Interval(0.0, 0.0)
        bound = 0.0
        native: list[int] = []
        for sign, a, b in terms:
            na = self.n(a)
            if b is None:
                t_iv, t_bound, f = na.iv, na.bound(), na.frac
            else:
                nb = self.n(b)
                t_iv, t_bound, f = na.iv * nb.iv, na.bound() * nb.bound(), na.frac + nb.frac
            iv = iv + (t_iv if sign > 0 else -t_iv)
            bound += t_bound
            native.append(f)
        acc = min(max(native), int(math.floor(math.log2(2.0**ACC_BITS / bound))))
        if frac is None:
            frac = frac_for(iv.mag, self.margin)
        frac = min(frac, acc)
        err = 2.0 ** -(frac + 1)  # final rounding
        for (sign, a, b), f in zip(terms, native):
            na = self.n(a)
            if b is None:
                err += na.err
            else:
                nb = self.n(b)
                err += na.iv.mag * nb.err + nb.iv.mag * na.err + na.err * nb.err
            if f > acc:
                err += 2.0 ** -(acc + 1)
            if f - acc > ACC_BITS:
                raise ValueError(f"{name}: a term needs a shift of {f - acc} bits")
        nid = self.add(Node(self.new_id(), "sum", frac, iv, err, terms=tuple(terms),
                            acc_frac=acc, name=name))
        self.memo[key] = nid
        return nid

    def convert(self, a: str, frac: int, name: str = "") -> str:
        na = self.n(a)
        if na.frac == frac:
            return a
        key = ("convert", a, frac)
        if key in self.memo:
            return self.memo[key]
        err = na.err + (2.0 ** -(frac + 1) if frac < na.frac else 0.0)
        nid = self.add(Node(self.new_id(), "convert", frac, na.iv, err, args=(a,), name=name))
        self.memo[key] = nid
        return nid

    def at(self, a: str, frac: int) -> str:
        """The value of node ``a`` at ``frac``: a sum is recomputed at that frac directly (one
        rounding), anything else converted."""
        na = self.n(a)
        if na.frac == frac:
            return a
        if na.op == "sum" and frac <= na.acc_frac:
            return self.sum(na.terms, frac=frac)
        return self.convert(a, frac)

    def _aligned(self, ids: Sequence[str]) -> tuple[int, float]:
        frac = min(self.n(i).frac for i in ids)
        err = max(self.n(i).err + (2.0 ** -(frac + 1) if self.n(i).frac > frac else 0.0)
                  for i in ids)
        return frac, err

    def minmax(self, op: str, a: str, b: str, frac: int | None = None) -> str:
        if frac is not None:
            a, b = self.at(a, frac), self.at(b, frac)
        key = (op, a, b)
        if key in self.memo:
            return self.memo[key]
        frac, err = self._aligned((a, b))
        ia, ib = self.n(a).iv, self.n(b).iv
        pick = min if op == "min" else max
        iv = Interval(pick(ia.lo, ib.lo), pick(ia.hi, ib.hi))
        nid = self.add(Node(self.new_id(), op, frac, iv, err, args=(a, b)))
        self.memo[key] = nid
        return nid

    def unary(self, op: str, a: str) -> str:
        key = (op, a)
        if key in self.memo:
            return self.memo[key]
        na = self.n(a)
        if op == "abs":
            node = Node(self.new_id(), "abs", na.frac, na.iv.abs(), na.err, args=(a,))
        else:  # sgn
            iv = Interval(-1.0 if na.iv.lo < 0 else 0.0, 1.0 if na.iv.hi > 0 else 0.0)
            node = Node(self.new_id(), "sgn", 0, iv, 0.0, args=(a,), threshold=na.err)
        nid = self.add(node)
        self.memo[key] = nid
        return nid

    def compare(self, a: str, b: str, op: str = "gt") -> str:
        """a > b (op "gt") or a == b (op "eq"), both at the coarser of their formats."""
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
            frac = min(frac_for(iv.mag, self.margin), max(self.n(a).frac, self.n(b).frac))
        a, b = self.at(a, frac), self.at(b, frac)
        key = ("select", cond, a, b)
        if key in self.memo:
            return self.memo[key]
        err = max(self.n(a).err, self.n(b).err)
        nid = self.add(Node(self.new_id(), "select", frac, iv, err, args=(cond, a, b)))
        self.memo[key] = nid
        return nid

    # -- SymPy -> nodes ---------------------------------------------------------------
    def lower(self, expr: sp.Basic) -> str:
        if isinstance(expr, sp.Symbol):
            return self.symbols[expr.name]
        if expr.is_Number:
            return self.const(float(expr))
        if isinstance(expr, sp.logic.boolalg.BooleanAtom):
            raise ValueError("constant condition")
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

    def lower_at(self, expr: sp.Basic, frac: int) -> str:
        """Lower ``expr`` so that its value comes out at ``frac`` (a state's format): clamps and
        branch selections are done at that frac, sums computed there directly."""
        if isinstance(expr, sp.Piecewise):
            out = self.lower_at(expr.args[-1].expr, frac)
            for e, c in reversed(expr.args[:-1]):
                out = self.select(self.lower(c), self.lower_at(e, frac), out, frac=frac)
            return out
        if isinstance(expr, (sp.Min, sp.Max)):
            ids = [self.lower_at(a, frac) for a in sorted(expr.args, key=sp.default_sort_key)]
            out = ids[0]
            for i in ids[1:]:
                out = self.minmax("min" if isinstance(expr, sp.Min) else "max", out, i, frac=frac)
            return out
        return self.at(self.lower(expr), frac)

    def _term(self, expr: sp.Expr) -> tuple[int, str, str | None]:
        coeff, factors = expr.as_coeff_mul()
        sign = 1
        if coeff.is_Number and float(coeff) < 0:
            sign, coeff = -1, -coeff
        ids = [self.lower(f) for f in factors]
        if coeff != 1:
            ids.insert(0, self.const(float(coeff)))
        while len(ids) > 2:
            ids = [self.sum([(1, ids[0], ids[1])])] + ids[2:]
        return (sign, ids[0], ids[1] if len(ids) > 1 else None)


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

    params = {}
    for name, v in known.items():
        if name in used:
            frac = frac_for(abs(v), 0.0)
            raw = quantise(v, frac)
            params[name] = {"name": name, "frac": frac, "raw": raw, "value": v,
                            "error": abs(raw / 2.0**frac - v)}

    def start(prefix: str) -> _Lowering:
        low = _Lowering(params, margin, prefix)
        for name, p in params.items():
            nid = low.add(Node(f"p->{name}", "param", p["frac"], Interval(p["value"], p["value"]),
                               err=p["error"], name=name, raw=p["raw"]))
            low.symbols[name] = nid
        return low

    inputs = []
    for s in system.inputs:
        iv = input_ranges[s.name]
        frac = frac_for(iv.mag, 0.0)
        inputs.append({"name": s.name, "unit": s.unit, "doc": s.doc, "frac": frac,
                       "range": iv, "lo_raw": quantise(iv.lo, frac), "hi_raw": quantise(iv.hi, frac)})

    def add_inputs(low: _Lowering) -> None:
        for i in inputs:
            nid = low.add(Node(f"in_{i['name']}", "input", i["frac"], i["range"],
                               err=2.0 ** -(i["frac"] + 1), name=i["name"]))
            low.symbols[i["name"]] = nid

    states = []
    for s in system.states:
        iv, source = ranges[s.name]
        frac = frac_for(iv.mag, margin)
        states.append({"name": s.name, "unit": s.unit, "doc": s.doc, "frac": frac, "range": iv,
                       "source": source, "envelope": envelope[s.name]})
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
            nid = low.lower_at(expr, state_frac[st])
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
        if expr.is_Number:
            nid = rlow.const(float(expr), frac)
        else:
            nid = rlow.lower_at(expr, frac)
        reset_state[sym.name] = nid
    step_roots = [o["node"] for o in outputs] + list(next_state.values()) + list(flags.values())
    prog = FixedProgram(system.name, margin, inputs, states, list(params.values()),
                        _live(step_nodes, step_roots), _live(rlow.nodes, reset_state.values()),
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
    """The nodes the roots depend on, in order (inputs, states and parameters always kept)."""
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
    return [n for n in nodes if n.id in keep or n.op in ("input", "state")
            or (n.op == "param" and n.name)]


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
