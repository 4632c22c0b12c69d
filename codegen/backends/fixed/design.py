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

import functools
import math
from typing import Callable, Mapping

import sympy as sp

from codegen.backends.fixed.intervals import Interval
from codegen.backends.fixed.ir import FixedProgram
from codegen.backends.fixed.program import build_program, check_increments
from codegen.backends.fixed.ranges import state_ranges, strip_freeze
from codegen.backends.fixed.report import explain_text, precision_text
from codegen.backends.inputs import input_ranges
from codegen import controllers
from codegen.derive_control import param_values, system_for
from codegen.discrete import DiscreteSystem
from codegen.evidence import Evidence
from codegen.params import Params
from codegen.tuning import Box, box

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


def box_state_ranges(system: DiscreteSystem, b: Box, input_ranges: Mapping[str, Interval],
                     envelope: Callable[[], Mapping[str, Interval]] | None
                     ) -> dict[str, tuple[Interval, str]]:
    """The states' ranges over the box of commissioning ranges: the hull over points of the
    tuned parameters a linear block's update holds (the corners and a grid between them), at
    each of them the block's matrix at that point and every parameter and coefficient as its
    interval over the rest of the box (clamps, the inputs of every block); at the nominal
    values when nothing is tuned."""
    names = [*b.law, *(s.name for s, _ in system.coefficients)]
    blocks = {law.signal.name for law in system.continuous.states if law.block}
    step = dict((s.name, e) for s, e in system.step)
    in_blocks = set().union(*(b.resolve(step[f"{m}_next"]).free_symbols for m in blocks))
    out: dict[str, tuple[Interval, str]] = {}
    for point in b.grid(sorted(in_blocks & {t.symbol for t in b.tunables}, key=str)):
        fixed = {t.symbol: point[t.field] for t in b.tunables if t.symbol in in_blocks}
        spans = {k: b.span(sp.Symbol(k, real=True), fixed) for k in names}
        for k, (iv, source) in state_ranges(system, b.at(point), input_ranges, envelope,
                                            spans).items():
            out[k] = (iv.hull(out[k][0]), source) if k in out else (iv, source)
    return out


def fixed_program(params: Params, name: str, evidence: Evidence) -> FixedProgram:
    """The integer program of one controller (cached per parameter hash and controller): its
    formats hold every parameter set of the box of commissioning ranges ([tuning])."""
    key = (params.sha256(), name, id(controllers.get(name)))
    if key not in _CACHE:
        system = system_for(params, name)
        b = box(params, name, system)
        # run only for a state no structural bound covers, once
        envelope = functools.cache(lambda: simulated_envelope(params, name, evidence))
        _CACHE[key] = build_program(system, param_values(name, params), input_ranges(params),
                                    envelope, params["fixed.margin_pct"] / 100.0,
                                    params["fixed.coefficient_bits"],
                                    span=b.span if b.tunables else None,
                                    ranges=box_state_ranges(system, b, input_ranges(params),
                                                            envelope))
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
