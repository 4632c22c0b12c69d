"""Flow-structured steps (codegen.flow: the supervisor's decisions taken once, a path per
outcome) and compile-time parameters (`generate --params const`).

That the flow structure keeps the semantics bit for bit is shown by the golden vectors (the
self-tests), the fixed back end's C-equals-model tests on random and extreme raw steps
(tests/test_fixed_point.py) and the float tolerance tests (tests/test_generated_c.py); here:
the planner on a small step, the structure of the generated steps, and the const drops
against the runtime ones."""
from __future__ import annotations

import re

import numpy as np
import pytest

from asmcgen.cli import main
from codegen.flow import Known, plan
from codegen.generate import render_drop, write_drop
from firmware_sim import bench
from firmware_sim.cbuild import CController, build
from firmware_sim.drops import drop_context


# -- the planner on a toy step: payloads ("op", args...) ------------------------------------
def _deps(p):
    return [a for a in p[1:] if isinstance(a, str)]


def _spec(p, known, facts):
    def val(a):
        k = known.get(a)
        return a if k is None else (k.reads if k.reads is not None else k.value)

    if p[0] == "sel":
        c = val(p[1])
        if isinstance(c, bool):
            chosen = val(p[2] if c else p[3])
            return Known(chosen, chosen) if isinstance(chosen, str) else Known(chosen)
    if p[0] == "or":
        vals = [val(a) for a in p[1:]]
        if True in vals:
            return Known(True)
        rest = [v for v in vals if v is not False]
        if len(rest) == 1:
            return Known(rest[0], rest[0])
        return ("or", *rest)
    return (p[0], *(val(a) for a in p[1:]))


STEP = [
    ("fault", ("gt", "x", "lim")),
    ("u", ("mul", "k", "x")),
    ("raw", ("gt", "u", "lim")),
    ("sat", ("sel", "fault", False, "raw")),  # not reported on a fault
    ("hold", ("or", "fault", "sat")),
    ("x_new", ("add", "x", "u")),
    ("x_next", ("sel", "fault", "x", "x_new")),
    ("i_new", ("add", "i", "x")),
    ("i_next", ("sel", "hold", "i", "i_new")),
    ("count", ("add", "n", 1)),
]
ROOTS = ["x_next", "i_next", "count", "sat", "fault"]


def test_plan_takes_each_gate_once_and_holds_without_computing():
    tree = plan(STEP, ["fault", "sat"], ROOTS, _deps, _spec)
    # before the split: the gate and what both outcomes need unchanged, nothing else
    assert [n for n, _ in tree.statements] == ["fault", "count"]
    assert tree.gate == "fault"
    hold = tree.then
    assert hold.gate is None and hold.statements == []  # nothing computed on a fault
    assert hold.values["x_next"] == Known("x", "x") and hold.values["i_next"] == Known("i", "i")
    assert hold.values["sat"] == Known(False)
    update = tree.orelse
    assert update.gate == "raw"  # the saturation, taken once on the update path only
    assert [n for n, _ in update.statements] == ["u", "raw", "x_new"]
    held, free = update.then, update.orelse
    assert held.values["i_next"] == Known("i", "i") and held.values["x_next"] == Known("x_new", "x_new")
    assert [n for n, _ in free.statements] == ["i_new"] and free.values["i_next"] == Known("i_new", "i_new")
    assert [leaf.values["sat"] for leaf in tree.leaves()] == [Known(False), Known(True),
                                                              Known(False)]
    assert free.values["count"] == "count" and hold.values["count"] == "count"


def test_plan_without_gates_is_the_step_itself():
    tree = plan(STEP, [], ROOTS, _deps, _spec)
    assert tree.gate is None and [n for n, _ in tree.statements] == [n for n, _ in STEP]
    assert tree.values == {r: r for r in ROOTS}


# -- the generated steps --------------------------------------------------------------------
def _step_text(drop, name: str) -> str:
    text = (drop / f"{name}.c").read_text()
    return text[text.index(f"void {name}_step("):]


@pytest.mark.parametrize("numeric", ["float32", "fixed"])
def test_supervisor_decision_taken_once(drops, numeric):
    """One test of the encoder fault and one of the saturation, as branches; no selection on
    either in the step, and on the fault path no state of the law is stored."""
    step = _step_text(drops[numeric], "asmc_dob")
    enc, sat = (("y_encoder_fault", "y_saturated") if numeric != "fixed" else
                re.findall(r"if \((t\d+)\) \{", step)[:2])
    # the float step wraps a gate in its layout hint, ASMC_DOB_RARE(gate)
    gate = r"if \((?:ASMC_DOB_RARE\()?{}\)?\) \{{"
    assert len(re.findall(gate.format(enc), step)) == 1
    assert len(re.findall(gate.format(sat), step)) == 1
    assert not re.search(rf"\b({enc}|{sat})\b *\?", step)
    hold = step[re.search(gate.format(enc), step).start():step.index("} else {")]
    stored = set(re.findall(r"st->(\w+) = ", hold))
    assert stored <= {"f_prev", "anchor", "dev_count"}  # the supervisor's own registers


def _paths(step: str) -> list[list[str]]:
    """The lines of each path after a gate of a fixed step (nested paths' lines included)."""
    body = step[step.index("/* Outputs from the present state"):]
    paths, open_ = [], []
    for line in body.splitlines():
        text = line.strip()
        if text in ("}", "} else {") and open_:
            paths.append(open_.pop())
        for path in open_:
            path.append(text)
        if text == "} else {" or (text.startswith("if (t") and text.endswith("{")):
            open_.append([])
    return paths


def test_paths_that_read_the_state_read_it_again(drops):
    """A path after a gate that reads the present state starts with ASMCGEN_REREAD(st) (the
    state loaded again there, not held from before the branch); a path that only stores, or
    reads no state, has none; the macro is no instruction where it is defined away."""
    for name in ("pid", "smc", "asmc_dob"):
        step = _step_text(drops["fixed"], name)
        paths = _paths(step)
        assert len(paths) == 4, name  # hold and update, saturated and not
        for path in paths:
            reads = any(re.search(r"\bst->\w+", re.sub(r"^st->\w+ = ", "", line))
                        for line in path)
            assert (path[0] == "ASMCGEN_REREAD(st);") == reads, (name, path)
        assert any(p[0] == "ASMCGEN_REREAD(st);" for p in paths), name
        assert "ASMCGEN_REREAD" not in step[:step.index("if (t")], name
    header = (drops["fixed"] / "asmcgen_fixed.h").read_text()
    assert '#define ASMCGEN_REREAD(ptr) __asm__("" : "+r"(ptr))' in header
    assert "#define ASMCGEN_REREAD(ptr) ((void)0)" in header


# -- --params const -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def const_built(params, tmp_path_factory):
    base = tmp_path_factory.mktemp("const")
    out = {}
    for numeric in ("float32", "fixed"):
        write_drop(render_drop(drop_context(params, numeric, params_binding="const")),
                   base / numeric)
        out[numeric] = build(base / numeric, cache=base / "cffi")
    return out


@pytest.mark.parametrize("numeric", ["float32", "fixed"])
def test_const_params_step_equals_runtime_bit_for_bit(params, built, const_built, numeric):
    """On every golden case and on the same cases with every state scaled (faults, clamps,
    saturation): outputs, status and next state identical to the runtime drop's."""
    rng = np.random.default_rng(3)
    for name in ("pid", "asmc_dob"):
        a, b = CController(built[numeric], name), CController(const_built[numeric], name)
        cases = bench.vector_cases(params, name, numeric)
        for case in cases + cases:
            state = case["state"]
            if case is not cases[0] and rng.random() < 0.5:
                scale = float(rng.choice([-3.0, 0.5, 2.0, 40.0]))
                state = [min(max(int(v * scale), -2**31), 2**31 - 1) if isinstance(v, int)
                         else v * scale for v in state]
            a.set_state_values(state)
            b.set_state_values(state)
            assert a.step_values(case["inputs"]) == b.step_values(case["inputs"])
            assert a.state_values() == b.state_values()


def test_const_params_ignore_the_struct_and_pass_the_selftest(const_built, built):
    mod = const_built["float32"]
    dev = mod.ffi.new("float *")
    assert mod.lib.asmcgen_selftest(dev) == 0
    inputs = [0.99, 0.05, 300.0, 250.0]
    state = [1.0, 0.1, 0.0, 0.0, 0.99, 249.0, 0.99, 0.0, 1e-5, 0.3, 0.05]
    torques = []
    for m in (built["float32"], mod):
        c = CController(m, "asmc_dob")
        c.set_state_values(state)
        base = c.step_values(inputs)[0][0]
        c.params.c3 = c.params.c3 * 1.5  # a commissioning change of the struct
        c.set_state_values(state)
        torques.append((base, c.step_values(inputs)[0][0]))
    assert torques[0][0] != torques[0][1]  # the runtime drop reads it
    assert torques[1][0] == torques[1][1] == torques[0][0]  # the const drop does not


def test_const_params_in_command_and_manifest(tmp_path, capsys):
    out = tmp_path / "d"
    assert main(["generate", "--controller", "pid", "--params", "const", "--out", str(out)]) == 0
    import json
    man = json.loads((out / "manifest.json").read_text())
    assert man["regenerate"]["params"] == "const"
    assert "--params const" in man["regenerate"]["command"]
    assert "--params const" in (out / "pid.c").read_text()
    assert "--params const" in (out / "README.md").read_text()
    with pytest.raises(SystemExit) as exc:
        main(["generate", "--controller", "pid", "--params", "fixed", "--out", str(tmp_path / "e")])
    assert exc.value.code == 2
    assert not (tmp_path / "e").exists()
