"""The fixed-point design of one controller from a parameter file: the integer program (cached
per parameter hash), the smallest meaningful increments of the accumulating states, the format
table, and the simulated envelope.

The ranges come from the law's structure (``ranges``), not from simulation, so the design
costs the same at any sample rate. The simulated envelope (every state and named
intermediate over the simulated scenarios, the reference closing the loop through the
caller's ``Evidence``: codegen has no plant) is run only for a state no structural bound covers
(a law from outside the package with neither a clamp nor an integration band); the tests hold
the analysed ranges against it.
"""
from __future__ import annotations

import math

import sympy as sp

from codegen.backends.fixed.intervals import Interval
from codegen.backends.fixed.ir import FixedProgram
from codegen.backends.fixed.program import build_program, check_increments
from codegen.backends.fixed.ranges import strip_freeze
from codegen.backends.fixed.report import explain_text, precision_text
from codegen.backends.inputs import input_ranges
from codegen import controllers
from codegen.derive_control import param_values, system_for
from codegen.evidence import Evidence
from codegen.params import Params

ENVELOPE_SCENARIOS = ("paper-step", "disturbance", "mismatch")


def simulated_envelope(params: Params, name: str, evidence: Evidence) -> dict[str, Interval]:
    """The range of every state, input, intermediate and output of the SymPy step, evaluated
    on the recorded (inputs, state) of the reference in the loop on the envelope scenarios."""
    system = system_for(params, name)
    run = system.evaluator(param_values(name, params))
    lo: dict[str, float] = {}
    hi: dict[str, float] = {}

    def note(key: str, v: float) -> None:
        if isinstance(v, bool):
            return
        lo[key] = min(lo.get(key, v), v)
        hi[key] = max(hi.get(key, v), v)

    for scenario in ENVELOPE_SCENARIOS:
        for inputs, state in evidence.loop_samples(params, scenario, name):
            for k, v in run(inputs, state).items():
                note(k, float(v) if not isinstance(v, bool) else v)
    return {k: Interval(lo[k], hi[k]) for k in lo}


_CACHE: dict[tuple[str, str, int], FixedProgram] = {}


def fixed_program(params: Params, name: str, evidence: Evidence) -> FixedProgram:
    """The integer program of one controller (cached per parameter hash and controller)."""
    key = (params.sha256(), name, id(controllers.get(name)))
    if key not in _CACHE:
        system = system_for(params, name)
        _CACHE[key] = build_program(system, param_values(name, params), input_ranges(params),
                                    lambda: simulated_envelope(params, name, evidence),
                                    params["fixed.margin_pct"] / 100.0,
                                    params["fixed.coefficient_bits"])
    return _CACHE[key]


def meaningful_increments(params: Params, name: str) -> dict[str, float]:
    """Smallest per-step change of each accumulating state that the law must not lose, from
    the controller's own rule (``Controller.increments``): e.g. one encoder count of error
    integrated over one sample, the adaptation at its slowest."""
    ts = params["controller.sample_time_s"]
    q = 2.0 * math.pi / params["sensors.encoder_counts_per_rev"]
    values = param_values(name, params)
    system = system_for(params, name)
    known = {sp.Symbol(k, real=True): v
             for k, v in {**values, **system.coefficient_values(values)}.items()}
    step = {s.name: e for s, e in system.step}

    def step_coefficient(update: str, symbol: str) -> float:
        state = update[:-len("_next")] if update.endswith("_next") else update
        return float(strip_freeze(step[update], state).coeff(sp.Symbol(symbol, real=True))
                     .subs(known))

    inc = controllers.get(name).increments(values, step_coefficient, ts, q)
    states = {s.name for s in system.states}
    return {k: v for k, v in inc.items() if k in states and v > 0}


def explain(params: Params, name: str, evidence: Evidence) -> str:
    prog = fixed_program(params, name, evidence)
    text = explain_text(prog, check_increments(prog, meaningful_increments(params, name)))
    if prog.coef_bits == 16:  # the precision it costs, against the 32-bit design
        ref = fixed_program(params.replace({"fixed.coefficient_bits": 32}), name, evidence)
        text += "\n" + precision_text(prog, ref)
    return text
