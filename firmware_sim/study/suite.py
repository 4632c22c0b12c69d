"""The study's scenarios and suites: what each scenario is, for the controller and for the plant.

A :class:`StudyScenario` keeps the controller's nominal parameters (``controller``: what the
controller is generated from, and the loop's sample time) apart from the true plant's
(``plant``: overrides on top of the nominal parameters, and ``scales`` of
``AxisConstants.scaled``). Every scenario states the load-cell trim explicitly, so that the
default of the parameter file does not matter. :func:`build` turns one into the nominal
parameters and the :class:`~firmware_sim.scenarios.Scenario` of the true plant for one seed
(the seed draws the load-cell noise and the phases of the waviness and the eccentricity).

A :class:`Suite` is scenarios x bandwidths x seeds: ``paper`` (the full study) and ``ci``
(every scenario at one bandwidth and two seeds).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Mapping

import numpy as np

from codegen.params import Params
from firmware_sim.physics import axis_constants
from firmware_sim.plant import Disturbances
from firmware_sim.scenarios import Scenario, disturbance_events, process_disturbances

Items = tuple[tuple[str, float], ...]

# the paper's declared uncertainty (issue 12): A +30 %, B +40 %, K_t -10 %, K_c +-20 %
UNCERTAIN = (("inertia", 1.3), ("damping", 1.4), ("torque_constant", 0.9))
# process disturbances under the roller (values: docs/study.md#scenarios)
SURFACE = (("process.tow_step_height_um", 25.0), ("process.eccentricity_um", 10.0),
           ("process.stiffness_change", -0.1), ("disturbance.waviness_amplitude_um", 10.0))
# an industrial PC (the paper's IPC-610 with PCI I/O cards): 4 ms, one sample late, 12-bit D/A
IPC_SAMPLE_S = 0.004
IPC_PLANT = (("drive.command_delay_samples", 1), ("drive.torque_quantum_nm", 16.0 / 4096))
# a raw set-point jump: the prefilter opened to 1000 rad/s
RAW_STEP = (("controller.prefilter_bandwidth_rad_s", 1000.0),)


@dataclass(frozen=True)
class StudyScenario:
    name: str
    description: str
    trim: int  # the load-cell trim, stated for every scenario
    controller: Items = ()  # nominal parameters the controller is generated from (and Ts)
    plant: Items = ()  # the true plant's parameters, over the nominal ones
    scales: Items = ()  # AxisConstants.scaled multipliers of the true plant
    waviness: bool = False  # the tool's waviness of [disturbance] under the roller
    duration_s: float | None = None  # default reference.duration_s


SCENARIOS: tuple[StudyScenario, ...] = (
    StudyScenario("paper-step", "the paper's 300 N step on the nominal plant (trim off)", 0),
    StudyScenario("paper-uncertain-soft",
                  "the paper's step with the declared uncertainty: A +30 %, B +40 %, K_t -10 %, "
                  "K_c -20 % (trim off, the paper's law)", 0,
                  scales=UNCERTAIN + (("stiffness", 0.8),)),
    StudyScenario("paper-uncertain-stiff",
                  "the paper's step with the declared uncertainty: A +30 %, B +40 %, K_t -10 %, "
                  "K_c +20 % (trim off)", 0,
                  scales=UNCERTAIN + (("stiffness", 1.2),)),
    StudyScenario("paper-uncertain-trim",
                  "the declared uncertainty with K_c -20 %, the load-cell trim on", 1,
                  scales=UNCERTAIN + (("stiffness", 0.8),)),
    StudyScenario("guide-friction",
                  "Karnopp guide friction with stiction and Stribeck curve, its normal force "
                  "from the gib preload and the roller force's moment, ball-screw preload drag "
                  "(trim off)", 0, plant=(("guide.model", 1),)),
    StudyScenario("surface-elastomer",
                  "process disturbances, elastomer roller 2e5 N/m: tow overlaps and gaps of "
                  "25 um every 30 mm at 0.1 m/s, waviness +-10 um, roller eccentricity 10 um, "
                  "contact stiffness -10 % during the run (trim on)", 1,
                  controller=(("contact.stiffness_n_per_m", 2e5),), plant=SURFACE,
                  waviness=True, duration_s=2.0),
    StudyScenario("surface-hard",
                  "the same process disturbances under a hard roller, 2e6 N/m (trim on)", 1,
                  controller=(("contact.stiffness_n_per_m", 2e6),), plant=SURFACE,
                  waviness=True, duration_s=2.0),
    StudyScenario("ipc-timing",
                  "industrial-PC timing: 4 ms sample time, one sample of command delay, 12-bit "
                  "torque D/A (0.0039 N*m) (trim off)", 0,
                  controller=(("controller.sample_time_s", IPC_SAMPLE_S),), plant=IPC_PLANT),
    StudyScenario("raw-step",
                  "a raw 300 N set-point jump (prefilter at 1000 rad/s) on the nominal plant "
                  "(trim off)", 0, controller=RAW_STEP),
    StudyScenario("raw-step-trim",
                  "the raw 300 N set-point jump with the load-cell trim on (the default drop's "
                  "law)", 1, controller=RAW_STEP),
)


@dataclass(frozen=True)
class Suite:
    name: str
    scenarios: tuple[StudyScenario, ...]
    lambdas: tuple[float, ...]
    seeds: int


SUITES: dict[str, Suite] = {
    "paper": Suite("paper", SCENARIOS, (10.0, 20.0, 40.0), 10),
    "ci": Suite("ci", SCENARIOS, (20.0,), 2),
}


def suite(name: str, lambdas: tuple[float, ...] | None = None, seeds: int | None = None,
          scenarios: tuple[str, ...] | None = None) -> Suite:
    """A suite by name, with its bandwidths, seed count or scenarios replaced when given."""
    if name not in SUITES:
        raise ValueError(f"suite '{name}': expected one of {', '.join(SUITES)}")
    s = SUITES[name]
    if scenarios is not None:
        known = {sc.name: sc for sc in s.scenarios}
        bad = [n for n in scenarios if n not in known]
        if bad:
            raise ValueError(f"scenario '{bad[0]}': expected one of {', '.join(known)}")
        s = replace(s, scenarios=tuple(known[n] for n in scenarios))
    if lambdas is not None:
        if not lambdas or not all(math.isfinite(x) and x > 0 for x in lambdas):
            raise ValueError(f"lambdas {lambdas!r}: expected positive numbers")
        s = replace(s, lambdas=tuple(float(x) for x in lambdas))
    if seeds is not None:
        if seeds < 1:
            raise ValueError(f"seeds {seeds}: expected >= 1")
        s = replace(s, seeds=int(seeds))
    return s


def nominal_params(sc: StudyScenario, base: Params) -> Params:
    """The controller's nominal parameters of a scenario (before the tuning protocol sets the
    bandwidth and the switching gain): the base file with the scenario's controller items and
    its trim."""
    return base.replace({**dict(sc.controller), "trim.enabled": sc.trim})


def true_params(sc: StudyScenario, nominal: Params) -> Params:
    """The true plant's parameters: the nominal ones with the scenario's plant items."""
    return nominal.replace(dict(sc.plant)) if sc.plant else nominal


def phases(seed: int) -> tuple[float, float]:
    """The phases (rad) of the waviness and the roller's eccentricity at t = 0 for a seed: a
    machine starts a course wherever the tool and the roller happen to be."""
    u = np.random.default_rng([int(seed), 12]).random(2)
    return float(2 * math.pi * u[0]), float(2 * math.pi * u[1])


def build(sc: StudyScenario, nominal: Params, seed: int) -> Scenario:
    """The true-plant :class:`Scenario` of a study scenario for one seed."""
    true = true_params(sc, nominal)
    ax = axis_constants(true).scaled(**dict(sc.scales)) if sc.scales else axis_constants(true)
    d = true.section("disturbance")
    wav_ph, ecc_ph = phases(seed)
    dist = Disturbances(
        waviness_amplitude_m=d["waviness_amplitude_um"] * 1e-6 if sc.waviness else 0.0,
        waviness_wavelength_m=d["waviness_wavelength_mm"] * 1e-3,
        waviness_phase_rad=wav_ph, eccentricity_phase_rad=ecc_ph)
    dist = process_disturbances(true, dist)
    r = nominal.section("reference")
    duration = r["duration_s"] if sc.duration_s is None else sc.duration_s
    drive = true.section("drive")
    return Scenario(
        name=sc.name, summary=sc.description, plant=ax, disturbances=dist,
        force_step_n=r["force_step_n"], step_time_s=r["step_time_s"], duration_s=duration,
        settle_start_s=r["step_time_s"] + r["settle_window_s"],
        command_delay_samples=drive["command_delay_samples"],
        torque_quantum_nm=drive["torque_quantum_nm"],
        events=disturbance_events(dist, duration))


def describe(sc: StudyScenario) -> Mapping[str, object]:
    """The scenario's definition as plain data (for the JSON)."""
    return {"trim": sc.trim, "controller": dict(sc.controller), "plant": dict(sc.plant),
            "scales": dict(sc.scales), "waviness": sc.waviness}
