"""Bit-exact Python model of a fixed-point controller (Python integers).

It executes the integer program of ``codegen.backends.fixed`` with the operation semantics
written out here in Python (each node list compiled once into a Python function, ``_compile``); the generated C implements the same semantics with its own
helpers (``asmcgen_fixed.h``), and the tests hold the two against each other bit for bit.
Users can study quantisation in simulation with it: ``asmcgen simulate --impl fixed``.
"""
from __future__ import annotations

import math
from typing import Mapping

from codegen.backends.fixed.ir import FixedProgram, Node
from codegen.backends.fixed.qformat import INT32_MAX, INT32_MIN
from codegen.status import FLAG_MASKS as FLAG_STATUS
from codegen.status import STATUS_INPUT_RANGE, STATUS_NOT_READY, STATUS_SATURATED
from firmware_sim.references import Output



def sat32(x: int) -> int:
    return INT32_MAX if x > INT32_MAX else (INT32_MIN if x < INT32_MIN else x)


def rshift_round(x: int, s: int) -> int:
    """floor(x / 2^s + 1/2): round to nearest, ties toward +infinity (s >= 1)."""
    return (x + (1 << (s - 1))) >> s


def align(x: int, f_from: int, f_to: int) -> int:
    if f_from > f_to:
        return rshift_round(x, f_from - f_to)
    return x << (f_to - f_from)


def to_raw(value: float, frac: int) -> int:
    """A physical value as the raw int32 of a field (round to nearest, saturate)."""
    if math.isnan(value):
        return 0
    if math.isinf(value):
        return INT32_MAX if value > 0 else INT32_MIN
    return sat32(int(math.floor(value * 2.0**frac + 0.5)))


def from_raw(raw: int, frac: int) -> float:
    return raw / 2.0**frac


class FixedModel:
    """One controller: raw int32 state, raw int32 inputs and outputs."""

    def __init__(self, prog: FixedProgram):
        self.prog = prog
        self.state = {s["name"]: 0 for s in prog.states}
        self.ready = False
        # the params struct, raw by field: the generated defaults until a test or a
        # commissioning step (<c>_params_compute()) puts others in
        self.params = {p["name"]: p["raw"] for p in prog.params}
        self.near_switch = False  # the last step had a switching quantity within its bound
        self._inputs = {i["name"]: i for i in prog.inputs}

    def _eval(self, nodes: list[Node], raw_inputs: Mapping[str, int]) -> tuple[dict, int]:
        v, status, near = _compiled(nodes, self._inputs)(self.params, self.state, raw_inputs)
        self.near_switch = near
        return v, status

    # -- raw interface (what the C does) ------------------------------------------------
    def reset_raw(self, raw_inputs: Mapping[str, int]) -> None:
        v, _ = self._eval(self.prog.reset, raw_inputs)
        for s, nid in self.prog.reset_state.items():
            self.state[s] = v[nid]
        self.ready = True

    def step_raw(self, raw_inputs: Mapping[str, int]) -> tuple[dict[str, int], int]:
        if not self.ready:
            return {o["name"]: 0 for o in self.prog.outputs}, STATUS_NOT_READY
        v, status = self._eval(self.prog.step, raw_inputs)
        for s, nid in self.prog.next_state.items():
            self.state[s] = v[nid]
        for name, nid in self.prog.flags.items():
            if v[nid]:
                status |= FLAG_STATUS[name]
        return {o["name"]: v[o["node"]] for o in self.prog.outputs}, status

    # -- physical interface (the closed loop) -------------------------------------------
    def _raw_inputs(self, theta, omega, force_ref, force) -> dict[str, int]:
        vals = {"theta": theta, "omega": omega, "force_ref": force_ref, "force": force}
        return {i["name"]: to_raw(vals[i["name"]], i["frac"]) for i in self.prog.inputs}

    def reset(self, theta: float, omega: float, force_ref: float, force: float) -> None:
        self.reset_raw(self._raw_inputs(theta, omega, force_ref, force))

    def step(self, theta: float, omega: float, force_ref: float, force: float) -> Output:
        raw, status = self.step_raw(self._raw_inputs(theta, omega, force_ref, force))
        phys = {o["name"]: from_raw(raw[o["name"]], o["frac"]) for o in self.prog.outputs}
        nan = math.nan
        return Output(torque=phys["torque"], theta_d=phys["theta_d"], error=phys["error"],
                      s=phys.get("s", nan), k=phys.get("k", nan), td_hat=phys.get("td_hat", nan),
                      saturated=bool(status & STATUS_SATURATED), status=status)

    def get_state(self) -> dict[str, float]:
        return {s["name"]: from_raw(self.state[s["name"]], s["frac"]) for s in self.prog.states}

    def set_state(self, state: Mapping[str, float]) -> None:
        for s in self.prog.states:
            self.state[s["name"]] = to_raw(state[s["name"]], s["frac"])
        self.ready = True


# -- the program as straight-line Python -------------------------------------------------
# Every node's operation, written once as Python source with its fractional bits, shifts and
# raw range as literals, and exec'd once per node list: the same integer semantics as stepping
# the nodes one by one (sat32, rshift_round, align above), without looking each node up per
# step. The params and the state are read at call time (a test or a commissioning step may
# change them); the inputs' clamps are the program's.

_COMPILED: dict[int, tuple[list[Node], object]] = {}


def _compiled(nodes: list[Node], inputs: Mapping[str, dict]):
    hit = _COMPILED.get(id(nodes))
    if hit is None or hit[0] is not nodes:
        hit = _COMPILED[id(nodes)] = (nodes, _compile(nodes, inputs))
    return hit[1]


def _align_src(x: str, f_from: int | None, f_to: int | None) -> str:
    if f_from is None or f_to is None:
        return f"align({x}, {f_from!r}, {f_to!r})"
    if f_from > f_to:
        s = f_from - f_to
        return f"(({x} + {1 << (s - 1)}) >> {s})"
    return f"({x} << {f_to - f_from})"


def _sat_src(out: str, r: str) -> list[str]:
    return [f"{out} = INT32_MAX if {r} > INT32_MAX else (INT32_MIN if {r} < INT32_MIN else {r})"]


def _compile(nodes: list[Node], inputs: Mapping[str, dict]):
    var: dict[str, str] = {}
    frac: dict[str, int | None] = {}
    consts: dict[str, object] = {}

    def const(value: object) -> str:
        name = f"K{len(consts)}"
        consts[name] = value
        return name

    def scaled(x: str) -> str:  # the physical value of node x, as _eval computed it
        return f"{var[x]} / {const(2.0 ** frac[x])}"

    body: list[str] = []
    for k, n in enumerate(nodes):
        out = f"v{k}"
        op = n.op
        if op == "param":
            raw = f"params[{n.id[3:]!r}]" if n.id.startswith("p->") else repr(n.raw)
            body.append(f"{out} = (({raw} & 0xFFFF) ^ 0x8000) - 0x8000" if n.coef16
                        else f"{out} = {raw}")
        elif op == "input":
            i = inputs[n.name]
            body += [f"x = raw_inputs[{n.name!r}]",
                     f"{out} = min(max(x, {i['lo_raw']!r}), {i['hi_raw']!r})",
                     f"if {out} != x:", f"    status |= {STATUS_INPUT_RANGE!r}"]
        elif op == "state":
            body.append(f"{out} = state[{n.name!r}]")
        elif op == "sum":
            terms = []
            for sign, a, b in n.terms:
                if b is None:
                    t = _align_src(var[a], frac[a], n.acc_frac)
                else:
                    t = _align_src(f"{var[a]} * {var[b]}", frac[a] + frac[b], n.acc_frac)
                terms.append(f"{sign!r} * {t}")
            body.append(f"r = {_align_src('(' + (' + '.join(terms) or '0') + ')', n.acc_frac, n.frac)}")
            if not n.sat:
                body += ["if not INT32_MIN <= r <= INT32_MAX:",
                         f"    raise AssertionError({n.id + ': sum outside int32 without saturation'!r})"]
            body += _sat_src(out, "r")
        elif op == "convert":
            (a,) = n.args
            body.append(f"r = {_align_src(var[a], frac[a], n.frac)}")
            body += _sat_src(out, "r")
        elif op in ("min", "max"):
            a, b = (_align_src(var[x], frac[x], n.frac) for x in n.args)
            body.append(f"{out} = {op}({a}, {b})")
        elif op == "abs":
            (a,) = n.args
            body.append(f"{out} = INT32_MAX if {var[a]} == INT32_MIN else abs({var[a]})")
        elif op == "sgn":
            (a,) = n.args
            x = var[a]
            body += [f"{out} = ({x} > 0) - ({x} < 0)",
                     f"near |= abs({x}) / {const(2.0 ** frac[a])} <= {const(n.threshold)}"]
        elif op in ("gt", "eq"):
            a, b = (_align_src(var[x], frac[x], n.acc_frac) for x in n.args)
            rel = ">" if op == "gt" else "=="
            body += [f"{out} = {a} {rel} {b}",
                     f"near |= abs({scaled(n.args[0])} - {scaled(n.args[1])}) <= {const(n.threshold)}"]
        elif op in ("and", "or"):
            fn = "all" if op == "and" else "any"
            body.append(f"{out} = {fn}(({''.join(var[x] + ', ' for x in n.args)}))")
        elif op == "not":
            body.append(f"{out} = not {var[n.args[0]]}")
        elif op == "select":
            c, a, b = n.args
            body.append(f"{out} = {_align_src(var[a], frac[a], n.frac)} if {var[c]} "
                        f"else {_align_src(var[b], frac[b], n.frac)}")
        else:
            body.append(f"raise ValueError({'unknown operation ' + str(op)!r})")
            break
        var[n.id], frac[n.id] = out, n.frac
        if n.frac is not None:
            body += [f"if not {n.rlo!r} <= {out} <= {n.rhi!r}:",
                     f"    raise AssertionError(f{n.id + ' = {' + out + '} outside its raw range [' + str(n.rlo) + ', ' + str(n.rhi) + ']'!r})"]
    values = ", ".join(f"{nid!r}: {name}" for nid, name in var.items())
    src = ("def run(params, state, raw_inputs):\n    status = 0\n    near = False\n"
           + "".join(f"    {line}\n" for line in body)
           + f"    return {{{values}}}, status, near\n")
    env = {"INT32_MAX": INT32_MAX, "INT32_MIN": INT32_MIN, "align": align, **consts}
    exec(compile(src, "<fixed program>", "exec"), env)
    return env["run"]
