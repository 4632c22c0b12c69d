"""Range analysis of the states of a discrete system, for the fixed-point formats.

The range of every state, from the law's structure alone (no simulation, so the same at any
sample rate):

- the clamp where the law has one;
- for a linear block (prefilter, observer, the registers of the supervisor) the exact
  bounded-input bound of its impulse response, driven by the input ranges and started
  anywhere a reset can put it;
- for an integrator (the integral of e, the PID integral term), which no stability argument
  bounds, its *integration band*: it is updated only while its freeze condition is false, and
  that condition holds a test ``|g| > c`` with ``g`` linear in the state (``|s| > s_band``,
  the torque saturation ``|u_raw| > torque_limit``). While it integrates, ``|a x + h| <= c``
  bounds the state by ``(+-c - h) / a``, ``h`` over the ranges of everything else; a step can
  only raise the state when its increment is positive, so the upper bound is taken with the
  increment's signal at its positive part (and the lower with its negative part), plus that
  one step's increment. With the reset values, that interval holds every value the state can
  take, for any input sequence inside the declared ranges (an induction over the steps).

:func:`state_ranges` is the entry point; it takes the parameter values, so it can be called
for several parameter sets. A state none of these bounds is an error, unless the caller
passes the envelope of simulated runs (``envelope``), which then gives it with 8x headroom.
"""
from __future__ import annotations

from functools import lru_cache
from typing import Callable, Mapping

import numpy as np
import sympy as sp

from codegen.backends.fixed.intervals import Interval, interval_of
from codegen.discrete import ContinuousLaw, DiscreteSystem, StateLaw

# A state no structural argument bounds (a law from outside the package without a band or a
# clamp) gets 8x (3 bits) more room than its simulated envelope, on top of the margin.
ENVELOPE_HEADROOM = 8.0
_BIBO_MAX_STEPS = 100_000_000
_BLOCK = 2048


def strip_freeze(expr: sp.Basic, state: str) -> sp.Basic:
    """The update branch of Piecewise((x, frozen), (update, True))."""
    if isinstance(expr, sp.Piecewise) and len(expr.args) == 2:
        (e0, _), (e1, c1) = expr.args
        if isinstance(e0, sp.Symbol) and e0.name == state and c1 == sp.true:
            return e1
    return expr


def _finite(iv: Interval | None) -> Interval | None:
    return iv if iv is not None and np.isfinite(iv.lo) and np.isfinite(iv.hi) else None


class _Open(dict):
    """An environment in which a symbol without a range may take any value."""

    def get(self, key, default=None):
        return super().get(key, _UNBOUNDED)


_UNBOUNDED = Interval(-np.inf, np.inf)


def _try_interval(expr: sp.Basic, env: Mapping[str, Interval]) -> Interval | None:
    """Interval of ``expr`` over ``env``, a symbol without a range taking any value (so a
    clamp bounds what it clamps); None when the result is not finite."""
    try:
        return _finite(interval_of(expr, _Open(env)))
    except ValueError:
        return None


def _bibo(J: np.ndarray, g: list[Interval], x0: list[Interval]) -> list[Interval]:
    """Reachable box of x+ = J x + g, g in a box, x(0) in a box (J stable)."""
    key = (J.tobytes(), J.shape[0], tuple((i.lo, i.hi) for i in g),
           tuple((i.lo, i.hi) for i in x0))
    return list(_bibo_cached(key))


@lru_cache(maxsize=256)
def _bibo_cached(key) -> tuple[Interval, ...]:
    """x_k = J^k x0 + sum_{j<k} J^j g, boxed over every k until J^k < 1e-15, then the forced
    steady state. The powers come in blocks of ``_BLOCK`` (the first by doubling, each next
    one J^m times the one before), so a slow block at a high sample rate (millions of steps)
    costs milliseconds, not a Python loop per step."""
    jb, n, gk, xk = key
    J = np.frombuffer(jb).reshape(n, n)
    gc = np.array([(lo + hi) / 2 for lo, hi in gk])
    gr = np.array([(hi - lo) / 2 for lo, hi in gk])
    xc = np.array([(lo + hi) / 2 for lo, hi in xk])
    xr = np.array([(hi - lo) / 2 for lo, hi in xk])
    lo, hi = np.full(n, np.inf), np.full(n, -np.inf)
    block, jm = np.eye(n)[None], J
    while len(block) < _BLOCK:
        block, jm = np.concatenate([block, np.matmul(jm, block)]), jm @ jm
    forced_c, forced_r = np.zeros(n), np.zeros(n)  # the sums over the steps before the block
    for _ in range(0, _BIBO_MAX_STEPS, _BLOCK):
        absb = np.abs(block)
        pc, pr = block @ gc, absb @ gr  # per step k: J^k gc, |J^k| gr
        cum_c = forced_c + np.cumsum(pc, axis=0) - pc  # sums over j < k
        cum_r = forced_r + np.cumsum(pr, axis=0) - pr
        settled = np.nonzero(absb.reshape(len(block), -1).max(axis=1) < 1e-15)[0]
        k = int(settled[0]) if len(settled) else len(block)
        if k:
            c = block[:k] @ xc + cum_c[:k]
            r = absb[:k] @ xr + cum_r[:k]
            lo, hi = np.minimum(lo, (c - r).min(axis=0)), np.maximum(hi, (c + r).max(axis=0))
        if len(settled):
            c, r = cum_c[k], cum_r[k]
            lo, hi = np.minimum(lo, c - r), np.maximum(hi, c + r)
            return tuple(Interval(float(a), float(b)) for a, b in zip(lo, hi))
        forced_c, forced_r = cum_c[-1] + pc[-1], cum_r[-1] + pr[-1]
        block = np.matmul(jm, block)
    raise ValueError("block does not settle: not bounded-input bounded-output")


# -- integrators: the integration band ------------------------------------------------------
_TESTS = (sp.StrictGreaterThan, sp.GreaterThan, sp.StrictLessThan, sp.LessThan)


def band_facts(cond: sp.Basic, flags: Mapping[str, sp.Basic],
               false: Mapping[sp.Basic, sp.Basic] | None = None) -> list[tuple[sp.Expr, sp.Expr]]:
    """(g, c) such that |g| <= c whenever ``cond`` is false: the tests |g| > c among its
    disjuncts, looked up through the status flags it names (``flags``: their definitions).
    A flag that is a disjunct is false too when ``cond`` is, so it is false inside the
    definitions of the others (saturation is reported only without an encoder fault)."""
    false = dict(false or {})
    if isinstance(cond, sp.Or):
        false.update({a: sp.false for a in cond.args if isinstance(a, sp.Symbol)})
        return [f for a in cond.args for f in band_facts(a, flags, false)]
    if isinstance(cond, sp.Symbol) and cond.name in flags:
        return band_facts(flags[cond.name].xreplace(false), flags, false)
    if isinstance(cond, _TESTS) and isinstance(cond.gts, sp.Abs):
        return [(cond.gts.args[0], cond.lts)]
    return []


def _law_intervals(law: ContinuousLaw, env: Mapping[str, Interval],
                   fixed: Mapping[str, Interval] = {}) -> dict[str, Interval]:
    """``env`` with the interval of every intermediate of the continuous law that has one
    (``fixed``: intervals to take as given)."""
    out = {**env, **fixed}
    for name, expr in law.intermediates:
        if name in fixed:
            continue
        iv = _try_interval(expr, out)
        if iv is None:
            out.pop(name, None)
        else:
            out[name] = iv
    return out


def _through(expr: sp.Basic, law: ContinuousLaw, x: sp.Symbol) -> sp.Basic:
    """``expr`` with the intermediates that lead to ``x`` substituted in (the others stay
    names: their intervals are kept apart from the state's)."""
    inter = {sp.Symbol(n, real=True): e for n, e in law.intermediates}
    reach: dict[sp.Symbol, bool] = {}

    def leads(s: sp.Symbol) -> bool:
        if s not in reach:
            reach[s] = False
            reach[s] = inter[s].has(x) or any(leads(t) for t in inter[s].free_symbols
                                              if t in inter)
        return reach[s]

    for _ in range(len(inter) + 1):
        sub = {s: inter[s] for s in expr.free_symbols if s in inter and leads(s)}
        if not sub:
            break
        expr = expr.xreplace(sub)
    return expr


def _split_linear(g: sp.Expr, x: sp.Symbol, params: set[sp.Symbol]) -> tuple[sp.Expr, sp.Expr] | None:
    """(a, h) with g = a x + h, a parameter-only and not zero, h free of x; else None."""
    a = sp.diff(g, x)
    if a == 0 or not a.free_symbols <= params:
        return None
    h = g - a * x
    return None if h.has(x) else (a, h)


@lru_cache(maxsize=256)
def _band_parts(st: StateLaw, law: ContinuousLaw
                ) -> tuple[list[tuple[sp.Expr, ...]], sp.Symbol | None, sp.Expr | None] | None:
    """The symbolic part of :func:`_integrator_range` (the same at every point of the
    [tuning] box: taken once): the bands (g, c, a, h) of its freeze condition, and the one
    signal v with f = a_f v (else None), or None when it is no integrator with a band."""
    x = sp.Symbol(st.signal.name, real=True)
    f = st.derivative
    if st.discrete is not None or st.clamp is not None or f.has(x):
        return None
    params = {sp.Symbol(p.name, real=True) for p in law.params}
    flags = {sig.name: cond for sig, cond in law.flags}
    bands = []
    for g, c in band_facts(st.freeze, flags):
        split = _split_linear(_through(g, law, x), x, params)
        if split is not None:
            bands.append((g, c, *split))
    if not bands:
        return None
    # f = a_f v, one signal v: a step raises x only where a_f v > 0
    signals = f.free_symbols - params
    v = next(iter(signals)) if len(signals) == 1 else None
    a_f = sp.diff(f, v) if v is not None else None
    if v is None or not a_f.free_symbols <= params or sp.expand(f - a_f * v) != 0:
        v = None
    return bands, v, a_f


def _integrator_range(st: StateLaw, law: ContinuousLaw, env: Mapping[str, Interval],
                      start: Interval, ts: float) -> tuple[Interval, str] | None:
    """The integration-band range of a pure integrator x+ = x + Ts f (module docstring), or
    None when its freeze condition has no usable band or something it reads has no range."""
    parts = _band_parts(st, law)
    if parts is None:
        return None
    bands, v, a_f = parts
    f = st.derivative
    base = _law_intervals(law, env)
    if v is not None and v.name not in base:
        v = None

    def reach(sign: float) -> float | None:
        """The furthest x+ in direction ``sign`` over the steps that move it that way."""
        fixed = {}
        if v is not None:
            af = _try_interval(a_f, base)
            vi = base[v.name]
            up = (af.lo > 0) == (sign > 0)  # the part of v that moves x in this direction
            part = Interval(max(vi.lo, 0.0), vi.hi) if up else Interval(vi.lo, min(vi.hi, 0.0))
            if part.lo > part.hi:
                return -np.inf  # no step moves it this way
            fixed = {v.name: part}
        cond_env = _law_intervals(law, env, fixed)
        lo, hi = -np.inf, np.inf
        for _, c, a, h in bands:
            ai, hi_, ci = (_try_interval(e, cond_env) for e in (a, h, c))
            if ai is None or hi_ is None or ci is None:
                continue
            ends = sorted([(-ci.hi - hi_.hi) / ai.lo, (ci.hi - hi_.lo) / ai.lo])
            lo, hi = max(lo, ends[0]), min(hi, ends[1])
        step = _try_interval(sp.Float(ts) * f, cond_env)
        if step is None or not np.isfinite(lo) or not np.isfinite(hi):
            return None
        return hi + step.hi if sign > 0 else -(lo + step.lo)

    up, down = reach(1.0), reach(-1.0)
    if up is None or down is None:
        return None
    iv = Interval(min(start.lo, -down), max(start.hi, up))
    tests = ", ".join(f"|{g}| <= {c}" for g, c, _, _ in bands)
    return iv, f"integration band ({tests})"


# -- the entry point --------------------------------------------------------------------------
def _step_intervals(system: DiscreteSystem, env: Mapping[str, Interval]) -> dict[str, Interval]:
    """``env`` with the interval of every named local of the step that has one yet."""
    out = dict(env)
    for sym, e in system.step:
        iv = _try_interval(e, out)
        if iv is None:
            out.pop(sym.name, None)
        else:
            out[sym.name] = iv
    return out


def _linear_block(system: DiscreteSystem, members: list[str], env: Mapping[str, Interval],
                  start: Mapping[str, Interval], subs) -> dict[str, Interval] | None:
    """The bounded-input bound of a stable linear block, or None (not one, or an input of
    it has no range yet)."""
    step = dict((s.name, e) for s, e in system.step)
    parts = _block_parts(tuple(strip_freeze(step[f"{m}_next"], m) for m in members),
                         tuple(members))
    if parts is None:
        return None
    jac, rest = parts
    try:
        J = np.array([[float(d.xreplace(subs)) for d in row] for row in jac])
    except TypeError:
        return None
    if np.max(np.abs(np.linalg.eigvals(J))) >= 1.0 - 1e-9:
        return None
    g = [_try_interval(r, env) for r in rest]
    if any(i is None for i in g):
        return None
    return {m: iv.hull(start[m]) for m, iv in zip(members, _bibo(J, g, [start[m] for m in members]))}


@lru_cache(maxsize=256)
def _block_parts(upd: tuple[sp.Expr, ...], members: tuple[str, ...]
                 ) -> tuple[tuple[tuple[sp.Expr, ...], ...], tuple[sp.Expr, ...]] | None:
    """The updates x+ = J x + g of a block as (J, g) in SymPy, or None when one is not linear
    in the block's states (symbolic, the same at every point of the [tuning] box: taken
    once)."""
    syms = [sp.Symbol(m, real=True) for m in members]
    jac = tuple(tuple(sp.diff(u, x) for x in syms) for u in upd)
    if any(d.diff(x).has(*syms) for row in jac for d, x in zip(row, syms)):
        return None
    return jac, tuple(sp.expand(u - sum(d * x for d, x in zip(row, syms)))
                      for u, row in zip(upd, jac))


def state_ranges(system: DiscreteSystem, values: Mapping[str, float],
                 input_ranges: Mapping[str, Interval],
                 envelope: Mapping[str, Interval] | Callable[[], Mapping[str, Interval]] | None = None,
                 spans: Mapping[str, Interval] | None = None) -> dict[str, tuple[Interval, str]]:
    """Range and its source ("clamp", "bounded-input bound", "integration band (...)") per
    state. ``envelope`` (a mapping, or a function that returns one, called only if needed):
    the simulated envelope for a state no structural bound covers; without it such a state is
    a ValueError. ``spans``: parameters and coefficients as intervals (their commissioning
    ranges) for the clamps, the bands and the inputs of the blocks; a block's matrix is taken
    at ``values``."""
    coeffs = system.coefficient_values(values)
    known = {**values, **coeffs}
    subs = {sp.Symbol(k, real=True): v for k, v in known.items()}
    base: dict[str, Interval] = {k: Interval(v, v) for k, v in known.items()}
    base.update(spans or {})
    base.update(input_ranges)
    law = system.continuous
    out: dict[str, tuple[Interval, str]] = {}
    for st in law.states:
        if st.clamp is not None:
            lo, hi = interval_of(st.clamp[0], base).lo, interval_of(st.clamp[1], base).hi
            out[st.signal.name] = (Interval(lo, hi), "clamp")
    # a reset may put a state anywhere its reset expression reaches over the input ranges
    start = {sym.name: interval_of(e, base) for sym, e in system.reset}
    blocks: dict[str, list[StateLaw]] = {}
    for st in law.states:
        blocks.setdefault(st.block or st.signal.name, []).append(st)
    pending = [b for b in blocks.values() if not any(st.signal.name in out for st in b)]
    while pending:
        env = _step_intervals(system, {**base, **{k: v for k, (v, _) in out.items()}})
        left = []
        for members in pending:
            names = [st.signal.name for st in members]
            found = _linear_block(system, names, env, start, subs)
            if found is not None:
                out.update({m: (iv, "bounded-input bound") for m, iv in found.items()})
                continue
            if len(members) == 1:
                got = _integrator_range(members[0], law, env, start[names[0]], values["Ts"])
                if got is not None:
                    out[names[0]] = got
                    continue
            left.append(members)
        if len(left) == len(pending):
            break
        pending = left
    missing = [st.signal.name for b in pending for st in b]
    if missing and envelope is None:
        raise ValueError(f"state {', '.join(missing)}: no range from the law's structure (a "
                         "clamp, a stable linear block, or an integration band |g| > c with g "
                         "linear in the state in its freeze condition)")
    if missing:
        env_map = envelope() if callable(envelope) else envelope
        for m in missing:
            iv = env_map[m].scaled(ENVELOPE_HEADROOM).hull(start[m])
            out[m] = (iv, f"simulated envelope x{ENVELOPE_HEADROOM:g}")
    return {s.name: out[s.name] for s in system.states}
