"""Named closed-loop scenarios: what the plant is, how it is disturbed, what is asked of it.

A scenario never changes the controller: the controller always uses the parameter file's
nominal model. It only changes the simulated plant and its environment.
"""
from __future__ import annotations

from dataclasses import dataclass

from codegen.params import Params
from firmware_sim.physics import AxisConstants, axis_constants
from firmware_sim.plant import Disturbances

SCENARIOS: dict[str, str] = {
    "paper-step": "300 N step (paper 5.1) on the nominal plant: friction, cogging ripple, "
                  "encoder quantisation, load-cell noise; flat tool surface",
    "disturbance": "paper-step plus tool-surface waviness under the moving roller, 3x torque "
                   "ripple and a torque pulse at a ply edge after settling",
    "mismatch": "paper-step on a plant that differs from the controller's model: inertia, "
                "damping, contact stiffness and friction scaled by the [mismatch] section",
}


@dataclass(frozen=True)
class Scenario:
    name: str
    summary: str
    plant: AxisConstants  # the simulated (true) axis
    disturbances: Disturbances
    force_step_n: float
    step_time_s: float
    duration_s: float
    settle_start_s: float

    def force_ref(self, t: float) -> float:
        return self.force_step_n if t >= self.step_time_s else 0.0


def build_scenario(name: str, params: Params) -> Scenario:
    if name not in SCENARIOS:
        raise ValueError(f"scenario '{name}': expected one of {', '.join(SCENARIOS)}")
    ax = axis_constants(params)
    dist = Disturbances()
    if name == "disturbance":
        d = params.section("disturbance")
        dist = Disturbances(
            waviness_amplitude_m=d["waviness_amplitude_um"] * 1e-6,
            waviness_wavelength_m=d["waviness_wavelength_mm"] * 1e-3,
            feed_speed_m_s=d["feed_speed_m_s"],
            ripple_scale=d["ripple_scale"],
            load_pulse_nm=d["load_pulse_nm"],
            load_pulse_start_s=d["load_pulse_start_s"],
            load_pulse_length_s=d["load_pulse_length_s"],
        )
    elif name == "mismatch":
        m = params.section("mismatch")
        ax = ax.scaled(inertia=m["inertia_scale"], damping=m["damping_scale"],
                       stiffness=m["stiffness_scale"], friction=m["friction_scale"])
    r = params.section("reference")
    return Scenario(
        name=name, summary=SCENARIOS[name], plant=ax, disturbances=dist,
        force_step_n=r["force_step_n"], step_time_s=r["step_time_s"],
        duration_s=r["duration_s"], settle_start_s=r["step_time_s"] + r["settle_window_s"],
    )
