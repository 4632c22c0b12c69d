"""PID on the angle error (baseline of the paper), integral term frozen while saturated.

    u = Kp e + xi + Kd e',   xi' = Ki e   (xi is the integral term Ki*int(e) itself)

Tuning: a triple closed-loop pole at -lambda on the nominal model A theta'' + B theta' = u:
A s^3 + (B + Kd) s^2 + Kp s + Ki = A (s + lambda)^3, so Kp = 3 A lambda^2, Ki = A lambda^3,
Kd = 3 A lambda - B.
"""
from __future__ import annotations

from codegen.controllers.api import (Controller, LawParts, Param, PaperRow, Signal, StateLaw,
                                     e, e_dot, force, held, positive, r, sym)


def pole_placement(lam: float, plant) -> dict[str, float]:
    """Kp, Ki, Kd that place a triple pole at -lam (shared with pid_ff)."""
    a, b = plant["A"], plant["B"]
    return {"kp": 3.0 * a * lam**2, "ki": a * lam**3, "kd": 3.0 * a * lam - b}


PID_PARAMS = (
    Param("kp", "N*m/rad", "proportional gain"),
    Param("ki", "N*m/(rad*s)", "integral gain"),
    Param("kd", "N*m*s/rad", "derivative gain (on the speed error)"),
)


def pid_terms(freeze=held) -> tuple[object, StateLaw]:
    """The PID feedback Kp e + xi + Kd e' and its integral state xi (shared with pid_ff).

    xi is kept within +-torque_limit (integrator clamping): an integral term beyond what the
    drive can give is windup, and the bound is what gives its fixed-point format at any
    sample rate and over the whole tuning range (the integration band alone bounds it only by
    the whole declared range of e: +-567 N*m)."""
    xi = sym("xi")
    law = sym("kp") * e + xi + sym("kd") * e_dot
    state = StateLaw(Signal("xi", "N*m", "integral term Ki*int(e)"), sym("ki") * e, r * force,
                     freeze=freeze, clamp=(-sym("torque_limit"), sym("torque_limit")))
    return law, state


class PID(Controller):
    name = "pid"
    label = "PID"
    doc = "PID on the angle error, integral term frozen while the torque saturates."
    order = 10
    color = "tab:blue"
    section = {"lambda_rad_s": positive(1e5)}
    paper_table2 = PaperRow(12.58, 13.92, "small")

    def law(self) -> LawParts:
        u, xi = pid_terms()
        return LawParts(u_raw=u, states=[xi], params=PID_PARAMS, uses=["lead_over_2pi"])

    def gains(self, section, plant):
        return pole_placement(section["lambda_rad_s"], plant)

    def increments(self, values, step_coefficient, ts, count_rad):
        return {"xi": ts * values["ki"] * count_rad}


CONTROLLER = PID()
