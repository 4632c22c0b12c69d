"""Retuning at commissioning: the parameters ``[tuning]`` declares a range of, the law's
parameters and every params field as SymPy expressions of them, their ranges over the box of
those ranges, and the render context of ``<c>_params_compute()`` (plain data).

The law's parameters come from the same tuning rule the generator evaluates
(``Controller.gains`` on the controller's section, with a symbol for each tuned key, and the
shared values of ``derive_control.common_values``); the coefficients are the discrete system's
hoisted SymPy expressions; ``<c>_params_compute()`` prints them with the project's C printer
(``codegen.c_printer.CommissioningPrinter``) in double. Its checks on tuned values are those of
``codegen.checks`` that a tuned value can break: the range, finiteness, the continuous poles of
every linear block against the bound of its method (``checks.block_limits``: |s| Ts < 2 for
Tustin's warping and for forward Euler's real pole) and every field against its type (float
overflow and underflow; a fixed field against the raw range its format was designed for).

The box is the product of the declared ranges (each widened to hold the nominal value); the
range of an expression over it is taken at its corners and on a grid inside (``span``), which
``params_compute`` makes safe: a fixed field outside the raw range the format design assumed
is refused there (``<C>_TUNE_FORMAT``).

Pure: no file access.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Mapping, Sequence

import numpy as np
import sympy as sp

from codegen import controllers
from codegen.backends.fixed.intervals import Interval
from codegen.derive_control import param_values, plant_values
from codegen.discrete import DiscreteSystem, numpy_function
from codegen.params import Params, tuning_ranges

# The shared keys [tuning] may name and the law parameter each sets.
SHARED_LAW = {"drive.torque_limit_nm": "torque_limit", "trim.gain_rad_s": "k_trim"}
# Grid points per dimension of the box inside its corners, by the number of tuned symbols
# an expression has (more symbols: corners only).
_GRID = {1: 33, 2: 9, 3: 5}
# Error codes of <c>_params_compute(), in the order they are tested.
TUNE_CODES = (
    ("ok", 0, "the parameters were written"),
    ("null", 1, "a NULL argument"),
    ("not_finite", 2, "a NaN or an infinity"),
    ("out_of_range", 3, "a value outside its [tuning] range"),
    ("unstable", 4, "a linear block (prefilter, observer) whose continuous pole s is not "
                    "stable or has abs(s) * Ts at or above the bound of its discretisation "
                    "(Tustin's warping limit 2, forward Euler's unit circle 2)"),
    ("format", 5, "a field that does not fit its type or (fixed point) the range its format "
                  "was designed for"),
)


@dataclass(frozen=True)
class Tunable:
    key: str  # the parameter file's key, "asmc_dob.observer_gain_rad_s"
    field: str  # the field of <c>_tuning_t
    lo: float
    hi: float
    nominal: float

    @cached_property
    def symbol(self) -> sp.Symbol:
        return sp.Symbol(self.field, real=True)


def _field_name(key: str, name: str) -> str:
    section, k = key.split(".")
    return k if section == name else f"{section}_{k}"


@dataclass(frozen=True)
class Box:
    """The tuned parameters of one controller and every law parameter as an expression of
    them (a Float where nothing tuned reaches it)."""

    name: str
    tunables: tuple[Tunable, ...]
    law: Mapping[str, sp.Expr]
    coefficients: Mapping[str, sp.Expr]  # hoisted coefficient -> expression of the tunables

    def __post_init__(self):
        # what resolve() and span() found, per expression (the lowering asks for the same
        # coefficient's range many times): pure functions of the box, kept with it
        object.__setattr__(self, "_memo", {})
        object.__setattr__(self, "_subs", {sp.Symbol(k, real=True): e for k, e in
                                           {**self.law, **self.coefficients}.items()})

    def resolve(self, expr: sp.Expr) -> sp.Expr:
        """``expr`` (law parameters, hoisted coefficients) in the tuned symbols."""
        key = ("resolve", expr)
        if key not in self._memo:
            self._memo[key] = sp.sympify(expr).xreplace(self._subs)
        return self._memo[key]

    def span(self, expr: sp.Expr, fixed: Mapping[sp.Symbol, float] | None = None) -> Interval:
        """Range of ``expr`` over the box (``fixed``: some tuned symbols at a value): its
        corners and a grid inside."""
        key = ("span", expr, tuple(sorted((fixed or {}).items(), key=lambda kv: str(kv[0]))))
        if key not in self._memo:
            self._memo[key] = _span(self.resolve(expr).xreplace(fixed or {}), self.tunables)
        return self._memo[key]

    def at(self, values: Mapping[str, float]) -> dict[str, float]:
        """The law's parameter values at a point of the box (tunable field -> value)."""
        subs = {t.symbol: values[t.field] for t in self.tunables}
        return {k: float(e.xreplace(subs)) for k, e in self.law.items()}

    def grid(self, symbols: Sequence[sp.Symbol]) -> list[dict[str, float]]:
        """Points of the box along ``symbols`` (the others nominal): its corners, the
        nominal value and a grid between them (``_GRID``, halved: each point is an
        analysis)."""
        tun = [t for t in self.tunables if t.symbol in set(symbols)]
        base = {t.field: t.nominal for t in self.tunables}
        n = max(2, _GRID.get(len(tun), 2) // 4)
        axes = [sorted({*np.linspace(t.lo, t.hi, n).tolist(), t.nominal}) for t in tun]
        return [{**base, **{t.field: float(v) for t, v in zip(tun, pick)}}
                for pick in itertools.product(*axes)]


_SPANS: dict[tuple, Interval] = {}


def _span(expr: sp.Expr, tunables: Sequence[Tunable]) -> Interval:
    expr = sp.sympify(expr)
    tun = [t for t in tunables if t.symbol in expr.free_symbols]
    if not tun:
        v = float(expr)
        return Interval(v, v)
    key = (expr, tuple(tun))  # equal expressions: equal Floats, of the same precision
    if key not in _SPANS:
        n = _GRID.get(len(tun), 2)
        axes = [np.linspace(t.lo, t.hi, n) for t in tun]
        # sorted and unique, as np.unique (which imports numpy.ma, 15 ms) gives them
        axes = [np.array(sorted({*a.tolist(), t.nominal})) for a, t in zip(axes, tun)]
        grid = np.meshgrid(*axes, indexing="ij")
        f = numpy_function([t.symbol for t in tun], expr)
        with np.errstate(all="ignore"):
            vals = np.broadcast_to(np.asarray(f(*grid), dtype=float), grid[0].shape)
        vals = vals[np.isfinite(vals)]
        if vals.size == 0:
            raise ValueError(f"{sp.sstr(expr)} is not finite anywhere on the [tuning] box")
        _SPANS[key] = Interval(float(vals.min()), float(vals.max()))
    return _SPANS[key]


def box(params: Params, name: str, system: DiscreteSystem) -> Box:
    """The box of controller ``name``: its own tuned keys and the shared ones that reach a
    parameter of its law."""
    ranges = tuning_ranges(params)
    c = controllers.get(name)
    values = param_values(name, params)
    tun = []
    for key, (lo, hi) in ranges.items():
        section = key.split(".")[0]
        if section == name or key in SHARED_LAW:
            v = float(params[key])
            tun.append(Tunable(key, _field_name(key, name), min(lo, v), max(hi, v), v))
    sym = {t.key: t.symbol for t in tun}
    section = {k: sym.get(f"{name}.{k}", v) for k, v in params.section(name).items()}
    law: dict[str, sp.Expr] = {k: sp.Float(v) for k, v in values.items()}
    try:
        own = c.gains(section, plant_values(params))
        law.update({k: sp.sympify(e) for k, e in own.items() if k in law})
    except (TypeError, ValueError, AttributeError):  # a rule SymPy cannot trace: not tunable
        tun = [t for t in tun if t.key.split(".")[0] != name]
    for key, p in SHARED_LAW.items():
        if key in sym and p in law:
            law[p] = sym[key]
    reached = set().union(*(e.free_symbols for e in law.values()))
    tun = [t for t in tun if t.symbol in reached]
    coefficients: dict[str, sp.Expr] = {}
    subs = {sp.Symbol(k, real=True): e for k, e in law.items()}
    for s, e in system.coefficients:
        coefficients[s.name] = e.xreplace(subs)
        subs[s] = coefficients[s.name]
    return Box(name, tuple(tun), law, coefficients)


# -- the C of <c>_params_compute() --------------------------------------------------------------
def compute_context(b: Box, system: DiscreteSystem, fields: Sequence[Mapping[str, Any]],
                    ctype: str, double, limits: Sequence[Any]) -> dict[str, Any]:
    """Render context of ``<c>_params_compute()``: the tuned inputs, the CSE'd double
    expressions of every params field a tuned value reaches (``fields``: name, expr, and for
    fixed point frac, lo_raw, hi_raw), the pole checks (``limits``: the system's
    ``checks.block_limits``). The other fields keep their generated defaults. ``double``:
    the float64 back end (its literals and printer types)."""
    from codegen.c_printer import CommissioningPrinter

    lit = double.literal
    syms = {t.symbol for t in b.tunables}
    chosen = []
    for f in fields:
        e = b.resolve(f["expr"])
        if e.free_symbols & syms:
            chosen.append((f, e))
    poles = []
    for lim in limits:
        for p in lim.poles or ():
            e = b.resolve(p)
            if not e.free_symbols & syms:
                continue
            if not e.free_symbols <= syms or e.has(sp.I) or any(
                    isinstance(x, sp.Pow) and not x.exp.is_Integer for x in sp.preorder_traversal(e)):
                continue  # a complex or irrational closed form: held by the [tuning] box
            poles.append({"block": lim.block, "rule": lim.rule, "bound": lit(lim.bound), "e": e})
    exprs = [e for _, e in chosen] + [p["e"] for p in poles]
    reps, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("w"), optimizations=None)
    printer = CommissioningPrinter(double,
                                   {t.field: f"t->{t.field}" for t in b.tunables}, b.name)
    temps = []
    for s, e in reps:
        temps.append({"name": s.name, "expr": printer.doprint(e)})
        printer.symbol_map[s.name] = s.name
    out_fields = []
    for (f, _), e in zip(chosen, reduced):
        out_fields.append({**{k: v for k, v in f.items() if k != "expr"},
                           "c_expr": printer.doprint(e),
                           **({"scale": lit(2.0 ** f["frac"])} if "frac" in f else {})})
    for p, e in zip(poles, reduced[len(chosen):]):
        p["c_expr"] = printer.doprint(e)
        del p["e"]
    ts = float(b.law["Ts"]) if "Ts" in b.law else system.sample_time_s
    return {
        "tunables": [{"field": t.field, "key": t.key, "lo": lit(t.lo), "hi": lit(t.hi),
                      "nominal": lit(t.nominal), "range": [t.lo, t.hi], "value": t.nominal}
                     for t in b.tunables],
        "temps": temps,
        "fields": out_fields,
        "poles": poles,
        "ts": lit(ts),
        "ctype": ctype,
        "codes": [{"name": n, "upper": n.upper(), "value": v, "doc": d} for n, v, d in TUNE_CODES],
    }
