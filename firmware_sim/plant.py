"""Continuous nonlinear plant of the compaction axis, integrated with classic RK4.

Hand-written (no SymPy), plain Python floats. One rigid degree of freedom: the motor angle
``theta`` (rad), counted from first contact of the roller with the surface, so ``theta <= 0``
means no contact on a flat surface. With the constants of :class:`AxisConstants` ``ax``::

    A theta'' + B theta' = T_m + T_ripple + T_load(t) - r (f + F_pn)
    tau T_m'             = clamp(T_cmd, -Tmax, Tmax) - T_m           (T_m = clamp(T_cmd) if tau == 0)

    r        = ax.lead_over_2pi_m_per_rad          slide travel per radian
    v        = r theta'                            slide velocity
    f        = F_c tanh(v / v_s)                   dovetail Coulomb friction, smoothed
    delta    = r theta - h(t)                      penetration into the surface at height h(t)
    F_pn     = max(0, K_c delta + C_c (r theta' - h'(t)))   if delta > 0 else 0   (no adhesion)
    T_ripple = T_r * ripple_scale * sin(N_r theta) position-dependent cogging
    T_load   = rectangular pulse, added with the sign given

The torque command is held constant over each call of :meth:`Plant.advance` (zero-order hold).

Energy bookkeeping (:meth:`Plant.power_terms`): with v_rel = r theta' - h' the power taken from
the roller by the contact is F_pn * v_rel plus the work of the moving surface; the part that is
not stored in the spring (0.5 K_c delta^2) is the contact dissipation
``F_pn * v_rel - K_c delta v_rel``, which is C_c v_rel^2 while the force is not clipped at zero
and ``-K_c delta v_rel >= 0`` while it is. So, exactly::

    d/dt (kinetic + spring) = motor + ripple + load + surface
                              - viscous - friction - contact_damping
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_sim.physics import AxisConstants

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class Disturbances:
    """Surface waviness, torque-ripple scale and a rectangular load-torque pulse."""

    waviness_amplitude_m: float = 0.0
    waviness_wavelength_m: float = 0.05
    feed_speed_m_s: float = 0.0
    ripple_scale: float = 1.0
    load_pulse_nm: float = 0.0
    load_pulse_start_s: float = 0.0
    load_pulse_length_s: float = 0.0
    surface_offset_m: float = 0.0  # mean height of the surface below first contact (plies: < 0)

    @property
    def waviness_rad_s(self) -> float:
        """Angular frequency of the surface height seen under the roller, 2 pi v_feed / lambda."""
        return _TWO_PI * self.feed_speed_m_s / self.waviness_wavelength_m

    def surface(self, t: float) -> tuple[float, float]:
        """Surface height h(t) under the roller (m) and its rate h'(t) (m/s): the offset plus
        the waviness."""
        a = self.waviness_amplitude_m
        if a == 0.0:
            return self.surface_offset_m, 0.0
        w = self.waviness_rad_s
        return self.surface_offset_m + a * math.sin(w * t), a * w * math.cos(w * t)

    def load_torque(self, t: float) -> float:
        """Load torque (N*m) at time t: load_pulse_nm on [start, start + length), else 0."""
        start = self.load_pulse_start_s
        if self.load_pulse_nm != 0.0 and start <= t < start + self.load_pulse_length_s:
            return self.load_pulse_nm
        return 0.0


@dataclass
class PlantState:
    theta: float = 0.0  # rad, motor angle past first contact
    omega: float = 0.0  # rad/s
    torque: float = 0.0  # N*m, motor torque after the current loop


class Plant:
    """The axis: state (theta, omega, T_m), time t, and an RK4 integrator with held command."""

    def __init__(self, ax: AxisConstants, dist: Disturbances = Disturbances(), substeps: int = 10,
                 state: PlantState | None = None, t0: float = 0.0) -> None:
        if substeps < 1:
            raise ValueError(f"substeps = {substeps!r}: expected an integer >= 1")
        if dist.waviness_amplitude_m != 0.0 and not dist.waviness_wavelength_m > 0.0:
            raise ValueError("waviness_wavelength_m must be > 0 when there is waviness")
        self.ax = ax
        self.dist = dist
        self.substeps = int(substeps)
        self.state = PlantState() if state is None else PlantState(state.theta, state.omega,
                                                                     state.torque)
        self.t = float(t0)
        self._rhs = self._make_rhs()

    # ------------------------------------------------------------------ model
    def _make_rhs(self):
        """A closure rhs(t, theta, omega, torque, cmd_clamped) -> (dtheta, domega, dtorque).

        All constants are bound as locals of the closure so that the inner loop does no
        attribute lookups.
        """
        ax, dist = self.ax, self.dist
        inv_a = 1.0 / ax.inertia_kg_m2
        b = ax.damping_nm_s_per_rad
        r = ax.lead_over_2pi_m_per_rad
        fc = ax.coulomb_friction_n
        inv_vs = 1.0 / ax.friction_smoothing_m_s if fc != 0.0 else 0.0
        kc = ax.contact_stiffness_n_per_m
        cc = ax.contact_damping_n_s_per_m
        tau = ax.current_loop_tau_s
        inv_tau = 1.0 / tau if tau > 0.0 else 0.0
        rip = ax.torque_ripple_nm * dist.ripple_scale
        n_rip = float(ax.ripple_periods_per_rev)
        wav_a = dist.waviness_amplitude_m
        wav_w = dist.waviness_rad_s if wav_a != 0.0 else 0.0
        wav_aw = wav_a * wav_w
        pulse = dist.load_pulse_nm
        p0 = dist.load_pulse_start_s
        p1 = p0 + dist.load_pulse_length_s
        sin, cos, tanh = math.sin, math.cos, math.tanh
        has_rip = rip != 0.0 and n_rip != 0.0
        has_wav = wav_a != 0.0
        has_pulse = pulse != 0.0 and p1 > p0
        has_fric = fc != 0.0
        lagged = tau > 0.0

        off = dist.surface_offset_m

        def rhs(t, theta, omega, torque, cmd):
            v = r * omega
            if has_wav:
                wt = wav_w * t
                delta = r * theta - off - wav_a * sin(wt)
                vrel = v - wav_aw * cos(wt)
            else:
                delta = r * theta - off
                vrel = v
            ext = torque
            if delta > 0.0:
                fpn = kc * delta + cc * vrel
                if fpn > 0.0:
                    ext -= r * fpn
            if has_fric:
                ext -= r * fc * tanh(v * inv_vs)
            if has_rip:
                ext += rip * sin(n_rip * theta)
            if has_pulse and p0 <= t < p1:
                ext += pulse
            dtorque = (cmd - torque) * inv_tau if lagged else 0.0
            return omega, (ext - b * omega) * inv_a, dtorque

        return rhs

    def set_model(self, ax: AxisConstants, dist: Disturbances) -> None:
        """Change the axis or its surroundings between two periods (layup: a new ply); the
        state carries over."""
        if ax is not self.ax or dist is not self.dist:
            self.ax, self.dist = ax, dist
            self._rhs = self._make_rhs()

    def clamp_command(self, cmd: float) -> float:
        lim = self.ax.torque_limit_nm
        return lim if cmd > lim else (-lim if cmd < -lim else float(cmd))

    def derivatives(self, t: float, theta: float, omega: float, torque: float,
                    cmd: float) -> tuple[float, float, float]:
        """(theta', omega', T_m') at this state for the torque command cmd (clamped here)."""
        return self._rhs(t, theta, omega, torque, self.clamp_command(cmd))

    def contact_force(self, t: float, theta: float, omega: float) -> float:
        """F_pn (N): the force of the roller on the surface, never negative."""
        ax = self.ax
        r = ax.lead_over_2pi_m_per_rad
        h, dh = self.dist.surface(t)
        delta = r * theta - h
        if delta <= 0.0:
            return 0.0
        f = ax.contact_stiffness_n_per_m * delta + ax.contact_damping_n_s_per_m * (r * omega - dh)
        return f if f > 0.0 else 0.0

    def power_terms(self, t: float, theta: float, omega: float, torque: float) -> dict[str, float]:
        """Instantaneous powers (W) and stored energies (J); see the module docstring.

        Sources (positive = into the axis): motor, ripple, load, surface.
        Dissipation (>= 0): viscous, friction, contact_damping.  Energies: kinetic, spring.
        """
        ax, dist = self.ax, self.dist
        r = ax.lead_over_2pi_m_per_rad
        kc = ax.contact_stiffness_n_per_m
        v = r * omega
        h, dh = dist.surface(t)
        delta = r * theta - h
        vrel = v - dh
        fpn = self.contact_force(t, theta, omega)
        in_contact = delta > 0.0
        spring = 0.5 * kc * delta * delta if in_contact else 0.0
        spring_rate = kc * delta * vrel if in_contact else 0.0
        ripple = (ax.torque_ripple_nm * dist.ripple_scale
                  * math.sin(ax.ripple_periods_per_rev * theta))
        friction = ax.coulomb_friction_n * math.tanh(v / ax.friction_smoothing_m_s)
        return {
            "motor": torque * omega,
            "ripple": ripple * omega,
            "load": dist.load_torque(t) * omega,
            "surface": -fpn * dh,
            "viscous": ax.damping_nm_s_per_rad * omega * omega,
            "friction": friction * v,
            "contact_damping": fpn * vrel - spring_rate,
            "kinetic": 0.5 * ax.inertia_kg_m2 * omega * omega,
            "spring": spring,
        }

    @property
    def force(self) -> float:
        """Contact force of the present state (N)."""
        s = self.state
        return self.contact_force(self.t, s.theta, s.omega)

    # ------------------------------------------------------------ integration
    def advance(self, torque_cmd: float, dt: float) -> None:
        """Advance by dt with the command held: classic RK4 on `substeps` equal sub-steps."""
        cmd = self.clamp_command(torque_cmd)
        s = self.state
        th, om, tq = s.theta, s.omega, s.torque
        if self.ax.current_loop_tau_s <= 0.0:
            tq = cmd  # no current-loop dynamics: the motor torque is the clamped command
        n = self.substeps
        h = dt / n
        h2 = 0.5 * h
        h6 = h / 6.0
        t0 = self.t
        rhs = self._rhs
        for i in range(n):
            t = t0 + i * h
            tm = t + h2
            a1, b1, c1 = rhs(t, th, om, tq, cmd)
            a2, b2, c2 = rhs(tm, th + h2 * a1, om + h2 * b1, tq + h2 * c1, cmd)
            a3, b3, c3 = rhs(tm, th + h2 * a2, om + h2 * b2, tq + h2 * c2, cmd)
            a4, b4, c4 = rhs(t + h, th + h * a3, om + h * b3, tq + h * c3, cmd)
            th += h6 * (a1 + 2.0 * (a2 + a3) + a4)
            om += h6 * (b1 + 2.0 * (b2 + b3) + b4)
            tq += h6 * (c1 + 2.0 * (c2 + c3) + c4)
        s.theta, s.omega, s.torque = th, om, tq
        self.t = t0 + dt
