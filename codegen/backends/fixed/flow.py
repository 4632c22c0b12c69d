"""The fixed-point step as C statements in flow structure (``codegen.flow``): the integer
program's nodes specialised to each outcome of the law's gates (a selection on a known
condition is the branch it picks, a held state its present value: no store), and the
stores of each path placed as early as they can be, so that fewer values stay live. A path
that reads the present state starts with ``ASMCGEN_REREAD(st);`` (asmcgen_fixed.h): the
compiler loads the state again where the path uses it instead of holding what it read above.
"""
from __future__ import annotations

import re
from dataclasses import replace
from typing import Callable, Mapping, Sequence

from codegen.backends.fixed.ir import FixedProgram, Node
from codegen.flow import Block, Known, plan
from codegen.status import FLAG_MACROS

_STATE = re.compile(r"\bst->(\w+)")
# at the top of a path that reads the present state (asmcgen_fixed.h): the state is read
# from memory again there, not kept in registers or on the stack from before the branch
REREAD = "ASMCGEN_REREAD(st);"
_STORE = re.compile(r"^\s*st->\w+ = ")  # a line's store target, not a read


def _deps(n: Node) -> list[str]:
    return [*n.args, *(x for _, a, b in n.terms for x in (a, b) if x is not None)]


def _specialise(n: Node, known: Mapping[str, Known], facts) -> Node | Known:
    """``n`` with what the path knows: constants folded into the logic, a selection on a known
    condition replaced by its branch (already at the selection's format), aliases renamed.
    (The torque clamp is not rewritten here: its lower bound is a literal, the limit a field
    that commissioning may change, so |u| <= limit does not prove u above the literal.)"""
    def alias(x: str) -> str:
        k = known.get(x)
        return k.reads if k is not None and k.reads is not None else x

    def const(x: str):
        k = known.get(x)
        return k.value if k is not None and k.reads is None else None

    if n.op == "not" and const(n.args[0]) is not None:
        return Known(not const(n.args[0]))
    if n.op in ("and", "or"):
        absorbing = n.op == "or"  # True absorbs an or, False an and
        args = []
        for a in n.args:
            c = const(a)
            if c is None:
                args.append(alias(a))
            elif c == absorbing:
                return Known(absorbing)
        if not args:
            return Known(not absorbing)
        if len(args) == 1:
            return Known(args[0], args[0])
        return replace(n, args=tuple(args))
    if n.op == "select" and const(n.args[0]) is not None:
        chosen = alias(n.args[1] if const(n.args[0]) else n.args[2])
        return Known(chosen, chosen)
    return replace(n, args=tuple(alias(a) for a in n.args),
                   terms=tuple((s, alias(a), None if b is None else alias(b))
                               for s, a, b in n.terms))


def _leaf_stores(leaf: Block, prog: FixedProgram) -> list[tuple[str, str, str]]:
    """(kind, target, value) of a leaf: the outputs, the states that change, and the status
    bits that are not constant on the path (``flag``: folded into ``status``)."""
    def text(nid: str) -> str:
        v = leaf.values[nid]
        return v.reads if isinstance(v, Known) else v

    outs = [("out", o["name"], text(o["node"])) for o in prog.outputs]
    states = [("state", s["name"], text(prog.next_state[s["name"]])) for s in prog.states]
    flags = [("flag", name, text(nid)) for name, nid in prog.flags.items()
             if not (isinstance(leaf.values[nid], Known) and leaf.values[nid].reads is None)]
    return outs + [s for s in states if s[2] != f"st->{s[1]}"] + flags


def _status(leaf: Block, prog: FixedProgram, folded: set[str]) -> str:
    """The leaf's status: the bits folded in above, the constant ones, the rest."""
    parts = ["status"]
    for name, nid in prog.flags.items():
        v = leaf.values[nid]
        if isinstance(v, Known) and v.reads is None:
            if v.value:
                parts.append(FLAG_MACROS[name])
        elif name not in folded:
            parts.append(f"({v.reads if isinstance(v, Known) else v} ? {FLAG_MACROS[name]} : 0u)")
    return "out->status = " + " | ".join(parts) + ";"


def _item_text(item: tuple[str, str, str]) -> str:
    kind, target, value = item
    if kind == "flag":
        return f"status |= {value} ? {FLAG_MACROS[target]} : 0u;"
    return f"{'out' if kind == 'out' else 'st'}->{target} = {value};"


def _schedule(statements: Sequence[tuple[str, Node]], texts: Sequence[str], items,
              live_out: set[str], values: set[str], constants: set[str],
              stores_last: bool) -> list[str]:
    """The block's statements and stores in an order that keeps few values live: a greedy
    list schedule (each next the ready one that ends the most live ranges for the fewest it
    starts, the program order on a tie; what only the blocks below read, such as the gate
    and its operands, after everything else), under the dependences: a statement after what it
    reads, a store after its value and after every read of the present state it overwrites
    (every state store last when a state takes another's present value: ``stores_last``)."""
    # a literal is written just before its first reader (no register to keep before)
    literal = {name: i for i, (name, _) in enumerate(statements) if name in constants}
    ops = [("stmt", i, _deps(n), name) for i, (name, n) in enumerate(statements)
           if name not in literal]
    ops += [("item", i, [it[2]], None) for i, it in enumerate(items)]
    state_reads = [set(_STATE.findall(t)) for t in texts]
    defined_here = {name for name, _ in statements if name not in literal}

    def uses(op) -> list[str]:
        return [u for u in op[2] if u in values and u not in constants]

    remaining: dict[str, int] = {}
    for op in ops:
        for u in set(uses(op)):
            remaining[u] = remaining.get(u, 0) + 1
    # what the block's stores and outputs read, directly or not; the rest only the blocks
    # below read (a gate and what leads to it): written last, when nothing else is left
    deps_of = {name: _deps(n) for name, n in statements}
    serves: set[str] = set()
    todo = [d for op in ops if op[0] == "item" for d in op[2]]
    while todo:
        d = todo.pop()
        if d in deps_of and d not in serves:
            serves.add(d)
            todo += deps_of[d]
    done_stmt: set[int] = set()
    done_names: set[str] = set()
    order: list[str] = []
    pending = list(ops)

    def ready(op) -> bool:
        kind, i, deps, _ = op
        if any(d in defined_here and d not in done_names for d in deps):
            return False
        if kind == "item" and items[i][0] == "state":
            target = items[i][1]
            if stores_last and len(done_stmt) < len(statements) - len(literal):
                return False
            if any(target in state_reads[j] for j in range(len(statements))
                   if j not in done_stmt and statements[j][0] not in literal):
                return False
            if any(target in _STATE.findall(it[2]) and k != i and ("item", k) not in done_items
                   for k, it in enumerate(items)):  # a store or output that reads it first
                return False
        return True

    done_items: set[tuple[str, int]] = set()

    def score(op) -> tuple:
        kind, i, _, name = op
        ends = sum(1 for u in set(uses(op)) if remaining[u] == 1 and u not in live_out)
        starts = 1 if kind == "stmt" and name not in constants else 0
        return (kind == "item" or name in serves, ends - starts, kind == "item",
                -i if kind == "stmt" else 0)

    while pending:
        cands = [op for op in pending if ready(op)]
        op = max(cands, key=score)
        pending.remove(op)
        kind, i, deps, name = op
        for u in set(uses(op)):
            remaining[u] -= 1
        for d in deps:
            if d in literal and d not in done_names:
                done_names.add(d)
                order.append(texts[literal[d]])
        if kind == "stmt":
            done_stmt.add(i)
            done_names.add(name)
            order.append(texts[i])
        else:
            done_items.add(("item", i))
            order.append(_item_text(items[i]))
    # literals only the blocks below read
    return order + [texts[i] for name, i in literal.items() if name not in done_names]


def flow_body(prog: FixedProgram, gates: Sequence[str],
              statement: Callable[[Node, dict[str, Node]], str]) -> list[str]:
    """The step's body (after the input clamps) as C lines, split on ``gates`` (flag names)."""
    by_id = {n.id: n for n in prog.step}
    nodes = [n for n in prog.step
             if n.op not in ("input", "state") and not (n.op == "param" and n.name)]
    roots = list(dict.fromkeys([o["node"] for o in prog.outputs]
                               + [prog.next_state[s["name"]] for s in prog.states]
                               + list(prog.flags.values())))
    tree = plan([(n.id, n) for n in nodes], [prog.flags[g] for g in gates if g in prog.flags],
                roots, _deps, _specialise)
    stores = {id(leaf): _leaf_stores(leaf, prog) for leaf in tree.leaves()}
    # a state that takes another state's present value: every store of a path at its end
    copies = any(k == "state" and re.fullmatch(r"st->\w+", v)
                 for ss in stores.values() for k, _, v in ss)
    assigned = {n.id for n in nodes}
    values = assigned | {n.id for n in prog.step if n.op == "input"}
    constants = {n.id for n in nodes if n.op == "param"}  # literals: no register to keep

    def texts(b: Block) -> list[str]:
        return [statement(n, by_id) for _, n in b.statements]

    def below(b: Block) -> tuple[set[str], set[str]]:
        """The values and the present states that ``b`` and its descendants read."""
        vals = {d for _, n in b.statements for d in _deps(n)}
        reads = {m for t in texts(b) for m in _STATE.findall(t)}
        if b.gate is None:
            vals |= {v for _, _, v in stores[id(b)]}
            reads |= {m for _, _, v in stores[id(b)] for m in _STATE.findall(v)}
            return vals, reads
        for child in (b.then, b.orelse):
            v, r = below(child)
            vals, reads = vals | v, reads | r
        return vals | {b.gate}, reads

    def emit(b: Block, placed: set, defined: set[str], depth: int) -> list[str]:
        ind = "    " * depth
        defined = defined | {n for n, _ in b.statements}
        leaves = b.leaves()
        common = set(stores[id(leaves[0])]).intersection(*(stores[id(x)] for x in leaves[1:]))
        if b.gate is None:
            live_out, reads_after = set(), set()
        else:
            (v1, r1), (v2, r2) = below(b.then), below(b.orelse)
            live_out, reads_after = v1 | v2 | {b.gate}, r1 | r2

        def here(s) -> bool:
            kind, target, value = s
            if s in placed or s not in common or (value in assigned and value not in defined):
                return False
            return b.gate is None or kind != "state" or not (copies or target in reads_after)

        mine = [s for s in stores[id(leaves[0])] if here(s)]
        lines = [ind + x for x in _schedule(b.statements, texts(b), mine, live_out, values,
                                            constants, copies)]
        placed = placed | set(mine)
        if b.gate is None:
            folded = {t for k, t, _ in placed if k == "flag"}
            lines = lines + [ind + _status(b, prog, folded)]
        else:
            lines = (lines + [f"{ind}if ({b.gate}) {{"]
                     + emit(b.then, placed, defined, depth + 1) + [f"{ind}}} else {{"]
                     + emit(b.orelse, placed, defined, depth + 1) + [f"{ind}}}"])
        if depth and any(_STATE.search(_STORE.sub("", x)) for x in lines):
            lines = [ind + REREAD] + lines  # a path that reads the present state
        return lines

    return emit(tree, set(), set(), 0)
