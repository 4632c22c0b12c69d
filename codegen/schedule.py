"""Variable-pressure layup schedule, paper equations (1)-(6) as read in paper-notes.md.

Equal initial stress in every ply needs a pressure that grows with the ply index j (ply 1 is
laid first, next to the platform):

    F_pj = ((j - 1) d + d_d) / ((n - 1) d + d_d) * F_pn,   d_d = (E0 / E) d0

d: ply thickness, d0: platform thickness, E0/E: platform-to-prepreg modulus ratio, n: plies,
F_pn: the outermost ply's pressure (the input). Pure: no file access.
"""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from codegen.params import Params

j, n, d, d0, ratio, F_pn = sp.symbols("j n delta delta_0 E0_over_E F_pn", positive=True)
DELTA_D = ratio * d0
PLY_FORCE = ((j - 1) * d + DELTA_D) / ((n - 1) * d + DELTA_D) * F_pn


@dataclass(frozen=True)
class Ply:
    index: int  # 1 = next to the platform
    surface_mm: float  # height of the ply's top surface above the platform
    force_n: float
    ratio: float  # force / outer-ply force


def schedule(params: Params) -> list[Ply]:
    lay = params.section("layup")
    values = {n: lay["plies"], d: lay["ply_thickness_mm"], d0: lay["platform_thickness_mm"],
              ratio: lay["modulus_ratio"], F_pn: lay["outer_ply_force_n"]}
    f = sp.lambdify(j, PLY_FORCE.subs(values), "math")
    plies = []
    for k in range(1, lay["plies"] + 1):
        force = float(f(k))
        plies.append(Ply(k, k * lay["ply_thickness_mm"], force,
                         force / lay["outer_ply_force_n"] if lay["outer_ply_force_n"] else 0.0))
    return plies


def schedule_text(plies: list[Ply]) -> str:
    lines = [f"{'ply':>4} {'surface (mm)':>13} {'force (N)':>11} {'F/F_pn':>8}"]
    lines += [f"{p.index:>4} {p.surface_mm:>13.3f} {p.force_n:>11.3f} {p.ratio:>8.4f}" for p in plies]
    return "\n".join(lines)


def schedule_csv(plies: list[Ply]) -> str:
    rows = ["ply,surface_mm,force_n,ratio"]
    rows += [f"{p.index},{p.surface_mm!r},{p.force_n!r},{p.ratio!r}" for p in plies]
    return "\n".join(rows) + "\n"
