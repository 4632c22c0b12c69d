"""One closed-loop run, sampled at the controller period: plain numpy arrays."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Trace:
    """Signals of one closed-loop run, one entry per controller sample.

    ``force`` is the true contact force of the plant at the sample instant; ``force_meas`` is
    what the load cell reports. Diagnostics a controller does not have (k for PID, say) are NaN.
    """

    controller: str
    scenario: str
    sample_time_s: float
    step_time_s: float
    settle_start_s: float  # steady-state metrics are taken on t >= settle_start_s
    force_step_n: float  # final value of the set-point
    t: np.ndarray  # s
    force_ref: np.ndarray  # N, the raw set-point
    force: np.ndarray  # N, true contact force
    force_meas: np.ndarray  # N, load cell
    theta: np.ndarray  # rad, true angle past first contact
    theta_d: np.ndarray  # rad, prefiltered angle reference
    force_d: np.ndarray  # N, nominal force of theta_d: what the controller is steering to
    torque: np.ndarray  # N*m, controller output (saturated command)
    s: np.ndarray  # rad/s, sliding variable
    k: np.ndarray  # N*m, switching gain
    td_hat: np.ndarray  # N*m, disturbance estimate
    extra: dict = field(default_factory=dict)
