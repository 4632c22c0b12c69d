"""What the drive measures: encoder angle, estimated speed, load-cell force.

- theta_meas = q * round(theta / q), q = 2 pi / counts_per_rev (Python's round: half to even).
- omega_est: backward difference of successive theta_meas over the sample time Ts, then a
  first-order low-pass of time constant tau discretised exactly for a piecewise-constant input:
  y[k] = alpha y[k-1] + (1 - alpha) u[k], alpha = exp(-Ts / tau); tau == 0 means no filter.
- force_meas = force + N(0, sigma^2), sigma = load_cell_noise_n * noise_scale, drawn from
  numpy.random.default_rng(seed) in blocks: the same seed gives the same sequence.
"""
from __future__ import annotations

import math

import numpy as np

_BLOCK = 4096


class Sensors:
    def __init__(self, encoder_counts_per_rev: int, velocity_filter_tau_s: float,
                 load_cell_noise_n: float, sample_time_s: float, seed: int,
                 noise_scale: float = 1.0) -> None:
        if int(encoder_counts_per_rev) < 1:
            raise ValueError("encoder_counts_per_rev must be >= 1")
        if not sample_time_s > 0.0:
            raise ValueError("sample_time_s must be > 0")
        if velocity_filter_tau_s < 0.0:
            raise ValueError("velocity_filter_tau_s must be >= 0")
        self.counts_per_rev = int(encoder_counts_per_rev)
        self.q = 2.0 * math.pi / self.counts_per_rev  # rad per count
        self.tau = float(velocity_filter_tau_s)
        self.ts = float(sample_time_s)
        self.alpha = math.exp(-self.ts / self.tau) if self.tau > 0.0 else 0.0
        self.sigma = float(load_cell_noise_n) * float(noise_scale)
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)
        self._noise: list[float] = []
        self._next = 0
        self._prev_theta = 0.0
        self._omega = 0.0

    @classmethod
    def from_params(cls, params, noise_scale: float = 1.0) -> "Sensors":
        s = params.section("sensors")
        return cls(
            encoder_counts_per_rev=s["encoder_counts_per_rev"],
            velocity_filter_tau_s=s["velocity_filter_tau_s"],
            load_cell_noise_n=s["load_cell_noise_n"],
            sample_time_s=params["controller.sample_time_s"],
            seed=s["noise_seed"],
            noise_scale=noise_scale,
        )

    def quantise(self, theta: float) -> float:
        """The encoder reading of angle theta (rad), a whole number of counts."""
        return round(theta / self.q) * self.q

    def reset(self, theta: float) -> None:
        """Start the velocity estimator at rest at this angle (the noise sequence goes on)."""
        self._prev_theta = self.quantise(theta)
        self._omega = 0.0

    def _gauss(self) -> float:
        if self._next >= len(self._noise):
            self._noise = self._rng.standard_normal(_BLOCK).tolist()
            self._next = 0
        x = self._noise[self._next]
        self._next += 1
        return x

    def measure(self, theta: float, force: float) -> tuple[float, float, float]:
        """One sample: (theta_meas rad, omega_est rad/s, force_meas N)."""
        th = round(theta / self.q) * self.q
        raw = (th - self._prev_theta) / self.ts
        self._prev_theta = th
        a = self.alpha
        self._omega = a * self._omega + (1.0 - a) * raw
        f = force + self.sigma * self._gauss() if self.sigma != 0.0 else float(force)
        return th, self._omega, f
