"""Metrics on synthetic signals with known answers; smoke test of the plots."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from firmware_sim.metrics import (METRIC_KEYS, metrics_for_json, step_metrics, trace_metrics,
                                  tracking_metrics)
from firmware_sim.trace import Trace

TS = 1e-3
F_STEP = 300.0
T_STEP = 0.1


def _time(t_end: float = 2.0, ts: float = TS) -> np.ndarray:
    return np.arange(int(round(t_end / ts)) + 1) * ts


def _first_order(t: np.ndarray, tau: float, t0: float = T_STEP, amp: float = F_STEP) -> np.ndarray:
    return amp * (1.0 - np.exp(-np.maximum(t - t0, 0.0) / tau))


def _metrics(t, force, torque=None, **kw):
    if torque is None:
        torque = np.zeros_like(t)
    kw.setdefault("step_time_s", T_STEP)
    kw.setdefault("force_step_n", F_STEP)
    kw.setdefault("settle_start_s", 1.0)
    return step_metrics(t, force, torque, **kw)


def test_keys_and_order():
    t = _time()
    m = _metrics(t, _first_order(t, 0.05))
    assert tuple(m) == METRIC_KEYS
    assert all(isinstance(v, float) for v in m.values())


@pytest.mark.parametrize("tau", [0.02, 0.05, 0.1])
def test_first_order_rise_and_settling(tau):
    t = _time()
    m = _metrics(t, _first_order(t, tau))
    # 10 %..90 % rise time of a first-order lag: tau*ln(9); interpolation is nearly exact
    assert m["rise_time_s"] == pytest.approx(tau * math.log(9.0), abs=0.05 * TS)
    # 2 % settling time: tau*ln(50), within one sample
    assert abs(m["settling_time_s"] - tau * math.log(50.0)) <= TS + 1e-12
    assert m["overshoot_pct"] == 0.0


def test_first_order_iae():
    tau = 0.05
    t = _time()
    m = _metrics(t, _first_order(t, tau))
    # int_0^T 300 exp(-x/tau) dx, T = t_end - t0
    expected = F_STEP * tau * (1.0 - math.exp(-(t[-1] - T_STEP) / tau))
    assert m["iae_n_s"] == pytest.approx(expected, rel=1e-3)


def test_ramp_iae_exact():
    # linear ramp 0 -> 300 N over 0.2 s: IAE = 300 * 0.2 / 2 exactly (trapezoid is exact)
    t = _time()
    force = F_STEP * np.clip((t - T_STEP) / 0.2, 0.0, 1.0)
    m = _metrics(t, force)
    assert m["iae_n_s"] == pytest.approx(F_STEP * 0.2 / 2.0, rel=1e-9)
    # ramp rise time 10 %..90 % = 0.8 * 0.2 s
    assert m["rise_time_s"] == pytest.approx(0.16, abs=1e-9)


def test_constant_error_iae():
    t = _time()
    force = np.full_like(t, F_STEP - 4.0)
    m = _metrics(t, force)
    post = t >= T_STEP
    assert m["iae_n_s"] == pytest.approx(4.0 * (t[-1] - t[post][0]), rel=1e-9)


@pytest.mark.parametrize("zeta", [0.2, 0.4, 0.6])
def test_second_order_overshoot(zeta):
    wn = 40.0
    ts = 1e-4
    t = _time(2.0, ts)
    x = np.maximum(t - T_STEP, 0.0)
    wd = wn * math.sqrt(1.0 - zeta**2)
    phi = math.acos(zeta)
    y = 1.0 - np.exp(-zeta * wn * x) / math.sqrt(1.0 - zeta**2) * np.sin(wd * x + phi)
    m = _metrics(t, F_STEP * y)
    expected = math.exp(-zeta * math.pi / math.sqrt(1.0 - zeta**2)) * 100.0
    assert m["overshoot_pct"] == pytest.approx(expected, abs=0.01)


def test_overshoot_relative_to_initial_force():
    # step from 100 N preload to 300 N, peaking at 320 N: 20 / 200 = 10 %
    t = _time()
    force = np.where(t < T_STEP, 100.0, 300.0)
    force[(t > 0.3) & (t < 0.31)] = 320.0
    m = _metrics(t, force, initial_force_n=100.0)
    assert m["overshoot_pct"] == pytest.approx(10.0)
    # overshoot to 320 N is outside the 2 % band of 200 N (4 N): settles after the bump
    assert m["settling_time_s"] == pytest.approx(0.31 - T_STEP, abs=1.5 * TS)


@pytest.mark.parametrize("offset", [2.5, -1.5])
def test_constant_offset(offset):
    # e = F* - force = offset everywhere after the step
    t = _time()
    force = np.where(t < T_STEP, 0.0, F_STEP - offset)
    m = _metrics(t, force)
    assert m["ss_rms_error_n"] == pytest.approx(abs(offset))
    assert m["ss_peak_error_n"] == pytest.approx(abs(offset))
    assert m["ss_mean_error_n"] == pytest.approx(offset)
    # inside the 2 % band (6 N) from the very first post-step sample
    assert m["settling_time_s"] == 0.0
    assert m["rise_time_s"] == 0.0


def test_sinusoid_rms():
    a = 3.0
    f = 50.0  # 50 periods in the 1 s window
    t = _time()
    force = F_STEP + a * np.sin(2.0 * math.pi * f * t)
    m = _metrics(t, force)
    assert m["ss_rms_error_n"] == pytest.approx(a / math.sqrt(2.0), rel=2e-3)
    assert m["ss_peak_error_n"] == pytest.approx(a, rel=1e-3)
    assert m["ss_mean_error_n"] == pytest.approx(0.0, abs=1e-2)


def test_window_is_fixed():
    # a big error before settle_start_s must not affect the steady-state metrics
    t = _time()
    force = np.full_like(t, F_STEP)
    force[(t >= T_STEP) & (t < 0.99)] = 0.0
    m = _metrics(t, force)
    assert m["ss_rms_error_n"] == 0.0
    assert m["ss_peak_error_n"] == 0.0


@pytest.mark.parametrize("k", [0.5, 2.0])
def test_square_wave_chattering(k):
    t = _time()
    torque = k * np.where(np.arange(t.size) % 2 == 0, 1.0, -1.0)
    m = _metrics(t, np.full_like(t, F_STEP), torque)
    assert m["chattering_tv_per_s"] == pytest.approx(2.0 * k / TS, rel=1e-9)


def test_constant_and_ramp_torque_chattering():
    t = _time()
    force = np.full_like(t, F_STEP)
    assert _metrics(t, force, np.full_like(t, 1.7))["chattering_tv_per_s"] == 0.0
    # monotonic ramp of slope 3 N*m/s: TV/s = 3
    assert _metrics(t, force, 3.0 * t)["chattering_tv_per_s"] == pytest.approx(3.0, rel=1e-9)


def test_never_settles_gives_inf():
    t = _time()
    force = F_STEP + 20.0 * np.sin(2.0 * math.pi * 7.0 * t)  # +-20 N, band is 6 N
    force[-1] = F_STEP + 20.0  # definitely outside at the last sample
    m = _metrics(t, force)
    assert m["settling_time_s"] == math.inf


def test_never_reaches_90_pct_gives_inf():
    t = _time()
    m = _metrics(t, _first_order(t, 0.05, amp=200.0))  # settles at 2/3 of the step
    assert m["rise_time_s"] == math.inf
    assert m["settling_time_s"] == math.inf
    assert m["ss_mean_error_n"] == pytest.approx(100.0, rel=1e-6)


def test_metrics_for_json():
    t = _time()
    m = _metrics(t, _first_order(t, 0.05, amp=200.0))
    j = metrics_for_json(m)
    assert j["rise_time_s"] is None and j["settling_time_s"] is None
    assert j["ss_mean_error_n"] == m["ss_mean_error_n"]
    json.dumps(j, allow_nan=False)


def test_downward_step():
    t = _time()
    force = 300.0 - _first_order(t, 0.05, amp=200.0)  # 300 -> 100 N
    force[t > 1.5] = 100.0
    m = _metrics(t, force, force_step_n=100.0, initial_force_n=300.0)
    assert m["rise_time_s"] == pytest.approx(0.05 * math.log(9.0), abs=0.05 * TS)
    assert m["overshoot_pct"] == 0.0


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda t, f, u: (t, f[:-1], u), "equal lengths"),
        (lambda t, f, u: (t, f, u[:-1]), "equal lengths"),
        (lambda t, f, u: (np.concatenate([t[:10], t[9:-1]]), f, u), "strictly increasing"),
        (lambda t, f, u: (t[::-1].copy(), f, u), "strictly increasing"),
        (lambda t, f, u: (t, np.where(t > 0.5, np.nan, f), u), "non-finite"),
        (lambda t, f, u: (t, f.reshape(-1, 1), u), "1-D"),
    ],
)
def test_bad_inputs(mutate, match):
    t = _time()
    f = _first_order(t, 0.05)
    u = np.zeros_like(t)
    t2, f2, u2 = mutate(t, f, u)
    with pytest.raises(ValueError, match=match):
        step_metrics(t2, f2, u2, step_time_s=T_STEP, force_step_n=F_STEP, settle_start_s=1.0)


def test_window_too_short_raises():
    t = _time()
    f = _first_order(t, 0.05)
    u = np.zeros_like(t)
    with pytest.raises(ValueError, match="at least 2"):
        step_metrics(t, f, u, step_time_s=T_STEP, force_step_n=F_STEP, settle_start_s=t[-1])
    with pytest.raises(ValueError, match="at least 2"):
        step_metrics(t, f, u, step_time_s=T_STEP, force_step_n=F_STEP, settle_start_s=5.0)


def test_zero_step_and_window_before_step_raise():
    t = _time()
    f = _first_order(t, 0.05)
    u = np.zeros_like(t)
    with pytest.raises(ValueError, match="non-zero"):
        step_metrics(t, f, u, step_time_s=T_STEP, force_step_n=0.0, settle_start_s=1.0)
    with pytest.raises(ValueError, match="settle_start_s"):
        step_metrics(t, f, u, step_time_s=T_STEP, force_step_n=F_STEP, settle_start_s=0.05)


# --- Trace helpers --------------------------------------------------------------------------


def _trace(controller: str, *, with_diag: bool, tau: float = 0.05, scenario: str = "step300") -> Trace:
    t = _time(1.5)
    n = t.size
    force = _first_order(t, tau)
    ref = np.where(t >= T_STEP, F_STEP, 0.0)
    rng = np.random.default_rng(0)
    nan = np.full(n, np.nan)
    torque = 2.0 * (1.0 - np.exp(-np.maximum(t - T_STEP, 0.0) / tau)) + 0.05 * np.sign(np.sin(900 * t))
    return Trace(
        controller=controller,
        scenario=scenario,
        sample_time_s=TS,
        step_time_s=T_STEP,
        settle_start_s=1.0,
        force_step_n=F_STEP,
        t=t,
        force_ref=ref,
        force=force,
        force_meas=force + rng.normal(0.0, 0.5, n),
        theta=force / 1e5,
        theta_d=ref / 1e5,
        force_d=_first_order(t, tau / 2),
        torque=torque,
        s=np.exp(-t / 0.1) * np.cos(50 * t) if with_diag else nan,
        k=1.0 + 0.5 * np.tanh(t) if with_diag else nan,
        td_hat=0.3 * (1 - np.exp(-t / 0.2)) if with_diag else nan,
    )


def test_trace_metrics_matches_step_metrics():
    tr = _trace("smc", with_diag=True)
    m = trace_metrics(tr)
    ref = step_metrics(tr.t, tr.force, tr.torque, step_time_s=T_STEP, force_step_n=F_STEP,
                       settle_start_s=1.0)
    assert {k: m[k] for k in METRIC_KEYS} == ref
    assert m["rise_time_s"] == pytest.approx(0.05 * math.log(9.0), abs=0.05 * TS)


def test_trace_metrics_initial_force_from_reference():
    tr = _trace("pid", with_diag=False)
    tr.force_ref = np.where(tr.t >= T_STEP, F_STEP, 100.0)
    tr.force = 100.0 + _first_order(tr.t, 0.05, amp=200.0)
    tr.force[(tr.t > 0.5) & (tr.t < 0.52)] = 310.0  # 10 N over a 200 N step: 5 %
    assert trace_metrics(tr)["overshoot_pct"] == pytest.approx(5.0)
    tr.extra["initial_force_n"] = 0.0  # explicit value wins: 10 / 300
    assert trace_metrics(tr)["overshoot_pct"] == pytest.approx(10.0 / 3.0)


def test_write_plots_smoke(tmp_path):
    from firmware_sim.plots import write_plots

    traces = [_trace("pid", with_diag=False, tau=0.08), _trace("asmc_dob", with_diag=True)]
    # a partially-NaN diagnostic must not break anything
    traces[1].td_hat[:10] = np.nan
    out = tmp_path / "plots" / "nested"
    paths = write_plots(traces, out)
    names = [p.name for p in paths]
    assert names == ["step300_pid.png", "step300_asmc_dob.png", "step300_overlay.png"]
    for p in paths:
        assert p.parent == out
        data = p.read_bytes()
        assert len(data) > 1000
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
    # deterministic order on a second call
    assert [p.name for p in write_plots(traces, out)] == names


def test_write_plots_duplicate_names_raise(tmp_path):
    from firmware_sim.plots import write_plots

    with pytest.raises(ValueError, match="duplicate"):
        write_plots([_trace("pid", with_diag=False), _trace("pid", with_diag=True)], tmp_path)


def test_tracking_metrics_known_answer():
    # force lags force_d by a constant 2 N after the step, 5 N once: peak 5, rms from the mix
    t = _time(1.0)
    fd = np.where(t >= T_STEP, 100.0, 0.0)
    f = fd - 2.0
    f[t < T_STEP] = 0.0
    post = t >= T_STEP
    i = int(np.flatnonzero(post)[10])
    f[i] = fd[i] - 5.0
    m = tracking_metrics(t, f, fd, step_time_s=T_STEP)
    n = int(post.sum())
    assert m["tracking_peak_error_n"] == pytest.approx(5.0)
    assert m["tracking_rms_error_n"] == pytest.approx(math.sqrt(((n - 1) * 4.0 + 25.0) / n))
    with pytest.raises(ValueError, match="no sample"):
        tracking_metrics(t, f, fd, step_time_s=10.0)
