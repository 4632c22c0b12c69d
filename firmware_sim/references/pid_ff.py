"""Reference PID with the reference feed-forward of the sliding-mode laws:

    u = A theta_d'' + B theta_d' + Kp e + xi + Kd e',   xi' = Ki e (frozen while saturated)

with PID's gains (triple pole at -lambda on the nominal model), computed here by hand.
"""
from __future__ import annotations

import math

from codegen.params import Params
from codegen.status import STATUS_SATURATED
from firmware_sim.physics import AxisConstants
from firmware_sim.references.base import Output, ReferenceBase
from firmware_sim.references.pid import pole_placement


class PIDFF(ReferenceBase):
    name = "pid_ff"
    OWN_STATE = ("xi",)

    def __init__(self, ax: AxisConstants, params: Params):
        super().__init__(ax, params)
        self.kp, self.ki, self.kd = pole_placement(params["pid_ff.lambda_rad_s"], ax)
        self.xi = 0.0  # N*m: the integral term Ki*int(e)

    def _own(self):
        return (self.xi,)

    def _set_own(self, v):
        (self.xi,) = v

    def _reset(self, theta: float, omega: float, force_ref: float, force: float) -> None:
        self.xi = self.r * force  # hold the present contact load: bumpless

    def _step(self, theta: float, omega: float, force_ref: float, force: float) -> Output:
        pos, vel, acc = self._reference()
        e = pos - theta
        e_dot = vel - omega
        feed_forward = self.A * acc + self.B * vel
        u, sat = self._saturate(feed_forward + self.kp * e + self.xi + self.kd * e_dot)
        self._advance_reference(theta, force_ref, force, sat)
        if not self._held(sat):
            # clamped at the torque limit, as the law's state (integrator clamping)
            self.xi = min(max(self.xi + self.ts * self.ki * e, -self.tmax), self.tmax)
        nan = math.nan
        st = self._status(sat)
        return Output(u, pos, e, nan, nan, nan, bool(st & STATUS_SATURATED), st)


REFERENCE = PIDFF
