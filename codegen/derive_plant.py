"""SymPy derivation of the axis model: paper equations (9)-(20), corrected, reduced to (23).

Pure: builds expressions from symbols, reads no file and writes nothing. The result maps the
physical parameters to the control-oriented model

    A * theta'' + B * theta' = T_m - T_d,

with A, B and T_d as expressions of the component parameters (paper-notes, "Plant").
"""
from __future__ import annotations

from functools import cached_property, lru_cache

from dataclasses import dataclass

import sympy as sp

from codegen.params import Params

t = sp.Symbol("t", real=True)
theta = sp.Function("theta", real=True)(t)

# Component parameters (SI). Positive where physics says so, which lets SymPy simplify.
J_m, J_s, c_m, c_s, c_v = sp.symbols("J_m J_s c_m c_s c_v", positive=True)
m, b, g, mu, chi, k_prime = sp.symbols("m b g mu chi k_prime", positive=True)
rho, l_s, d_s = sp.symbols("rho l_s d_s", positive=True)
p, N_t, phi, varphi = sp.symbols("p N phi varphi", positive=True)
F_pn, f, T_m, I_m, omega_m, n_rpm = sp.symbols("F_pn f T_m I omega n", real=True)


@dataclass(frozen=True)
class PlantDerivation:
    """The reduced model and the component laws it came from (SymPy expressions)."""

    component_equations: tuple[tuple[str, sp.Eq], ...]
    A: sp.Expr  # kg*m^2
    B: sp.Expr  # N*m*s/rad
    disturbance: sp.Expr  # N*m: T_d as the reduction leaves it (see T_d)
    friction: sp.Expr  # N, eq. (16)
    screw_inertia: sp.Expr  # kg*m^2, solid cylinder
    torque_constant: sp.Expr  # N*m/A, from (9)-(11)

    @cached_property
    def T_d(self) -> sp.Expr:
        """N*m, in terms of F_pn and f, simplified (on first use: only the derivation's
        print-out and the C loop's plant need it, not a drop)."""
        return sp.simplify(self.disturbance)

    def substitutions(self, params: Params) -> dict[sp.Symbol, float]:
        """Numeric values of the component symbols, SI units, from a parameter file."""
        mo, sc, sl, fr = (params.section(n) for n in ("motor", "screw", "slide", "friction"))
        subs = {
            J_m: mo["rotor_inertia_kg_m2"], c_m: mo["damping_nm_s_per_rad"],
            c_s: sc["damping_nm_s_per_rad"], c_v: sl["damping_n_s_per_m"],
            m: sl["mass_kg"], b: sc["lead_mm"] * 1e-3,
            rho: sc["density_kg_m3"], l_s: sc["length_mm"] * 1e-3, d_s: sc["diameter_mm"] * 1e-3,
            g: fr["gravity_m_s2"], mu: fr["coefficient"], k_prime: fr["k_prime"],
            chi: sp.pi * sp.Rational(str(fr["slope_deg"])) / 180,
            p: mo["pole_pairs"], N_t: mo["turns"], phi: mo["flux_mwb"] * 1e-3,
            varphi: mo["pole_arc_coefficient"],
        }
        subs[J_s] = self.screw_inertia.subs(subs)
        return {k: sp.Float(v, 17) if not isinstance(v, sp.Expr) else v for k, v in subs.items()}

    def numeric(self, params: Params) -> dict[str, float]:
        """A, B, lead/(2 pi), friction force and K_t as floats."""
        subs = self.substitutions(params)
        return {
            "A": float(self.A.subs(subs)),
            "B": float(self.B.subs(subs)),
            "lead_over_2pi": float((b / (2 * sp.pi)).subs(subs)),
            "friction_n": float(self.friction.subs(subs)),
            "screw_inertia": float(subs[J_s]),
            "torque_constant": float(self.torque_constant.subs(subs)),
        }


def _eq(lhs: sp.Expr, rhs: sp.Expr) -> sp.Equality:
    """The equation as written: Eq without SymPy's attempt to decide it (is_eq through the
    assumptions, a tenth of a second for these six, that cannot decide an equation between
    symbols)."""
    return sp.Eq(lhs, rhs, evaluate=False)


@lru_cache(maxsize=1)
def derive_plant() -> PlantDerivation:
    """Build (13)-(19) and collect them into A theta'' + B theta' = T_m - T_d (derived once:
    the result is immutable)."""
    r = b / (2 * sp.pi)
    v = r * theta.diff(t)  # (17)
    F_G = m * v.diff(t) + c_v * v + f + F_pn  # (15), "g" read as the mass m, second c_s as c_v
    T_s = J_s * theta.diff(t, 2) + c_s * theta.diff(t) + r * F_G  # (14)
    motor = _eq(T_m, J_m * theta.diff(t, 2) + c_m * theta.diff(t) + T_s)  # (13)

    # Reduce: collect the acceleration and velocity coefficients; the rest is the disturbance.
    dd, d1 = sp.symbols("thetadd thetad")
    lhs = sp.expand((motor.rhs).subs(theta.diff(t, 2), dd).subs(theta.diff(t), d1))
    A = lhs.coeff(dd)  # already in simplest form (tests/test_derivation.py holds it)
    B = lhs.coeff(d1)
    T_d = lhs - A * dd - B * d1

    friction = k_prime * sp.cos(chi) * m * g * mu  # (16), Coulomb magnitude
    screw_inertia = sp.pi * rho * l_s * d_s**4 / 32

    # Motor torque constant: E = 2 p n N phi / (15 varphi) with n in rpm (9), T = E I / omega (10).
    E = 2 * p * n_rpm * N_t * phi / (15 * varphi)
    T_of_I = (E * I_m / omega_m).subs(n_rpm, 30 * omega_m / sp.pi)
    torque_constant = T_of_I / I_m  # simplest form as it stands (the test holds it)

    equations = (
        ("(13) motor", motor),
        ("(14) screw", _eq(sp.Symbol("T_s"), T_s)),
        ("(15) slide", _eq(sp.Symbol("F_G"), F_G)),
        ("(16) friction", _eq(f, friction)),
        ("(17) feed", _eq(sp.Symbol("v"), v)),
        ("(11) torque", _eq(T_m, torque_constant * I_m)),
    )
    return PlantDerivation(equations, A, B, T_d, friction, screw_inertia, torque_constant)
