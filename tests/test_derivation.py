"""SymPy derivation: the reduced model against hand arithmetic on Table 1, and the discrete
systems against the hand-written reference controllers on random states and inputs."""
import math

import numpy as np
import pytest

from codegen import controllers
from codegen.vectors import random_case
import sympy as sp

from codegen.derive_control import derive_controller, param_values, system_for
from codegen.derive_plant import derive_plant
from codegen.status import FLAG_MASKS
from firmware_sim.physics import axis_constants
from firmware_sim.references import Prefilter, make_controller

CONTROLLERS = controllers.names()  # the registry: every built-in law

# Table 1 and the assumed values of the default file, by hand.
J_M, C_M, C_S, M, LEAD = 0.03, 0.12, 0.11, 5.0, 0.008
C_V, RHO, L_SCREW, D_SCREW = 50.0, 7850.0, 0.5, 0.016


def test_reduced_model_against_hand_values(params):
    d = derive_plant()
    num = d.numeric(params)
    r = LEAD / (2 * math.pi)
    j_s = math.pi * RHO * L_SCREW * D_SCREW**4 / 32
    assert num["screw_inertia"] == pytest.approx(2.5253e-5, rel=1e-4)
    assert num["A"] == pytest.approx(J_M + j_s + M * r * r, rel=1e-14)
    assert num["A"] == pytest.approx(0.0300334, rel=1e-5)
    assert num["B"] == pytest.approx(C_M + C_S + C_V * r * r, rel=1e-14)
    assert num["B"] == pytest.approx(0.230081, rel=1e-5)
    assert num["friction_n"] == pytest.approx(math.cos(math.pi / 4) * M * 9.81 * 0.15, rel=1e-12)
    assert num["torque_constant"] == pytest.approx(4 * 3 * 40 * 0.020 / (math.pi * 3), rel=1e-12)
    F, f = sp.symbols("F_pn f", real=True)
    b = sp.Symbol("b", positive=True)
    assert sp.simplify(d.T_d - b / (2 * sp.pi) * (F + f)) == 0
    # A, B and K_t are kept as the reduction gives them: already SymPy's simplest form
    for e in (d.A, d.B, d.torque_constant):
        assert sp.srepr(sp.simplify(e)) == sp.srepr(e)


def test_hand_written_axis_matches_derivation(params):
    num = derive_plant().numeric(params)
    ax = axis_constants(params)
    assert ax.inertia_kg_m2 == pytest.approx(num["A"], rel=1e-14)
    assert ax.damping_nm_s_per_rad == pytest.approx(num["B"], rel=1e-14)
    assert ax.coulomb_friction_n == pytest.approx(num["friction_n"], rel=1e-12)
    assert ax.torque_constant_nm_per_a == pytest.approx(num["torque_constant"], rel=1e-14)


@pytest.mark.parametrize("name", ["pid", "pid_ff"])
@pytest.mark.parametrize("lam", [10.0, 40.0, 120.0])
def test_pid_gains_are_the_documented_pole_placement(params, name, lam):
    """Fair tuning: PID (and PID+FF) derive their gains from their own lambda by a triple pole
    at -lambda on the nominal model, A s^3 + (B + Kd) s^2 + Kp s + Ki = A (s + lambda)^3: the
    closed-loop roots are checked, not the formulas restated."""
    p = params.replace({f"{name}.lambda_rad_s": lam})
    v = param_values(name, p)
    ax = axis_constants(p)
    A, B = ax.inertia_kg_m2, ax.damping_nm_s_per_rad
    roots = np.roots([A, B + v["kd"], v["kp"], v["ki"]])
    assert np.allclose(roots, -lam, atol=lam * 1e-4)  # a triple root: cbrt(eps) accuracy


def test_default_gains_are_the_stored_ones_of_before(params):
    """At lambda = 40 the rule gives the gains the parameter file stored before the rule
    (rounded there to the digits shown)."""
    assert params["pid.lambda_rad_s"] == params["smc.lambda_rad_s"] == 40.0
    assert params["asmc_dob.lambda_rad_s"] == params["pid_ff.lambda_rad_s"] == 40.0
    v = param_values("pid", params)
    assert v["kp"] == pytest.approx(144.16, rel=5e-5)
    assert v["ki"] == pytest.approx(1922.1, rel=5e-5)
    assert v["kd"] == pytest.approx(3.374, rel=5e-4)


def test_set_pid_lambda_retunes_pid(params):
    slow = param_values("pid", params.replace({"pid.lambda_rad_s": 10.0}))
    fast = param_values("pid", params)
    assert slow["kp"] == pytest.approx(fast["kp"] / 16, rel=1e-12)  # Kp ~ lambda^2
    assert slow["ki"] == pytest.approx(fast["ki"] / 64, rel=1e-12)  # Ki ~ lambda^3
    assert param_values("smc", params.replace({"pid.lambda_rad_s": 10.0}))["lam"] == 40.0


@pytest.mark.parametrize("method", ["euler", "tustin"])
def test_prefilter_poles(method):
    wn, ts = 20.0, 1e-3
    pf = Prefilter(wn, ts, method)
    eig = np.linalg.eigvals(np.array(pf.ad))
    z = (1 - wn * ts) if method == "euler" else (1 - wn * ts / 2) / (1 + wn * ts / 2)
    # a triple eigenvalue is only computed to about cbrt(machine eps)
    assert np.allclose(eig, z, atol=2e-5)
    # unit DC gain: theta_d settles at theta_ref
    ad, bd = np.array(pf.ad), np.array(pf.bd)
    x_ss = np.linalg.solve(np.eye(3) - ad, bd)
    assert x_ss == pytest.approx([1.0, 0.0, 0.0], abs=1e-9)


@pytest.mark.parametrize("trim", [0, 1])
@pytest.mark.parametrize("method", ["euler", "tustin"])
@pytest.mark.parametrize("name", CONTROLLERS)
def test_sympy_system_equals_reference(params, name, method, trim):
    p = params.replace({"controller.discretisation": method, "trim.enabled": trim})
    system = derive_controller(name, method, p["controller.sample_time_s"], bool(trim))
    run = system.evaluator(param_values(name, p))
    reset = system.reset_evaluator(param_values(name, p))
    ref = make_controller(name, p)
    rng = np.random.default_rng(7)
    saturated = 0
    flags_seen = {f.name: 0 for f in system.flags}
    for _ in range(400):
        inputs, state = random_case(rng, axis_constants(p).force_per_rad_n)
        st = {s.name: state[s.name] for s in system.states}
        ref.set_state(st)
        out = ref.step(**inputs)
        env = run(inputs, st)
        saturated += out.saturated
        # Round-off of a sum is relative to its largest term, not to the result: the absolute
        # tolerance is 1e-12 of the largest magnitude among the inputs and states.
        tol = 1e-12 * max(1.0, *(abs(v) for v in (*inputs.values(), *st.values())))
        assert env["y_saturated"] == out.saturated
        for flag in system.flags:  # every status bit the law computes, the supervisor's too
            assert bool(env[flag.name]) == bool(out.status & FLAG_MASKS[flag.name[2:]]), flag.name
            flags_seen[flag.name] += bool(env[flag.name])
        for field in ("torque", "theta_d", "error", "s", "k", "td_hat"):
            key = f"y_{field}"
            if key in env:
                assert env[key] == pytest.approx(getattr(out, field), rel=1e-12, abs=tol), field
        nxt = ref.get_state()
        for s in system.states:
            assert env[f"{s.name}_next"] == pytest.approx(nxt[s.name], rel=1e-12, abs=tol), s.name
        # reset: the same bumpless start
        ref.reset(**inputs)
        r = reset(inputs)
        for s in system.states:
            assert r[s.name] == pytest.approx(ref.get_state()[s.name], rel=1e-12, abs=tol)
    assert 20 < saturated < 380  # both branches were exercised
    assert all(0 < n < 400 for n in flags_seen.values()), flags_seen  # every flag both ways


def test_tustin_and_euler_differ_only_in_linear_blocks(params):
    e = derive_controller("asmc_dob", "euler", 1e-3)
    t = derive_controller("asmc_dob", "tustin", 1e-3)
    assert [s.name for s in e.states] == [s.name for s in t.states]
    assert dict(e.step)[sp.Symbol("ie_next", real=True)] == dict(t.step)[sp.Symbol("ie_next", real=True)]


def test_step_has_no_division_and_parameter_products_are_hoisted(params):
    """Divisions and parameter-only arithmetic live in the coefficients, computed once."""
    for name in CONTROLLERS:
        system = derive_controller(name, "tustin", 1e-3)
        pnames = {p.name for p in system.params} | {c.name for c, _ in system.coefficients}
        for sym, expr in system.step:
            for pw in expr.atoms(sp.Pow):
                assert pw.exp.is_positive, f"{name}: division in {sym} = {expr}"
            for mul in expr.atoms(sp.Mul):
                factors = [f for f in mul.args if f.free_symbols]
                only_params = [f for f in factors if {s.name for s in f.free_symbols} <= pnames]
                assert len(only_params) <= 1, f"{name}: unhoisted product {mul}"


def test_invalid_method():
    with pytest.raises(ValueError, match="expected one of euler, tustin"):
        derive_controller("pid", "rk4", 1e-3)


def test_unit_text_of_monomials_is_the_simplified_text(params):
    """The unit of a coefficient is printed without simplify when it is a product of powers
    of unit symbols; for every coefficient of every built-in law that is the text simplify
    would give (and a unit that is no monomial still goes through simplify)."""
    from codegen.c_context import _unit_expr, _unit_text, unit_of

    def slow(u):
        u = sp.powsimp(sp.simplify(u))
        return "1" if u == 1 else sp.sstr(u).replace("**", "^")

    for name in controllers.names():
        system = system_for(params, name)
        units = {p.name: _unit_expr(p.unit) for p in system.params}
        for sym, e in system.coefficients:
            units[sym.name] = unit_of(e, units)
            assert _unit_text(units[sym.name]) == slow(units[sym.name]), sym
    N, m = sp.symbols("N m", positive=True)
    assert _unit_text(N * m + N) == slow(N * m + N)
