"""Human-readable print-out of the derivation: plant, continuous laws, discrete systems."""
from __future__ import annotations

from typing import Iterable

import sympy as sp

from codegen.derive_control import continuous_law, derive_controller, param_values
from codegen.derive_plant import derive_plant
from codegen.params import Params


def _assign(lhs: str, rhs: sp.Basic, latex: bool) -> str:
    if latex:
        return f"  {sp.latex(sp.Symbol(lhs))} &= {sp.latex(rhs)} \\\\"
    return f"  {lhs} = {sp.sstr(rhs)}"


def derive_report(params: Params, controllers: Iterable[str], method: str,
                  latex: bool = False) -> str:
    out: list[str] = []
    plant = derive_plant()
    num = plant.numeric(params)
    begin, end = ("\\begin{aligned}", "\\end{aligned}") if latex else ("", "")

    out.append("# Plant: component equations (paper (11), (13)-(17), corrected)")
    out.append(begin)
    for label, eq in plant.component_equations:
        if latex:
            out.append(f"  {sp.latex(eq.lhs)} &= {sp.latex(eq.rhs)} && \\text{{{label}}} \\\\")
        else:
            out.append(f"  {label}: {sp.sstr(eq.lhs)} = {sp.sstr(eq.rhs)}")
    out.append(end)
    out.append("# Control-oriented model: A*theta'' + B*theta' = T_m - T_d")
    out.append(begin)
    out.append(_assign("A", plant.A, latex))
    out.append(_assign("B", plant.B, latex))
    out.append(_assign("T_d", plant.T_d, latex))
    out.append(_assign("J_s", plant.screw_inertia, latex))
    out.append(_assign("K_t", plant.torque_constant, latex))
    out.append(end)
    out.append(f"  numerically: A = {num['A']:.9g} kg*m^2, B = {num['B']:.9g} N*m*s/rad, "
               f"b/2pi = {num['lead_over_2pi']:.9g} m/rad, f = {num['friction_n']:.6g} N, "
               f"K_t = {num['torque_constant']:.6g} N*m/A")

    ts = params["controller.sample_time_s"]
    for name in controllers:
        law = continuous_law(name, bool(params["trim.enabled"]))
        out.append("")
        out.append(f"# Controller {name}: {law.doc}")
        out.append("## continuous law")
        out.append(begin)
        for n, e in law.intermediates:
            out.append(_assign(n, e, latex))
        for sig, e in law.outputs:
            out.append(_assign(sig.name, e, latex))
        for sig, e in law.flags:
            out.append(_assign(sig.name, e, latex))
        for s in law.states:
            out.append(_assign(f"d/dt {s.signal.name}" if not latex else f"\\dot{{{s.signal.name}}}",
                               s.derivative, latex))
        out.append(end)
        system = derive_controller(name, method, ts, bool(params["trim.enabled"]))
        values = param_values(name, params)
        coeffs = system.coefficient_values(values)
        out.append(f"## discrete system ({method}, Ts = {ts:g} s): outputs from the present "
                   "state, then the next state")
        out.append("  parameters: " + ", ".join(f"{k} = {v:.9g}" for k, v in values.items()))
        out.append(begin)
        for sym, e in system.coefficients:
            line = _assign(sym.name, e, latex)
            out.append(line if latex else f"{line}    (= {coeffs[sym.name]:.12g})")
        for sym, e in system.step:
            out.append(_assign(sym.name, e, latex))
        out.append(end)
        out.append("## reset (bumpless start from the present inputs)")
        out.append(begin)
        for sym, e in system.reset:
            out.append(_assign(sym.name, e, latex))
        out.append(end)
    return "\n".join(line for line in out if line != "")
