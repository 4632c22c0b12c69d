"""The integer program of one controller from its discrete system: the states' formats, the
step and the reset lowered, the parameter fields named; and the check that accumulating states resolve their smallest
meaningful increment.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

import sympy as sp

from codegen.backends.fixed.intervals import Interval
from codegen.backends.fixed.ir import FixedProgram, Node, live_nodes, read_order, renamed
from codegen.backends.fixed.lower import Lowering
from codegen.backends.fixed.qformat import MAX_FRAC, format_name, frac_for, quantise
from codegen.backends.fixed.ranges import state_ranges
from codegen.backends.fixed.report import explain_rows
from codegen.discrete import DiscreteSystem, selected_symbols


def _copied_input(expr: sp.Basic | None, state: str, input_frac: Mapping[str, int]) -> str | None:
    """The one input a state copies, if its update only selects between itself and that input
    (a last-value or anchor register), else None."""
    names = selected_symbols(expr) if expr is not None else None
    sources = (names or set()) - {state}
    if len(sources) == 1 and next(iter(sources)) in input_frac:
        return next(iter(sources))
    return None


def build_program(system: DiscreteSystem, values: Mapping[str, float],
                  input_ranges: Mapping[str, Interval],
                  envelope: Mapping[str, Interval] | Callable[[], Mapping[str, Interval]] | None,
                  margin: float, coef_bits: int = 32,
                  span: Callable[[sp.Expr], Interval] | None = None,
                  ranges: Mapping[str, tuple[Interval, str]] | None = None) -> FixedProgram:
    """The program of ``system`` at the parameter ``values``. ``envelope``: the simulated
    envelope (or a function giving it) for a state the range analysis cannot bound from the
    law's structure (``ranges.state_ranges``); None: such a state is an error. ``coef_bits``:
    the significant bits of a product coefficient (32, or 16 for two MULS on Thumb-1).
    ``span``: the range of a parameter expression over the box of commissioning ranges
    (None: every parameter at its value); ``ranges``: the states' ranges over that box
    (None: ``state_ranges`` at the values)."""
    coeffs = system.coefficient_values(values)
    known = {**values, **coeffs}
    if ranges is None:
        ranges = state_ranges(system, values, input_ranges, envelope)
    used: set[str] = set()
    for _, e in (*system.step, *system.reset):
        used |= {s.name for s in e.free_symbols}

    pvalues = {name: v for name, v in known.items() if name in used}
    shared: dict[tuple, Node] = {}
    exprs: dict[str, sp.Expr] = {}

    def start(prefix: str) -> Lowering:
        return Lowering(pvalues, margin, prefix, shared, exprs, span, coef_bits)

    inputs = []
    for s in system.inputs:
        iv = input_ranges[s.name]
        frac = frac_for(iv.mag, 0.0)
        inputs.append({"name": s.name, "unit": s.unit, "doc": s.doc, "frac": frac,
                       "range": iv, "lo_raw": quantise(iv.lo, frac), "hi_raw": quantise(iv.hi, frac)})

    def add_inputs(low: Lowering) -> None:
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
                           "source": source, "copies": copied})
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
    step_live = live_nodes(step_nodes, step_roots)
    reset_live = live_nodes(rlow.nodes, reset_state.values())
    # one parameter field per (parameter, format) in use: the plain name if it has one format
    # in the order the step first reads them (then the reset), so that neighbouring loads can
    # pair (LDRD) and the struct reads like the step
    in_use = []
    roots = [n for n in (*step_live, *reset_live)
             if n.id in (*step_roots, *reset_state.values())]
    for n in read_order(step_live) + read_order(reset_live) + roots:
        key = (n.name, n.frac, 16) if n.coef16 else (n.name, n.frac)
        if n.op == "param" and n.name and key not in in_use:
            in_use.append(key)
    count: dict[str, int] = {}
    for name, *_ in in_use:
        count[name] = count.get(name, 0) + 1
    rename, params = {}, []
    param_exprs: dict[str, sp.Expr] = {}  # field -> its expression in the law's parameters
    for key in in_use:
        name, frac = key[:2]
        node = shared[key]
        fname = name if count[name] == 1 else f"{name}_q{frac}" + ("_16" if node.coef16 else "")
        rename[node.id] = f"p->{fname}"
        expr = exprs[name]
        params.append({"name": fname, "frac": frac, "raw": node.raw,
                       "param": f"-{name[4:]}" if name.startswith("neg_") else name,
                       "value": float(expr.xreplace({sp.Symbol(k, real=True): v
                                                     for k, v in known.items()})),
                       "error": node.err, "range": node.iv, "lo_raw": node.rlo,
                       "hi_raw": node.rhi, "bits": 16 if node.coef16 else 32})
        param_exprs[fname] = expr
    step_live = renamed(step_live, rename)
    reset_live = renamed(reset_live, rename)
    r = lambda nid: rename.get(nid, nid)  # noqa: E731
    outputs = [{**o, "node": r(o["node"])} for o in outputs]
    flags = {k: r(v) for k, v in flags.items()}
    next_state = {k: r(v) for k, v in next_state.items()}
    reset_state = {k: r(v) for k, v in reset_state.items()}
    prog = FixedProgram(system.name, margin, inputs, states, params, step_live, reset_live,
                        [], flags, next_state, reset_state, coef_bits=coef_bits,
                        param_exprs=param_exprs)
    prog.index()
    for o in outputs:
        node = prog.node(o["node"])
        sig = next(s for s in system.outputs if s.name == f"y_{o['name']}")
        prog.outputs.append({"name": o["name"], "node": o["node"], "frac": node.frac,
                             "unit": sig.unit, "doc": sig.doc, "range": node.iv,
                             "error": node.err})
    prog.explain = explain_rows(prog)
    return prog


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
