"""Golden test vectors for a drop: cases of one step, computed by the Python reference.

Each case is independent: the state before the step, the inputs, and the reference's outputs,
status and next state. Replaying a case loads the state, steps once and compares, so float32
rounding never accumulates across cases (the per-step bound of the float32 drop).

Cases come from two sources: samples of the ``paper-step`` closed loop (the reference in the
loop with the simulated plant; its first 1501 samples, all of it at 1 kHz; rounded to the
program's formats for a fixed drop, whose expected values are the bit-exact model's) and
random states and inputs, a quarter of them far enough off to saturate the torque.

The guard cases (:func:`guard_cases`, :func:`fixed_guard_cases`) are built around one closed-loop
sample so that each trips one guard: every input NaN, +inf and -inf (float), below and above
its declared range, at the type's extremes, -0.0 (float: the exact slow path, in range), an
encoder jump either way, a stuck load cell, a non-finite state (float: what the result test
catches). Their expected outputs and status are what the reference (or the bit-exact model)
computes, and the self-test compares the status bit for bit, so a build that lost a guard
(``-ffast-math`` deleting a NaN test, say) fails its own self-test.

A switching law is discontinuous where a switching quantity crosses its threshold (sgn(s),
|u| against the torque limit, k against eta, |s| against eps). A case whose switching quantity
lies within rounding distance of its threshold has two right answers; it is left out for the
numeric type concerned. "Rounding distance" is ``64 * unit roundoff`` of the type times the
magnitude of the terms that make up the quantity (the sum of their absolute values), found from
the SymPy discrete system, so nothing here restates the control law.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import sympy as sp

from codegen.derive_control import param_values, system_for
from codegen.discrete import DiscreteSystem, _compile
from codegen.evidence import Evidence
from codegen.params import Params

SWITCH_MARGIN_ULPS = 64.0
_CHECKS: dict[tuple, tuple[DiscreteSystem, "AmbiguityCheck"]] = {}
INPUT_ORDER = ("theta", "omega", "force_ref", "force")  # the input struct's field order


@dataclass
class Case:
    inputs: dict[str, float]
    state: dict[str, float]
    outputs: dict[str, float]
    status: int
    next_state: dict[str, float]
    source: str  # "closed-loop", "random" or "guard"
    label: str = ""  # what a guard case trips


def _magnitude(expr: sp.Basic) -> sp.Expr:
    """The sum of the absolute values of the terms of ``expr`` (an upper bound of |expr|
    and the scale of its rounding error)."""
    if isinstance(expr, sp.Symbol):
        return sp.Symbol(f"M_{expr.name}", nonnegative=True)
    if expr.is_Number:
        return sp.Abs(expr)
    if expr.is_Add or expr.is_Mul:
        parts = [_magnitude(a) for a in expr.args]
        return sp.Add(*parts) if expr.is_Add else sp.Mul(*parts)
    if isinstance(expr, sp.sign):
        return sp.S.One
    if isinstance(expr, sp.Abs):
        return _magnitude(expr.args[0])
    # Max unevaluated: it is only ever evaluated at numbers, where dropping a dominated
    # argument (SymPy's costly search for them) changes nothing
    if isinstance(expr, (sp.Min, sp.Max)):
        return sp.Max(*[_magnitude(a) for a in expr.args], evaluate=False)
    if isinstance(expr, sp.Piecewise):
        return sp.Max(*[_magnitude(e) for e, _ in expr.args], evaluate=False)
    if isinstance(expr, sp.Pow) and expr.exp.is_Integer and expr.exp > 0:
        return _magnitude(expr.base) ** expr.exp
    if isinstance(expr, sp.logic.boolalg.Boolean):
        return sp.S.Zero
    raise ValueError(f"no magnitude rule for {expr}")


def _switches(system: DiscreteSystem) -> list[sp.Expr]:
    """The quantities whose sign decides a branch: arguments of sgn, lhs - rhs of comparisons."""
    found: list[sp.Expr] = []
    for _, expr in system.step:
        for node in sp.preorder_traversal(expr):
            if isinstance(node, sp.sign):
                found.append(node.args[0])
            elif isinstance(node, sp.core.relational.Relational):
                found.append(node.lhs - node.rhs)
    unique: list[sp.Expr] = []
    for f in found:
        if f not in unique:
            unique.append(f)
    return unique


def ambiguity_check(system: DiscreteSystem, values: dict[str, float]) -> "AmbiguityCheck":
    """The :class:`AmbiguityCheck` of a system at these values (kept: the golden and the
    guard cases of a drop ask for the same one)."""
    key = (id(system), tuple(sorted(values.items())))
    hit = _CHECKS.get(key)
    if hit is None or hit[0] is not system:
        if len(_CHECKS) >= 64:
            _CHECKS.clear()
        hit = _CHECKS[key] = (system, AmbiguityCheck(system, values))
    return hit[1]


class AmbiguityCheck:
    """Tells whether a (state, inputs) case is within rounding distance of a switch."""

    def __init__(self, system: DiscreteSystem, values: dict[str, float]):
        known = {**values, **system.coefficient_values(values)}
        self._known = {f"M_{k}": abs(v) for k, v in known.items()}
        self._step = _compile(system.step, known)
        mags = [(sp.Symbol(f"M_{sym.name}"), _magnitude(e)) for sym, e in system.step]
        self._mag = _compile(mags, self._known)
        sw = _switches(system)
        self._sw = _compile([(sp.Symbol(f"sw{i}"), f) for i, f in enumerate(sw)], known)
        self._swmag = _compile([(sp.Symbol(f"swm{i}"), _magnitude(f)) for i, f in enumerate(sw)],
                               self._known)
        self.count = len(sw)

    def margin(self, inputs: dict[str, float], state: dict[str, float]) -> float:
        """min over switches of |quantity| / magnitude (inf when there is no switch)."""
        env = self._step(inputs, state)
        menv = self._mag({f"M_{k}": abs(float(v)) for k, v in {**inputs, **state}.items()}, {})
        sw = self._sw(env, {})
        swm = self._swmag(menv, {})
        worst = math.inf
        for i in range(self.count):
            q, mag = float(sw[f"sw{i}"]), float(swm[f"swm{i}"])
            if q == 0.0:  # an exact cancellation (s = 0 after a reset, k = eta): the same in
                continue  # every type, since both sides round alike
            worst = min(worst, abs(q) / mag if mag > 0 else math.inf)
        return worst


def _supervisor_state(rng, theta, force):
    """Fault-supervisor states: mostly consistent with the inputs, sometimes an encoder jump or
    an unchanged load-cell reading with the axis moved; a force-deviation count of none, some
    or many samples (1e6: the most any parameter file allows, so above the threshold)."""
    jump = rng.random() < 0.1
    stuck = rng.random() < 0.1
    return {"th_prev": theta + (rng.choice([-1.0, 1.0]) * 0.5 if jump else rng.normal(0, 0.01)),
            "f_prev": force if stuck else force + rng.normal(0, 1.0),
            "anchor": theta + (rng.choice([-0.1, 0.1]) if rng.random() < 0.5 else rng.normal(0, 0.005)),
            "dev_count": float(rng.choice([0.0, float(rng.integers(0, 1000)), 1e6]))}


def random_case(rng: np.random.Generator, force_per_rad: float) -> tuple[dict, dict]:
    """Inputs and a state near the tracking regime, or (a quarter of them) far enough off that
    the torque saturates. The state holds every controller's states; pick by name."""
    far = rng.random() < 0.25
    spread = 1.0 if far else 0.002
    theta = rng.uniform(-0.2, 600.0 / force_per_rad)
    omega = rng.normal(0.0, 2.0)
    inputs = {"theta": theta, "omega": omega, "force_ref": rng.uniform(0.0, 600.0),
              "force": rng.uniform(0.0, 600.0)}
    state = {"pf_pos": theta + rng.normal(0.0, spread),
             "pf_vel": omega + rng.normal(0.0, 10.0 * spread), "pf_acc": rng.normal(0.0, 5.0),
             "ie": rng.normal(0.0, 1e-4), "xi": rng.normal(0.0, 1.0), "trim": rng.normal(0.0, 0.05), **_supervisor_state(rng, theta, inputs["force"]),
             "z": rng.normal(0.0, 0.5) + 3.0 * omega,
             "k": float(rng.choice([0.01, 0.02, rng.uniform(0.01, 1.0)]))}
    return inputs, state


def _reference_case(ctrl, inputs, state, source, label="") -> Case:
    ctrl.set_state(state)
    out = ctrl.step(**inputs)
    outputs = {f: getattr(out, f) for f in ("torque", "theta_d", "error", "s", "k", "td_hat")}
    return Case(dict(inputs), dict(state), outputs, out.status, ctrl.get_state(), source, label)


def golden_cases(params: Params, name: str, unit_roundoff: float, evidence: Evidence,
                 n_loop: int = 300, n_random: int = 200,
                 to_type=float) -> tuple[list[Case], int]:
    """Cases for one controller, and how many candidates were left out as ambiguous for a type
    of this unit roundoff (the back end's). ``evidence`` runs the reference in the loop.
    ``to_type`` rounds a value to the drop's type: a closed-loop sample is rounded to it before
    the reference steps, so the expected outputs are those of the values the table holds, and
    do not depend on the last bits of the simulated plant (whose libm and numpy SIMD paths
    differ between machines)."""
    system = system_for(params, name)
    check = ambiguity_check(system, param_values(name, params))
    limit = SWITCH_MARGIN_ULPS * unit_roundoff
    states = [s.name for s in system.states]
    recorded = evidence.loop_samples(params, "paper-step", name)
    ctrl = evidence.reference(params, name)
    cases: list[Case] = []
    skipped = 0
    stride = max(1, len(recorded) // n_loop)
    for inputs, state in recorded[::stride]:
        if len([c for c in cases if c.source == "closed-loop"]) >= n_loop:
            break
        inputs = {k: to_type(v) for k, v in inputs.items()}
        state = {k: to_type(v) for k, v in state.items()}
        if check.margin(inputs, state) < limit:
            skipped += 1
            continue
        cases.append(_reference_case(ctrl, inputs, state, "closed-loop"))

    rng = np.random.default_rng(params["sensors.noise_seed"] + 1000)
    force_per_rad = evidence.force_per_rad(params)
    n = 0
    while n < n_random:
        inputs, full = random_case(rng, force_per_rad)
        # a state random_case does not know (a law from outside the package): unit normal
        state = {k: full[k] if k in full else float(rng.normal(0.0, 1.0)) for k in states}
        if check.margin(inputs, state) < limit:
            skipped += 1
            continue
        cases.append(_reference_case(ctrl, inputs, state, "random"))
        n += 1
    return cases, skipped


def _guard_variants(base_in: dict, base_state: dict, ranges: dict, params: Params,
                    extreme: float) -> list[tuple[str, dict, dict]]:
    """(label, inputs, state) of every float guard case around one sample, in physical units
    (``extreme``: the type's largest finite value). An out-of-range angle comes with the
    supervisor's last accepted angle at its clamped value, so that the case shows the clamp,
    not an encoder jump."""
    jump = 2.0 * params["faults.encoder_jump_max_rad"]
    stuck = 2.0 * params["faults.load_cell_stuck_angle_rad"]
    lo_th, hi_th = ranges["theta"].lo, ranges["theta"].hi

    def case(label, inputs=None, **state):
        ins = {**base_in, **(inputs or {})}
        st = dict(base_state)
        th = ins["theta"]
        if math.isfinite(th) and th != base_in["theta"]:
            th = min(max(th, lo_th), hi_th)
            st.update(th_prev=th, anchor=th)
        st.update(state)
        return label, ins, st

    out = []
    for k in INPUT_ORDER:
        for v, text in ((math.nan, "NaN"), (math.inf, "+inf"), (-math.inf, "-inf")):
            out.append(case(f"{k} = {text}", {k: v}))
    for k in INPUT_ORDER:
        lo, hi = ranges[k].lo, ranges[k].hi
        d = max(1.0, 0.25 * (hi - lo))
        out.append(case(f"{k} below its range", {k: lo - d}))
        out.append(case(f"{k} above its range", {k: hi + d}))
        out.append(case(f"{k} = -max", {k: -extreme}))
        out.append(case(f"{k} = +max", {k: extreme}))
    out.append(case("force_ref = -0.0 (in range: the exact slow path)", {"force_ref": -0.0}))
    out.append(case("theta above its range and omega = NaN",
                    {"theta": hi_th + 1.0, "omega": math.nan}))
    th = base_in["theta"]
    up = th + jump <= hi_th
    out.append(case("encoder jump", th_prev=th + jump if up else th - jump))
    out.append(case("encoder jump, other way", th_prev=th - jump if up else th + jump))
    out.append(case("stuck load cell", f_prev=base_in["force"],
                    anchor=th + stuck if th + stuck <= hi_th else th - stuck))
    out.append(case("non-finite state: pf_pos = NaN", pf_pos=math.nan))
    out.append(case("non-finite state: pf_pos = +inf", pf_pos=math.inf))
    out.append(case("non-finite state: pf_vel = -inf", pf_vel=-math.inf))
    return out


def guard_cases(params: Params, name: str, unit_roundoff: float, to_type, extreme: float,
                evidence: Evidence) -> list[Case]:
    """The guard cases of one controller for a float type (``to_type`` rounds a value to it,
    ``extreme`` is its largest finite value), from the reference. Built around the first
    closed-loop sample from the middle of the loop on that steps with status 0 and whose
    every variant that runs the law is clear of the switching thresholds (inputs clamped as
    the step clamps them): every case has one right answer."""
    from codegen.backends.inputs import input_ranges

    system = system_for(params, name)
    check = ambiguity_check(system, param_values(name, params))
    limit = SWITCH_MARGIN_ULPS * unit_roundoff
    ranges = input_ranges(params)
    states = [s.name for s in system.states]
    recorded = evidence.loop_samples(params, "paper-step", name)
    ctrl = evidence.reference(params, name)

    def clamped(inputs):
        return {k: min(max(v, ranges[k].lo), ranges[k].hi) for k, v in inputs.items()}

    for base_in, base_state in recorded[len(recorded) // 2:]:
        base_in = {k: to_type(base_in[k]) for k in INPUT_ORDER}
        base_state = {k: to_type(base_state[k]) for k in states}
        if _reference_case(ctrl, base_in, base_state, "guard").status != 0:
            continue
        variants = [(label, {k: to_type(v) for k, v in ins.items()},
                     {k: to_type(v) for k, v in st.items()})
                    for label, ins, st in _guard_variants(base_in, base_state, ranges, params,
                                                          extreme)]
        if all(check.margin(clamped(ins), st) >= limit for _, ins, st in variants
               if all(math.isfinite(v) for v in (*ins.values(), *st.values()))):
            return [_reference_case(ctrl, ins, st, "guard", label) for label, ins, st in variants]
    raise ValueError(f"{name}: no closed-loop sample is clear of the switching thresholds "
                     "for the guard cases")


def fixed_guard_cases(params: Params, name: str, prog, evidence: Evidence) -> list[dict[str, Any]]:
    """The guard cases of one controller for the fixed drop, raw and bit exact (the model):
    every input one LSB outside its range on either side and at INT32_MIN and INT32_MAX, an
    encoder jump either way, a stuck load cell, around the first closed-loop sample from the
    middle of the loop on that steps with status 0. Fixed inputs are raw integers: nothing is
    non-finite."""
    from codegen.backends.fixed.qformat import quantise

    model = evidence.fixed_model(prog)

    def run(label, inputs, state):
        model.state = dict(state)
        model.ready = True
        outputs, status = model.step_raw(inputs)
        return {"inputs": dict(inputs), "state": dict(state), "outputs": outputs,
                "status": status, "next": dict(model.state), "source": "guard", "label": label}

    recorded = evidence.fixed_loop_samples(params, name, prog)
    base = next(((i, s) for i, s in recorded[len(recorded) // 2:]
                 if run("", i, s)["status"] == 0), None)
    if base is None:
        raise ValueError(f"{name}: no closed-loop sample steps with status 0 for the guard cases")
    base_in, base_state = base
    ins = {i["name"]: i for i in prog.inputs}
    frac = {s["name"]: s["frac"] for s in prog.states}
    th = ins["theta"]

    def case(label, inputs=None, **state_phys):
        raw_in = {**base_in, **(inputs or {})}
        st = dict(base_state)
        if raw_in["theta"] != base_in["theta"]:  # the clamped angle is the accepted one
            t = min(max(raw_in["theta"], th["lo_raw"]), th["hi_raw"]) / 2.0 ** th["frac"]
            st.update(th_prev=quantise(t, frac["th_prev"]), anchor=quantise(t, frac["anchor"]))
        st.update({k: quantise(v, frac[k]) for k, v in state_phys.items()})
        return run(label, raw_in, st)

    cases = []
    for k, i in ins.items():
        cases.append(case(f"{k} one LSB below its range", {k: i["lo_raw"] - 1}))
        cases.append(case(f"{k} one LSB above its range", {k: i["hi_raw"] + 1}))
        cases.append(case(f"{k} = INT32_MIN", {k: -(2**31)}))
        cases.append(case(f"{k} = INT32_MAX", {k: 2**31 - 1}))
    t, hi = base_in["theta"] / 2.0 ** th["frac"], th["range"].hi
    jump = 2.0 * params["faults.encoder_jump_max_rad"]
    stuck = 2.0 * params["faults.load_cell_stuck_angle_rad"]
    up = t + jump <= hi
    cases.append(case("encoder jump", th_prev=t + jump if up else t - jump))
    cases.append(case("encoder jump, other way", th_prev=t - jump if up else t + jump))
    f = base_in["force"] / 2.0 ** ins["force"]["frac"]
    cases.append(case("stuck load cell", f_prev=f,
                      anchor=t + stuck if t + stuck <= hi else t - stuck))
    return cases


def vector_table(system_outputs: list[str], system_states: list[str], cases: list[Case],
                 rtol: float, floor: dict[str, Any] | None = None) -> dict[str, Any]:
    """Plain data for the vectors template: rows and per-signal tolerances (``rtol``: the back
    end's per-step tolerance relative to each signal's largest finite magnitude over the
    cases). The guard cases get their own, from their own magnitudes (a clamped input reaches
    values the golden cases do not), never below the golden cases' (``floor``, their table):
    the guard cases all start from one closed-loop sample, where a signal can be far smaller
    than the rounding of what it is computed from (an integral of e near 0, its increment
    Ts e carrying the rounding of theta_d - theta)."""

    def scale(values):
        m = max((abs(v) for v in values if math.isfinite(v)), default=0.0)
        return m if m > 0 else 1.0

    def at_least(tols, key):
        return tols if floor is None else [max(a, b) for a, b in zip(tols, floor[key])]

    out_tol = at_least([rtol * scale(c.outputs[o] for c in cases) for o in system_outputs],
                       "output_tol")
    state_tol = at_least([rtol * scale(c.next_state[s] for c in cases) for s in system_states],
                         "state_tol")
    return {"rtol": rtol, "output_tol": out_tol, "state_tol": state_tol, "rows": [
        {"inputs": [c.inputs[k] for k in ("theta", "omega", "force_ref", "force")],
         "state": [c.state[s] for s in system_states],
         "outputs": [c.outputs[o] for o in system_outputs],
         "status": c.status,
         "next": [c.next_state[s] for s in system_states]} for c in cases]}


EXTREME_RAW = (-(2**31), 2**31 - 1, 0, -1, 1, 0x55555555, -0x55555556, 0x2AAAAAAA, -0x2AAAAAAB)


def fixed_random_case(rng: np.random.Generator, prog) -> tuple[dict[str, int], dict[str, int]]:
    """Raw inputs and state: mostly inside the declared and analysed ranges, some outside,
    some extreme bit patterns."""
    def pick(lo: int, hi: int) -> int:
        u = rng.random()
        if u < 0.7:
            return int(rng.integers(lo, hi, endpoint=True))
        if u < 0.9:  # outside the range, still representable
            span = hi - lo
            return min(max(int(rng.integers(lo - span, hi + span, endpoint=True)), -(2**31)),
                       2**31 - 1)  # np.clip's value, without its cost on a scalar
        return int(rng.choice(EXTREME_RAW))

    inputs = {i["name"]: pick(i["lo_raw"], i["hi_raw"]) for i in prog.inputs}
    state = {}
    for s in prog.states:
        scale = 2.0 ** s["frac"]
        lo = max(-(2**31), int(s["range"].lo * scale))
        hi = min(2**31 - 1, int(s["range"].hi * scale))
        state[s["name"]] = pick(lo, hi)
    return inputs, state


def fixed_golden_cases(params: Params, name: str, prog, evidence: Evidence, n_loop: int = 300,
                       n_random: int = 200) -> list[dict[str, Any]]:
    """Bit-exact cases from the Python fixed-point model (``evidence`` has it)."""
    recorded = evidence.fixed_loop_samples(params, name, prog)
    stride = max(1, len(recorded) // n_loop)
    candidates = [(i, s, "closed-loop") for i, s in recorded[::stride][:n_loop]]
    rng = np.random.default_rng(params["sensors.noise_seed"] + 2000)
    candidates += [(*fixed_random_case(rng, prog), "random") for _ in range(n_random)]
    model = evidence.fixed_model(prog)
    cases = []
    for inputs, state, source in candidates:
        model.state = dict(state)
        model.ready = True
        outputs, status = model.step_raw(inputs)
        cases.append({"inputs": inputs, "state": state, "outputs": outputs, "status": status,
                      "next": dict(model.state), "source": source})
    return cases
