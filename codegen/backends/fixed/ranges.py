"""Range analysis of the states of a discrete system, for the fixed-point formats.

The range of every state: the clamp where the law has one; for a linear block (prefilter,
observer) the exact bounded-input bound of its impulse response, driven by the input ranges
and started anywhere a reset can put it; for the integrators (integral of e, PID integral
term), which no range argument bounds on its own, the envelope of the simulated scenarios
with headroom.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import sympy as sp

from codegen.backends.fixed.intervals import Interval, interval_of
from codegen.discrete import DiscreteSystem

# States whose range only the simulation gives (integrators) get 8x (3 bits) more room than
# their simulated envelope, on top of the margin.
ENVELOPE_HEADROOM = 8.0


def strip_freeze(expr: sp.Basic, state: str) -> sp.Basic:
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
                 envelope: Mapping[str, Interval],
                 spans: Mapping[str, Interval] | None = None) -> dict[str, tuple[Interval, str]]:
    """Range and its source ("clamp", "bounded-input bound", "simulated envelope") per state.
    ``spans``: parameters and coefficients as intervals (their commissioning ranges) for the
    clamps and the inputs of the blocks; a block's matrix is taken at ``values``."""
    coeffs = system.coefficient_values(values)
    known = {**values, **coeffs}
    env: dict[str, Interval] = {k: Interval(v, v) for k, v in known.items()}
    env.update(spans or {})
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
            lo, hi = interval_of(law.clamp[0], env).lo, interval_of(law.clamp[1], env).hi
            out[law.signal.name] = (Interval(lo, hi), "clamp")
            env[law.signal.name] = Interval(lo, hi)
            done.add(law.signal.name)
    for members in blocks.values():
        if any(m in done for m in members):
            continue
        syms = [sp.Symbol(m, real=True) for m in members]
        upd = [strip_freeze(step[f"{m}_next"], m) for m in members]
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
