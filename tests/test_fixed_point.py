"""Fixed-point drop: format analysis, the bit-exact Python model against the C, closed loop
against float64, error bounds, sanitizers and the absence of floating-point helpers."""
import math
import shutil
import subprocess

import numpy as np
import pytest

from codegen import controllers
from asmcgen.cli import main
from codegen.backends.fixed import design
from codegen.backends.fixed.design import meaningful_increments
from firmware_sim.evidence import EVIDENCE
from codegen.backends.fixed.program import check_increments
from codegen.backends.fixed.qformat import INT32_MAX, INT32_MIN, frac_for
from codegen.vectors import random_case, fixed_random_case
from firmware_sim.cbuild import CController
from firmware_sim.closed_loop import simulate
from firmware_sim.fixed_model import STATUS_INPUT_RANGE, FixedModel, align, rshift_round, sat32
from firmware_sim.metrics import trace_metrics
from firmware_sim.physics import axis_constants
from firmware_sim.references import make_controller

CONTROLLERS = controllers.names()  # the registry: every built-in law


@pytest.fixture(scope="module")
def fixed_drop(drops):
    return drops["fixed"]


@pytest.fixture(scope="module")
def fixed_mod(built):
    return built["fixed"]


# -- formats ---------------------------------------------------------------------------------
def test_frac_for_holds_range_with_margin():
    for mag in (1e-9, 0.01, 1.0, 7.9, 300.0, 1e6):
        f = frac_for(mag, 0.25)
        assert mag * 1.25 * 2**f <= INT32_MAX
        assert f == 62 or mag * 1.25 * 2 ** (f + 1) > INT32_MAX  # the most bits that fit


@pytest.mark.parametrize("name", CONTROLLERS)
def test_ranges_contain_the_simulated_envelope(params, name):
    prog = design.fixed_program(params, name, EVIDENCE)
    env = design.simulated_envelope(params, name, EVIDENCE)
    for s in prog.states:
        e = env[s["name"]]
        assert s["range"].lo <= e.lo and e.hi <= s["range"].hi, s["name"]
        if s["copies"]:  # a register of an input's last value: the input's own format
            assert s["frac"] == next(i["frac"] for i in prog.inputs if i["name"] == s["copies"])
            continue
        # the format holds the range with the margin
        assert max(abs(s["range"].lo), abs(s["range"].hi)) * 1.25 * 2 ** s["frac"] <= INT32_MAX
    for o in prog.outputs:
        e = env[f"y_{o['name']}"]
        assert o["range"].lo <= e.lo and e.hi <= o["range"].hi, o["name"]


def test_range_sources(params):
    prog = design.fixed_program(params, "asmc_dob", EVIDENCE)
    src = {s["name"]: s["source"] for s in prog.states}
    assert src["k"] == "clamp"
    assert src["pf_pos"] == src["pf_vel"] == src["pf_acc"] == src["z"] == "bounded-input bound"
    assert src["ie"] == "integration band (|s| <= s_band)"
    pid = {s["name"]: s for s in design.fixed_program(params, "pid", EVIDENCE).states}
    assert pid["xi"]["source"] == "clamp"  # integrator clamping at the torque limit
    from codegen.params import tuning_ranges

    assert pid["xi"]["range"].hi >= tuning_ranges(params)["drive.torque_limit_nm"][1]
    # the prefilter's bound covers every set-point in the declared range and every reset angle
    prog = design.fixed_program(params, "asmc_dob", EVIDENCE)
    r = {s["name"]: s["range"] for s in prog.states}
    assert r["pf_pos"].hi >= params["fixed.force_ref_max_n"] / axis_constants(params).force_per_rad_n
    assert r["pf_pos"].lo <= params["fixed.theta_min_rad"]
    assert r["pf_vel"].hi >= params["fixed.omega_max_rad_s"]


def _adversarial_inputs(rng, ranges, jump, n):
    """Inputs inside the declared ranges, each target held for a random 1..200 samples at a
    random value or at one end of its range (long enough for an integrator to wind up, often
    enough to reach the corners: a large error with the speed error opposing it); the angle
    moves toward its target by half the encoder-jump limit per sample, so that the supervisor
    does not hold everything."""
    value, left, theta = {}, {k: 0 for k in ranges}, 0.0
    for _ in range(n):
        for k, iv in ranges.items():
            if left[k] == 0:
                u = rng.random()
                value[k] = iv.lo if u < 0.3 else iv.hi if u < 0.6 else float(rng.uniform(iv.lo, iv.hi))
                left[k] = int(rng.integers(1, 200))
            left[k] -= 1
        theta += min(max(value["theta"] - theta, -0.5 * jump), 0.5 * jump)
        yield {**value, "theta": theta}


@pytest.mark.parametrize("name", CONTROLLERS)
def test_static_ranges_hold_for_any_input_sequence(params, name):
    """The ranges come from the law's structure, so they must hold for any input sequence
    inside the declared ranges, not only for the simulated scenarios: the float64 SymPy step
    from a reset, driven by adversarial held inputs, never leaves them."""
    from codegen.backends.inputs import input_ranges
    from codegen.derive_control import param_values, system_for

    prog = design.fixed_program(params, name, EVIDENCE)
    box = {s["name"]: s["range"] for s in prog.states}
    system = system_for(params, name)
    values = param_values(name, params)
    step, reset = system.evaluator(values), system.reset_evaluator(values)
    ranges = input_ranges(params)
    rng = np.random.default_rng(7)
    inputs = _adversarial_inputs(rng, ranges, params["faults.encoder_jump_max_rad"], 40_000)
    first = next(inputs)
    state = reset(first)
    seen = {k: [v, v] for k, v in state.items()}
    for x in inputs:
        env = step(x, state)
        state = {k: float(env[f"{k}_next"]) for k in state}
        for k, v in state.items():
            seen[k] = [min(seen[k][0], v), max(seen[k][1], v)]
    for k, (lo, hi) in seen.items():
        assert box[k].contains(lo, hi), (k, (lo, hi), box[k])
    # PID's integral term winds up to its clamp (+-torque_limit) here, past the largest value
    # of the simulated scenarios: the range must come from the law (the clamp), not from the
    # simulation (the old source of the integrators' range)
    if "xi" in seen:
        env = design.simulated_envelope(params, name, EVIDENCE)
        reached = max(abs(v) for v in seen["xi"])
        assert reached == params["drive.torque_limit_nm"] and reached > env["xi"].mag


def test_a_box_the_format_cannot_hold_at_the_rate_is_refused(tmp_path, capsys):
    """At 20 kHz one encoder count of error over one sample is 2.4e-9 rad*s, below 16 LSB of
    the format int(e) needs for lambda down to 20 rad/s (the default box): one line, exit 2,
    nothing written; with the lambda box from 25 rad/s the drop is made."""
    from asmcgen.cli import main

    rate = ["--set", "controller.sample_time_s=5e-5"]
    out = tmp_path / "drop"
    assert main(["generate", "--numeric", "fixed", *rate, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "state ie" in err and "16 LSB" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    narrow = ["--set", "tuning.smc.lambda_rad_s=[25,60]", "--set",
              "tuning.asmc_dob.lambda_rad_s=[25,60]"]
    assert main(["generate", "--numeric", "fixed", *rate, *narrow, "--out", str(out)]) == 0
    assert (out / "smc.c").exists()


@pytest.mark.parametrize("name", CONTROLLERS)
def test_ranges_do_not_depend_on_the_sample_rate(params, name):
    """1 kHz and 20 kHz give about the same analysed ranges (up to the one-step increment of
    an integrator): nothing in them comes from a simulation whose length grows with the rate."""
    from codegen.backends.fixed.ranges import state_ranges
    from codegen.backends.inputs import input_ranges
    from codegen.derive_control import param_values, system_for

    def ranges(p):
        return state_ranges(system_for(p, name), param_values(name, p), input_ranges(p))

    slow = ranges(params)
    fast = ranges(params.replace({"controller.sample_time_s": 5e-5}))
    for k, (iv, source) in slow.items():
        assert fast[k][1] == source
        if source == "clamp":  # declared (a count of samples, dev_count, grows with the rate)
            continue
        # no wider (an integrator's one-step increment Ts*f shrinks with Ts), and not much
        # narrower: the band, not the step count, sets it
        lo, hi = fast[k][0].lo, fast[k][0].hi
        assert lo >= iv.lo - 0.02 * iv.mag and hi <= iv.hi + 0.02 * iv.mag, k
        assert fast[k][0].mag >= 0.9 * iv.mag, k


@pytest.mark.parametrize("name", CONTROLLERS)
def test_accumulators_do_not_underflow(params, name):
    prog = design.fixed_program(params, name, EVIDENCE)
    rows = check_increments(prog, meaningful_increments(params, name))
    # every integrator of the law (integral of e, PID integral term) is among the checked
    integrators = {"ie", "xi"} & {s["name"] for s in prog.states}
    assert integrators and {r["state"] for r in rows} >= integrators
    assert all(r["ratio"] >= 16 for r in rows)
    with pytest.raises(ValueError, match="below"):
        check_increments(prog, {rows[0]["state"]: rows[0]["lsb"]})


def test_explain_table(capsys, tmp_path):
    assert main(["generate", "--numeric", "fixed", "--explain", "--controller", "asmc_dob",
                 "--out", str(tmp_path / "d")]) == 0
    out = capsys.readouterr().out
    for word in ("state.ie", "out.torque", "Q", "resolution", "worst error", "switch",
                 "accumulator k"):
        assert word in out
    assert main(["generate", "--explain", "--out", str(tmp_path / "e")]) == 2


# -- operation semantics ---------------------------------------------------------------------
def test_rounding_and_saturation_semantics():
    assert rshift_round(5, 1) == 3 and rshift_round(-5, 1) == -2  # ties toward +inf
    assert rshift_round(-6, 2) == -1 and rshift_round(6, 2) == 2
    for x in range(-40, 41):
        for s in (1, 2, 3):
            assert rshift_round(x, s) == math.floor(x / 2**s + 0.5)
    assert sat32(2**40) == INT32_MAX and sat32(-(2**40)) == INT32_MIN
    assert align(3, 2, 5) == 24


# -- the C against the Python model, bit for bit ---------------------------------------------
@pytest.mark.parametrize("name", CONTROLLERS)
def test_c_equals_python_model_on_random_raw_steps(params, fixed_mod, name):
    """10,000 one-step cases over the declared ranges, outside them and at extreme bit
    patterns: outputs, status and next state identical."""
    prog = design.fixed_program(params, name, EVIDENCE)
    model, c = FixedModel(prog), CController(fixed_mod, name)
    rng = np.random.default_rng(11)
    out_of_range = 0
    for _ in range(10_000):
        inputs, state = fixed_random_case(rng, prog)
        model.state, model.ready = dict(state), True
        c.set_raw_state(state)
        a, b = model.step_raw(inputs), c.step_raw(inputs)
        assert a == b, (inputs, state)
        assert model.state == c.raw_state()
        out_of_range += bool(a[1] & STATUS_INPUT_RANGE)
    assert out_of_range > 500  # the clamping path was exercised


@pytest.mark.parametrize("name", CONTROLLERS)
def test_c_equals_python_model_in_closed_loop(params, fixed_mod, name):
    a = simulate(params, "paper-step", name, 
                 make=lambda n, p: FixedModel(design.fixed_program(p, n, EVIDENCE)))
    b = simulate(params, "paper-step", name, make=lambda n, p: CController(fixed_mod, n))
    assert np.array_equal(a.torque, b.torque)
    assert np.array_equal(a.force, b.force)


def test_fixed_selftest_passes(fixed_mod):
    dev = fixed_mod.ffi.new("int32_t *")
    assert fixed_mod.lib.asmcgen_selftest(dev) == 0
    assert dev[0] == 0
    # max_dev NULL: the same result, nothing written (the header says so)
    assert fixed_mod.lib.asmcgen_selftest(fixed_mod.ffi.NULL) == 0
    assert fixed_mod.lib.asmc_dob_selftest(fixed_mod.ffi.NULL) == 0


def test_out_of_range_inputs_saturate_and_flag(params, fixed_mod):
    c = CController(fixed_mod, "asmc_dob")
    c.reset(0.0, 0.0, 0.0, 0.0)
    out = c.step(100.0, 0.0, 300.0, 0.0)  # theta far beyond its declared range
    assert out.status & STATUS_INPUT_RANGE
    assert abs(out.torque) <= params["drive.torque_limit_nm"]
    c.reset(0.0, 0.0, 0.0, 0.0)
    assert not c.step(0.0, 0.0, 300.0, 0.0).status & STATUS_INPUT_RANGE


# -- fixed point against float64 -------------------------------------------------------------
@pytest.mark.parametrize("name", CONTROLLERS)
def test_closed_loop_against_float64(params, name):
    """paper-step: force within 0.1 N of the float64 trajectory after settling; steady-state
    error metrics within 5 %, or within one encoder count of force where the metric itself is
    at that resolution floor (0.012 N: the steady state dithers between counts)."""
    fx = simulate(params, "paper-step", name, 
                 make=lambda n, p: FixedModel(design.fixed_program(p, n, EVIDENCE)))
    fl = simulate(params, "paper-step", name)
    ss = fx.t >= fx.settle_start_s
    assert np.max(np.abs(fx.force - fl.force)[ss]) <= 0.1
    q_force = 2 * math.pi / params["sensors.encoder_counts_per_rev"] * axis_constants(params).force_per_rad_n
    mx, mf = trace_metrics(fx), trace_metrics(fl)
    for key in ("ss_rms_error_n", "ss_mean_error_n"):
        assert abs(mx[key] - mf[key]) <= max(0.05 * abs(mf[key]), q_force), key
    # The peak of a chattering signal is its largest excursion, which moves by more than a
    # count whenever a switching decision differs, and with the load-cell trim (on by default)
    # it is the largest excursion of the load-cell noise fed back: from one noise draw it is a
    # coin toss either way (ASMC-DOB, seeds 1-8: fixed minus float64 from -0.008 to +0.016 N).
    # What must hold is that fixed point does not make it worse: the mean over noise seeds.
    prog = design.fixed_program(params, name, EVIDENCE)

    def peak(make, seed):
        return trace_metrics(simulate(params, "paper-step", name, make=make, seed=seed))[
            "ss_peak_error_n"]

    seeds = range(1, 9)
    px = np.mean([peak(lambda n, p: FixedModel(prog), s) for s in seeds])
    pf = np.mean([peak(None, s) for s in seeds])
    assert px <= pf + max(0.05 * pf, q_force), (px, pf)
    assert mx["settling_time_s"] == pytest.approx(mf["settling_time_s"], abs=0.005)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_per_step_error_within_printed_bound(params, name):
    """One step from the same state (the fixed state is the quantised float state), inputs
    inside their declared ranges, no switching quantity within its error bound: every output
    and next state within the worst-case error the tool prints."""
    prog = design.fixed_program(params, name, EVIDENCE)
    fm, ref = FixedModel(prog), make_controller(name, params)
    out_bound = {o["name"]: o["error"] for o in prog.outputs}
    state_bound = {s["name"]: prog.node(prog.next_state[s["name"]]).err for s in prog.states}
    rng = np.random.default_rng(3)
    kpr = axis_constants(params).force_per_rad_n
    fxr = params.section("fixed")
    checked = 0
    while checked < 3000:
        inputs, full = random_case(rng, kpr)
        inputs["theta"] = min(max(inputs["theta"], fxr["theta_min_rad"]), fxr["theta_max_rad"])
        inputs["force_ref"] = min(inputs["force_ref"], fxr["force_ref_max_n"])
        state = {s["name"]: full[s["name"]] for s in prog.states}
        fm.set_state(state)
        ref.set_state(state)
        a, b = fm.step(**inputs), ref.step(**inputs)
        if fm.near_switch:
            continue
        checked += 1
        for k, bound in out_bound.items():
            assert abs(getattr(a, k) - getattr(b, k)) <= bound * (1 + 1e-9), k
        sa, sb = fm.get_state(), ref.get_state()
        for k, bound in state_bound.items():
            assert abs(sa[k] - sb[k]) <= bound * (1 + 1e-9), k


# -- undefined behaviour and target symbols --------------------------------------------------
SANITIZE_DRIVER = r"""
#include <stdint.h>
#include <stdio.h>
#include "asmc_dob.h"
#include "pid.h"
#include "smc.h"

static const int32_t pats[] = {INT32_MIN, INT32_MAX, 0, -1, 1, 0x55555555, (int32_t)0xAAAAAAAAu,
                               0x7FFF0000, (int32_t)0x80008000u, 12345678, -87654321};
#define NP (sizeof pats / sizeof pats[0])

#define FUZZ(NAME)                                                                   \
    do {                                                                             \
        NAME##_state_t st; NAME##_input_t in; NAME##_output_t out;                   \
        NAME##_init(&st, &NAME##_params_default);                                    \
        for (unsigned i = 0; i < 20000u; ++i) {                                      \
            in.theta = pats[i % NP]; in.omega = pats[(i / NP) % NP];                 \
            in.force_ref = pats[(i / (NP * NP)) % NP]; in.force = pats[(i * 7u) % NP];\
            if (i % 97u == 0u) { NAME##_reset(&st, &in); }                           \
            NAME##_step(&st, &in, &out);                                             \
            sum += out.torque;                                                       \
        }                                                                            \
    } while (0)

int main(void)
{
    int64_t sum = 0;
    FUZZ(pid);
    FUZZ(smc);
    FUZZ(asmc_dob);
    printf("%lld\n", (long long)sum);
    return 0;
}
"""


def test_sanitizers_on_extreme_bit_patterns(fixed_drop, tmp_path):
    """Host build with -fsanitize=undefined,address, inputs and (through the fixed states the
    steps leave behind) states driven with INT32_MIN, INT32_MAX and alternating patterns."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc not installed")
    drv = tmp_path / "driver.c"
    drv.write_text(SANITIZE_DRIVER)
    exe = tmp_path / "fuzz"
    srcs = [str(fixed_drop / f"{n}.c") for n in CONTROLLERS]
    subprocess.run(["gcc", "-std=c99", "-O1", "-g", "-fsanitize=undefined,address",
                    "-fno-sanitize-recover=all", "-I", str(fixed_drop), str(drv), *srcs,
                    "-o", str(exe)], check=True, capture_output=True, text=True)
    proc = subprocess.run([str(exe)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "runtime error" not in proc.stderr and "AddressSanitizer" not in proc.stderr


@pytest.mark.parametrize("cpu", ["cortex-m0plus", "cortex-m3"])
def test_no_float_or_division_helpers_on_fpu_less_cores(fixed_drop, tmp_path, cpu):
    gcc = shutil.which("arm-none-eabi-gcc")
    if gcc is None:
        pytest.skip("arm-none-eabi-gcc not installed (CI installs gcc-arm-none-eabi)")
    for name in CONTROLLERS:
        obj = tmp_path / f"{name}.o"
        subprocess.run([gcc, f"-mcpu={cpu}", "-mthumb", "-O2", "-std=c99", "-Wall", "-Wextra",
                        "-Wpedantic", "-Wconversion", "-Wshadow", "-Wdouble-promotion", "-Werror",
                        "-c", str(fixed_drop / f"{name}.c"), "-o", str(obj)], check=True)
        undefined = subprocess.run(["arm-none-eabi-nm", "-u", str(obj)], check=True,
                                   capture_output=True, text=True).stdout.split()
        bad = [s for s in undefined if s.startswith(("__aeabi_f", "__aeabi_d")) or "div" in s]
        assert bad == [], (name, bad)


def test_simulate_impl_fixed(tmp_path):
    assert main(["simulate", "--impl", "fixed", "--controller", "asmc_dob", "--out", "",
                 "--json", str(tmp_path / "m.json")]) == 0
    import json

    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["impl"] == "fixed"
    assert doc["controllers"]["asmc_dob"]["ss_rms_error_n"] < 0.1


def test_manifest_frac_bits(fixed_drop, params):
    import json

    man = json.loads((fixed_drop / "manifest.json").read_text())
    assert man["numeric"] == "fixed"
    prog = design.fixed_program(params, "asmc_dob", EVIDENCE)
    a = man["controllers"]["asmc_dob"]
    assert [f["frac_bits"] for f in a["inputs"]] == [i["frac"] for i in prog.inputs]
    assert [f["frac_bits"] for f in a["outputs"][:-1]] == [o["frac"] for o in prog.outputs]
    assert all(f["ctype"] == "int32_t" for f in a["inputs"] + a["outputs"][:-1])
    header = (fixed_drop / "asmc_dob.h").read_text()
    assert f"#define ASMC_DOB_THETA_FRAC_BITS {prog.inputs[0]['frac']}" in header
