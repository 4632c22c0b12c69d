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
