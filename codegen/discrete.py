"""The discrete system: the plain data object every later stage consumes.

A controller is written as a continuous law (:class:`ContinuousLaw`): outputs as expressions of
inputs, states and parameters, and the time derivative of every state. :func:`discretise` turns
it into a :class:`DiscreteSystem` for a fixed sample time:

1. outputs are computed from the present state and inputs;
2. then the next state is computed from the present state, the inputs and the outputs.

Discretisation methods (``method``):

``euler``
    forward Euler for every state: ``x+ = x + Ts * f(x, w)``.
``tustin``
    for the states whose derivative is linear in their own block of states (prefilter,
    observer): the trapezoidal rule ``x+ = x + Ts/2 (f(x, w) + f(x+, w))`` solved for ``x+``,
    with the inputs ``w`` held over the sample. Its poles are Tustin's map
    ``z = (1 + s Ts/2) / (1 - s Ts/2)``, stable for every stable ``s``. States whose derivative
    does not depend on any state (pure integrators) and nonlinear ones (the adaptive gain) use
    forward Euler, where the two rules agree or the trapezoid has no closed form.

A state may carry a *freeze* condition (a SymPy boolean): while it holds the state keeps its
value (integral and gain adaptation frozen under torque saturation), and a *clamp* (lo, hi).

Parameters are symbols; products of parameters that the step needs (``A*lambda**2``, the
Tustin coefficients) are hoisted into *coefficients*, computed once at generation time, so a
step has no division and no parameter-only arithmetic. Common subexpressions of the step are
shared with ``sympy.cse``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import Callable, Mapping, Sequence

import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

METHODS = ("euler", "tustin")


@dataclass(frozen=True)
class Signal:
    name: str
    unit: str
    doc: str


@dataclass(frozen=True)
class Param:
    name: str
    unit: str
    doc: str


@dataclass(frozen=True)
class StateLaw:
    signal: Signal
    derivative: sp.Expr
    reset: sp.Expr  # initial value, from inputs and parameters (bumpless start)
    freeze: sp.Basic = sp.false  # keep the value while this holds
    clamp: tuple[sp.Expr, sp.Expr] | None = None
    block: str = ""  # states of one linear block are discretised together
    discrete: sp.Basic | None = None  # a sampled-data state: its next value, not a derivative


@dataclass(frozen=True)
class ContinuousLaw:
    name: str
    doc: str
    inputs: tuple[Signal, ...]
    params: tuple[Param, ...]
    intermediates: tuple[tuple[str, sp.Expr], ...]  # named, in order, for printing
    outputs: tuple[tuple[Signal, sp.Expr], ...]  # first: torque
    flags: tuple[tuple[Signal, sp.Basic], ...]  # boolean outputs (status bits)
    states: tuple[StateLaw, ...]
    # flags the step branches on, in order (codegen.flow): each taken once, then a path per
    # outcome, rather than a selection in every state it holds
    gates: tuple[str, ...] = ()


@dataclass(frozen=True)
class DiscreteSystem:
    """Ordered assignments of one controller step, in SymPy expressions over named symbols.

    ``coefficients`` depend only on parameters; ``step`` assigns, in order, shared
    intermediates, then the outputs and flags (by their names), then ``<state>_next``.
    ``reset`` assigns every state from the inputs at enable time.
    """

    name: str
    doc: str
    method: str
    sample_time_s: float
    inputs: tuple[Signal, ...]
    states: tuple[Signal, ...]
    outputs: tuple[Signal, ...]
    flags: tuple[Signal, ...]
    params: tuple[Param, ...]
    coefficients: tuple[tuple[sp.Symbol, sp.Expr], ...]
    step: tuple[tuple[sp.Symbol, sp.Basic], ...]
    reset: tuple[tuple[sp.Symbol, sp.Expr], ...]
    continuous: ContinuousLaw = field(repr=False)

    # -- numeric evaluation (used by tests and the derive printout, not by generated code) --
    def coefficient_values(self, param_values: Mapping[str, float]) -> dict[str, float]:
        env = self._coefficient_run(param_values, {})
        return {sym.name: float(env[sym.name]) for sym, _ in self.coefficients}

    @cached_property
    def _coefficient_run(self) -> Callable[..., dict[str, float]]:
        """The coefficients as one Python function of the parameter values (printed once)."""
        return _compile(self.coefficients, {})

    def evaluator(self, param_values: Mapping[str, float]) -> Callable[..., dict[str, float]]:
        """A float64 function (inputs, state) -> outputs, flags and next states, by name."""
        return _compile(self.step, {**param_values, **self.coefficient_values(param_values)})

    def reset_evaluator(self, param_values: Mapping[str, float]) -> Callable[..., dict[str, float]]:
        """A float64 function (inputs) -> initial state, by name."""
        run = _compile(self.reset, {**param_values, **self.coefficient_values(param_values)})
        names = [sym.name for sym, _ in self.reset]
        return lambda inputs: {n: float(v) for n, v in run(inputs, {}).items() if n in names}


class _LocalsPrinter(PythonCodePrinter):
    """Python source of an expression whose symbols are the locals ``names`` gives them."""

    def __init__(self, names: Mapping[str, str]):
        super().__init__({"fully_qualified_modules": True})
        self._names = names

    def _print_Symbol(self, expr: sp.Symbol) -> str:
        return self._names[expr.name]


def _compile(assignments, known: Mapping[str, float]) -> Callable[..., dict[str, float]]:
    """Ordered assignments as one Python function of the names not in ``known`` (printed
    once, the constants read at run time rather than substituted into the expressions)."""
    names: dict[str, str] = {}
    for sym, expr in assignments:
        for s in sorted(expr.free_symbols, key=lambda s: s.name):
            names.setdefault(s.name, f"_{len(names)}")
        names.setdefault(sym.name, f"_{len(names)}")
    assigned = [sym.name for sym, _ in assignments]
    reads = [n for n in names if n not in assigned]
    printer = _LocalsPrinter(names)
    lines = ["def run(inputs, state):", "    env = {**inputs, **state}"]
    lines += [f"    {names[n]} = {'known' if n in known else 'env'}[{n!r}]" for n in reads]
    for sym, expr in assignments:
        lines.append(f"    {names[sym.name]} = env[{sym.name!r}] = {printer.doprint(expr)}")
    lines.append("    return env")
    scope = {"math": math, "known": dict(known)}
    exec(compile("\n".join(lines), "<discrete step>", "exec"), scope)  # noqa: S102
    return scope["run"]


def numpy_function(args: Sequence[sp.Symbol], expr, ordered: bool = True) -> Callable:
    """``expr`` as a numpy function of ``args``: numpy's printer and numpy itself as the
    namespace (the code names numpy.sqrt etc., the functions lambdify's "numpy" calls),
    since "from numpy import *" (lambdify's "numpy") would load all of numpy's submodules.
    ``ordered`` false: the terms in SymPy's own order rather than sorted for reading (a
    third of the printing time; the sums and products are then rounded in another order)."""
    import numpy as np
    from sympy.printing.numpy import NumPyPrinter

    settings = {"fully_qualified_modules": True, **({} if ordered else {"order": "none"})}
    return sp.lambdify(list(args), expr, [{"numpy": np}], printer=NumPyPrinter(settings),
                       docstring_limit=0)


def numpy_source(fn: Callable) -> str:
    """The source of a function :func:`numpy_function` made (lambdify keeps it in linecache)."""
    import inspect

    return inspect.getsource(fn)


def numpy_function_from_source(source: str) -> Callable:
    """The function of a :func:`numpy_source` text, in lambdify's namespace for it (numpy by
    its module name, as the printer qualifies every call)."""
    import builtins

    import numpy as np

    scope = {"numpy": np, "builtins": builtins, "range": range}
    exec(compile(source, "<lambdified>", "exec"), scope)  # noqa: S102 -- our own package data
    (name,) = [k for k, v in scope.items() if callable(v) and k.startswith("_lambdifygenerated")]
    return scope[name]


def selected_symbols(expr: sp.Basic) -> set[str] | None:
    """The names an update only picks from (one symbol, or a Piecewise whose every branch is
    a symbol: a last-value register), or None when it computes anything."""
    values = [e for e, _ in expr.args] if isinstance(expr, sp.Piecewise) else [expr]
    if not all(isinstance(v, sp.Symbol) for v in values):
        return None
    return {v.name for v in values}


def _is_param_only(expr: sp.Basic, params: set[sp.Symbol]) -> bool:
    return bool(expr.free_symbols) and expr.free_symbols <= params


class _Hoister:
    """Replaces parameter-only factors by coefficient symbols c0, c1, ... (deduplicated)."""

    def __init__(self, params: set[sp.Symbol]):
        self.params = params
        self.table: dict[sp.Expr, sp.Symbol] = {}
        self.order: list[tuple[sp.Symbol, sp.Expr]] = []

    def coefficient(self, expr: sp.Expr) -> sp.Expr:
        expr = _canonical(expr)
        if expr.is_Symbol or expr.is_Number:
            return expr
        if expr.could_extract_minus_sign():
            return -self.coefficient(-expr)
        if expr not in self.table:
            sym = sp.Symbol(f"c{len(self.order)}", real=True)
            self.table[expr] = sym
            self.order.append((sym, expr))
        return self.table[expr]

    def __call__(self, expr: sp.Basic) -> sp.Basic:
        if isinstance(expr, (sp.Symbol, sp.Number, sp.logic.boolalg.BooleanAtom)):
            return expr
        if _is_param_only(expr, self.params):
            return self.coefficient(expr)
        if isinstance(expr, sp.Piecewise):
            return sp.Piecewise(*[(self(e), self(c)) for e, c in expr.args])
        if expr.is_Add:
            expanded = sp.expand(expr)
            if not expanded.is_Add:
                return self(expanded)
            groups: dict[sp.Expr, sp.Expr] = {}
            order: list[sp.Expr] = []
            for term in expanded.args:
                coeff, rest = _split_params(term, self.params)
                if rest not in groups:
                    groups[rest] = sp.S.Zero
                    order.append(rest)
                groups[rest] += coeff
            # Terms that share a coefficient are summed before the multiply:
            # c*(pf_pos - theta) rather than c*pf_pos - c*theta (one multiply fewer, and the
            # rounding error scales with the difference, not with the operands).
            buckets: dict[sp.Expr, sp.Expr] = {}
            for r in order:
                coeff = groups[r]
                if coeff == 0:
                    continue
                inner = self(r) if r != 1 else sp.S.One
                if coeff.free_symbols:
                    c = self.coefficient(coeff)
                    sign = sp.S.One
                    if c.could_extract_minus_sign():
                        c, sign = -c, sp.S.NegativeOne
                else:
                    c, sign = sp.S.One, sp.nsimplify(coeff)
                buckets[c] = buckets.get(c, sp.S.Zero) + sign * inner
            return sp.Add(*[c * part for c, part in buckets.items()])
        if expr.is_Mul:
            coeff, rest = _split_params(expr, self.params)
            if coeff != 1:
                return self._scaled(coeff, rest)
            return expr.func(*[self(a) for a in expr.args])
        if isinstance(expr, sp.Pow) and _is_param_only(expr.base, self.params):
            return self.coefficient(expr)
        return rebuilt(expr, [self(a) for a in expr.args])

    def _scaled(self, coeff: sp.Expr, rest: sp.Expr) -> sp.Expr:
        inner = self(rest) if rest != 1 else sp.S.One
        if coeff == 0:
            return sp.S.Zero
        c = self.coefficient(coeff) if coeff.free_symbols else sp.nsimplify(coeff)
        return c * inner


@lru_cache(maxsize=4096)
def _canonical(expr: sp.Expr) -> sp.Expr:
    """The form a coefficient is kept in (the same parameter products recur in every law)."""
    return sp.nsimplify(expr) if expr.is_Float else sp.factor_terms(sp.together(expr))


def rebuilt(expr: sp.Basic, args) -> sp.Basic:
    """``expr`` with new ``args``: itself when none changed; a Min, Max, comparison, Abs or
    sign without SymPy's attempt to decide it (``_find_localzeros``, ``is_ge``, the sign of
    the argument: queries through the assumptions that cost milliseconds per node and decide
    nothing among the signals and parameters of a law, real symbols whose order and sign no
    assumption fixes), the rest evaluated."""
    args = list(args)
    if all(a is b for a, b in zip(args, expr.args)):
        return expr
    if isinstance(expr, (sp.Min, sp.Max, sp.Abs, sp.sign, sp.core.relational.Relational)):
        return expr.func(*args, evaluate=False)
    return expr.func(*args)


def _held(cls: type) -> type:
    """A subclass of the lattice ``cls`` (Min, Max) that is built unevaluated, with the same
    name: the same hash, sort key and printed form, so that ``sympy.cse`` orders and shares
    its nodes exactly as it does the originals'."""

    def __new__(kind, *args, **options):
        options["evaluate"] = False
        return cls.__new__(kind, *args, **options)

    return type(cls.__name__, (cls,), {"__new__": __new__, "__module__": __name__})


_HELD = {sp.Min: _held(sp.Min), sp.Max: _held(sp.Max)}
_UNHELD = {v: k for k, v in _HELD.items()}


def _retyped(expr: sp.Basic, table: Mapping[type, type]) -> sp.Basic:
    """``expr`` with every node of a type in ``table`` rebuilt, unevaluated, as its image."""
    if not expr.args:
        return expr
    args = [_retyped(a, table) for a in expr.args]
    kind = table.get(type(expr))
    if kind is not None:
        return kind(*args, evaluate=False)
    return rebuilt(expr, args)


def held_cse(exprs: Sequence[sp.Basic], **options):
    """``sympy.cse(exprs, **options)`` with the same result, without its cost on a clamp:
    cse rebuilds every node whose arguments it replaced, and a rebuilt Min or Max is
    evaluated (``_find_localzeros``: pairwise comparisons through the assumptions, most of
    the cost of a derivation, that decide nothing among the real symbols of a law; see
    :func:`rebuilt`). Here they are rebuilt unevaluated (:func:`_held`), then turned back."""
    repl, reduced = sp.cse([_retyped(e, _HELD) for e in exprs], **options)
    return ([(s, _retyped(e, _UNHELD)) for s, e in repl],
            [_retyped(e, _UNHELD) for e in reduced])


def substituted(expr: sp.Basic, rule: Mapping[sp.Basic, sp.Basic]) -> sp.Basic:
    """``expr.xreplace(rule)``, rebuilt with :func:`rebuilt`."""
    if expr in rule:
        return rule[expr]
    if not expr.args:
        return expr
    return rebuilt(expr, [substituted(a, rule) for a in expr.args])


def _split_params(term: sp.Expr, params: set[sp.Symbol]) -> tuple[sp.Expr, sp.Expr]:
    """term = coeff * rest with coeff free of signals."""
    factors = term.args if term.is_Mul else (term,)
    coeff, rest = [], []
    for fct in factors:
        if fct.is_Number or _is_param_only(fct, params):
            coeff.append(fct)
        else:
            rest.append(fct)
    return sp.Mul(*coeff), sp.Mul(*rest)


@dataclass(frozen=True)
class StateBlock:
    """States discretised together: one ``block`` of a law, or one state on its own.

    ``linear``: every derivative is linear in the block's states, reads no state of another
    block and has no switching (Piecewise, Abs, sign); ``depends``: some derivative reads a
    block state (not a pure integrator). Tustin treats the blocks that are both: the linear
    blocks (prefilter, observer)."""

    name: str
    members: tuple[StateLaw, ...]
    linear: bool
    depends: bool

    @property
    def linear_block(self) -> bool:
        return self.linear and self.depends


def state_blocks(law: ContinuousLaw) -> list[StateBlock]:
    """The continuous states of ``law`` (sampled-data states left out) in their blocks."""
    states = {s.signal.name: sp.Symbol(s.signal.name, real=True) for s in law.states}
    blocks: dict[str, list[StateLaw]] = {}
    for s in law.states:
        if s.discrete is None:
            blocks.setdefault(s.block or s.signal.name, []).append(s)
    out = []
    for name, members in blocks.items():
        syms = [states[s.signal.name] for s in members]
        linear = all(
            sp.diff(s.derivative, x).free_symbols.isdisjoint(states.values())
            for s in members for x in syms
        ) and all(
            s.derivative.free_symbols.isdisjoint(set(states.values()) - set(syms)) for s in members
        ) and not any(s.derivative.has(sp.Piecewise, sp.Abs, sp.sign) for s in members)
        depends = any(s.derivative.has(*syms) for s in members)
        out.append(StateBlock(name, tuple(members), linear, depends))
    return out


def next_states(law: ContinuousLaw, Ts: sp.Symbol, method: str) -> dict[str, sp.Expr]:
    """Unfrozen, unclamped next value of every state (the method's rule for each block)."""
    return dict(_next_states(law, Ts, method))


@lru_cache(maxsize=64)
def _next_states(law: ContinuousLaw, Ts: sp.Symbol, method: str) -> tuple[tuple[str, sp.Expr], ...]:
    nxt: dict[str, sp.Expr] = {}
    for s in law.states:
        if s.discrete is not None:
            nxt[s.signal.name] = s.discrete
    for block in state_blocks(law):
        members = block.members
        syms = [sp.Symbol(s.signal.name, real=True) for s in members]
        if method == "tustin" and block.linear_block:
            for s, value in zip(members, _tustin(tuple(syms), tuple(s.derivative for s in members),
                                                 Ts)):
                nxt[s.signal.name] = value
        else:
            for s, x in zip(members, syms):
                nxt[s.signal.name] = x + Ts * s.derivative
    return tuple(nxt.items())


@lru_cache(maxsize=64)
def _tustin(syms: tuple[sp.Symbol, ...], derivatives: tuple[sp.Expr, ...],
            Ts: sp.Symbol) -> tuple[sp.Expr, ...]:
    """Next values of a linear block by the trapezoidal rule (the prefilter is the same block
    in every law: solved once)."""
    new = [sp.Symbol(f"{x.name}__new", real=True) for x in syms]
    eqs = [n - x - Ts / 2 * (d + d.subs(dict(zip(syms, new)), simultaneous=True))
           for n, x, d in zip(new, syms, derivatives)]
    # simplify=False: the solution is expanded below, simplifying it first gives the same
    # terms; check=False: no test of the solution against the symbols' assumptions (that it is
    # real: undecidable for real parameters, so it never excludes it). Together most of the
    # cost of solve.
    sol = sp.solve(eqs, new, dict=True, simplify=False, check=False)[0]
    return tuple(sp.expand(sol[n]) for n in new)


def discretise(law: ContinuousLaw, method: str, sample_time_s: float,
               Ts: sp.Symbol) -> DiscreteSystem:
    if method not in METHODS:
        raise ValueError(f"discretisation '{method}': expected one of {', '.join(METHODS)}")
    params = {sp.Symbol(p.name, real=True) for p in law.params}
    hoist = _Hoister(params)

    # Flags first (the outputs may depend on them: zero torque on a fault), then outputs.
    named: list[tuple[sp.Symbol, sp.Basic]] = []
    for sig, cond in law.flags:
        named.append((sp.Symbol(sig.name), cond))
    for sig, expr in law.outputs:
        named.append((sp.Symbol(sig.name, real=True), expr))
    raw_next = next_states(law, Ts, method)
    for s in law.states:
        x = sp.Symbol(s.signal.name, real=True)
        value = raw_next[s.signal.name]
        if s.clamp is not None:
            # unevaluated, as in rebuilt(): nothing of a law's clamp dominates another part
            value = sp.Min(sp.Max(value, s.clamp[0], evaluate=False), s.clamp[1],
                           evaluate=False)
        if s.freeze is not sp.false:
            value = sp.Piecewise((x, s.freeze), (value, True))
        named.append((sp.Symbol(f"{s.signal.name}_next", real=True), value))

    # The intermediates of the law are substituted in, hoisted, then shared again by cse.
    inter = {sp.Symbol(n, real=True): e for n, e in law.intermediates}

    def expand_all(e: sp.Basic) -> sp.Basic:
        for _ in range(len(inter) + 1):
            e2 = substituted(e, inter)
            if e2 == e:
                return e
            e = e2
        return e

    hoisted = [(sym, hoist(expand_all(expr))) for sym, expr in named]
    # State updates refer to outputs (applied torque, saturation flag) by their names, so the
    # outputs are assigned first and the state updates read them.
    repl, reduced = held_cse([e for _, e in hoisted],
                             symbols=sp.numbered_symbols("w", real=True), order="canonical")
    step = _dependency_order(list(repl) + [(sym, e) for (sym, _), e in zip(hoisted, reduced)])

    reset = [(sp.Symbol(s.signal.name, real=True), hoist(expand_all(s.reset))) for s in law.states]
    return DiscreteSystem(
        name=law.name, doc=law.doc, method=method, sample_time_s=sample_time_s,
        inputs=law.inputs, states=tuple(s.signal for s in law.states),
        outputs=tuple(sig for sig, _ in law.outputs), flags=tuple(sig for sig, _ in law.flags),
        params=law.params, coefficients=tuple(hoist.order), step=tuple(step),
        reset=tuple(reset), continuous=law,
    )


def _dependency_order(assignments: list[tuple[sp.Symbol, sp.Basic]]) -> list[tuple[sp.Symbol, sp.Basic]]:
    """Every assignment after those it reads (shared subexpressions may read flags); otherwise
    the given order."""
    assigned = {sym for sym, _ in assignments}
    done: set[sp.Symbol] = set()
    out: list[tuple[sp.Symbol, sp.Basic]] = []
    pending = list(assignments)
    while pending:
        for i, (sym, expr) in enumerate(pending):
            if (expr.free_symbols & assigned) <= done:
                out.append(pending.pop(i))
                done.add(sym)
                break
        else:
            raise ValueError("circular assignments: " + ", ".join(s.name for s, _ in pending))
    return out
