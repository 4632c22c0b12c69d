"""Step-response metrics of one closed-loop run (force step scenario).

All metrics are computed from arrays sampled at the controller period. Let ``t0`` be
``step_time_s``, ``F*`` be ``force_step_n`` (the final value of the *raw* step set-point),
``F0`` be ``initial_force_n`` and ``dF = F* - F0`` the step size (must be non-zero).
The *post-step samples* are those with ``t >= t0``; the *steady-state window* is the
samples with ``t >= settle_start_s`` (the same fixed window for every controller;
``settle_start_s >= step_time_s`` is required).

- **force error** ``e(t) = F* - force(t)`` for ``t >= t0``. It is taken against the raw step
  set-point, not the prefiltered reference: the controllers are compared against what the
  operator asked for.
- **ss_rms_error_n** (N): RMS of ``e`` over the steady-state window,
  ``sqrt(mean(e^2))``.
- **ss_peak_error_n** (N): ``max |e|`` over the steady-state window.
- **ss_mean_error_n** (N): mean of ``e`` over the steady-state window (signed static
  offset; positive means the force stays below the set-point).
- **overshoot_pct** (%): ``max(0, max(force) - F*) / (F* - F0) * 100`` over the post-step
  samples. For a downward step (``dF < 0``) the overshoot is measured in the direction of the
  step, i.e. ``max(0, F* - min(force)) / |dF| * 100``.
- **settling_time_s** (s): time from ``t0`` until ``|e|`` stays within 2 % of the step size
  ``|dF|`` for the rest of the run: ``t[i + 1] - t0`` where ``i`` is the last post-step sample
  index with ``|e| > 0.02 |dF|`` (the last sample outside the band, + 1 sample); ``0.0`` if
  ``|e|`` is inside the band at every post-step sample; ``float('inf')`` if it is still
  outside at the last sample.
- **rise_time_s** (s): time between the first crossing of 10 % and the first crossing of
  90 % of the step, i.e. of the levels ``F0 + 0.1 dF`` and ``F0 + 0.9 dF``, over the
  post-step samples. Crossing instants are linearly interpolated between the two samples
  that bracket the level (a level already reached at the first post-step sample is crossed
  at that sample's time). ``float('inf')`` if 90 % is never reached.
- **iae_n_s** (N*s): integral of ``|e| dt`` over the post-step samples, from the first sample
  at or after ``t0`` to the last sample (trapezoid rule).
- **chattering_tv_per_s** (N*m/s): total variation ``sum |u[k+1] - u[k]|`` of the torque
  command ``u`` over the steady-state window divided by the window duration (time of the last
  window sample minus time of the first window sample).

``settling_time_s`` and ``rise_time_s`` may be ``float('inf')``. ``json.dumps`` would write
that as the non-standard token ``Infinity``; JSON writers must handle it, e.g. with
:func:`metrics_for_json`, which maps non-finite values to ``None`` (JSON ``null``).

Inputs are validated: ``t``, ``force`` and ``torque`` must be 1-D, of equal length, finite,
``t`` strictly increasing, at least 2 samples in the steady-state window; otherwise
:class:`ValueError` is raised.
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from .trace import Trace

METRIC_KEYS = (
    "ss_rms_error_n",
    "ss_peak_error_n",
    "ss_mean_error_n",
    "overshoot_pct",
    "settling_time_s",
    "rise_time_s",
    "iae_n_s",
    "chattering_tv_per_s",
)

SETTLING_BAND = 0.02
RISE_LOW = 0.10
RISE_HIGH = 0.90


def _as_1d(name: str, x) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values (NaN or inf)")
    return a


def _first_crossing_time(t: np.ndarray, p: np.ndarray, level: float) -> float:
    """First time the normalised progress ``p`` reaches ``level`` (linear interpolation)."""
    above = p >= level
    if not above.any():
        return math.inf
    i = int(np.argmax(above))
    if i == 0:
        return float(t[0])
    p0, p1 = p[i - 1], p[i]
    frac = (level - p0) / (p1 - p0)  # p0 < level <= p1, so p1 > p0
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


def _trapezoid(y: np.ndarray, x: np.ndarray) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))


def step_metrics(
    t,
    force,
    torque,
    *,
    step_time_s: float,
    force_step_n: float,
    settle_start_s: float,
    initial_force_n: float = 0.0,
) -> dict[str, float]:
    """Metrics of a force step response; see the module docstring for the definitions.

    Returns a dict with exactly the keys of :data:`METRIC_KEYS`, in that order.
    """
    t = _as_1d("t", t)
    force = _as_1d("force", force)
    torque = _as_1d("torque", torque)
    if not (len(t) == len(force) == len(torque)):
        raise ValueError(
            f"t, force and torque must have equal lengths, got {len(t)}, {len(force)}, {len(torque)}"
        )
    if len(t) < 2:
        raise ValueError(f"need at least 2 samples, got {len(t)}")
    dt = np.diff(t)
    if not np.all(dt > 0):
        k = int(np.argmax(dt <= 0))
        raise ValueError(f"t must be strictly increasing (t[{k}]={t[k]!r} >= t[{k + 1}]={t[k + 1]!r})")
    for name, v in (("step_time_s", step_time_s), ("force_step_n", force_step_n),
                    ("settle_start_s", settle_start_s), ("initial_force_n", initial_force_n)):
        if not math.isfinite(float(v)):
            raise ValueError(f"{name} must be finite, got {v!r}")
    step_time_s = float(step_time_s)
    settle_start_s = float(settle_start_s)
    force_step_n = float(force_step_n)
    initial_force_n = float(initial_force_n)
    step = force_step_n - initial_force_n
    if step == 0.0:
        raise ValueError("step size force_step_n - initial_force_n must be non-zero")
    if settle_start_s < step_time_s:
        raise ValueError(
            f"settle_start_s ({settle_start_s}) must not be before step_time_s ({step_time_s})"
        )

    post = t >= step_time_s
    win = t >= settle_start_s
    n_win = int(np.count_nonzero(win))
    if n_win < 2:
        raise ValueError(
            f"steady-state window t >= {settle_start_s} s holds {n_win} sample(s); need at least 2 "
            f"(t spans [{t[0]}, {t[-1]}] s)"
        )

    tp = t[post]
    fp = force[post]
    ep = force_step_n - fp
    abs_ep = np.abs(ep)
    step_abs = abs(step)

    # steady-state window
    e_w = force_step_n - force[win]
    ss_rms = float(np.sqrt(np.mean(e_w * e_w)))
    ss_peak = float(np.max(np.abs(e_w)))
    ss_mean = float(np.mean(e_w))

    # overshoot in the direction of the step
    direction = 1.0 if step > 0 else -1.0
    overshoot = float(max(0.0, float(np.max(direction * (fp - force_step_n)))) / step_abs * 100.0)

    # settling time (2 % band)
    outside = abs_ep > SETTLING_BAND * step_abs
    if not outside.any():
        settling = 0.0
    elif outside[-1]:
        settling = math.inf
    else:
        i_last = len(outside) - 1 - int(np.argmax(outside[::-1]))
        settling = float(tp[i_last + 1] - step_time_s)

    # rise time 10 % -> 90 %
    progress = (fp - initial_force_n) / step
    t_hi = _first_crossing_time(tp, progress, RISE_HIGH)
    if math.isinf(t_hi):
        rise = math.inf
    else:
        t_lo = _first_crossing_time(tp, progress, RISE_LOW)
        rise = float(t_hi - t_lo)

    iae = _trapezoid(abs_ep, tp) if len(tp) >= 2 else 0.0

    tw = t[win]
    tv = float(np.sum(np.abs(np.diff(torque[win]))))
    chattering = tv / float(tw[-1] - tw[0])

    out = {
        "ss_rms_error_n": ss_rms,
        "ss_peak_error_n": ss_peak,
        "ss_mean_error_n": ss_mean,
        "overshoot_pct": overshoot,
        "settling_time_s": settling,
        "rise_time_s": rise,
        "iae_n_s": iae,
        "chattering_tv_per_s": chattering,
    }
    assert tuple(out) == METRIC_KEYS
    return out


def trace_initial_force(trace: Trace) -> float:
    """Force before the step for :func:`trace_metrics`.

    ``trace.extra["initial_force_n"]`` if present; otherwise the raw set-point
    ``force_ref`` at the last sample before ``step_time_s``; otherwise 0.0.
    """
    if "initial_force_n" in trace.extra:
        return float(trace.extra["initial_force_n"])
    t = np.asarray(trace.t, dtype=float)
    ref = np.asarray(trace.force_ref, dtype=float)
    pre = np.flatnonzero(t < trace.step_time_s)
    if pre.size and pre[-1] < ref.size and math.isfinite(float(ref[pre[-1]])):
        return float(ref[pre[-1]])
    return 0.0


TRACKING_KEYS = ("tracking_peak_error_n", "tracking_rms_error_n")


def tracking_metrics(t, force, force_d, *, step_time_s: float) -> dict[str, float]:
    """Error against the prefiltered reference ``force_d`` over the post-step samples.

    - **tracking_peak_error_n** (N): ``max |force_d - force|`` for ``t >= t0``;
    - **tracking_rms_error_n** (N): RMS of ``force_d - force`` for ``t >= t0``.

    ``force_d`` is the force the controller is steering to (the nominal contact model applied
    to theta_d), so these show how closely each controller follows the shared reference
    trajectory during the transient, which the step metrics against the raw set-point cannot
    separate from the prefilter's own rise.
    """
    t = _as_1d("t", t)
    err = _as_1d("force_d", force_d) - _as_1d("force", force)
    if not len(t) == len(err):
        raise ValueError(f"t and force_d must have equal lengths, got {len(t)}, {len(err)}")
    post = t >= float(step_time_s)
    if not post.any():
        raise ValueError(f"no sample at or after step_time_s = {step_time_s}")
    e = err[post]
    return {"tracking_peak_error_n": float(np.max(np.abs(e))),
            "tracking_rms_error_n": float(np.sqrt(np.mean(e * e)))}


def trace_metrics(trace: Trace) -> dict[str, float]:
    """:func:`step_metrics` and :func:`tracking_metrics` on a :class:`Trace` (true force,
    torque command). The initial force is :func:`trace_initial_force` of the trace.
    """
    return {**_trace_step_metrics(trace),
            **tracking_metrics(trace.t, trace.force, trace.force_d, step_time_s=trace.step_time_s)}


def _trace_step_metrics(trace: Trace) -> dict[str, float]:
    return step_metrics(
        trace.t,
        trace.force,
        trace.torque,
        step_time_s=trace.step_time_s,
        force_step_n=trace.force_step_n,
        settle_start_s=trace.settle_start_s,
        initial_force_n=trace_initial_force(trace),
    )


def metrics_for_json(metrics: Mapping[str, float]) -> dict[str, float | None]:
    """Copy of ``metrics`` with non-finite values (inf, NaN) replaced by ``None``."""
    return {k: (float(v) if math.isfinite(float(v)) else None) for k, v in metrics.items()}
