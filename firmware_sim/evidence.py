"""The closed-loop runs the generator asks for (``codegen.evidence.Evidence``): the reference
controllers, or the bit-exact model of a fixed-point program, in the loop with the simulated
axis (``firmware_sim.closed_loop``).

A run lasts the scenario or ``LOOP_STEPS`` samples, whichever is shorter: all of the 1.5 s
paper step at the default 1 kHz, its first 1501 samples at a higher rate, so that the runs a
drop needs cost the same at any sample rate (each golden case is one step from a recorded
state: it needs states the loop reaches, not the whole response). A run is kept per
parameter hash, scenario and controller: the golden and guard cases of the float and the
fixed drops share it."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from codegen import controllers
from codegen.params import Params
from firmware_sim.closed_loop import simulate
from firmware_sim.fixed_model import FixedModel, to_raw
from firmware_sim.physics import axis_constants
from firmware_sim.references import make_controller
from firmware_sim.scenarios import build_scenario

LOOP_STEPS = 1501


def loop_scenario(params: Params, scenario: str):
    """The scenario, cut to ``LOOP_STEPS`` samples."""
    sc = build_scenario(scenario, params)
    ts = params["controller.sample_time_s"]
    return replace(sc, duration_s=min(sc.duration_s, (LOOP_STEPS - 1) * ts))


class ClosedLoopEvidence:
    """``codegen.evidence.Evidence`` from simulations of the nominal axis."""

    def __init__(self):
        self._runs: dict[tuple[str, str, str, int], list] = {}
        self._raw: dict[tuple[str, str, int], tuple] = {}

    def loop_samples(self, params: Params, scenario: str, name: str):
        key = (params.sha256(), scenario, name, id(controllers.get(name)))
        if key not in self._runs:
            if len(self._runs) >= 64:
                self._runs.clear()
                self._raw.clear()
            self._runs[key] = self._loop_samples(params, scenario, name)
        return self._runs[key]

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

        simulate(params, loop_scenario(params, scenario), name,
                 make=lambda n, p: Recorder(make_controller(n, p)))
        return recorded

    def reference(self, params: Params, name: str):
        return make_controller(name, params)

    def fixed_loop_samples(self, params: Params, name: str, program):
        """The reference's samples of the paper-step loop (``loop_samples``) as raw values
        of ``program``: every input and state rounded to its field's format, as the step's
        caller would convert them. The reference steps ten times faster than the bit-exact
        model, and a golden case only needs a state the loop reaches; its expected values
        are the model's (``codegen.vectors.fixed_golden_cases``)."""
        key = (params.sha256(), name, id(program))
        hit = self._raw.get(key)
        if hit is None or hit[0] is not program:
            ins = [(i["name"], i["frac"]) for i in program.inputs]
            sts = [(s["name"], s["frac"]) for s in program.states]
            hit = self._raw[key] = (program, _RawSamples(
                self.loop_samples(params, "paper-step", name), ins, sts))
        return hit[1]

    def fixed_model(self, program):
        return FixedModel(program)

    def force_per_rad(self, params: Params) -> float:
        return axis_constants(params).force_per_rad_n


class _RawSamples(Sequence):
    """The samples of a run as raw values of a program's formats, each converted when first
    read (the golden cases read every fifth, the guard cases one from the middle)."""

    def __init__(self, samples, ins, sts, indices: range | None = None):
        self._samples, self._ins, self._sts = samples, ins, sts
        self._indices = range(len(samples)) if indices is None else indices
        self._memo: dict[int, tuple[dict, dict]] = {}

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, i):
        if isinstance(i, slice):
            view = _RawSamples(self._samples, self._ins, self._sts, self._indices[i])
            view._memo = self._memo  # the same run: share what was converted
            return view
        k = self._indices[i]
        hit = self._memo.get(k)
        if hit is None:
            inputs, state = self._samples[k]
            hit = self._memo[k] = ({n: to_raw(inputs[n], f) for n, f in self._ins},
                                   {n: to_raw(state[n], f) for n, f in self._sts})
        return hit


EVIDENCE = ClosedLoopEvidence()
