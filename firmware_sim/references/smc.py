"""Reference SMC (26): u = u_eq + k sgn(s) on the integral sliding surface (22)."""
from __future__ import annotations

import math

from codegen.params import Params
from firmware_sim.physics import AxisConstants
from firmware_sim.references.base import Output, ReferenceBase, _sign
from codegen.status import STATUS_SATURATED


class SMC(ReferenceBase):
    name = "smc"
    OWN_STATE = ("ie",)

    def __init__(self, ax: AxisConstants, params: Params, lam: float | None = None):
        super().__init__(ax, params)
        self.lam = params["smc.lambda_rad_s"] if lam is None else lam
        self.k_sw = params["smc.switching_gain_nm"]
        self.s_band = params[f"{self.name}.integral_band_rad_s"]
        self.ie = 0.0  # rad*s, integral of e

    def _own(self):
        return (self.ie,)

    def _set_own(self, v):
        (self.ie,) = v

    def _reset(self, theta: float, omega: float, force_ref: float, force: float) -> None:
        self.ie = 0.0  # with e = e' = 0 at reset this makes s = 0

    def _surface(self, theta: float, omega: float) -> tuple[float, float, float, float, float]:
        """theta_d, e, e', s (22) and u_eq (24)."""
        pos, vel, acc = self._reference()
        lam = self.lam
        e = pos - theta
        e_dot = vel - omega
        s = e_dot + 2.0 * lam * e + lam * lam * self.ie
        u_eq = self.A * (acc + 2.0 * lam * e_dot + lam * lam * e) + self.B * omega
        return pos, e, e_dot, s, u_eq

    def _step(self, theta: float, omega: float, force_ref: float, force: float) -> Output:
        pos, e, _, s, u_eq = self._surface(theta, omega)
        u, sat = self._saturate(u_eq + self.k_sw * _sign(s))  # (26)
        self._advance_reference(theta, force_ref, force, sat)
        if not self._held(sat) and abs(s) <= self.s_band:  # conditional integration
            self.ie += self.ts * e
        st = self._status(sat)
        return Output(u, pos, e, s, self.k_sw, math.nan, bool(st & STATUS_SATURATED), st)


REFERENCE = SMC
