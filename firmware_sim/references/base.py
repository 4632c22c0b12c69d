"""What every hand-written reference controller shares: the output record, the prefilter,
the load-cell trim, the guards and the fault supervisor (:class:`ReferenceBase`).

Written from the paper's equations (21)-(35) as corrected in paper-notes.md, not generated from
the SymPy objects: a test holds ``codegen.derive_control`` against the references, and the
generated C is held against them in turn. Plain Python floats: one step is a few dozen flops.

Order in one step (the same in every implementation):
1. outputs from the present state and inputs: prefilter output theta_d, errors, sliding
   variable s, observer estimate, raw torque, saturation to +-torque_limit;
2. then the next state: prefilter, integral of e (frozen while saturated), observer fed the
   applied (saturated) torque, adaptive gain (frozen while saturated, kept in [eta, k_max]).
"""
from __future__ import annotations

import math
from fractions import Fraction
from dataclasses import dataclass, replace
from typing import Mapping


from codegen.params import Params
from codegen.status import (STATUS_ENCODER_FAULT, STATUS_FORCE_DEVIATION, STATUS_INPUT_FAULT,
                            STATUS_INPUT_RANGE, STATUS_LOAD_CELL_FAULT, STATUS_NOT_READY,
                            STATUS_NUMERIC_FAULT, STATUS_SATURATED)
from firmware_sim.physics import AxisConstants



@dataclass(frozen=True)
class Output:
    torque: float  # N*m, saturated command
    theta_d: float  # rad
    error: float  # rad
    s: float  # rad/s (NaN for PID)
    k: float  # N*m (NaN for PID; the fixed gain for SMC)
    td_hat: float  # N*m (NaN unless ASMC-DOB)
    saturated: bool
    status: int = 0


def _fault(status: int) -> Output:
    """What every controller outputs on a fault: zero torque, zero diagnostics."""
    return Output(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False, status)


def declared_ranges(params: Params) -> tuple[tuple[float, float], ...]:
    """(lo, hi) of theta, omega, force_ref, force: the declared input ranges ([fixed] in the
    parameters), for every numeric type."""
    r = params.section("fixed")
    return ((r["theta_min_rad"], r["theta_max_rad"]),
            (-r["omega_max_rad_s"], r["omega_max_rad_s"]),
            (0.0, r["force_ref_max_n"]), (r["force_min_n"], r["force_max_n"]))


def clamp_inputs(values, ranges) -> tuple[tuple[float, ...], bool]:
    """Inputs clamped to their declared ranges, and whether they all were inside."""
    out = tuple(min(max(v, lo), hi) for v, (lo, hi) in zip(values, ranges))
    return out, out == tuple(values)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _sign(x: float) -> float:
    return 0.0 if x == 0.0 else math.copysign(1.0, x)


def _solve_exact(a: list[list[Fraction]], b: list[list[Fraction]]) -> list[list[Fraction]]:
    """X with a X = b, by Gauss-Jordan elimination in exact rational arithmetic."""
    n = len(a)
    m = [list(a[i]) + list(b[i]) for i in range(n)]
    for col in range(n):
        piv = next(r for r in range(col, n) if m[r][col] != 0)
        m[col], m[piv] = m[piv], m[col]
        inv = 1 / m[col][col]
        m[col] = [v * inv for v in m[col]]
        for r in range(n):
            if r != col and m[r][col] != 0:
                f = m[r][col]
                m[r] = [v - f * p for v, p in zip(m[r], m[col])]
    return [row[n:] for row in m]


class Prefilter:
    """Triple pole at -wn from theta_ref to theta_d; state (theta_d, theta_d', theta_d'')."""

    def __init__(self, wn: float, ts: float, method: str):
        # Exact rational arithmetic on the float parameters, rounded once: the coefficients
        # are correctly rounded and the same on every machine (a BLAS/LAPACK inverse picks
        # CPU-specific kernels, whose last bits would reach the golden vectors).
        w, t = Fraction(wn), Fraction(ts)
        ac = [[Fraction(0), Fraction(1), Fraction(0)], [Fraction(0), Fraction(0), Fraction(1)],
              [-w**3, -3 * w**2, -3 * w]]
        bc = [Fraction(0), Fraction(0), w**3]
        eye = [[Fraction(int(i == j)) for j in range(3)] for i in range(3)]
        if method == "euler":
            ad = [[eye[i][j] + t * ac[i][j] for j in range(3)] for i in range(3)]
            bd = [t * b for b in bc]
        elif method == "tustin":  # trapezoid on the state, input held over the sample
            h = t / 2
            lhs = [[eye[i][j] - h * ac[i][j] for j in range(3)] for i in range(3)]
            rhs = [[eye[i][j] + h * ac[i][j] for j in range(3)] + [t * bc[i]] for i in range(3)]
            sol = _solve_exact(lhs, rhs)
            ad, bd = [row[:3] for row in sol], [row[3] for row in sol]
        else:
            raise ValueError(f"discretisation '{method}': expected euler or tustin")
        self.ad = tuple(tuple(float(v) for v in row) for row in ad)
        self.bd = tuple(float(v) for v in bd)

    def advance(self, x: tuple[float, float, float], u: float) -> tuple[float, float, float]:
        a, b = self.ad, self.bd
        return (a[0][0] * x[0] + a[0][1] * x[1] + a[0][2] * x[2] + b[0] * u,
                a[1][0] * x[0] + a[1][1] * x[1] + a[1][2] * x[2] + b[1] * u,
                a[2][0] * x[0] + a[2][1] * x[1] + a[2][2] * x[2] + b[2] * u)


class ReferenceBase:
    """Prefilter, optional load-cell trim, guards; subclasses add their law and own states."""

    name = ""
    OWN_STATE: tuple[str, ...] = ()

    def __init__(self, ax: AxisConstants, params: Params):
        c = params.section("controller")
        self.ts = c["sample_time_s"]
        self.method = c["discretisation"]
        self.tmax = ax.torque_limit_nm
        self.A = ax.inertia_kg_m2
        self.B = ax.damping_nm_s_per_rad
        self.r = ax.lead_over_2pi_m_per_rad
        self.force_per_rad = ax.force_per_rad_n
        self.prefilter = Prefilter(c["prefilter_bandwidth_rad_s"], self.ts, self.method)
        self.pf = (0.0, 0.0, 0.0)
        self.trim_on = bool(params["trim.enabled"])
        self.k_trim = params["trim.gain_rad_s"]
        self.trim_max = params["trim.max_rad"]
        self.trim = 0.0  # rad, load-cell trim of the angle reference
        f = params.section("faults")
        self.jump_max = f["encoder_jump_max_rad"]
        self.stuck_angle = f["load_cell_stuck_angle_rad"]
        self.th_prev = self.f_prev = self.anchor = 0.0  # fault supervisor
        self.dev_band = f["force_deviation_band_n"]
        self.dev_samples = round(f["force_deviation_time_s"] / self.ts)
        self.dev_count = 0.0  # samples in a row with the force outside the band
        self.ranges = declared_ranges(params)
        self._enc = self._lc = self._dev = False
        self.ready = False  # init state: step outputs STATUS_NOT_READY until a reset

    @property
    def STATE(self) -> tuple[str, ...]:
        return (("pf_pos", "pf_vel", "pf_acc") + (("trim",) if self.trim_on else ())
                + ("th_prev", "f_prev", "anchor", "dev_count") + self.OWN_STATE)

    def reset(self, theta: float, omega: float, force_ref: float, force: float) -> None:
        """Bumpless start from the present measurements. Non-finite inputs, or a start state
        that would not be finite, leave the controller not ready (and the state as it was)."""
        self.ready = _finite(theta, omega, force_ref, force)
        if self.ready:
            (theta, omega, force_ref, force), _ = self._clamp(theta, omega, force_ref, force)
            saved = self._state_tuple()
            self.pf = (theta, omega, 0.0)  # theta_d starts where the axis is: no bump
            self.trim = 0.0
            self.th_prev, self.f_prev, self.anchor = theta, force, theta
            self.dev_count = 0.0
            self._reset(theta, omega, force_ref, force)
            if not _finite(*self._state_tuple()):  # finite inputs, non-finite start: not ready
                self._set_state_tuple(saved)
                self.ready = False

    def step(self, theta: float, omega: float, force_ref: float, force: float) -> Output:
        """One sample: guards, then the control law of the subclass."""
        if not self.ready:
            return _fault(STATUS_NOT_READY)
        if not _finite(theta, omega, force_ref, force):
            return _fault(STATUS_INPUT_FAULT)
        (theta, omega, force_ref, force), in_range = self._clamp(theta, omega, force_ref, force)
        saved = self._state_tuple()
        # fault supervisor: an encoder jump holds everything and commands zero torque; a stuck
        # load cell (reading unchanged while the axis moved in contact) holds the trim
        self._enc = abs(theta - self.th_prev) > self.jump_max
        self._lc = force == self.f_prev and self._contact_travel(theta) > self.stuck_angle
        # force deviation: outside the band for more than dev_samples samples in a row (the
        # count is a whole number; half a count of margin makes the test exact in any type)
        outside = abs(force_ref - force) > self.dev_band
        self._dev = outside and self.dev_count > self.dev_samples - 0.5
        out = self._step(theta, omega, force_ref, force)
        if not self._enc:
            self.th_prev = theta
        if force != self.f_prev:
            self.anchor = theta
        self.f_prev = force
        count = self.dev_count + 1.0 if outside else 0.0
        self.dev_count = min(max(count, 0.0), float(self.dev_samples))
        if self._dev:
            out = replace(out, status=out.status | STATUS_FORCE_DEVIATION)
        if not in_range:
            out = replace(out, status=out.status | STATUS_INPUT_RANGE)
        if not (_finite(out.torque, out.theta_d, out.error) and _finite(*self._state_tuple())
                and all(math.isnan(v) or math.isfinite(v) for v in (out.s, out.k, out.td_hat))):
            self._set_state_tuple(saved)
            return _fault(STATUS_NUMERIC_FAULT)
        return out

    # State as a mapping with the names the SymPy system uses.
    def get_state(self) -> dict[str, float]:
        return dict(zip(self.STATE, self._state_tuple()))

    def set_state(self, state: Mapping[str, float]) -> None:
        self._set_state_tuple(tuple(float(state[n]) for n in self.STATE))
        self.ready = True

    def _state_tuple(self) -> tuple[float, ...]:
        return (*self.pf, *((self.trim,) if self.trim_on else ()),
                self.th_prev, self.f_prev, self.anchor, self.dev_count, *self._own())

    def _set_state_tuple(self, values: tuple[float, ...]) -> None:
        self.pf = tuple(values[:3])
        rest = values[3:]
        if self.trim_on:
            self.trim, rest = rest[0], rest[1:]
        self.th_prev, self.f_prev, self.anchor, self.dev_count = rest[:4]
        self._set_own(rest[4:])

    def _contact_travel(self, theta: float) -> float:
        """How far the axis moved in contact since the load-cell reading last changed: the
        travel of both angles clipped at first contact (theta = 0). In free air (theta <= 0)
        nothing presses on the load cell, so an unchanged reading there is no evidence of a
        fault; in contact it changes by force_per_rad per radian."""
        return abs(max(theta, 0.0) - max(self.anchor, 0.0))

    def _clamp(self, *values: float) -> tuple[tuple[float, ...], bool]:
        """Inputs clamped to their declared ranges, and whether they all were inside."""
        return clamp_inputs(values, self.ranges)

    def _own(self) -> tuple[float, ...]:
        raise NotImplementedError

    def _set_own(self, values: tuple[float, ...]) -> None:
        raise NotImplementedError

    def _reference(self) -> tuple[float, float, float]:
        """theta_d (prefilter output plus the trim), theta_d', theta_d''."""
        pos, vel, acc = self.pf
        return pos + self.trim, vel, acc

    def _advance_reference(self, theta: float, force_ref: float, force: float,
                           saturated: bool) -> None:
        """Next prefilter state, and the trim: the force error in angle units integrated, the
        force asked for taken at the prefiltered reference less the tracking error (pf - e =
        theta - trim) and clipped at first contact, against the reading; frozen while saturated
        or the load cell is stuck, kept within +-trim_max. Both are held on an encoder fault."""
        if self._enc:
            return
        if self.trim_on and not saturated and not self._lc:
            # what the angle loop has not yet tracked is its own to correct, not the trim's;
            # above first contact the reference asks for no force, never a negative one
            asked = max(theta - self.trim, 0.0)
            t = self.trim + self.ts * self.k_trim * (asked - force / self.force_per_rad)
            self.trim = min(max(t, -self.trim_max), self.trim_max)
        self.pf = self.prefilter.advance(self.pf, force_ref / self.force_per_rad)

    def _saturate(self, u: float) -> tuple[float, bool]:
        """The command clipped to +-torque_limit (zero on an encoder fault), and whether it
        clipped."""
        sat = u > self.tmax or u < -self.tmax
        u = min(max(u, -self.tmax), self.tmax)
        return (0.0 if self._enc else u), sat

    def _held(self, sat: bool) -> bool:
        """Integrators and adaptation hold while saturated or on an encoder fault."""
        return sat or self._enc

    def _status(self, sat: bool) -> int:
        return ((STATUS_SATURATED if sat and not self._enc else 0)
                | (STATUS_ENCODER_FAULT if self._enc else 0)
                | (STATUS_LOAD_CELL_FAULT if self._lc else 0))
