"""The integer program of a fixed-point controller: nodes (one operation each, with its
format, value interval, raw range and error bound) and the program that lists them.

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
    With ``fixed.coefficient_bits`` 16, a coefficient of a product with a node has an int16
    raw (``Node.coef16``; 16 significant bits): the same exact product, two 16x16 MULS on a
    Cortex-M0 instead of four (``asmcgen_mul64_c16``, which reads the field's low 16 bits as
    a signed value).
``min``, ``max``, ``gt`` (comparison), ``select``
    operands aligned to the coarser frac (rounding), then compared or chosen.
``abs`` (saturating), ``sgn`` (-1, 0, 1 with frac 0), ``convert`` (rounding, saturating).

Rounding is to nearest, ties toward +infinity: ``floor(x / 2^s + 1/2)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Mapping

from codegen.backends.fixed.intervals import Interval
from codegen.backends.fixed.qformat import INT32_MAX, INT32_MIN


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
    coef16: bool = False  # param: a 16-bit product coefficient (raw in int16, see ``lower``)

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
    states: list[dict[str, Any]]  # name, frac, range, source, copies
    params: list[dict[str, Any]]  # name (field), param, frac, raw, value, error
    step: list[Node]
    reset: list[Node]
    outputs: list[dict[str, Any]]  # name, node, frac
    flags: dict[str, str]  # flag name (saturated, encoder_fault, ...) -> node id
    next_state: dict[str, str]  # state -> node id
    reset_state: dict[str, str]
    explain: list[dict[str, Any]] = field(default_factory=list)
    coef_bits: int = 32  # significant bits of a product coefficient (fixed.coefficient_bits)
    # params field -> its SymPy expression in the law's parameters and hoisted coefficients
    # (what <c>_params_compute() evaluates)
    param_exprs: dict[str, Any] = field(default_factory=dict)

    def node(self, nid: str) -> Node:
        return self._index[nid]

    def index(self) -> None:
        self._index = {n.id: n for n in (*self.step, *self.reset)}

    def nominal(self, n: Node) -> float:
        """The value of constant node ``n`` at the nominal parameters: a params field's (whose
        interval is its range over the box of commissioning ranges), a literal's own."""
        if n.id.startswith("p->"):
            return next(p["value"] for p in self.params if p["name"] == n.id[3:])
        return n.iv.lo


def live_nodes(nodes: list[Node], roots) -> list[Node]:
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


def read_order(nodes: list[Node]) -> list[Node]:
    """The nodes in the order the program reads them (operands of each node, in turn)."""
    by_id = {n.id: n for n in nodes}
    out = []
    for n in nodes:
        for a in (*n.args, *(x for _, a, b in n.terms for x in (a, b) if x is not None)):
            out.append(by_id[a])
    return out


def renamed(nodes: list[Node], rename: Mapping[str, str]) -> list[Node]:
    r = lambda nid: rename.get(nid, nid)  # noqa: E731
    return [replace(n, id=r(n.id), args=tuple(r(a) for a in n.args),
                                terms=tuple((s, r(a), None if b is None else r(b))
                                            for s, a, b in n.terms))
            for n in nodes]
