"""Render context of a float controller: the discrete system turned into plain data for the C
templates, in the types of a float back end (``codegen.backends.floating``).

Templates never see SymPy: every expression is printed to C text here, every number to a C
literal, every name checked to be a C identifier. The context is JSON-serialisable (strings,
numbers, lists, dicts), so it can be inspected on its own (``asmcgen generate --dump-context``).
"""
from __future__ import annotations

import re
from typing import Any, Mapping

from functools import lru_cache

import sympy as sp

from codegen.discrete import DiscreteSystem, selected_symbols
from codegen.flow import Block, Known, plan
from codegen.status import FLAG_MACROS

C_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
C_KEYWORDS = frozenset("""auto break case char const continue default do double else enum extern
float for goto if inline int long register restrict return short signed sizeof static struct
switch typedef union unsigned void volatile while _Bool _Complex _Imaginary bool true false
""".split())

_UNIT_SYMBOLS = {n: sp.Symbol(n, positive=True) for n in ("N", "m", "s", "kg", "A")}


def check_identifier(name: str, what: str) -> str:
    if not C_IDENT.match(name) or name in C_KEYWORDS:
        raise ValueError(f"{what} '{name}': expected a C identifier (letters, digits, _), "
                         "not a keyword")
    return name


@lru_cache(maxsize=256)
def _unit_expr(unit: str) -> sp.Expr:
    """'N*m*s/rad' -> SymPy expression in N, m, s, kg, A; rad is dimensionless (parsed once
    per unit: the laws share most of them)."""
    if not unit:
        return sp.S.One
    text = unit.replace("^", "**").replace("rad", "1")
    return sp.sympify(text, locals=_UNIT_SYMBOLS)


def unit_of(expr: sp.Expr, units: Mapping[str, sp.Expr]) -> sp.Expr:
    """Dimension of a dimensionally consistent expression of parameters."""
    if expr.is_Number:
        return sp.S.One
    if expr.is_Symbol:
        return units[expr.name]
    if expr.is_Mul:
        return sp.Mul(*[unit_of(a, units) for a in expr.args])
    if expr.is_Pow:
        return unit_of(expr.base, units) ** expr.exp
    if expr.is_Add:
        for a in expr.args:
            if not a.is_Number:
                return unit_of(a, units)
        return sp.S.One
    raise ValueError(f"cannot find the unit of {expr}")


def _monomial(u: sp.Expr) -> bool:
    """A product of powers of unit symbols (and a number): SymPy keeps it in its simplest
    form as built, so simplify (whose first call imports sympy.physics) leaves it alone."""
    return all(f.is_Number or (b.is_Symbol and e.is_Rational)
               for f in sp.Mul.make_args(u) for b, e in [f.as_base_exp()])


@lru_cache(maxsize=512)
def _unit_text(u: sp.Expr) -> str:
    u = u if _monomial(u) else sp.powsimp(sp.simplify(u))
    if u == 1:
        return "1"
    return sp.sstr(u).replace("**", "^")


def controller_context(system: DiscreteSystem, param_values: Mapping[str, float],
                       backend, input_ranges: Mapping[str, Any]) -> dict[str, Any]:
    """Everything the templates need for one controller, as plain data, for the float back end
    ``backend`` (its C type, literals, printer and fast input test)."""
    ctype = backend.ctype
    lit = backend.literal
    name = check_identifier(system.name, "controller name")
    for sig in (*system.inputs, *system.states, *system.outputs, *system.flags, *system.params):
        check_identifier(sig.name, f"{name}: signal")

    coeffs = system.coefficient_values(param_values)
    used: set[str] = set()
    for _, e in (*system.step, *system.reset):
        used |= {s.name for s in e.free_symbols}
    units = {p.name: _unit_expr(p.unit) for p in system.params}
    params = []
    for p in system.params:
        if p.name in used:
            params.append({"name": p.name, "unit": p.unit, "doc": p.doc,
                           "value": param_values[p.name],
                           "literal": lit(param_values[p.name])})
    for sym, expr in system.coefficients:
        if sym.name in used:
            params.append({"name": sym.name, "unit": _unit_text(unit_of(expr, units)),
                           "doc": "= " + sp.sstr(expr), "value": coeffs[sym.name],
                           "literal": lit(coeffs[sym.name])})

    symbols: dict[str, str] = {}
    # the law reads the inputs clamped to their declared ranges (a local copy g)
    symbols.update({s.name: f"g.{s.name}" for s in system.inputs})
    symbols.update({s.name: f"st->{s.name}" for s in system.states})
    symbols.update({p["name"]: f"p->{p['name']}" for p in params})
    printer = backend.printer(symbols, name)

    locals_: list[dict[str, str]] = []
    flag_names = {f.name for f in system.flags}
    bool_names: set[str] = set(flag_names)
    for sym, expr in system.step:
        if isinstance(expr, sp.Symbol):  # a Symbol is a SymPy Boolean too: look at its name
            is_bool = sym.name in flag_names or expr.name in bool_names
        else:
            is_bool = sym.name in flag_names or isinstance(expr, sp.logic.boolalg.Boolean)
        if is_bool:
            bool_names.add(sym.name)
        local_type = "bool" if is_bool else ctype
        text = printer.doprint(expr)
        printer.symbol_map[sym.name] = sym.name  # later assignments read the local
        locals_.append({"ctype": local_type, "name": check_identifier(sym.name, "local"),
                        "expr": text})

    flow = _flow_block(system, printer, {l["name"]: l["ctype"] for l in locals_})

    reset_printer = backend.printer({k: v for k, v in symbols.items()
                                     if not v.startswith("st->")}, name)
    ranges = {s.name: {"lo": lit(input_ranges[s.name].lo), "hi": lit(input_ranges[s.name].hi),
                       "fast": backend.fast_range_test(s.name, input_ranges[s.name].lo,
                                                       input_ranges[s.name].hi)}
              for s in system.inputs}
    reset = [{"state": sym.name, "expr": reset_printer.doprint(expr)} for sym, expr in system.reset]

    body = " ".join(l["expr"] for l in locals_) + " " + " ".join(r["expr"] for r in reset)
    # min and max also clamp the inputs in reset
    step_exprs = {sym.name: e for sym, e in system.step}
    helpers = {h for h in ("abs", "min", "max", "sgn", "mulsgn", "clamp") if f"{name}_{h}(" in body}
    # the clamp helper is written with abs, min and max
    helpers = sorted(helpers | {"min", "max"} | ({"abs"} if "clamp" in helpers else set()))

    def strip(n: str) -> str:
        return n[2:] if n.startswith("y_") else n

    outputs = [{"name": strip(s.name), "local": s.name, "unit": s.unit, "doc": s.doc}
               for s in system.outputs]
    return {
        "name": name,
        "upper": name.upper(),
        "doc": system.doc,
        "method": system.method,
        "ctype": ctype,
        "numeric": backend.name,
        "inputs": [{"name": s.name, "unit": s.unit, "doc": s.doc, **ranges[s.name],
                    "range": [input_ranges[s.name].lo, input_ranges[s.name].hi]}
                   for s in system.inputs],
        "outputs": outputs,
        "flags": [{"name": strip(s.name), "local": s.name, "doc": s.doc,
                   "bit": FLAG_MACROS[strip(s.name)]} for s in system.flags],
        "states": [{"name": s.name, "unit": s.unit, "doc": s.doc, "next": f"{s.name}_next"}
                   for s in system.states],
        "params": params,
        "locals": locals_,
        "flow": flow,
        # what the step stores, and the torque: the other outputs come from the present state
        # (checked when it was stored) and the clamped inputs; an update that only picks an
        # input or a state is finite whenever those are
        "finite_checks": [o["local"] for o in outputs if o["name"] == "torque"]
        + [f"{s.name}_next" for s in system.states
           if selected_symbols(step_exprs[f"{s.name}_next"]) is None],
        "reset": reset,
        "reset_uses_params": any("p->" in r["expr"] for r in reset),
        "reset_inputs": [s.name for s in system.inputs
                         if any(re.search(rf"\bg\.{s.name}\b", r["expr"]) for r in reset)],
        "helpers": helpers,
        "zero": lit(0.0),
        "one": lit(1.0),
        "sample_time_s": system.sample_time_s,
        "sample_time_literal": lit(system.sample_time_s),
    }


# -- flow structure (codegen.flow) on SymPy expressions ---------------------------------------
def _sympy_value(k: Known) -> sp.Basic:
    if isinstance(k.value, bool):
        return sp.true if k.value else sp.false
    return k.value


def _unclamped(expr: sp.Basic, facts) -> sp.Basic:
    """On a path where |u| > L is known false, the clamp Min(Max(u, -L), L) is u itself: for
    |u| <= L (then L >= 0 and -L <= u <= L, -0.0 included) and for a NaN u (neither |u| > L nor
    the clamp's comparisons hold, and the clamp returns u). The saturation test is reused."""
    for f in facts:
        test = f.payload
        if f.value or not (isinstance(test, sp.core.relational.StrictGreaterThan)
                           and isinstance(test.lhs, sp.Abs)):
            continue
        u, lim = test.lhs.args[0], test.rhs
        clamps = {sp.Min(sp.Max(u, -lim, evaluate=False), lim, evaluate=False),
                  sp.Max(sp.Min(u, lim, evaluate=False), -lim, evaluate=False)}
        expr = expr.replace(lambda e: e in clamps, lambda e: u)
    return expr


def _specialise(expr: sp.Basic, known, facts):
    subs = {s: _sympy_value(known[s.name]) for s in expr.free_symbols if s.name in known}
    new = _unclamped(expr.xreplace(subs) if subs else expr, facts)
    if isinstance(new, sp.logic.boolalg.BooleanAtom) or new.is_Number:
        return Known(new)
    if isinstance(new, sp.Symbol):
        return Known(new, new.name)
    return new


def flow_tree(system: DiscreteSystem) -> Block:
    """The step as blocks (codegen.flow) split on the law's gates, on SymPy payloads; its
    roots are the outputs, the flags and every state's next value."""
    roots = ([s.name for s in system.outputs] + [s.name for s in system.flags]
             + [f"{s.name}_next" for s in system.states])
    return plan([(s.name, e) for s, e in system.step], system.continuous.gates, roots,
                lambda e: [s.name for s in e.free_symbols], _specialise)


def _flow_block(system: DiscreteSystem, printer, ctypes: Mapping[str, str]) -> dict[str, Any]:
    """The flow tree, printed: statements, then a split or, in a leaf, what it tests for
    finiteness, stores and outputs."""
    return _hoisted_outputs(_printed(flow_tree(system), system, printer, ctypes, {}))


def _printed_leaves(b: dict[str, Any]) -> list[dict[str, Any]]:
    return [b] if b["gate"] is None else _printed_leaves(b["then"]) + _printed_leaves(b["else"])


def _hoisted_outputs(root: dict[str, Any]) -> dict[str, Any]:
    """The outputs every leaf writes with the same value, when that value is known before the
    first split (a local of the first block, a state, an input or a constant), are written
    once there instead of in each leaf (``early_outputs``): fewer values live across the
    paths (on the M4F, fewer FPU registers to save). The memory they leave is the same: a
    leaf that faults overwrites every output, the others write what they wrote before, and
    every early write still comes before the first store to the state (out->k = st->k reads
    the present gain)."""
    root["early_outputs"] = []
    leaves = _printed_leaves(root)
    if len(leaves) < 2:
        return root

    def block_locals(b):
        names = {l["name"] for l in b["locals"]}
        if b["gate"] is not None:
            names |= block_locals(b["then"]) | block_locals(b["else"])
        return names

    inner = block_locals(root) - {l["name"] for l in root["locals"]}
    first = leaves[0]["outputs"]
    early = [o for i, o in enumerate(first)
             if all(len(l["outputs"]) == len(first) and l["outputs"][i] == o for l in leaves)
             and o["value"] not in inner]
    for leaf in leaves:
        leaf["outputs"] = [o for o in leaf["outputs"] if o not in early]
    root["early_outputs"] = early
    return root


def _printed(b: Block, system: DiscreteSystem, printer, ctypes, above) -> dict[str, Any]:
    on_path = {**above, **dict(b.statements)}
    out: dict[str, Any] = {
        "locals": [{"ctype": ctypes[n], "name": n, "expr": printer.doprint(e)}
                   for n, e in b.statements],
        "gate": b.gate, "early_outputs": []}
    if b.gate is not None:
        out["then"] = _printed(b.then, system, printer, ctypes, on_path)
        out["else"] = _printed(b.orelse, system, printer, ctypes, on_path)
        return out

    def text(name: str) -> str:
        v = b.values[name]
        return printer.doprint(_sympy_value(v)) if isinstance(v, Known) else v

    def computed(name: str) -> bool:  # not a constant, an input or a state, nor a selection
        v = b.values[name]
        local = v.reads if isinstance(v, Known) else v
        return local in on_path and selected_symbols(on_path[local]) is None

    torque = [s.name for s in system.outputs if s.name == "y_torque"]
    nexts = [f"{s.name}_next" for s in system.states]
    out["finite_checks"] = [text(n) for n in torque + nexts if computed(n)]
    out["stores"] = [{"name": s.name, "value": text(f"{s.name}_next")} for s in system.states
                     if text(f"{s.name}_next") != f"st->{s.name}"]
    out["outputs"] = [{"name": s.name[2:] if s.name.startswith("y_") else s.name,
                       "value": text(s.name)} for s in system.outputs]
    out["flags"] = [{"bit": FLAG_MACROS[f.name[2:]], "value": text(f.name)}
                    for f in system.flags if text(f.name) != "false"]
    return out
