"""Flow structure of a step: the supervisor's decisions taken once, then one path per outcome.

A step is a list of ordered assignments (a name and what computes it). Written as it is
derived, every held state is a selection ``fault ? held : new``, and a compiler repeats the
test and adds a branch per state. :func:`plan` splits the step on *gates* (boolean names of
the step, in order: the encoder fault, then the saturation) instead: the statements the gate
reads and those both outcomes need unchanged come first, then ``if (gate)`` one path and
``else`` the other, each specialised to the gate's value (a held state is then the present
state: no store; the torque on a fault is 0). A path splits again on the next gate that
still varies in it. What each path stores is the value the original step computes for that
outcome: the same semantics, bit for bit.

Generic over the back end: the step's payloads (SymPy expressions, integer-program nodes)
are opaque here; the back end says what a payload reads (``deps``) and rewrites it for a
known set of values (``specialise``). Pure: no SymPy, no C.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Sequence


@dataclass(frozen=True)
class Known:
    """A name whose value a path knows: ``value`` in the back end's terms (a constant, or
    another name's value), ``reads`` the name it stands for (None for a constant)."""

    value: Any
    reads: str | None = None


@dataclass(frozen=True)
class Fact:
    """A gate's outcome on a path: the gate's own payload and its value."""

    payload: Any
    value: bool


@dataclass
class Block:
    """Statements in order, then either a split (``gate``: ``then`` if true, ``orelse`` if
    not) or, in a leaf, ``values``: each root's value on this path (a name assigned on the
    path or above, or a :class:`Known`)."""

    statements: list[tuple[str, Any]]
    gate: str | None = None
    then: "Block | None" = None
    orelse: "Block | None" = None
    values: dict[str, Any] = field(default_factory=dict)

    def leaves(self) -> list["Block"]:
        if self.gate is None:
            return [self]
        return self.then.leaves() + self.orelse.leaves()


# deps(payload) -> names it reads; specialise(payload, known, facts) -> a new payload or Known
Deps = Callable[[Any], Iterable[str]]
Specialise = Callable[[Any, Mapping[str, Known], Sequence[Fact]], Any]


def plan(assignments: Sequence[tuple[str, Any]], gates: Sequence[str], roots: Sequence[str],
         deps: Deps, specialise: Specialise) -> Block:
    """The step as a tree of blocks split on ``gates`` (those assigned and read on a path)."""
    return _block(list(assignments), {}, tuple(gates), (), tuple(roots), deps, specialise)


def _resolve(name: str, known: Mapping[str, Known]) -> Any:
    """What ``name`` is on the path: itself, or what it is known to be (aliases followed)."""
    v = known.get(name, name)
    while isinstance(v, Known) and v.reads is not None and v.reads in known:
        v = known[v.reads]
    return v


def _live(assigns: Sequence[tuple[str, Any]], known: Mapping[str, Known], roots: Sequence[str],
          deps: Deps) -> set[str]:
    """The assigned names the roots need on this path."""
    payload = dict(assigns)
    todo = []
    for r in roots:
        v = _resolve(r, known)
        todo.append(v.reads if isinstance(v, Known) else v)
    live: set[str] = set()
    while todo:
        n = todo.pop()
        if n is None or n in live or n not in payload:
            continue
        live.add(n)
        todo.extend(deps(payload[n]))
    return live


def _specialised(assigns, known, facts, gate: str, value: bool, specialise, gate_payload):
    """The path's assignments with ``gate`` = ``value``: what becomes known is dropped."""
    known = {**known, gate: Known(value)}
    facts = (*facts, Fact(gate_payload, value))
    out = []
    for name, payload in assigns:
        if name == gate:
            continue
        new = specialise(payload, known, facts)
        if isinstance(new, Known):
            known[name] = _resolve(new.reads, known) if new.reads in known else new
        else:
            out.append((name, new))
    return out, known, facts


def _block(assigns, known, gates, facts, roots, deps, specialise) -> Block:
    live = _live(assigns, known, roots, deps)
    payload = dict(assigns)
    # a gate may stand for another name on this path (an and with a known true operand)
    named = [(i, k.reads if isinstance(k, Known) else k)
             for i, k in enumerate(_resolve(g, known) for g in gates)]
    i, gate = next(((i, g) for i, g in named if g in live), (None, None))
    if gate is None:
        return Block([(n, p) for n, p in assigns if n in live],
                     values={r: _resolve(r, known) for r in roots})
    rest = gates[i + 1:]
    t_assigns, t_known, t_facts = _specialised(assigns, known, facts, gate, True, specialise,
                                               payload[gate])
    f_assigns, f_known, f_facts = _specialised(assigns, known, facts, gate, False, specialise,
                                               payload[gate])
    t_live = _live(t_assigns, t_known, roots, deps)
    f_live = _live(f_assigns, f_known, roots, deps)
    t_pay, f_pay = dict(t_assigns), dict(f_assigns)
    # before the split: what the gate reads, and what both paths need unchanged
    need_gate = _live(assigns, known, [gate], deps)
    here: list[tuple[str, Any]] = []
    here_names: set[str] = set()
    assigned = set(payload)
    for name, p in assigns:
        inputs_here = all(d in here_names or d not in assigned for d in deps(p))
        both = (name in t_live and name in f_live and t_pay.get(name) == p
                and f_pay.get(name) == p)
        if name in need_gate or (both and inputs_here):
            here.append((name, p))
            here_names.add(name)
    then = _block([a for a in t_assigns if a[0] not in here_names], t_known, rest, t_facts,
                  roots, deps, specialise)
    orelse = _block([a for a in f_assigns if a[0] not in here_names], f_known, rest, f_facts,
                    roots, deps, specialise)
    return Block(here, gate=gate, then=then, orelse=orelse)
