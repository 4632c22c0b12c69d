"""Bit-exact Python model of a fixed-point controller (Python integers).

It executes the integer program of ``codegen.backends.fixed`` with the operation semantics
written out here in Python; the generated C implements the same semantics with its own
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
        v: dict[str, object] = {}
        status = 0
        frac = {}
        near = False
        for n in nodes:
            op = n.op
            if op == "param":  # a field of the params struct (self.params), or a literal; a
                # 16-bit coefficient: its low 16 bits, signed (as the C reads it)
                raw = self.params[n.id[3:]] if n.id.startswith("p->") else n.raw
                v[n.id] = ((raw & 0xFFFF) ^ 0x8000) - 0x8000 if n.coef16 else raw
            elif op == "input":
                i = self._inputs[n.name]
                x = raw_inputs[n.name]
                c = min(max(x, i["lo_raw"]), i["hi_raw"])
                if c != x:
                    status |= STATUS_INPUT_RANGE
                v[n.id] = c
            elif op == "state":
                v[n.id] = self.state[n.name]
            elif op == "sum":
                acc = 0
                for sign, a, b in n.terms:
                    if b is None:
                        t, f = v[a], frac[a]
                    else:
                        t, f = v[a] * v[b], frac[a] + frac[b]
                    acc += sign * align(t, f, n.acc_frac)
                r = align(acc, n.acc_frac, n.frac)
                if not n.sat and not INT32_MIN <= r <= INT32_MAX:
                    raise AssertionError(f"{n.id}: sum outside int32 without saturation")
                v[n.id] = sat32(r)
            elif op == "convert":
                (a,) = n.args
                v[n.id] = sat32(align(v[a], frac[a], n.frac))
            elif op in ("min", "max"):
                a, b = (align(v[x], frac[x], n.frac) for x in n.args)
                v[n.id] = min(a, b) if op == "min" else max(a, b)
            elif op == "abs":
                (a,) = n.args
                v[n.id] = INT32_MAX if v[a] == INT32_MIN else abs(v[a])
            elif op == "sgn":
                (a,) = n.args
                x = v[a]
                v[n.id] = (x > 0) - (x < 0)
                near |= abs(x) / 2.0 ** frac[a] <= n.threshold
            elif op == "gt":
                a, b = (align(v[x], frac[x], n.acc_frac) for x in n.args)
                v[n.id] = a > b
                diff = abs(v[n.args[0]] / 2.0 ** frac[n.args[0]] - v[n.args[1]] / 2.0 ** frac[n.args[1]])
                near |= diff <= n.threshold
            elif op == "eq":
                a, b = (align(v[x], frac[x], n.acc_frac) for x in n.args)
                v[n.id] = a == b
                diff = abs(v[n.args[0]] / 2.0 ** frac[n.args[0]] - v[n.args[1]] / 2.0 ** frac[n.args[1]])
                near |= diff <= n.threshold
            elif op == "and":
                v[n.id] = all(v[x] for x in n.args)
            elif op == "or":
                v[n.id] = any(v[x] for x in n.args)
            elif op == "not":
                v[n.id] = not v[n.args[0]]
            elif op == "select":
                c, a, b = n.args
                pick = a if v[c] else b
                v[n.id] = align(v[pick], frac[pick], n.frac)
            else:
                raise ValueError(f"unknown operation {op}")
            frac[n.id] = n.frac
            if n.frac is not None and not n.rlo <= v[n.id] <= n.rhi:
                # the generator's raw range (for any state bit pattern) is what its no-overflow
                # and no-saturation proofs rest on: a value outside it is a generator bug
                raise AssertionError(f"{n.id} = {v[n.id]} outside its raw range [{n.rlo}, {n.rhi}]")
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
