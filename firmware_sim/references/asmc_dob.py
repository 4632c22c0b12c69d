"""Reference ASMC-DOB (33): equivalent control, observer (29)-(30) fed the applied torque,
adaptive gain (35) frozen while saturated and kept in [eta, k_max]."""
from __future__ import annotations

from codegen.params import Params
from firmware_sim.physics import AxisConstants
from firmware_sim.references.base import Output, _sign
from firmware_sim.references.smc import SMC
from codegen.status import STATUS_SATURATED


class ASMCDOB(SMC):
    name = "asmc_dob"
    OWN_STATE = ("ie", "z", "k")

    def __init__(self, ax: AxisConstants, params: Params):
        a = params.section("asmc_dob")
        super().__init__(ax, params, lam=a["lambda_rad_s"])
        self.L = a["observer_gain_rad_s"]
        self.a = a["adapt_rate"]
        self.eps = a["adapt_eps_rad_s"]
        self.eta = a["adapt_eta_nm"]
        self.k0 = a["gain_initial_nm"]
        self.kmax = a["gain_max_nm"]
        self.sigma = a["gain_leakage_per_s"]
        self.z = 0.0
        self.k = self.k0

    def _own(self):
        return (self.ie, self.z, self.k)

    def _set_own(self, v):
        self.ie, self.z, self.k = v

    def _reset(self, theta: float, omega: float, force_ref: float, force: float) -> None:
        super()._reset(theta, omega, force_ref, force)
        self.z = self.L * self.A * omega + self.r * force  # Td_hat starts at the present load
        self.k = self.k0

    def _step(self, theta: float, omega: float, force_ref: float, force: float) -> Output:
        pos, e, _, s, u_eq = self._surface(theta, omega)
        L, A, B, ts = self.L, self.A, self.B, self.ts
        td_hat = self.z - L * A * omega  # (30)
        k = self.k
        u, sat = self._saturate(u_eq + td_hat + k * _sign(s))  # (33)

        self._advance_reference(theta, force_ref, force, sat)
        # Observer (30): z' = -L Td_hat + L (u - B w) = -L z + g, fed the applied torque.
        g = L * L * A * omega + L * (u - B * omega)
        if self._enc:
            pass  # held
        elif self.method == "tustin":
            self.z = ((1.0 - 0.5 * L * ts) * self.z + ts * g) / (1.0 + 0.5 * L * ts)
        else:
            self.z = self.z + ts * (g - L * self.z)
        if not self._held(sat):
            abs_s = abs(s)
            if abs_s <= self.s_band:  # conditional integration (anti-windup)
                self.ie += ts * e
            if k > self.eta:  # (35) with the leakage sigma (k - k(0)); sigma = 0: (35) itself
                k_dot = self.a * abs_s * _sign(abs_s - self.eps) - self.sigma * (k - self.k0)
            else:
                k_dot = self.eta
            self.k = min(max(k + ts * k_dot, self.eta), self.kmax)
        st = self._status(sat)
        return Output(u, pos, e, s, k, td_hat, bool(st & STATUS_SATURATED), st)


REFERENCE = ASMCDOB
