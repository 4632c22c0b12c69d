"""Render context of a fixed-point controller: the integer program as C statements (plain data)."""
from __future__ import annotations

import re
from typing import Any

from codegen.c_context import check_identifier
from codegen.backends.fixed.flow import flow_body
from codegen.backends.fixed.ir import FixedProgram, Node
from codegen.backends.fixed.qformat import format_name
from codegen.status import FLAG_MACROS


def _ref(n: Node) -> str:
    return n.id  # states are st->x, parameters p->x, everything else a local


def _rsr32(expr: str, hi: int, s: int) -> str:
    """Rounding right shift of an int32 whose largest value is ``hi``: adding the half first
    (two instructions) where that cannot overflow, the overflow-free form otherwise."""
    if hi + (1 << (s - 1)) <= 2**31 - 1:
        return f"asmcgen_rsr32_small({expr}, {s})"
    return f"asmcgen_rsr32({expr}, {s})"


def _aligned32(n: Node, frac: int) -> str:
    """Node value at a coarser or equal frac, as an int32 expression."""
    if n.frac == frac:
        return _ref(n)
    return _rsr32(_ref(n), n.rhi, n.frac - frac)


def _fits_up32(n: Node, frac: int) -> bool:
    """Whether the node's value at a finer or equal frac is still an int32."""
    k = frac - n.frac
    return k == 0 or (k > 0 and -(2**31) <= n.rlo * 2**k and n.rhi * 2**k < 2**31)


def _aligned_up32(n: Node, frac: int) -> str:
    """Node value at a finer or equal frac as an int32 expression (the caller has checked that
    it stays inside int32)."""
    return _ref(n) if n.frac == frac else f"{_ref(n)} * {1 << (frac - n.frac)}"


def _align64(expr: str, f_from: int, f_to: int) -> str:
    if f_from > f_to:
        return f"asmcgen_rsr64({expr}, {f_from - f_to})"
    if f_from < f_to:
        return f"asmcgen_lsl64({expr}, {f_to - f_from})"
    return expr


def _mul_c16(c: str, x: str, f: int, acc: int) -> tuple[str, int]:
    """The exact product of a 16-bit coefficient and a node (frac ``f``) for an accumulator at
    ``acc``, and the frac it comes out at: the shift up to the accumulator is the helper's
    (``asmcgen_mul64_c16s`` for 0..15 bits, ``asmcgen_mul64_c16`` for 16)."""
    s = acc - f
    if 0 <= s < 16:
        return f"asmcgen_mul64_c16s({c}, {x}, {s})", acc
    if s < 0:
        return f"asmcgen_mul64_c16s({c}, {x}, 0)", f
    return f"asmcgen_mul64_c16({c}, {x})", f + 16


_PRODUCT = re.compile(r"asmcgen_mul64((?:_c16s?)?)\(([^()]*)\)")


def _accumulate(parts: list[tuple[str, str]]) -> str:
    """A 64-bit sum as one accumulator: its first term (a term that is not a product that
    lands unshifted on the accumulator, if there is one: the start costs no multiply-
    accumulate), then each such product added onto it by ``asmcgen_mac64`` in turn
    (``asmcgen_mac64_c16``, ``_c16s`` for a 16-bit coefficient's), the other terms by ``+``
    and ``-`` in their place. The same exact sum (integer addition is associative, and no
    partial sum leaves int64: the generator's bound is the sum of the terms' magnitudes),
    computed so that no product is a 64-bit value of its own (fixed.h.j2)."""
    def mac(sign: str, expr: str) -> re.Match | None:
        return _PRODUCT.fullmatch(expr) if sign == "+" else None

    start = next((i for i, (s, e) in enumerate(parts) if not mac(s, e)), 0)
    sign, acc = parts[start]
    acc = acc if sign == "+" else f"- {acc}"
    for i, (sign, expr) in enumerate(parts):
        if i == start:
            continue
        m = mac(sign, expr)
        acc = f"asmcgen_mac64{m.group(1)}({acc}, {m.group(2)})" if m else f"{acc} {sign} {expr}"
    return acc


def _sum_statement(n: Node, g) -> str:
    """A sum in int64 (products exact, one accumulator) or, when no partial sum can leave
    int32 (the generator's bound), in int32."""
    def pre(a, b):  # |term| before its alignment
        return g(a).max_raw() * (g(b).max_raw() if b is not None else 1)

    wide = n.mag >= 2**31 or any(pre(a, b) >= 2**31 for _, a, b in n.terms) or any(
        b is not None and g(b).op != "sgn" and g(a).op != "sgn" for _, a, b in n.terms)
    if (n.sat and len(n.terms) == 2 and n.acc_frac == n.frac
            and all(s > 0 and b is None and _fits_up32(g(a), n.frac) for s, a, b in n.terms)):
        # two int32 terms, each still an int32 once aligned (a product by 2^k that cannot
        # overflow): the saturating sum in int32, the same value as the int64 sum saturated
        a, b = (_aligned_up32(g(a), n.frac) for _, a, _ in n.terms)
        return f"const int32_t {n.id} = asmcgen_add_sat32({a}, {b});"
    parts = []
    for sign, a, b in n.terms:
        na, nb = g(a), (g(b) if b is not None else None)
        if nb is None:
            f = na.frac
            expr = f"(int64_t){_ref(na)}" if wide else _ref(na)
        else:
            f = na.frac + nb.frac
            if nb.op == "sgn" or na.op == "sgn":
                x, sg = (na, nb) if nb.op == "sgn" else (nb, na)
                expr = f"asmcgen_mulsgn{'64' if wide else '32'}({_ref(x)}, {_ref(sg)})"
            elif na.coef16:  # a 16-bit coefficient: two MULS, shifted onto the accumulator
                expr, f = _mul_c16(_ref(na), _ref(nb), f, n.acc_frac)
            else:
                expr = f"asmcgen_mul64({_ref(na)}, {_ref(nb)})"
        if wide:
            expr = _align64(expr, f, n.acc_frac)
        elif f > n.acc_frac:
            expr = _rsr32(expr, pre(a, b), f - n.acc_frac)
        elif f < n.acc_frac:
            expr = f"{expr} * {1 << (n.acc_frac - f)}"
        parts.append(("-" if sign < 0 else "+", expr))
    if not wide:
        acc = " ".join(f"{s} {e}" for s, e in parts)
        acc = acc[2:] if acc.startswith("+ ") else acc
        value = acc if n.acc_frac == n.frac else _rsr32(acc, n.mag, n.acc_frac - n.frac)
        return f"const int32_t {n.id} = {value};"
    acc = _accumulate(parts)
    value = _align64("(" + acc + ")", n.acc_frac, n.frac)
    if n.sat:
        return f"const int32_t {n.id} = asmcgen_sat32({value});"
    if n.acc_frac - n.frac == 32:  # the high word, rounded: no 64-bit addition
        return f"const int32_t {n.id} = asmcgen_rsr64_hi({acc}); /* in range by construction */"
    return f"const int32_t {n.id} = (int32_t){value}; /* in range by construction */"


def _statement(n: Node, by_id: dict[str, Node]) -> str:
    g = by_id.__getitem__
    if n.op == "param":  # a constant of the law (not a named parameter)
        return f"const int32_t {n.id} = {n.raw};"
    if n.op == "sum":
        return _sum_statement(n, g)
    if n.op == "convert":
        a = g(n.args[0])
        if a.frac > n.frac:
            return f"const int32_t {n.id} = {_rsr32(_ref(a), a.rhi, a.frac - n.frac)};"
        return f"const int32_t {n.id} = asmcgen_lsl_sat32({_ref(a)}, {n.frac - a.frac});"
    if n.op in ("min", "max"):
        a, b = (g(x) for x in n.args)
        return f"const int32_t {n.id} = asmcgen_{n.op}_i32({_aligned32(a, n.frac)}, {_aligned32(b, n.frac)});"
    if n.op == "abs":
        a = g(n.args[0])
        if a.rlo > -(2**31):  # INT32_MIN cannot occur: a plain |x|
            return f"const int32_t {n.id} = asmcgen_abs32({_ref(a)});"
        return f"const int32_t {n.id} = asmcgen_abs_sat32({_ref(a)});"
    if n.op == "sgn":
        return f"const int32_t {n.id} = asmcgen_sgn_i32({_ref(g(n.args[0]))});"
    if n.op == "gt":
        a, b = (g(x) for x in n.args)
        return f"const bool {n.id} = {_aligned32(a, n.acc_frac)} > {_aligned32(b, n.acc_frac)};"
    if n.op == "eq":
        a, b = (g(x) for x in n.args)
        return f"const bool {n.id} = {_aligned32(a, n.acc_frac)} == {_aligned32(b, n.acc_frac)};"
    if n.op in ("and", "or"):
        joiner = " && " if n.op == "and" else " || "
        return f"const bool {n.id} = " + joiner.join(_ref(g(x)) for x in n.args) + ";"
    if n.op == "not":
        return f"const bool {n.id} = !{_ref(g(n.args[0]))};"
    if n.op == "select":
        c, a, b = (g(x) for x in n.args)
        return (f"const int32_t {n.id} = {_ref(c)} ? {_aligned32(a, n.frac)} : "
                f"{_aligned32(b, n.frac)};")
    raise ValueError(f"no C for operation {n.op}")


def fixed_controller_context(prog: FixedProgram, doc: str, method: str,
                             sample_time_s: float, gates: tuple[str, ...] = ()) -> dict[str, Any]:
    name = check_identifier(prog.name, "controller name")
    step_ids = {n.id: n for n in prog.step}
    reset_ids = {n.id: n for n in prog.reset}
    statements = [_statement(n, step_ids) for n in prog.step
                  if n.op not in ("input", "state") and not (n.op == "param" and n.name)]
    reset_statements = [_statement(n, reset_ids) for n in prog.reset
                        if n.op not in ("input", "state") and not (n.op == "param" and n.name)]

    # the flags the step branches on (codegen.flow), by their flag names
    body = flow_body(prog, [g[2:] if g.startswith("y_") else g for g in gates], _statement)

    def field(d, extra=None):
        out = {"name": check_identifier(d["name"], "field"), "unit": d["unit"], "doc": d["doc"],
               "frac": d["frac"], "format": format_name(d["frac"]),
               "scale": f"{2.0 ** d['frac']:.17g}", "upper": d["name"].upper()}
        out.update(extra or {})
        return out

    step_text = " ".join(statements + [prog.next_state[s["name"]] for s in prog.states]
                         + [o["node"] for o in prog.outputs])
    reset_text = " ".join(reset_statements + list(prog.reset_state.values()))

    def used_in(text):
        return [i for i in prog.inputs if re.search(rf"\bin_{i['name']}\b", text)]

    return {
        "name": name, "upper": name.upper(), "doc": doc, "method": method,
        "ctype": "int32_t", "numeric": "fixed",
        "inputs": [field(i, {"lo_raw": i["lo_raw"], "hi_raw": i["hi_raw"],
                             "range": [i["range"].lo, i["range"].hi]}) for i in prog.inputs],
        "outputs": [field(o, {"node": o["node"]}) for o in prog.outputs],
        "states": [field(s, {"next": prog.next_state[s["name"]],
                             "reset": prog.reset_state[s["name"]], "source": s["source"],
                             "range": [s["range"].lo, s["range"].hi]}) for s in prog.states],
        "params": [{"name": p["name"], "frac": p["frac"], "raw": p["raw"], "value": p["value"],
                    "format": format_name(p["frac"]) + (" int16" if p["bits"] == 16 else ""),
                    "bits": p["bits"], "error": p["error"], "param": p["param"]}
                   for p in prog.params],
        "statements": statements,
        "body": body,
        "reset_statements": reset_statements,
        "reset_inputs": used_in(reset_text),
        "step_inputs": used_in(step_text),
        "step_input_names": [i["name"] for i in used_in(step_text)],
        "reset_uses_params": "p->" in reset_text,
        "flags": [{"name": k, "node": v, "bit": FLAG_MACROS[k]} for k, v in prog.flags.items()],
        "sample_time_s": sample_time_s,
        "sample_time_literal": f"{sample_time_s!r}",
        "margin_pct": prog.margin * 100,
    }
