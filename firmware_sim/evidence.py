"""The closed-loop runs the generator asks for (``codegen.evidence.Evidence``): the reference
controllers, or the bit-exact model of a fixed-point program, in the loop with the simulated
axis (``firmware_sim.closed_loop``).

A run lasts the scenario or ``LOOP_STEPS`` samples, whichever is shorter: all of the 1.5 s
paper step at the default 1 kHz, its first 1501 samples at a higher rate, so that the runs a
drop needs cost the same at any sample rate (each golden case is one step from a recorded
state: it needs states the loop reaches, not the whole response). A run is kept per
parameter hash, scenario and controller (the float and guard cases share it; so do the fixed
golden and guard cases)."""
from __future__ import annotations

from dataclasses import replace

from codegen.params import Params
from firmware_sim.closed_loop import simulate
from firmware_sim.fixed_model import FixedModel
from firmware_sim.physics import axis_constants
from firmware_sim.references import make_controller
from firmware_sim.scenarios import build_scenario

LOOP_STEPS = 1501


def _scenario(params: Params, scenario: str):
    """The scenario, cut to ``LOOP_STEPS`` samples."""
    sc = build_scenario(scenario, params)
    ts = params["controller.sample_time_s"]
    return replace(sc, duration_s=min(sc.duration_s, (LOOP_STEPS - 1) * ts))


class ClosedLoopEvidence:
    """``codegen.evidence.Evidence`` from simulations of the nominal axis."""

    def __init__(self):
        self._runs: dict[tuple, tuple] = {}

    def _kept(self, key: tuple, run, *keep):
        """``run()``, once per key (``keep``: objects the key names by identity)."""
        if key not in self._runs:
            self._runs[key] = (run(), keep)
        return self._runs[key][0]

    def loop_samples(self, params: Params, scenario: str, name: str):
        return self._kept((params.sha256(), scenario, name, "reference"),
                          lambda: self._loop_samples(params, scenario, name))

    def _loop_samples(self, params: Params, scenario: str, name: str):
        recorded: list[tuple[dict, dict]] = []

        class Recorder:
            def __init__(self, ctrl):
                self.ctrl = ctrl

            def reset(self, *args):
                self.ctrl.reset(*args)

            def step(self, theta, omega, force_ref, force):
                recorded.append(({"theta": theta, "omega": omega, "force_ref": force_ref,
                                  "force": force}, self.ctrl.get_state()))
                return self.ctrl.step(theta, omega, force_ref, force)

        simulate(params, _scenario(params, scenario), name,
                 make=lambda n, p: Recorder(make_controller(n, p)))
        return recorded

    def reference(self, params: Params, name: str):
        return make_controller(name, params)

    def fixed_loop_samples(self, params: Params, name: str, program):
        return self._kept((params.sha256(), name, id(program)),
                          lambda: self._fixed_loop_samples(params, name, program), program)

    def _fixed_loop_samples(self, params: Params, name: str, program):
        recorded: list[tuple[dict, dict]] = []

        class Recorder(FixedModel):
            def step_raw(self, raw_inputs):
                recorded.append((dict(raw_inputs), dict(self.state)))
                return super().step_raw(raw_inputs)

        simulate(params, _scenario(params, "paper-step"), name,
                 make=lambda n, p: Recorder(program))
        return recorded

    def fixed_model(self, program):
        return FixedModel(program)

    def force_per_rad(self, params: Params) -> float:
        return axis_constants(params).force_per_rad_n


EVIDENCE = ClosedLoopEvidence()
