"""A lower bound on the Cortex-M4F cost of a float32 step, from the step's own operations.

How far below the measured cost could any implementation of the same step go, compiler or
hand assembly? :func:`path_floors` counts what the step must do on each path of its flow
structure (``codegen.flow``, the tree the C is printed from) and charges each operation the
least the cycle model (docs/cycle-model.md) charges any instruction sequence that does it:

- every distinct word the path reads (a parameter, a state, an input; the parameter pointer
  and the ready flag): 1 cycle, as if every load were in a perfectly pipelined run or a VLDM
  with no start-up cycle; instructions: one per run of adjacent fields of one struct (a VLDM
  each);
- every word it writes (the outputs, the status, the stored states): 1 cycle; one
  instruction per run of adjacent fields;
- every distinct add, subtract, multiply and absolute value: 1 cycle, 1 instruction. A
  negation is free (it folds into VNMUL or VSUB). For instructions only, a product that
  feeds a sum folds into a VMLA (one instruction for two; in cycles a VMLA costs 3, more
  than the VMUL and VADD it replaces, so the cycle bound does not fold);
- every distinct floating-point comparison: VCMP + VMRS, 2 cycles, 2 instructions; 1 when
  neither side is computed (words as read, or a constant: an integer CMP on the bits could
  do, were the signs known);
- every selection (a conditional, min, max, the two of sign(x)*y): one conditional VMOV,
  1 cycle (the IT in front of it is not charged); the symmetric clamp on its common path:
  |u| and one comparison, no selection; and, or, not and constants: free;
- the guards: one untaken branch each for the ready flag, the input range, every gate of the
  path and the finiteness test; one compare per input for the range; VMOV and a compare for
  the finiteness test (its sum counted as additions); one conditional ORR per status flag
  whose value the path does not know;
- the return, BX LR: 3 cycles. No register is saved, no branch is taken, no instruction
  waits for an operand or an address.

``cycles_fpu`` charges the same the way the FPU compares and selects: VCMP + VMRS for every
comparison (also of two words as read), and an IT or a branch in front of every conditional
move and ORR (2 cycles for a selection, as IT + VMOV, or a branch + VMOV, cost): what code
that keeps its values in FPU registers cannot go below.

Each item is at most what the model charges the cheapest instruction sequence for it, so the
sum is a lower bound, not an estimate, for code that does the step's operations (the printed
C's, each rounding as it does) however it schedules and allocates them; bit tricks on the
integer side could beat an item here and there, by a cycle or so. ``tests/test_floor.py``
holds the bound under the measured cost of every golden case of every controller at both
optimisation levels. Pure analysis: it reads the derivation, writes nothing.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Mapping

import sympy as sp

from codegen.c_context import flow_tree
from codegen.discrete import DiscreteSystem, selected_symbols
from codegen.flow import Block, Known
from codegen.status import BY_NAME

_FREE = (sp.Symbol, sp.Number, sp.logic.boolalg.BooleanAtom, sp.And, sp.Or, sp.Not)
# the statuses that end a step before the law (charged nothing)
FAULT_BITS = sum(1 << BY_NAME[n].bit for n in ("input_fault", "not_ready", "numeric_fault"))


@dataclass(frozen=True)
class PathFloor:
    """The least cost of one path: ``gates`` its decisions (gate name, value) in order."""

    gates: tuple[tuple[str, bool], ...]
    cycles: int
    instructions: int
    cycles_fpu: int
    words_read: int
    words_written: int
    arith: int
    compares: int
    selects: int
    vmla: int

    @property
    def label(self) -> str:
        return ", ".join(f"{g}={int(v)}" for g, v in self.gates) or "only path"

    def takes(self, status: int) -> bool:
        """Whether a step that returned ``status`` (not a fault) went this way."""
        return all(bool(status >> BY_NAME[g[2:]].bit & 1) == v for g, v in self.gates)


class _Ops:
    """The operations of one path, each distinct SymPy node once (one computation of a
    repeated subexpression), comparisons up to the swap a < b == b > a."""

    def __init__(self):
        self.seen: set[sp.Basic] = set()
        self.compares: set[tuple] = set()
        self.n = collections.Counter()
        self.reads: set[str] = set()

    def compare(self, lhs: sp.Basic, rhs: sp.Basic, kind: str) -> None:
        if kind in ("<", "<="):
            lhs, rhs, kind = rhs, lhs, {"<": ">", "<=": ">="}[kind]
        key = (kind, frozenset((lhs, rhs))) if kind in ("==", "!=") else (kind, lhs, rhs)
        if key not in self.compares:
            self.compares.add(key)
            # words as read (or a constant) could be compared as integers in core registers
            # (one CMP) where their signs are known; a computed operand needs VCMP + VMRS
            both_read = all(isinstance(o, (sp.Symbol, sp.Number)) for o in (lhs, rhs))
            self.n["compare_read" if both_read else "compare"] += 1
        self.walk(lhs)
        self.walk(rhs)

    def walk(self, e: sp.Basic) -> None:
        if isinstance(e, sp.Symbol):
            self.reads.add(e.name)
            return
        if e in self.seen:
            return
        self.seen.add(e)
        if isinstance(e, sp.core.relational.Relational):
            self.compare(e.lhs, e.rhs, e.rel_op)
            return
        if isinstance(e, sp.Add):
            self.n["add"] += len(e.args) - 1
            self.n["vmla"] += sum(1 for a in e.args if _product(a))
        elif isinstance(e, sp.Mul):
            signs = [a for a in e.args if isinstance(a, sp.sign)]
            rest = [a for a in e.args if not isinstance(a, sp.sign)
                    and not (a.is_Number and abs(a) == 1)]
            self.n["mul"] += max(len(rest) - 1, 0)
            for s in signs:  # y * sign(x): x > 0 and x < 0, two selections
                self.compare(s.args[0], sp.S.Zero, ">")
                self.compare(s.args[0], sp.S.Zero, "<")
                self.n["select"] += 2
            for a in rest + [a for s in signs for a in s.args]:
                self.walk(a)
            return
        elif isinstance(e, sp.Abs):
            self.n["abs"] += 1
        elif isinstance(e, sp.sign):  # sgn(x) alone: x > 0, x < 0, two selections
            self.compare(e.args[0], sp.S.Zero, ">")
            self.compare(e.args[0], sp.S.Zero, "<")
            self.n["select"] += 2
            return
        elif isinstance(e, sp.Pow) and e.exp.is_Integer and int(e.exp) >= 2:
            self.n["mul"] += int(e.exp) - 1  # the printer's repeated product
        elif isinstance(e, (sp.Min, sp.Max)):
            clamp = _clamp_of(e)
            if clamp is not None:  # its common path: |u| > L false
                u, lim = clamp
                self.compare(sp.Abs(u), lim, ">")  # walks |u|, and u
                return
            self.n["compare"] += len(e.args) - 1
            self.n["select"] += len(e.args) - 1
        elif isinstance(e, sp.Piecewise):
            for expr, cond in e.args:
                self.walk(expr)
                if cond != sp.true:
                    self.walk(cond)
                    self.n["select"] += 1
            return
        elif not isinstance(e, _FREE):
            raise ValueError(f"floor: no cost rule for {type(e).__name__}: {e}")
        for a in e.args:
            self.walk(a)


def _product(e: sp.Basic) -> bool:
    return (isinstance(e, sp.Mul) and not any(isinstance(a, sp.sign) for a in e.args)
            and sum(1 for a in e.args if not a.is_Number) > 1)


def _clamp_of(e: sp.Basic):
    """(u, L) when ``e`` is Min(Max(u, -L), L)."""
    if not (isinstance(e, sp.Min) and len(e.args) == 2):
        return None
    for lim, inner in (e.args, e.args[::-1]):
        if isinstance(inner, sp.Max) and len(inner.args) == 2:
            for neg, u in (inner.args, inner.args[::-1]):
                if sp.expand(neg + lim) == 0:
                    return u, lim
    return None


def _runs(fields, order) -> int:
    """Runs of adjacent fields of one struct (one VLDM or VSTM each)."""
    idx = sorted(order.index(f) for f in fields)
    return sum(1 for i, k in enumerate(idx) if i == 0 or k != idx[i - 1] + 1)


def _leaves(system: DiscreteSystem):
    out = []

    def go(b: Block, above, gates):
        stmts = above + b.statements
        if b.gate is None:
            out.append((tuple(gates), stmts, b))
            return
        go(b.then, stmts, gates + [(b.gate, True)])
        go(b.orelse, stmts, gates + [(b.gate, False)])

    go(flow_tree(system), [], [])
    return out


def _floor(system: DiscreteSystem, gates, stmts, leaf: Block) -> PathFloor:
    inputs = [s.name for s in system.inputs]
    states = [s.name for s in system.states]
    params = [p.name for p in system.params] + [c.name for c, _ in system.coefficients]
    payload = dict(stmts)

    def name_of(v):
        return v.reads if isinstance(v, Known) else v

    need, todo = set(), [name_of(v) for v in leaf.values.values()] + [g for g, _ in gates]
    while todo:  # the statements the leaf's values and the path's gates need
        n = todo.pop()
        if n is None or n in need or n not in payload:
            continue
        need.add(n)
        todo.extend(s.name for s in payload[n].free_symbols)
    ops = _Ops()
    for n, e in stmts:
        if n in need:
            ops.walk(e)
    ops.reads |= {name_of(v) for v in leaf.values.values() if name_of(v) is not None}
    ops.reads -= set(payload)

    stored = [s for s in states if name_of(leaf.values[f"{s}_next"]) != s]

    def computed(root: str) -> bool:  # as the C's finiteness test: not a constant or a pick
        n = name_of(leaf.values[root])
        return n in payload and selected_symbols(payload[n]) is None

    checked = [r for r in [o.name for o in system.outputs if o.name == "y_torque"]
               + [f"{s}_next" for s in states] if computed(r)]
    varying = sum(1 for f in system.flags if not isinstance(leaf.values[f.name], Known))

    r_in, r_st, r_p = ([n for n in ops.reads if n in names] for names in (inputs, states, params))
    words_read = len(r_in) + len(r_st) + len(r_p) + 2  # + st->p and st->ready
    words_written = len(system.outputs) + 1 + len(stored)  # + the status
    arith = ops.n["add"] + ops.n["mul"] + ops.n["abs"]
    finite = len(checked) + 2 if checked else 0  # the sum's additions, VMOV, compare, branch
    guards = 1 + (len(inputs) + 1) + len(gates) + varying
    compares = 2 * ops.n["compare"] + ops.n["compare_read"]
    cycles = (words_read + words_written + arith + compares + ops.n["select"]
              + finite + guards + 3)
    loads = sum(_runs(r, order) for r, order in ((r_in, inputs), (r_st, states), (r_p, params))
                if r) + 2
    stores = 2 + (_runs(stored, states) if stored else 0)  # outputs, status, states
    instructions = (loads + stores + arith - ops.n["vmla"] + compares
                    + ops.n["select"] + finite + guards + 1)
    # the FPU's way: every comparison VCMP + VMRS, every conditional move and ORR behind an
    # IT (or a branch): one more cycle for each
    cycles_fpu = cycles + ops.n["compare_read"] + ops.n["select"] + varying
    return PathFloor(tuple(gates), cycles, instructions, cycles_fpu, words_read, words_written,
                     arith,
                     ops.n["compare"] + ops.n["compare_read"], ops.n["select"], ops.n["vmla"])


def path_floors(system: DiscreteSystem) -> list[PathFloor]:
    """The lower bound of every path of the step, in the flow structure's order."""
    return [_floor(system, gates, stmts, leaf) for gates, stmts, leaf in _leaves(system)]


def floor_of(floors: list[PathFloor], status: int) -> PathFloor | None:
    """The path a step that returned ``status`` took; None for a fault (no law computed)."""
    if status & FAULT_BITS:
        return None
    for f in floors:
        if f.takes(status):
            return f
    raise ValueError(f"status {status:#x}: no path of the flow structure matches")


def mean_floor(floors: list[PathFloor], statuses: Mapping[int, int]
               ) -> tuple[float, float, float]:
    """(cycles, instructions, cycles_fpu) of the floor averaged over cases with these
    statuses (status -> number of cases); a fault counts 0."""
    n = sum(statuses.values())
    c = i = cf = 0
    for status, k in statuses.items():
        f = floor_of(floors, status)
        if f is not None:
            c += k * f.cycles
            i += k * f.instructions
            cf += k * f.cycles_fpu
    return c / n, i / n, cf / n
