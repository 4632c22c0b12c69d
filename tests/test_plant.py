"""Tests of the continuous plant (firmware_sim.plant) and the sensor models (firmware_sim.sensors).

Every expected number is derived here from the physics (equations in the plant's docstring),
never copied from the code's output.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from codegen.params import load_params
from firmware_sim.physics import axis_constants
from firmware_sim.plant import Disturbances, Plant, PlantState
from firmware_sim.sensors import Sensors


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.fixture(scope="module")
def ax(params):
    return axis_constants(params)


def no_ripple(ax):
    return replace(ax, torque_ripple_nm=0.0)


# --------------------------------------------------------------------------- static equilibrium
def test_static_equilibrium_force_and_angle(ax):
    a = no_ripple(ax)
    r, kc = a.lead_over_2pi_m_per_rad, a.contact_stiffness_n_per_m
    torque = 0.3  # N*m, well inside the limit
    assert torque < a.torque_limit_nm
    # Near rest the smoothed friction acts as a viscous term F_c/v_s on v, so the slowest pole
    # of A s^2 + B_eff s + K_c r^2 sets the settling time.
    b_eff = (a.damping_nm_s_per_rad + a.coulomb_friction_n / a.friction_smoothing_m_s * r * r
             + a.contact_damping_n_s_per_m * r * r)
    disc = b_eff**2 - 4.0 * a.inertia_kg_m2 * kc * r * r
    slow = (b_eff - math.sqrt(disc)) / (2.0 * a.inertia_kg_m2) if disc > 0 else (
        b_eff / (2.0 * a.inertia_kg_m2))
    t_end = 12.0 / slow + 10.0 * a.current_loop_tau_s
    plant = Plant(a, Disturbances(), substeps=10)
    dt = 0.01
    for _ in range(int(math.ceil(t_end / dt))):
        plant.advance(torque, dt)
    f_expected = torque / r
    theta_expected = torque / (r * r * kc)
    assert plant.force == pytest.approx(f_expected, rel=1e-3)
    assert plant.state.theta == pytest.approx(theta_expected, rel=1e-3)
    assert abs(plant.state.omega) < 1e-3 * theta_expected * slow
    assert plant.state.torque == pytest.approx(torque, rel=1e-9)


# ------------------------------------------------------------------------------ energy balance
def _command(t):
    # a step that brings the roller into contact, then a sinusoid that pulls it off and back
    return 2.0 if t < 0.05 else -0.5 - 5.0 * math.cos(2.0 * math.pi * 4.0 * (t - 0.05))


@pytest.mark.parametrize("wavy", [False, True], ids=["flat", "wavy"])
def test_energy_balance(ax, wavy):
    """motor + ripple + load (+ surface) work = d(kinetic + spring) + dissipated energy."""
    dist = Disturbances(
        waviness_amplitude_m=1e-4 if wavy else 0.0,
        waviness_wavelength_m=0.05,
        feed_speed_m_s=1.0 if wavy else 0.0,
        ripple_scale=3.0,
        load_pulse_nm=-0.5,
        load_pulse_start_s=0.1,
        load_pulse_length_s=0.05,
    )
    plant = Plant(ax, dist, substeps=1, state=PlantState(theta=-0.05, omega=0.0, torque=0.0))
    h = 1e-5
    n = 36000
    sources = ("motor", "ripple", "load", "surface")
    sinks = ("viscous", "friction", "contact_damping")
    keys = sources + sinks
    work = dict.fromkeys(keys, 0.0)
    s = plant.state
    p_prev = plant.power_terms(plant.t, s.theta, s.omega, s.torque)
    e0 = p_prev["kinetic"] + p_prev["spring"]
    abs_motor = 0.0
    contact_samples = free_samples = 0
    worst = 0.0  # largest |balance| over the run, checked in and out of contact
    worst_in_contact = None
    for _ in range(n):
        plant.advance(_command(plant.t), h)
        p = plant.power_terms(plant.t, s.theta, s.omega, s.torque)
        for k in sinks:
            assert p[k] >= 0.0, k  # dissipation is never negative
        for k in keys:
            work[k] += 0.5 * h * (p[k] + p_prev[k])
        abs_motor += 0.5 * h * (abs(p["motor"]) + abs(p_prev["motor"]))
        balance = (sum(work[k] for k in sources) - (p["kinetic"] + p["spring"] - e0)
                   - sum(work[k] for k in sinks))
        worst = max(worst, abs(balance))
        if p["spring"] > 0.0:
            contact_samples += 1
            if p["spring"] > 1e-3:
                worst_in_contact = max(worst_in_contact or 0.0, abs(balance))
        else:
            free_samples += 1
        p_prev = p
    # the run really went in and out of contact, and every term took part
    assert contact_samples > 1000 and free_samples > 1000
    assert worst_in_contact is not None
    assert work["viscous"] > 0 and work["friction"] > 0 and work["contact_damping"] > 0
    assert work["load"] != 0.0 and work["ripple"] != 0.0
    if wavy:
        assert work["surface"] != 0.0
    else:
        assert work["surface"] == 0.0
    assert worst < 1e-3 * abs(work["motor"])
    assert worst < 1e-3 * abs_motor
    # tighter: every single term is needed to close the balance (dropping or flipping any fails)
    for k in keys:
        if work[k] != 0.0:
            assert worst < 0.05 * abs(work[k]), (k, worst, work[k])


def test_power_terms_match_equation_of_motion(ax):
    """d(kinetic)/dt from the derivatives equals the power terms (one instant, in contact)."""
    dist = Disturbances(waviness_amplitude_m=1e-5, feed_speed_m_s=0.1, ripple_scale=2.0,
                        load_pulse_nm=0.3, load_pulse_start_s=0.0, load_pulse_length_s=1.0)
    plant = Plant(ax, dist)
    t, theta, omega, torque = 0.3, 0.4, 1.5, 0.7
    _, domega, _ = plant.derivatives(t, theta, omega, torque, torque)
    p = plant.power_terms(t, theta, omega, torque)
    r = ax.lead_over_2pi_m_per_rad
    f_contact = plant.contact_force(t, theta, omega)
    # A omega omega' = (T_m + T_rip + T_load - B omega - r f - r F) omega
    lhs = ax.inertia_kg_m2 * omega * domega
    rhs = p["motor"] + p["ripple"] + p["load"] - p["viscous"] - p["friction"] - r * f_contact * omega
    assert lhs == pytest.approx(rhs, rel=1e-12, abs=1e-12)


# ----------------------------------------------------------------------------- free motion
def test_free_motion_decays_with_time_constant_a_over_b(ax):
    a = replace(ax, coulomb_friction_n=0.0, torque_ripple_nm=0.0)
    omega0, theta0 = -5.0, -0.1
    plant = Plant(a, Disturbances(), substeps=10, state=PlantState(theta0, omega0, 0.0))
    tc = a.inertia_kg_m2 / a.damping_nm_s_per_rad
    dt = 1e-3
    for k in range(1, 501):
        plant.advance(0.0, dt)
        t = k * dt
        assert plant.force == 0.0
        if k % 50 == 0:
            assert plant.state.omega == pytest.approx(omega0 * math.exp(-t / tc), rel=1e-7)
            assert plant.state.theta == pytest.approx(
                theta0 + omega0 * tc * (1.0 - math.exp(-t / tc)), rel=1e-7)
    assert plant.state.theta < theta0  # moved away from the surface
    # just short of the surface and approaching fast: still no force (the damper acts only in
    # contact), although K_c*delta + C_c*v would be positive here
    r = a.lead_over_2pi_m_per_rad
    theta, omega = -1e-3, 50.0
    assert a.contact_stiffness_n_per_m * r * theta + a.contact_damping_n_s_per_m * r * omega > 0
    assert plant.contact_force(0.0, theta, omega) == 0.0
    _, domega, _ = plant.derivatives(0.0, theta, omega, 0.0, 0.0)
    assert domega == pytest.approx(-a.damping_nm_s_per_rad * omega / a.inertia_kg_m2, rel=1e-12)


# --------------------------------------------------------------------------- drive: limit, lag
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_torque_limit(ax, sign):
    tmax = ax.torque_limit_nm
    plant = Plant(ax, Disturbances(), state=PlantState(theta=-0.5 * sign))
    peak = 0.0
    for _ in range(200):  # 0.2 s = 400 current-loop time constants
        plant.advance(sign * 10.0 * tmax, 1e-3)
        peak = max(peak, abs(plant.state.torque))
    assert peak <= tmax * (1.0 + 1e-12)
    assert sign * plant.state.torque == pytest.approx(tmax, rel=1e-9)
    d = plant.derivatives(0.0, 0.0, 0.0, 0.0, sign * 10.0 * tmax)
    assert d[2] == pytest.approx(sign * tmax / ax.current_loop_tau_s, rel=1e-12)


def test_torque_limit_without_current_loop_lag(ax):
    a = replace(ax, current_loop_tau_s=0.0)
    plant = Plant(a, Disturbances(), state=PlantState(theta=-1.0))
    plant.advance(10.0 * a.torque_limit_nm, 1e-3)
    assert plant.state.torque == a.torque_limit_nm
    plant.advance(0.5, 1e-3)
    assert plant.state.torque == 0.5


def test_current_loop_lag_time_constant(ax):
    tau = ax.current_loop_tau_s
    assert tau > 0
    cmd = 2.0
    plant = Plant(ax, Disturbances(), substeps=2, state=PlantState(theta=-1.0))
    dt = tau / 200.0
    target = (1.0 - math.exp(-1.0)) * cmd
    prev_t, prev_q = 0.0, 0.0
    crossing = None
    for _ in range(2000):
        plant.advance(cmd, dt)
        q = plant.state.torque
        if q >= target:
            crossing = prev_t + (target - prev_q) / (q - prev_q) * (plant.t - prev_t)
            break
        prev_t, prev_q = plant.t, q
    assert crossing is not None
    assert crossing == pytest.approx(tau, rel=0.1)
    assert crossing == pytest.approx(tau, rel=1e-3)  # first-order lag, RK4 on tau/400 steps


# ------------------------------------------------------------------------------ contact force
def test_no_adhesion_when_pulling_away(ax):
    r, kc, cc = (ax.lead_over_2pi_m_per_rad, ax.contact_stiffness_n_per_m,
                 ax.contact_damping_n_s_per_m)
    plant = Plant(ax, Disturbances(), substeps=1)
    s = plant.state
    h = 1e-5
    for _ in range(20000):  # 0.2 s pressing
        plant.advance(2.0, h)
    assert plant.force > 50.0
    raw_negative = 0
    for _ in range(30000):  # then pull off with the full torque
        plant.advance(-ax.torque_limit_nm, h)
        f = plant.force
        assert f >= 0.0
        delta = r * s.theta
        raw = kc * delta + cc * r * s.omega
        if delta > 0.0 and raw < 0.0:
            raw_negative += 1
            assert f == 0.0
            # nothing pulls the roller back: the acceleration is that of free motion
            _, domega, _ = plant.derivatives(plant.t, s.theta, s.omega, s.torque, -ax.torque_limit_nm)
            v = r * s.omega
            fric = ax.coulomb_friction_n * math.tanh(v / ax.friction_smoothing_m_s)
            rip = ax.torque_ripple_nm * math.sin(ax.ripple_periods_per_rev * s.theta)
            free = (s.torque + rip - ax.damping_nm_s_per_rad * s.omega - r * fric) / ax.inertia_kg_m2
            assert domega == pytest.approx(free, rel=1e-12)
    assert raw_negative > 0, "the test never reached the region where K_c*delta + C_c*v < 0"
    assert s.theta < 0.0 and plant.force == 0.0


def test_waviness_modulates_contact_force(ax):
    amp, wl, feed = 1e-5, 0.05, 0.1
    dist = Disturbances(waviness_amplitude_m=amp, waviness_wavelength_m=wl, feed_speed_m_s=feed)
    r, kc, cc = (ax.lead_over_2pi_m_per_rad, ax.contact_stiffness_n_per_m,
                 ax.contact_damping_n_s_per_m)
    theta = 1.0  # r*theta = 1.27 mm >> amp: always in contact
    w = 2.0 * math.pi * feed / wl
    t = np.linspace(0.0, 2.0 * math.pi / w, 2001)
    # without contact damping the force is K_c (r theta - h): it swings by +-K_c*amp
    stiff = Plant(replace(ax, contact_damping_n_s_per_m=0.0), dist)
    f = np.array([stiff.contact_force(ti, theta, 0.0) for ti in t])
    assert f.mean() == pytest.approx(kc * r * theta, rel=1e-6)
    assert f.max() - f.mean() == pytest.approx(kc * amp, rel=1e-4)
    assert f.mean() - f.min() == pytest.approx(kc * amp, rel=1e-4)
    # with damping, the surface rate adds C_c * (0 - h')
    plant = Plant(ax, dist)
    for ti in t[::97]:
        expected = kc * (r * theta - amp * math.sin(w * ti)) - cc * amp * w * math.cos(w * ti)
        assert plant.contact_force(ti, theta, 0.0) == pytest.approx(expected, rel=1e-12)
    h, dh = dist.surface(0.01)
    assert h == pytest.approx(amp * math.sin(w * 0.01), rel=1e-12)
    assert dh == pytest.approx(amp * w * math.cos(w * 0.01), rel=1e-12)
    assert Disturbances().surface(0.3) == (0.0, 0.0)


def test_load_pulse_is_rectangular():
    dist = Disturbances(load_pulse_nm=-0.2, load_pulse_start_s=0.9, load_pulse_length_s=0.1)
    assert dist.load_torque(0.899) == 0.0
    assert dist.load_torque(0.9) == -0.2
    assert dist.load_torque(0.95) == -0.2
    assert dist.load_torque(1.0) == 0.0  # half-open interval [start, start + length)
    assert dist.load_torque(1.0005) == 0.0
    assert dist.load_torque(1.001) == 0.0


def test_ripple_and_load_enter_the_acceleration(ax):
    dist = Disturbances(ripple_scale=3.0, load_pulse_nm=0.2, load_pulse_start_s=0.0,
                        load_pulse_length_s=1.0)
    a = replace(ax, coulomb_friction_n=0.0)
    plant = Plant(a, dist)
    theta = -0.3  # free of the surface
    _, domega, _ = plant.derivatives(0.5, theta, 0.0, 0.0, 0.0)
    expected = (3.0 * a.torque_ripple_nm * math.sin(a.ripple_periods_per_rev * theta) + 0.2) \
        / a.inertia_kg_m2
    assert domega == pytest.approx(expected, rel=1e-12)
    # after the pulse only the ripple is left
    _, domega, _ = plant.derivatives(1.0005, theta, 0.0, 0.0, 0.0)
    expected = 3.0 * a.torque_ripple_nm * math.sin(a.ripple_periods_per_rev * theta) \
        / a.inertia_kg_m2
    assert domega == pytest.approx(expected, rel=1e-12)


# ------------------------------------------------------------------------------------- sensors
def test_encoder_quantisation(params):
    sens = Sensors.from_params(params)
    cpr = params["sensors.encoder_counts_per_rev"]
    q = 2.0 * math.pi / cpr
    rng = np.random.default_rng(123)
    for theta in rng.uniform(-50.0, 50.0, 2000):
        th = sens.quantise(float(theta))
        assert abs(th - theta) <= 0.5 * q * (1.0 + 1e-9)
        counts = th / q
        assert abs(counts - round(counts)) < 1e-6
    sens.reset(0.0)
    th, _, _ = sens.measure(0.3 * q, 0.0)
    assert th == 0.0
    th, _, _ = sens.measure(0.7 * q, 0.0)
    assert th == pytest.approx(q, rel=1e-12)


def test_velocity_estimate_of_a_ramp(params):
    sens = Sensors.from_params(params, noise_scale=0.0)
    ts = params["controller.sample_time_s"]
    tau = params["sensors.velocity_filter_tau_s"]
    q = 2.0 * math.pi / params["sensors.encoder_counts_per_rev"]
    speed, theta0 = 3.7, 0.0123
    sens.reset(theta0)
    settle = int(math.ceil(30.0 * tau / ts)) + 1
    est = []
    for k in range(1, settle + 1000):
        _, w, _ = sens.measure(theta0 + speed * k * ts, 0.0)
        if k > settle:
            assert abs(w - speed) <= q / ts
            est.append(w)
    # the backward differences telescope: the mean is the speed up to a count over the window
    assert abs(np.mean(est) - speed) < 2.0 * q / (ts * len(est)) + 1e-9


def test_velocity_filter_is_exact_first_order(params):
    ts, tau = 1e-3, 2e-3
    q = 2.0 * math.pi / 1000
    sens = Sensors(1000, tau, 0.0, ts, seed=0)
    sens.reset(0.0)
    alpha = math.exp(-ts / tau)
    _, w1, _ = sens.measure(q, 0.0)  # one count in one sample: raw difference q/Ts
    assert w1 == pytest.approx((1.0 - alpha) * q / ts, rel=1e-12)
    _, w2, _ = sens.measure(q, 0.0)
    assert w2 == pytest.approx(alpha * (1.0 - alpha) * q / ts, rel=1e-12)
    raw = Sensors(1000, 0.0, 0.0, ts, seed=0)  # tau == 0: no filter
    raw.reset(0.0)
    assert raw.measure(3 * q, 0.0)[1] == pytest.approx(3 * q / ts, rel=1e-12)


def test_load_cell_noise(params):
    sigma = params["sensors.load_cell_noise_n"]
    assert sigma > 0
    n = 20000
    a = Sensors.from_params(params)
    b = Sensors.from_params(params)
    a.reset(0.0)
    b.reset(0.0)
    fa = np.array([a.measure(0.0, 300.0)[2] for _ in range(n)])
    fb = np.array([b.measure(0.0, 300.0)[2] for _ in range(n)])
    err = fa - 300.0
    assert err.std() == pytest.approx(sigma, rel=0.1)
    assert abs(err.mean()) < 5.0 * sigma / math.sqrt(n)
    np.testing.assert_array_equal(fa, fb)  # same seed, same sequence
    c = Sensors.from_params(params.replace({"sensors.noise_seed": params["sensors.noise_seed"] + 1}))
    c.reset(0.0)
    fc = np.array([c.measure(0.0, 300.0)[2] for _ in range(200)])
    assert not np.array_equal(fc, fa[:200])
    double = Sensors.from_params(params, noise_scale=2.0)
    double.reset(0.0)
    fd = np.array([double.measure(0.0, 300.0)[2] for _ in range(n)])
    assert (fd - 300.0).std() == pytest.approx(2.0 * sigma, rel=0.1)
    silent = Sensors.from_params(params, noise_scale=0.0)
    silent.reset(0.0)
    assert silent.measure(0.0, 123.4)[2] == 123.4
