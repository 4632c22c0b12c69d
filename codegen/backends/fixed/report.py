"""The format table of a fixed-point program (``asmcgen generate --numeric fixed --explain``):
per signal and params field its range (a field's: over the box of commissioning ranges),
format, resolution, worst-case error and where the range comes from."""
from __future__ import annotations

from typing import Any, Mapping, Sequence

from codegen.backends.fixed.ir import FixedProgram
from codegen.backends.fixed.qformat import format_name


def explain_rows(prog: FixedProgram) -> list[dict[str, Any]]:
    rows = []
    for i in prog.inputs:
        rows.append({"signal": f"in.{i['name']}", "range": i["range"], "frac": i["frac"],
                     "error": 2.0 ** -(i["frac"] + 1), "source": "declared"})
    for s in prog.states:
        rows.append({"signal": f"state.{s['name']}", "range": s["range"], "frac": s["frac"],
                     "error": prog.node(prog.next_state[s["name"]]).err, "source": s["source"]})
    for o in prog.outputs:
        rows.append({"signal": f"out.{o['name']}", "range": o["range"], "frac": o["frac"],
                     "error": o["error"], "source": "interval arithmetic"})
    for p in prog.params:  # the range over the box of commissioning ranges ([tuning])
        tuned = p["range"].lo != p["range"].hi
        rows.append({"signal": f"param.{p['name']}", "range": p["range"], "frac": p["frac"],
                     "error": p["error"],
                     "source": f"[tuning] box, nominal {p['value']:.6g}" if tuned else "fixed"})
    for n in prog.step:
        if n.op in ("sgn", "gt", "eq"):
            rows.append({"signal": f"switch {n.label}", "range": None, "frac": None,
                         "error": n.threshold, "source": "branch may differ within this"})
    return rows


def explain_text(prog: FixedProgram, increments: Sequence[Mapping[str, Any]] = ()) -> str:
    lines = [f"{prog.name}: fixed point, int32, margin {prog.margin * 100:g} %",
             f"  {'signal':<22}{'range':>28}  {'format':>9} {'resolution':>11} {'worst error':>12}  source"]
    for r in prog.explain:
        if r["frac"] is None:
            lines.append(f"  {r['signal']:<22}{'':>28}  {'':>9} {'':>11} {r['error']:>12.3g}  {r['source']}")
            continue
        rng = f"[{r['range'].lo:.4g}, {r['range'].hi:.4g}]"
        lines.append(f"  {r['signal']:<22}{rng:>28}  {format_name(r['frac']):>9} "
                     f"{2.0 ** -r['frac']:>11.3g} {r['error']:>12.3g}  {r['source']}")
    for r in increments:
        lines.append(f"  accumulator {r['state']}: smallest meaningful increment {r['increment']:.3g} "
                     f"= {r['ratio']:.3g} LSB")
    return "\n".join(lines)


# -- the precision a 16-bit coefficient costs (fixed.coefficient_bits = 16) ------------------
def real_step(prog: FixedProgram, values: Mapping[str, float], exact: bool) -> dict[str, float]:
    """The step's nodes evaluated in real arithmetic (no rounding, no saturation) from the
    physical inputs and states in ``values``: the coefficients at their exact values
    (``exact``) or at their quantised ones. What the coefficients alone change."""
    v: dict[str, Any] = {}
    for n in prog.step:
        a = [v[x] for x in n.args]
        if n.op == "param":
            v[n.id] = prog.nominal(n) if exact else n.raw / 2.0**n.frac
        elif n.op in ("input", "state"):
            v[n.id] = values[n.name]
        elif n.op == "sum":
            v[n.id] = sum(s * v[x] * (1.0 if y is None else v[y]) for s, x, y in n.terms)
        elif n.op in ("convert", "abs", "sgn"):
            x = a[0]
            v[n.id] = x if n.op == "convert" else (abs(x) if n.op == "abs" else
                                                   float(int(x > 0) - int(x < 0)))
        elif n.op in ("min", "max"):
            v[n.id] = min(a) if n.op == "min" else max(a)
        elif n.op in ("gt", "eq"):
            v[n.id] = a[0] > a[1] if n.op == "gt" else a[0] == a[1]
        elif n.op in ("and", "or"):
            v[n.id] = all(a) if n.op == "and" else any(a)
        elif n.op == "not":
            v[n.id] = not a[0]
        elif n.op == "select":
            v[n.id] = a[1] if a[0] else a[2]
        else:
            raise ValueError(f"no real value for operation {n.op}")
    return v


def prefilter_dc_gain(prog: FixedProgram, exact: bool, refs=(100.0, 500.0)) -> float:
    """DC gain of the prefilter (force_ref -> pf_pos, rad/N) from its linear update: the
    fixed point x = A x + B u of the real step with the other states at rest."""
    import numpy as np

    pf = [s["name"] for s in prog.states if s["name"].startswith("pf_")]
    rest = {s["name"]: 0.0 for s in prog.states}
    base = {i["name"]: 0.0 for i in prog.inputs}

    def nxt(x, u):
        vals = {**base, **rest, **dict(zip(pf, map(float, x))), "force_ref": u}
        v = real_step(prog, vals, exact)
        return np.array([v[prog.next_state[s]] for s in pf])

    outs = []
    for u in refs:
        f0 = nxt(np.zeros(len(pf)), u)
        a = np.column_stack([nxt(np.eye(len(pf))[k], u) - f0 for k in range(len(pf))])
        outs.append(np.linalg.solve(np.eye(len(pf)) - a, f0)[pf.index("pf_pos")])
    return (outs[1] - outs[0]) / (refs[1] - refs[0])


def precision_text(prog: FixedProgram, reference: FixedProgram | None) -> str:
    """What 16-bit coefficients cost: per coefficient the relative error of its int16 value,
    the prefilter's DC gain against the exact coefficients', the worst-case torque error
    against that of ``reference`` (the same design with 32-bit coefficients)."""
    lines = [f"{prog.name}: precision of {prog.coef_bits}-bit product coefficients",
             f"  {'coefficient':<22}{'value':>14}  {'format':>13} {'relative error':>15}"]
    coefs = [n for n in prog.step if n.op == "param" and n.coef16]
    worst = 0.0
    for n in coefs:
        value = prog.nominal(n)
        rel = abs(n.raw / 2.0**n.frac - value) / abs(value) if value else 0.0
        worst = max(worst, rel)
        label = n.id[3:] if n.id.startswith("p->") else f"{n.id} (literal)"
        lines.append(f"  {label:<22}{value:>14.7g}  {format_name(n.frac) + ' int16':>13} "
                     f"{rel:>15.2e}")
    lines.append(f"  largest relative coefficient error {worst:.2e} ({len(coefs)} coefficients)")
    g_exact, g_q = prefilter_dc_gain(prog, True), prefilter_dc_gain(prog, False)
    lines.append(f"  prefilter DC gain force_ref -> pf_pos: {g_q:.9g} rad/N, exact {g_exact:.9g}"
                 f" ({g_q / g_exact - 1.0:+.2e} relative)")
    torque = next(o["error"] for o in prog.outputs if o["name"] == "torque")
    text = f"  worst-case torque error per step {torque:.3g} N*m"
    if reference is not None:
        ref = next(o["error"] for o in reference.outputs if o["name"] == "torque")
        text += f" (32-bit coefficients: {ref:.3g} N*m, +{torque - ref:.3g})"
    lines.append(text)
    return "\n".join(lines)
