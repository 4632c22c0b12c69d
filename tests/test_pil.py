"""Processor in the loop: the drops cross-compiled for Cortex-M, run on an emulated core,
against the host build of the same sources; cost figures; the all-C closed loop."""
import json
import math
import re
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from codegen import controllers
from codegen.cost_table import cost_markdown
from firmware_sim import bench
from codegen.params import load_params
from firmware_sim.c_loop import CLoop
from firmware_sim.cbuild import CController, c_controllers
from firmware_sim.physics import axis_constants
from firmware_sim.closed_loop import simulate
from firmware_sim.pil import (OPT_LEVELS, TARGETS, Emulator, PILController, cross_build,
                              selftest_on_target, toolchain)

ROOT = Path(__file__).resolve().parent.parent
CONTROLLERS = controllers.names()  # the registry: every built-in law
needs_arm = pytest.mark.skipif(toolchain() is None,
                               reason="arm-none-eabi-gcc not installed (CI installs it)")


@pytest.fixture(scope="module")
def builds(drops, tmp_path_factory):
    if toolchain() is None:
        pytest.skip("arm-none-eabi-gcc not installed (CI installs it)")
    work = tmp_path_factory.mktemp("pil-builds")
    return {(t, o): cross_build(drops[TARGETS[t].numeric], t, o, work / f"{t}{o}")
            for t in TARGETS for o in OPT_LEVELS}


@needs_arm
def test_cross_builds_have_stack_usage(builds):
    for (t, o), b in builds.items():
        for name in CONTROLLERS:
            assert f"{name}_step" in b.stack_usage, (t, o, name)
            assert b.stack_usage[f"{name}_step"] <= 256


@needs_arm
def test_selftest_passes_on_every_emulated_core(builds):
    for key, b in builds.items():
        failures, worst = selftest_on_target(Emulator(b))
        assert failures == 0, key
        assert worst <= 1.0 if b.manifest["numeric"] != "fixed" else worst == 0, key


def _host_step(c, case):
    """One step of the host build from a case's raw state and inputs (struct values)."""
    c.set_raw_state(dict(zip(c.state_names, case["state"])))
    outs, status = c.step_raw(dict(zip(("theta", "omega", "force_ref", "force"), case["inputs"])))
    return outs, status


def _bits(values, fmt):
    return [struct.pack(fmt, v) for v in values]


@needs_arm
@pytest.mark.parametrize("target", sorted(TARGETS))
def test_vectors_bit_for_bit_against_host(builds, built, params, target):
    """Every golden case, one step from the same state: the emulated core and the host build
    give the same bits (float32 built without contraction on both sides)."""
    t = TARGETS[target]
    fmt = "<i" if t.numeric == "fixed" else "<f"
    mod = built[t.numeric]
    for opt in OPT_LEVELS:
        emu = Emulator(builds[(target, opt)])
        for name in CONTROLLERS:
            pil = PILController(emu, name)
            c = CController(mod, name)
            for case in bench.vector_cases(params, name, t.numeric):
                pil.set_state_values(case["state"])
                outs, status = pil.step_values(case["inputs"])
                want, want_status = _host_step(c, case)
                assert _bits(outs, fmt) == _bits([want[f] for f in pil.outputs], fmt), (
                    target, opt, name, case)
                assert status == want_status
                assert _bits(pil.state_values(), fmt) == _bits(list(c.raw_state().values()), fmt)


@needs_arm
@pytest.mark.parametrize("target", sorted(TARGETS))
def test_closed_loop_on_the_emulated_core(builds, built, params, target):
    """paper-step with the plant in Python and the controller on the emulated core: the same
    trajectory as with the host build in the loop."""
    t = TARGETS[target]
    emu = Emulator(builds[(target, "-O2")])
    for name in ("asmc_dob",) if target != "cortex-m4f" else CONTROLLERS:
        a = simulate(params, "paper-step", name, make=lambda n, p: PILController(emu, n))
        b = simulate(params, "paper-step", name, make=lambda n, p: CController(built[t.numeric], n))
        assert np.array_equal(a.torque, b.torque), name
        assert np.array_equal(a.force, b.force), name


def _fused_ops(obj: Path) -> int:
    """Fused multiply-add instructions (vfma, vfms, vfnma, vfnms) in an object's code."""
    objdump = Path(toolchain()).with_name("arm-none-eabi-objdump")
    text = subprocess.run([str(objdump), "-d", str(obj)], capture_output=True, text=True,
                          check=True).stdout
    return len(re.findall(r"\tvfn?m[as]\.f32\b", text))


@needs_arm
def test_fused_multiply_add_difference_is_bounded(drops, builds, built, params, tmp_path):
    """GCC's ARM default contracts a*b + c into vfma. Built that way, the M4F differs from the
    host by rounding only: the self-test still passes on the core, and no output moves by more
    than the float32 vector tolerance.

    Whether the compiler fuses, and where, is its own choice: this test used to require that
    the fused build gives different bits (``differ > 0``), which held only while GCC
    contracted. It now requires what holds for any correct build: the -ffp-contract=off build
    of the same sources has no fused instruction (so it computes the host's operations, bit
    for bit, see test_vectors_bit_for_bit_against_host), and a controller whose fused build
    has none either gives the host's bits exactly; with fused instructions the difference is
    bounded."""
    b = cross_build(drops["float32"], "cortex-m4f", "-O2", tmp_path / "fma", fp_contract="fast")
    plain = builds[("cortex-m4f", "-O2")]
    emu = Emulator(b)
    assert selftest_on_target(emu)[0] == 0
    from codegen.backends import get_backend

    for name in CONTROLLERS:
        assert _fused_ops(plain.objects[f"{name}.c"]) == 0, name  # -ffp-contract=off is off
        fused = _fused_ops(b.objects[f"{name}.c"])
        pil, c = PILController(emu, name), CController(built["float32"], name)
        cases = bench.vector_cases(params, name, "float32")
        got, want = [], []
        for case in cases:
            pil.set_state_values(case["state"])
            outs, _ = pil.step_values(case["inputs"])
            host_out, _ = _host_step(c, case)
            got.append(outs)
            want.append([host_out[f] for f in pil.outputs])
        got, want = np.array(got, dtype=np.float64), np.array(want, dtype=np.float64)
        assert got.shape == (len(cases), len(pil.outputs)) and len(cases) > 0, name
        if fused == 0:  # nothing fused: the operations of the source, the host's bits
            assert _bits(got.ravel(), "<f") == _bits(want.ravel(), "<f"), name
        scale = np.maximum(np.max(np.abs(want), axis=0), 1e-30)
        assert np.all(np.abs(got - want) <= get_backend("float32").vector_rtol * scale), name


@needs_arm
def test_committed_cost_table_is_current(params, builds, drops, tmp_path):
    """generated/COST.md is what `asmcgen bench --cost-md` measures now (deterministic for the
    toolchain: instruction counts, cycles, sizes and stack do not depend on the machine)."""
    rows = bench.target_costs(params, drops, tmp_path)
    assert (ROOT / "generated" / "COST.md").read_text() == cost_markdown(
        rows, params["controller.sample_time_s"], params.sha256())
    by = {(r["target"], r["opt"], r["controller"]): r for r in rows}
    ts = params["controller.sample_time_s"]
    for r in rows:
        assert 0 < r["instructions_mean"] <= r["instructions_worst"]
        assert r["rom_bytes"] > 0 and r["ram_bytes"] >= r["state_bytes"]
        # every executed instruction costs at least a cycle; wait states only add
        assert r["instructions_mean"] < r["cycles_mean"] <= r["cycles_worst"]
        assert r["instructions_worst"] < r["cycles_worst"] < r["cycles_worst_ws"]
        assert r["wait_states"] == TARGETS[r["target"]].wait_states > 0
        assert r["cpu_load_pct"] == round(100 * r["cycles_worst_ws"] / (r["clock_hz"] * ts), 3)
        assert r["cpu_load_0ws_pct"] == round(100 * r["cycles_worst"] / (r["clock_hz"] * ts), 3)
    # the chosen level: one per core and controller, the fewer worst-case cycles at the WS
    for t in TARGETS:
        for name in CONTROLLERS:
            pair = [by[(t, o, name)] for o in OPT_LEVELS]
            assert sum(r["opt_chosen"] for r in pair) == 1, (t, name)
            chosen = next(r for r in pair if r["opt_chosen"])
            assert chosen["cycles_worst_ws"] == min(r["cycles_worst_ws"] for r in pair)
    # ASMC-DOB does more work than PID on every core
    for t in TARGETS:
        assert by[(t, "-O2", "asmc_dob")]["instructions_mean"] > by[(t, "-O2", "pid")]["instructions_mean"]


def test_c_loop_reproduces_the_python_loop(params, c_loop, built):
    """Plant and controller in C give the trajectory of the Python plant with the same C
    controller (cffi) in the loop.

    The two plants agree to the last bits, not bit for bit (the C right-hand side is printed
    from SymPy, the Python one written by hand). The paper's law reads the load cell only at
    reset, so those bits never reach it: the trajectories agree to 1e-9. The default drop's
    trim reads it every sample, so they do, and now and then one moves an encoder count (for
    one sample: a torque step of kd * q / Ts), and ASMC-DOB's switching then runs out of phase
    for a while. Pointwise the force differs by about what one encoder count is in force
    (observed up to 1.04 counts: held to two); what must not differ is the result: the mean
    force over the steady window agrees to 0.05 counts (observed 0.005) and the mean torque to
    1e-3 N*m (observed 3e-5): no drift, no bias."""
    paper = load_params(None, ["trim.enabled=0"])
    q_force = 2 * math.pi / params["sensors.encoder_counts_per_rev"] * \
        axis_constants(params).force_per_rad_n
    runs = ((paper, CLoop(paper, "float64"), c_controllers(paper, "float64", CONTROLLERS)),
            (params, c_loop, lambda name, _p: CController(built["float64"], name)))
    for p, loop, make in runs:
        trim = bool(p["trim.enabled"])
        for scenario in ("paper-step", "disturbance", "mismatch"):
            for name in CONTROLLERS:
                r = loop.run(scenario, name)
                py = simulate(p, scenario, name, make=make)
                df, du = np.abs(r["force"] - py.force), np.abs(r["torque"] - py.torque)
                if not trim:
                    assert np.max(df) <= 1e-9 and np.max(du) <= 1e-9, (scenario, name)
                else:
                    w = py.t >= py.settle_start_s
                    assert np.max(df) <= 2.0 * q_force, (scenario, name)
                    assert abs(np.mean(r["force"][w]) - np.mean(py.force[w])) <= 0.05 * q_force
                    assert abs(np.mean(r["torque"]) - np.mean(py.torque)) <= 1e-3, (scenario, name)


def test_bench_host_only_json(tmp_path, capsys):
    from asmcgen.cli import main

    out = tmp_path / "b.json"
    assert main(["bench", "--host-only", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    for key in ("python_reference_steps_per_s", "cffi_sil_steps_per_s", "c_loop_steps_per_s",
                "scalar_c_loop_plant_steps_per_s_core", "batch_plant_steps_per_s_core",
                "batch_speedup_vs_scalar"):
        assert doc["host"][key] > 0
    assert "batch" in capsys.readouterr().out
    # the generation rows: every drop made, at 1, 10 and 20 kHz
    gen = doc["generate"]
    assert list(gen) == ["float32", "fixed", "fixed at 10 kHz",
                         "fixed at 20 kHz, lambda box [25, 60]"]
    assert all(r["ok"] and r["wall_s"] > 0 for r in gen.values()), gen
