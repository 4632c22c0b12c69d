"""Reference PID: u = Kp e + xi + Kd e', xi' = Ki e (frozen while saturated), with the gains of
a triple closed-loop pole at -lambda on the nominal model (Kp = 3 A lambda^2, Ki = A lambda^3,
Kd = 3 A lambda - B), computed here by hand.
"""
from __future__ import annotations

import math

from codegen.params import Params
from firmware_sim.physics import AxisConstants
from firmware_sim.references.base import Output, ReferenceBase
from codegen.status import STATUS_SATURATED


def pole_placement(lam: float, ax: AxisConstants) -> tuple[float, float, float]:
    """(Kp, Ki, Kd) of A s^3 + (B + Kd) s^2 + Kp s + Ki = A (s + lam)^3."""
    a, b = ax.inertia_kg_m2, ax.damping_nm_s_per_rad
    return 3.0 * a * lam * lam, a * lam * lam * lam, 3.0 * a * lam - b


class PID(ReferenceBase):
    name = "pid"
    OWN_STATE = ("xi",)

    def __init__(self, ax: AxisConstants, params: Params):
        super().__init__(ax, params)
        self.kp, self.ki, self.kd = pole_placement(params[f"{self.name}.lambda_rad_s"], ax)
        self.xi = 0.0  # N*m: the integral term Ki*int(e) itself, so a reset can preload it

    def _own(self):
        return (self.xi,)

    def _set_own(self, v):
        (self.xi,) = v

    def _reset(self, theta: float, omega: float, force_ref: float, force: float) -> None:
        self.xi = self.r * force  # hold the present contact load: bumpless

    def _step(self, theta: float, omega: float, force_ref: float, force: float) -> Output:
        pos, vel, _ = self._reference()
        e = pos - theta
        e_dot = vel - omega
        u, sat = self._saturate(self.kp * e + self.xi + self.kd * e_dot)
        self._advance_reference(theta, force_ref, force, sat)
        if not self._held(sat):
            # clamped at the torque limit, as the law's state (integrator clamping)
            self.xi = min(max(self.xi + self.ts * self.ki * e, -self.tmax), self.tmax)
        nan = math.nan
        st = self._status(sat)
        return Output(u, pos, e, nan, nan, nan, bool(st & STATUS_SATURATED), st)


REFERENCE = PID
