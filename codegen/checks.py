"""Parameters that cannot work, found before anything is written: the rules (as data and pure
functions) and the one-line problems they give. ``asmcgen generate`` (and every command that
builds a drop) refuses them, ``asmcgen simulate`` and ``faults`` warn (docs/bad-input.md).

The rules read the controller's SymPy law and discrete system (``codegen.discrete``), never a
controller's name: a law loaded with ``--controller-file`` is checked as the built-ins are.
Ts is the sample time, s a continuous pole, z a discrete one.

``pole``
    Every *linear block* of the law -- states discretised together whose derivatives are
    linear in them and read them: the reference prefilter, the disturbance observer
    (``codegen.discrete.state_blocks``) -- has, discretised by the law's method at the
    parameter values, every eigenvalue of its state-transition matrix inside the unit circle
    by :data:`POLE_MARGIN`: ``|z| <= 1 - 1e-6``. (A pole nearer the circle is a mode longer
    than 10^6 samples, within 17 float32 steps of 1.) Forward Euler maps a real pole to
    z = 1 + s Ts: there the rule is ``|s| Ts < 2`` (``L*Ts < 2`` for the observer). Pure
    integrators (integral of e, PID's integral term, the trim) and the adaptive gain are not
    linear blocks; the closed loop below holds the integrators.
``warping``
    Where Tustin maps a block, every continuous pole of it has
    ``|s| Ts < TUSTIN_WARP_LIMIT = 2``. Tustin keeps a stable pole stable,
    z = (1 + s Ts/2) / (1 - s Ts/2), but at |s| Ts = 2 a real pole lands on z = 0 and beyond
    it on the negative axis: a mode that changes sign every sample, which no continuous pole
    does (a resonance at that rate is mapped 21 % low, 2/Ts atan(|s| Ts/2)).
``closed loop``
    The law's linear part -- switching terms sgn(.) dropped, no saturation, no fault, nothing
    frozen, states with nonlinear dynamics (the adaptive gain) held at their start value, and
    only the states that reach the torque (SMC's integral of e, read only by sgn(s), does
    not) -- in the loop with the nominal plant A theta'' + B theta' = u held over each sample
    (zero-order hold), the speed measured exactly and the contact force K_c b/2pi theta: every
    pole of the sampled loop has ``|z| <= 1 - POLE_MARGIN``, and every pole of the continuous
    loop (the bandwidths: lambda, L, the prefilter's wn) lies below the Nyquist rate,
    ``|s| Ts < NYQUIST_LIMIT = pi``. Checked once the blocks pass (their poles are among the
    loop's). A necessary condition only: the nominal loop has no sensor or current-loop lag
    (PID: the exact-speed loop is unstable from lambda = 669 rad/s at 1 kHz; with the
    simulated speed estimate, a backward difference through a 1 ms filter, from 340).
``coefficient``
    Every parameter of the step and every hoisted coefficient is finite and a constant of the
    drop's numeric type; the back end says which (``Backend.constant_problem``): float32 and
    float64 overflow, or a nonzero value below the smallest normal; fixed point beyond an
    int32, or rounding to zero. (The fixed-point format design raises its own errors, one line
    naming the controller.) Without a back end (the float64 reference): finite only.

A problem is one line: the controller, the block or coefficient, the pole or value, and the
fix -- the parameter-file keys that set it, with the value where the rule starts to hold, and
another method or numeric type if that one passes. Which key sets which law parameter is found
by perturbing each key through the tuning rule (``Controller.gains``) and the shared values
(``derive_control.common_values``): no controller has to declare it.

For ``<c>_params_compute()`` in C: :data:`RULES` (names and bounds), :func:`block_limits`
(each linear block's continuous poles as SymPy expressions of the law's parameters, with the
bound on |s| Ts of its method) and ``Backend.constant_problem`` are the same rules as data.

Pure: no file access.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Callable, Mapping, Sequence

import numpy as np
import sympy as sp

from codegen import controllers as registry
from codegen import derived_laws
from codegen.controllers import ControllerError, common
from codegen.derive_control import common_values, param_values, plant_values, system_for
from codegen.discrete import (METHODS, ContinuousLaw, DiscreteSystem, next_states, numpy_function,
                              numpy_function_from_source, numpy_source,
                              state_blocks)
from codegen.params import ConfigError, Params, schema

POLE_MARGIN = 1e-6  # every discrete pole: |z| <= 1 - POLE_MARGIN
TUSTIN_WARP_LIMIT = 2.0  # a Tustin-mapped block pole: |s| * Ts < 2
NYQUIST_LIMIT = math.pi  # a pole of the continuous closed loop: |s| * Ts < pi
EULER_REAL_LIMIT = 2.0  # forward Euler, real pole: z = 1 - |s| Ts inside the circle


@dataclass(frozen=True)
class Rule:
    name: str
    bound: float
    applies_to: str


RULES = (
    Rule("pole", 1.0 - POLE_MARGIN, "|z| of every discrete pole of a linear block"),
    Rule("warping", TUSTIN_WARP_LIMIT, "|s|*Ts of every continuous pole of a Tustin block"),
    Rule("closed loop", 1.0 - POLE_MARGIN,
         "|z| of every pole of the sampled loop of the linear part on the nominal plant"),
    Rule("nyquist", NYQUIST_LIMIT, "|s|*Ts of every pole of that loop in continuous time"),
    Rule("coefficient", math.nan, "every parameter and coefficient: Backend.constant_problem"),
)


@dataclass(frozen=True)
class Problem:
    """One thing that cannot work. ``line()`` is what the user reads."""

    controller: str
    rule: str  # a RULES name
    subject: str  # "observer", "closed loop", "coefficient c7 = ..."
    what: str  # the pole or value and the bound it breaks
    symbols: frozenset[str]  # the law parameters that set it
    fix: str = ""
    value: complex | None = None  # the offending pole or constant
    also: tuple[str, ...] = ()  # other controllers with the same problem (the prefilter's)

    @property
    def key(self) -> tuple[str, str]:
        return self.controller, self.subject.split(" = ")[0]

    def line(self) -> str:
        text = f"{', '.join((self.controller, *self.also))}: {self.subject} {self.what}"
        return f"{text}: {self.fix}" if self.fix else text


@dataclass(frozen=True)
class BlockLimit:
    """A linear block's continuous poles (SymPy, over the law's parameters) and the bound on
    |s| * Ts that its method gives: for ``<c>_params_compute()``."""

    block: str
    states: tuple[str, ...]
    poles: tuple[sp.Expr, ...] | None  # None: no closed form (a block of more than 3 states)
    rule: str  # "warping" (Tustin) or "pole" (Euler: the bound holds for a real pole)
    bound: float


# -- the symbolic part, once per discrete system ----------------------------------------------
# Every number an analysis needs is one entry of a single lambdified list (``_Analysis.fn``);
# the fields below hold indices into it.
@dataclass(frozen=True)
class _Block:
    name: str
    states: tuple[str, ...]
    tustin: bool
    continuous: int  # its continuous matrix
    discrete: int  # its state-transition matrix
    poles: tuple[sp.Expr, ...] | None  # continuous poles in closed form (distinct)
    continuous_poles: int | None  # those poles (exact, also when repeated)
    discrete_poles: int | None  # the discrete poles in closed form
    symbols: frozenset[str]


@dataclass(frozen=True)
class _Loop:
    states: tuple[str, ...]
    parts: tuple[int, ...]  # Jcc, Jcp, Fc, Fp, Cu, Du
    symbols: frozenset[str]


@dataclass(frozen=True)
class _Analysis:
    args: tuple[str, ...]
    fn: Callable  # values (in the order of args) -> every number below
    blocks: tuple[_Block, ...]
    loop: _Loop | None
    constants: tuple[tuple[str, frozenset[str]], ...]  # subject and symbols: params, then
    # the hoisted coefficients (their values: DiscreteSystem.coefficient_values)
    params: tuple[str, ...]
    exprs: tuple = ()  # what fn evaluates: matrices, lists of expressions, expressions


_PLANT = ("Ts", "inertia", "damping", "force_per_rad")  # the nominal loop's numbers
_SWITCHING = (sp.Piecewise, sp.Abs, sp.sign, sp.Min, sp.Max, sp.Heaviside, sp.DiracDelta)
_ANALYSES: dict[int, tuple[DiscreteSystem, _Analysis]] = {}


def _real(name: str) -> sp.Symbol:
    return sp.Symbol(name, real=True)


def _expander(law: ContinuousLaw) -> Callable[[sp.Basic], sp.Basic]:
    """Intermediates substituted in, every status flag false (nothing held, no fault)."""
    inter = {_real(n): e for n, e in law.intermediates}
    flags = {sp.Symbol(sig.name): sp.false for sig, _ in law.flags}

    def expand(e: sp.Basic) -> sp.Basic:
        for _ in range(len(inter) + 1):
            e2 = e.xreplace(inter)
            if e2 == e:
                break
            e = e2
        return e.xreplace(flags)

    return expand


def _no_switching(e: sp.Basic) -> sp.Basic:
    """The linear part: switching terms sgn(.) dropped."""
    return e.replace(lambda x: isinstance(x, sp.sign), lambda x: sp.S.Zero)


def _constant(m: sp.Matrix, params: set[sp.Symbol]) -> bool:
    return m.free_symbols <= params and not m.has(*_SWITCHING)


@lru_cache(maxsize=4096)
def _derivative(expr: sp.Expr, x: sp.Symbol) -> sp.Expr:
    """d expr / d x, as ``sympy.diff`` gives it (the prefilter's updates are in every law's
    block and loop: taken once). A term that is x times factors free of x (all of an
    expanded linear update) is differentiated by leaving x out, without SymPy's product
    rule over every factor."""
    terms = []
    for t in sp.Add.make_args(expr):
        if t == x:
            terms.append(sp.S.One)
        elif t.is_Mul and x in t.args and not any(a.has(x) for a in t.args if a != x):
            terms.append(sp.Mul(*[a for a in t.args if a != x]))
        elif t.has(x):
            terms.append(sp.diff(t, x))
    return sp.Add(*terms)


def _jacobian(exprs: Sequence[sp.Expr], syms: Sequence[sp.Symbol]) -> sp.ImmutableMatrix:
    """d exprs / d syms."""
    return sp.ImmutableMatrix([[_derivative(e, x) for x in syms] for e in exprs])


def _mapped_poles(poles: tuple[sp.Expr, ...], tustin: bool) -> tuple[sp.Expr, ...]:
    """The discrete poles of a block from its continuous ones, by its method's map: Tustin's
    z = (1 + s Ts/2) / (1 - s Ts/2), forward Euler's z = 1 + s Ts. Exact for forward Euler
    (x+ = x + Ts f: its matrix is I + Ts J), and for Tustin when the block's derivatives, as
    the trapezoid was solved with them, read its states only directly (their Jacobian before
    the intermediates are substituted is the one after): the caller tests that, else takes
    the roots of the state-transition matrix (a tenth of a second of SymPy for the
    prefilter's)."""
    ts = common.Ts
    return tuple((1 + p * ts / 2) / (1 - p * ts / 2) if tustin else 1 + p * ts for p in poles)


def _closed_form_poles(jc: sp.Matrix) -> tuple[sp.Expr, ...] | None:
    return _roots(sp.ImmutableMatrix(jc))


@lru_cache(maxsize=64)
def _roots(jc: sp.ImmutableMatrix) -> tuple[sp.Expr, ...] | None:
    """The distinct eigenvalues in closed form (a block of at most 3 states), or None."""
    if jc.shape[0] > 3:
        return None
    lam = sp.Symbol("s__pole")
    roots = sp.roots(sp.Poly(jc.charpoly(lam).as_expr(), lam))
    if sum(roots.values()) != jc.shape[0]:
        return None
    return tuple(roots)


def _analysis(system: DiscreteSystem) -> _Analysis:
    hit = _ANALYSES.get(id(system))
    if hit is not None and hit[0] is system:
        return hit[1]
    stored = derived_laws.analysis(system)
    return_value = None
    if stored is not None:
        try:
            return_value = _from_entry(stored)
        except Exception:  # noqa: BLE001 -- a name the loader does not know: analyse
            return_value = None
    if return_value is None:
        return_value = _analysed(system)
    if len(_ANALYSES) >= 128:  # as many as derive_control keeps systems, and some
        _ANALYSES.clear()
    _ANALYSES[id(system)] = (system, return_value)
    return return_value


def _analysed(system: DiscreteSystem) -> _Analysis:
    """The symbolic part of the checks of ``system`` (depends on its law and method only)."""
    law = system.continuous
    params = {_real(p.name) for p in law.params} | {_real(n) for n in _PLANT}
    args = tuple(sorted(s.name for s in params))
    arg_syms = [_real(n) for n in args]
    expand = _expander(law)
    nxt = next_states(law, common.Ts, system.method)

    exprs: list = []

    def fn(expr) -> int:
        exprs.append(expr)
        return len(exprs) - 1

    blocks = []
    for blk in state_blocks(law):
        syms = [_real(s.signal.name) for s in blk.members]
        jc = _jacobian(tuple(expand(s.derivative) for s in blk.members), tuple(syms))
        if not _constant(jc, params) or jc.is_zero_matrix:
            continue  # nonlinear (adaptive gain) or a pure integrator
        jd = _jacobian(tuple(expand(nxt[s.signal.name]) for s in blk.members), tuple(syms))
        if not _constant(jd, params):
            continue
        tustin = system.method == "tustin" and blk.linear_block
        poles = _closed_form_poles(jc)
        zpoles = _mapped_poles(poles, tustin) if poles is not None and (
            not tustin or _jacobian(tuple(s.derivative for s in blk.members), tuple(syms)) == jc
        ) else _closed_form_poles(jd)
        blocks.append(_Block(blk.name, tuple(s.name for s in syms), tustin, fn(jc), fn(jd),
                             poles, None if poles is None else fn(list(poles)),
                             None if zpoles is None else fn(list(zpoles)),
                             frozenset(s.name for s in jd.free_symbols | jc.free_symbols)))

    constants = [(f"parameter {p.name}", frozenset({p.name})) for p in law.params]
    reads: dict[sp.Symbol, frozenset[str]] = {}  # the parameters a coefficient is made of
    for sym, expr in system.coefficients:
        reads[sym] = frozenset().union(*(reads.get(x, {x.name}) for x in expr.free_symbols))
        constants.append((f"coefficient {sym.name}", reads[sym]))
    loop = _closed_loop(law, nxt, expand, params, fn)
    return _Analysis(args, _numeric(args, exprs), tuple(blocks), loop, tuple(constants),
                     tuple(p.name for p in law.params), tuple(exprs))


# -- the analysis as committed data (codegen.derived_laws: the built-in laws') ----------------
def _expr_entry(e) -> dict:
    if isinstance(e, sp.MatrixBase):
        return {"matrix": [e.rows, e.cols, [derived_laws.tree(x) for x in e]]}
    if isinstance(e, list):
        return {"list": [derived_laws.tree(x) for x in e]}
    return {"expr": derived_laws.tree(e)}


def _entry_expr(d: dict):
    if "matrix" in d:
        rows, cols, items = d["matrix"]
        return sp.ImmutableMatrix(rows, cols, [derived_laws.expr(x) for x in items])
    if "list" in d:
        return [derived_laws.expr(x) for x in d["list"]]
    return derived_laws.expr(d["expr"])


def analysis_entry(system: DiscreteSystem) -> dict:
    """What ``derived_laws.json`` keeps of the analysis of ``system`` (JSON, deterministic)."""
    an = _analysed(system)
    return {
        "args": list(an.args), "exprs": [_expr_entry(e) for e in an.exprs],
        "blocks": [{"name": b.name, "states": list(b.states), "tustin": b.tustin,
                    "continuous": b.continuous, "discrete": b.discrete,
                    "poles": None if b.poles is None else [derived_laws.tree(p) for p in b.poles],
                    "continuous_poles": b.continuous_poles, "discrete_poles": b.discrete_poles,
                    "symbols": sorted(b.symbols)} for b in an.blocks],
        "loop": None if an.loop is None else {"states": list(an.loop.states),
                                              "parts": list(an.loop.parts),
                                              "symbols": sorted(an.loop.symbols)},
        "constants": [[subject, sorted(symbols)] for subject, symbols in an.constants],
        "params": list(an.params),
        # the numpy functions of the exprs, as lambdify printed them (compiled at load: a
        # twentieth of lambdify's printing)
        "code": [[list(names), numpy_source(f)] for names, f in _numeric_parts(list(an.exprs))],
    }


def _from_entry(d: dict) -> _Analysis:
    args = tuple(d["args"])
    exprs = [_entry_expr(e) for e in d["exprs"]]
    blocks = tuple(_Block(b["name"], tuple(b["states"]), b["tustin"], b["continuous"],
                          b["discrete"],
                          None if b["poles"] is None else tuple(derived_laws.expr(p)
                                                                for p in b["poles"]),
                          b["continuous_poles"], b["discrete_poles"], frozenset(b["symbols"]))
                   for b in d["blocks"])
    lp = d["loop"]
    loop = None if lp is None else _Loop(tuple(lp["states"]), tuple(lp["parts"]),
                                         frozenset(lp["symbols"]))
    constants = tuple((subject, frozenset(symbols)) for subject, symbols in d["constants"])
    parts = [(tuple(names), numpy_function_from_source(code)) for names, code in d["code"]]
    if len(parts) != len(exprs):
        raise ValueError("stored analysis: one function per expression expected")
    return _Analysis(args, _numeric(args, exprs, parts), blocks, loop, constants,
                     tuple(d["params"]), tuple(exprs))


@lru_cache(maxsize=512)
def _lambdified(expr) -> tuple[tuple[str, ...], Callable]:
    """One expression (or matrix) as a numpy function of its symbols, by name (printed once:
    the prefilter's poles and matrices are the same in every law)."""
    names = tuple(sorted(s.name for s in expr.free_symbols))
    return names, numpy_function([_real(n) for n in names], expr, ordered=False)


def _numeric_parts(exprs: list) -> list[tuple[tuple[str, ...], Callable]]:
    return [_lambdified(sp.ImmutableMatrix(e) if isinstance(e, sp.MatrixBase)
                        else sp.Tuple(*e) if isinstance(e, list) else e) for e in exprs]


def _numeric(args: tuple[str, ...], exprs: list, parts=None) -> Callable:
    """values (in the order of ``args``) -> every expression of ``exprs``, evaluated (by
    ``parts``, (names, function) per expression, when given: the stored ones)."""
    parts = _numeric_parts(exprs) if parts is None else parts

    def fn(*values):
        env = dict(zip(args, values))
        return [f(*[env[n] for n in names]) for names, f in parts]

    return fn


def _closed_loop(law: ContinuousLaw, nxt, expand, params: set[sp.Symbol], fn) -> _Loop | None:
    """The linear part of the law in the loop with the nominal plant, or None when the law
    has none (its torque or a state update stays nonlinear without the switching terms)."""
    theta, omega = common.theta, common.omega
    plant_inputs = {common.force: _real("force_per_rad") * theta, common.force_ref: sp.S.Zero}
    continuous = [s for blk in state_blocks(law) for s in blk.members]
    u = _no_switching(expand(_real("u_raw"))).xreplace(plant_inputs)
    signals = [_real(s.signal.name) for s in continuous] + [theta, omega, common.applied_torque]

    def linear(e: sp.Expr) -> bool:
        if e.has(*_SWITCHING):
            return False
        try:
            return sp.Poly(e, *signals).total_degree() <= 1
        except (sp.PolynomialError, sp.GeneratorsNeeded):
            return True  # no signal in it
        except Exception:  # noqa: BLE001 -- anything SymPy cannot make a polynomial of
            return False

    held: dict[sp.Symbol, sp.Expr] = {}
    for s in continuous:
        d = _no_switching(expand(s.derivative))
        if not linear(d):  # nonlinear dynamics: held at the start value
            if not s.reset.free_symbols <= params:
                return None
            held[_real(s.signal.name)] = s.reset
    u = u.xreplace(held)
    if not linear(u):
        return None
    subs = {common.applied_torque: u, **plant_inputs}

    def loop_expr(e):
        return _no_switching(expand(e)).xreplace(held).xreplace(subs)

    # Only the states that reach the torque (directly or through other states) are in the
    # loop: a state that feeds nothing (the integral of e of SMC, which only the switching
    # term reads) has its own pole at 1 and cannot destabilise it.
    updates = {_real(s.signal.name): loop_expr(nxt[s.signal.name]) for s in continuous
               if _real(s.signal.name) not in held}
    reach = u.free_symbols & set(updates)
    while True:
        more = {x for y in reach for x in updates[y].free_symbols & set(updates)} - reach
        if not more:
            break
        reach |= more
    included = [s for s in continuous if _real(s.signal.name) in reach]
    xs = [_real(s.signal.name) for s in included]
    nd = [updates[x] for x in xs]
    cd = [loop_expr(s.derivative) for s in included]
    mats = [_jacobian(rows, v) for rows in (nd, cd, [u]) for v in (xs, [theta, omega])]
    if not all(_constant(m, params) for m in mats):
        return None
    syms = frozenset(s.name for m in mats for s in m.free_symbols) | frozenset(_PLANT)
    return _Loop(tuple(x.name for x in xs), tuple(fn(m) for m in mats), syms)


def block_limits(system: DiscreteSystem) -> list[BlockLimit]:
    """Every linear block's continuous poles and the bound on |s| Ts of its method."""
    out = []
    for b in _analysis(system).blocks:
        rule, bound = ("warping", TUSTIN_WARP_LIMIT) if b.tustin else ("pole", EULER_REAL_LIMIT)
        out.append(BlockLimit(b.name, b.states, b.poles, rule, bound))
    return out


# -- numbers ----------------------------------------------------------------------------------
def values_for(params: Params, name: str, plant: Mapping[str, float] | None = None
               ) -> dict[str, float]:
    """The law's parameter values and the nominal loop's (sample time, A, B, K_c b/2pi);
    ``plant``: the nominal plant of these parameters when already known."""
    if plant is None:
        return {**{k: float(v) for k, v in common_values(params).items()},
                **param_values(name, params)}
    own = registry.get(name).gains(params.section(name), plant)
    return {**{k: float(v) for k, v in common_values(params, plant).items()},
            **{k: float(v) for k, v in own.items()}}


def _zoh(a: np.ndarray, b: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Phi = e^(a Ts), Gamma = int_0^Ts e^(a t) dt b (scaling and squaring, Taylor)."""
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = a * ts, b * ts
    norm = np.max(np.sum(np.abs(big), axis=1))
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    x = big / 2.0**squarings
    term, total = np.eye(n + m), np.eye(n + m)
    for k in range(1, 20):
        term = term @ x / k
        total = total + term
    for _ in range(squarings):
        total = total @ total
    return total[:n, :n], total[:n, n:]


def _num(x: float) -> str:
    """3 significant digits, positional where that reads well (2000, 0.000667)."""
    r = float(f"{x:.3g}")
    if r != 0 and 1e-4 <= abs(r) < 1e6:
        return f"{r:.10f}".rstrip("0").rstrip(".")
    return f"{r:g}"


def _is_real(z: complex) -> bool:
    """Real within the accuracy of a repeated eigenvalue (about eps^(1/3))."""
    return abs(z.imag) <= 1e-4 * abs(z)


def _pole(z: complex) -> str:
    if _is_real(z):
        return _num(z.real)
    return f"{_num(z.real)}{'+' if z.imag >= 0 else '-'}{_num(abs(z.imag))}j"


def _rate_text(b: _Block, s: complex, ts: float) -> str:
    """'L_obs*Ts = 3' when the pole has a simple closed form, else '|s|*Ts = 3'."""
    rate = abs(s) * ts
    if b.poles is not None and _is_real(s):
        for p in b.poles:
            q = -p
            if sp.count_ops(q) <= 2 and q.free_symbols:
                return f"{sp.sstr(q)}*Ts = {_num(rate)}"
    return f"|s|*Ts = {_num(rate)}"


def _eig(m: np.ndarray) -> np.ndarray | None:
    m = np.asarray(m, dtype=float)
    if m.size == 0 or not np.all(np.isfinite(m)):
        return None
    return np.linalg.eigvals(m)


def _poles(closed_form, matrix) -> np.ndarray | None:
    """The poles from their closed form where there is one (exact for a repeated pole), else
    the eigenvalues of the matrix; None when a value is not finite."""
    if closed_form is not None:
        z = np.asarray(closed_form, dtype=complex).ravel()
        if np.all(np.isfinite(z)):
            return z
    return _eig(matrix)


def _evaluate(system: DiscreteSystem, values: Mapping[str, float], backend=None,
              loop_always: bool = False) -> list[Problem]:
    an = _analysis(system)
    ts = values["Ts"]
    name, method = system.name, system.method
    out: list[Problem] = []
    with np.errstate(all="ignore"):
        num = an.fn(*[values[a] for a in an.args])

        def at(i: int | None):
            return None if i is None else num[i]

        for b in an.blocks:
            z = _poles(at(b.discrete_poles), num[b.discrete])
            s = _poles(at(b.continuous_poles), num[b.continuous])
            if z is None or s is None:
                continue  # a non-finite parameter: the coefficient rule reports it
            worst = z[np.argmax(np.abs(z))]
            fastest = s[np.argmax(np.abs(s))]
            if abs(worst) > 1.0 - POLE_MARGIN:
                what = (f"pole z = {_pole(worst)} outside the unit circle (|z| = "
                        f"{_num(abs(worst))} > 1 - {POLE_MARGIN:g})")
                if not b.tustin and _is_real(fastest) \
                        and abs(fastest) * ts >= EULER_REAL_LIMIT - POLE_MARGIN:
                    what += f": {_rate_text(b, fastest, ts)} > {EULER_REAL_LIMIT:g} with {method}"
                out.append(Problem(name, "pole", b.name, what, b.symbols, value=complex(worst)))
            elif b.tustin and abs(fastest) * ts >= TUSTIN_WARP_LIMIT:
                what = (f"pole s = {_pole(fastest)} rad/s too fast for the sample time: "
                        f"{_rate_text(b, fastest, ts)} >= {TUSTIN_WARP_LIMIT:g}, Tustin's "
                        f"warping limit (its image z = {_pole(worst)} alternates sign each "
                        "sample)")
                out.append(Problem(name, "warping", b.name, what, b.symbols,
                                   value=complex(fastest)))
        if an.loop is not None and (loop_always or not out):
            jcc, jcp, fc, fp, cu, du = (np.atleast_2d(np.asarray(num[i], dtype=float))
                                        for i in an.loop.parts)
            a_inv = 1.0 / values["inertia"]
            ap = np.array([[0.0, 1.0], [0.0, -values["damping"] * a_inv]])
            bp = np.array([[0.0], [a_inv]])
            ok = all(np.all(np.isfinite(m)) for m in (jcc, jcp, fc, fp, cu, du, ap))
            if ok:
                phi, gam = _zoh(ap, bp, ts)
                md = np.block([[jcc, jcp], [gam @ cu, phi + gam @ du]])
                mc = np.block([[fc, fp], [bp @ cu, ap + bp @ du]])
                z, s = _eig(md), _eig(mc)
                if z is not None and s is not None:
                    worst = z[np.argmax(np.abs(z))]
                    fastest = s[np.argmax(np.abs(s))]
                    subject = "closed loop (linear part on the nominal plant)"
                    if abs(worst) > 1.0 - POLE_MARGIN:
                        out.append(Problem(name, "closed loop", subject,
                                           f"pole z = {_pole(worst)} outside the unit circle "
                                           f"(|z| = {_num(abs(worst))} > 1 - {POLE_MARGIN:g})",
                                           an.loop.symbols))
                    elif abs(fastest) * ts >= NYQUIST_LIMIT:
                        out.append(Problem(name, "nyquist", subject,
                                           f"pole s = {_pole(fastest)} rad/s beyond the Nyquist "
                                           f"rate: |s|*Ts = {_num(abs(fastest) * ts)} >= pi",
                                           an.loop.symbols))
        numbers = [values[p] for p in an.params]
        # the coefficients as the drop computes them, in numpy's arithmetic (an overflow or a
        # division by zero is a value that is not finite, not an exception)
        try:
            coefficients = system.coefficient_values({k: np.float64(v)
                                                      for k, v in values.items()})
        except (ArithmeticError, ValueError) as exc:  # a math function out of its domain
            out.append(Problem(name, "coefficient", "coefficients",
                               f"cannot be computed ({exc})",
                               frozenset().union(*(syms for _, syms in an.constants))))
            coefficients = {s.name: 0.0 for s, _ in system.coefficients}
        numbers += [coefficients[s.name] for s, _ in system.coefficients]
    for (subject, syms), v in zip(an.constants, numbers):
        problem = backend.constant_problem(v) if backend is not None else \
            (None if math.isfinite(v) else "is not finite")
        if problem is not None:
            out.append(Problem(name, "coefficient", _constant_subject(system, subject),
                               f"= {_num(v)} {problem}", syms, value=v))
    return out


def _constant_subject(system: DiscreteSystem, subject: str) -> str:
    """'coefficient c7 = <its expression in the parameters>' when that is short."""
    if not subject.startswith("coefficient "):
        return subject
    env: dict[sp.Symbol, sp.Expr] = {}
    for sym, expr in system.coefficients:
        env[sym] = expr.xreplace(env)
        if subject == f"coefficient {sym.name}":
            text = sp.sstr(env[sym])
            return subject + (f" = {text}" if len(text) <= 40 else "")
    return subject


# -- fixes ------------------------------------------------------------------------------------
def _rank(dotted: str, name: str) -> int:
    section = dotted.split(".")[0]
    if section == name:
        return 0
    if dotted == "controller.sample_time_s":
        return 2
    if section in ("controller", "trim"):
        return 1
    return 3


def keys_setting(params: Params, name: str, symbols: frozenset[str]
                 ) -> list[tuple[str, bool]]:
    """The parameter-file keys that change any of the law parameters ``symbols`` of
    controller ``name``, found by perturbing each number, with whether the key is one of the
    nominal plant's; tuning keys first: its own section, then the controller and trim
    sections, the sample time, the plant. (A controller's section never changes the plant.)"""
    plant = plant_values(params)
    base = values_for(params, name, plant)
    sections = set(registry.names())

    def differs(values: Mapping[str, float]) -> bool:
        return any(k in base and k in values and base[k] != values[k] for k in symbols)

    # the symbols the plant numbers reach (through the shared values and the tuning rule)
    via_plant = False
    for k in plant:
        try:
            via_plant = via_plant or differs(values_for(params, name,
                                                        {**plant, k: plant[k] * 1.001 + 1e-9}))
        except (ArithmeticError, ValueError):
            via_plant = True
    found = []
    for section, specs in schema().items():
        if section in sections and section != name:
            continue
        for key, spec in specs.items():
            dotted = f"{section}.{key}"
            if spec.kind != "float":
                continue
            v = params[dotted]
            trial = v * 1.001 if v != 0 else 1e-3 * (spec.hi if spec.hi else 1.0)
            if spec.hi is not None and trial > spec.hi:
                trial = v * 0.999
            try:
                p2 = params.replace({dotted: trial})
                direct = differs(values_for(p2, name, plant))
                if section in sections:
                    if direct:
                        found.append((dotted, False))
                    continue
                if direct or via_plant:
                    plant2 = plant_values(p2)
                    if direct or differs(values_for(p2, name, plant2)):
                        found.append((dotted, plant2 != plant))
            except (ConfigError, ControllerError, ArithmeticError, ValueError):
                continue
    return sorted(found, key=lambda kp: (_rank(kp[0], name), kp[1]))


def _fails(params: Params, name: str, key: tuple[str, str], backend, system: DiscreteSystem,
           plant: Mapping[str, float] | None = None) -> bool:
    """Whether the problem ``key`` (controller, subject) is there with these parameters.
    ``system``: the law's discrete system for their method (its expressions hold Ts as a
    symbol: one derivation serves every sample time)."""
    try:
        probs = _evaluate(system, values_for(params, name, plant), backend, loop_always=True)
    except (ConfigError, ControllerError, ArithmeticError, ValueError):
        return True
    return any(p.key == key for p in probs)


def _limit(params: Params, dotted: str, fails: Callable[[Params], bool]
           ) -> tuple[str, float] | None:
    """("lower" | "raise", value) where the rule starts to hold when ``dotted`` moves alone,
    the nearer side first (factors of 2 within the key's range, then bisection)."""
    section, key = dotted.split(".")
    spec = schema()[section][key]
    v0 = params[dotted]
    if not v0 > 0:
        return None

    def inside(v: float) -> bool:
        if spec.lo is not None and (v <= spec.lo if spec.lo_open else v < spec.lo):
            return False
        return spec.hi is None or v <= spec.hi

    def at(v: float) -> Params | None:
        try:
            return params.replace({dotted: v})
        except ConfigError:
            return None

    for k in range(1, 61):
        for direction in (-1, 1):
            v = v0 * 2.0 ** (direction * k)
            p = at(v) if inside(v) else None
            if p is None or fails(p):
                continue
            bad, good = v0 * 2.0 ** (direction * (k - 1)), v
            for _ in range(16):  # to 1e-5 relative
                mid = math.sqrt(bad * good)
                p = at(mid)
                if p is not None and not fails(p):
                    good = mid
                else:
                    bad = mid
            return ("lower" if direction < 0 else "raise", good)
    return None


def _with_fix(params: Params, problem: Problem, backend) -> Problem:
    """The problem with its fix: the first tuning key and the sample time that set it (else
    the first other key that can), each with the value where the rule starts to hold, and
    another method or numeric type where that one passes."""
    name = problem.controller
    keys = keys_setting(params, name, problem.symbols)
    first = [kp for kp in keys if _rank(kp[0], name) < 2][:1] + \
        [kp for kp in keys if _rank(kp[0], name) == 2]
    rest = [kp for kp in keys if kp not in first]
    plant = plant_values(params)
    system = system_for(params, name)
    parts = []
    for k, plant_key in first + rest:
        if parts and (k, plant_key) in rest:
            break  # the plant's keys only when no tuning key can fix it
        lim = _limit(params, k, lambda p: _fails(p, name, problem.key, backend, system,
                                                 None if plant_key else plant))
        if lim is not None:
            verb, v = lim
            parts.append(f"{verb} {k} {'below' if verb == 'lower' else 'above'} {_num(v)}")
    if problem.rule == "coefficient":
        from codegen.backends import BACKENDS

        for other in BACKENDS.values():
            if backend is not None and other is not backend and problem.value is not None \
                    and other.constant_problem(float(problem.value.real)) is None:
                parts.append(f"use --numeric {other.name}")
    else:
        current = params["controller.discretisation"]
        for m in METHODS:
            other = params.replace({"controller.discretisation": m})
            if m != current and not _fails(other, name, problem.key, backend,
                                           system_for(other, name), plant):
                parts.append(f"use {m}")
    if not parts and keys:
        parts.append(f"set by {', '.join(k for k, _ in keys[:3])}")
    fix = ", ".join(parts[:-1]) + (" or " if len(parts) > 1 else "") + parts[-1] \
        if parts else ""
    return replace(problem, fix=fix)


# -- entry points -----------------------------------------------------------------------------
def check(params: Params, names: Sequence[str] | None = None, backend=None,
          fixes: bool = True) -> list[Problem]:
    """Every problem of the controllers ``names`` (default: all) with these parameters, for
    the numeric back end ``backend`` (None: the float64 reference, finite values only), each
    with its fix unless ``fixes`` is false; the same problem of several controllers (a
    prefilter they share) once. An empty list: nothing found."""
    names = registry.names() if names is None else tuple(names)
    # the command checks before it writes, the drop pipeline again: the same answer
    key = (params.sha256(), tuple(registry.get(n) for n in names), backend, fixes)
    hit = _CHECKED.get(key)
    if hit is None:
        if len(_CHECKED) >= 64:
            _CHECKED.clear()
        hit = _CHECKED[key] = tuple(_check(params, names, backend, fixes))
    return list(hit)


_CHECKED: dict[tuple, tuple[Problem, ...]] = {}


def _check(params: Params, names: tuple[str, ...], backend, fixes: bool) -> list[Problem]:
    merged: dict[tuple[str, str, str], Problem] = {}
    for name in names:
        for p in _evaluate(system_for(params, name), values_for(params, name), backend):
            same = merged.get((p.rule, p.subject, p.what))
            if same is None:
                merged[(p.rule, p.subject, p.what)] = p
            else:
                merged[(p.rule, p.subject, p.what)] = replace(same, also=(*same.also, name))
    return [_with_fix(params, p, backend) if fixes else p for p in merged.values()]


def refusal(problems: Sequence[Problem]) -> str:
    """The one line of an error: the first problem, and how many more there are."""
    more = len(problems) - 1
    return problems[0].line() + (f" (and {more} more problem{'s' if more > 1 else ''})"
                                 if more else "")
