"""The Thumb-1 multiply (the inline assembly of asmcgen_mul64 and asmcgen_mul64_c16 on the
emulated Cortex-M0+, against Python's exact products) and the fixed drop with 16-bit product
coefficients (``fixed.coefficient_bits`` = 16, ``--coefficient-bits 16``): the C against the
Python model bit for bit, the golden vectors on the emulated core, the closed loop against
float64, the explain table, the manifest and ``asmcgen diff``."""
import json
import math
import random
import shutil
import struct
import subprocess

import numpy as np
import pytest

from asmcgen.cli import main
from codegen import controllers
from codegen.backends.fixed import design
from codegen.backends.fixed.report import prefilter_dc_gain
from codegen.drop_diff import diff_drops
from codegen.generate import render_drop, write_drop
from codegen.vectors import fixed_random_case
from firmware_sim.cbuild import CController, build
from firmware_sim.closed_loop import simulate
from firmware_sim.drops import drop_context
from firmware_sim.evidence import EVIDENCE
from firmware_sim.fixed_model import FixedModel
from firmware_sim.pil import (FLASH, LINKER_SCRIPT, TARGETS, CrossBuild, Emulator, cross_build,
                              selftest_on_target, toolchain)

CONTROLLERS = controllers.names()
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
needs_arm = pytest.mark.skipif(toolchain() is None, reason="arm-none-eabi-gcc not installed")


@pytest.fixture(scope="module")
def params16(params):
    return params.replace({"fixed.coefficient_bits": 16})


@pytest.fixture(scope="module")
def drop16(params16, tmp_path_factory):
    out = tmp_path_factory.mktemp("drop16") / "fixed"
    write_drop(render_drop(drop_context(params16, "fixed")), out)
    return out


@pytest.fixture(scope="module")
def mod16(drop16, tmp_path_factory):
    return build(drop16, cache=tmp_path_factory.mktemp("cffi16"))


# -- the Thumb-1 helpers on the emulated core -------------------------------------------------
HELPER_C = r"""
#include "asmcgen_fixed.h"
void w_mul64(const int32_t *ab, int64_t *out, int32_t n)
{
    for (int32_t i = 0; i < n; i++) { out[i] = asmcgen_mul64(ab[2 * i], ab[2 * i + 1]); }
}
void w_mul64_c16(const int32_t *ab, int64_t *out, int32_t n)
{
    for (int32_t i = 0; i < n; i++) { out[i] = asmcgen_mul64_c16(ab[2 * i], ab[2 * i + 1]); }
}
/* a sum of products as the generated step writes it: a first term, products accumulated */
void w_mac(const int32_t *ab, int64_t *out, int32_t n)
{
    for (int32_t i = 0; i < n; i++) {
        out[i] = asmcgen_mac64(asmcgen_mul64(ab[4 * i], ab[4 * i + 1]), ab[4 * i + 2], ab[4 * i + 3])
                 + asmcgen_mul64_c16(ab[4 * i + 1], ab[4 * i + 2]);
    }
}
/* one product onto an accumulator: (acc low word, acc high word, a, b) */
void w_mac64(const int32_t *ab, int64_t *out, int32_t n)
{
    for (int32_t i = 0; i < n; i++) {
        const int64_t acc = (int64_t)((uint64_t)(uint32_t)ab[4 * i]
                                      | ((uint64_t)(uint32_t)ab[4 * i + 1] << 32));
        out[i] = asmcgen_mac64(acc, ab[4 * i + 2], ab[4 * i + 3]);
    }
}
/* 16-bit coefficients' products onto an accumulator, chained as in a sum: 2^16, 2^15, 2^0 */
void w_mac64_c16(const int32_t *ab, int64_t *out, int32_t n)
{
    for (int32_t i = 0; i < n; i++) {
        const int64_t acc = (int64_t)((uint64_t)(uint32_t)ab[4 * i]
                                      | ((uint64_t)(uint32_t)ab[4 * i + 1] << 32));
        const int32_t c = ab[4 * i + 2], x = ab[4 * i + 3];
        out[i] = asmcgen_mac64_c16s(asmcgen_mac64_c16s(asmcgen_mac64_c16(acc, c, x), c, x, 15),
                                    x, c, 0);
    }
}
"""
EDGES = (INT32_MIN, INT32_MIN + 1, INT32_MAX, INT32_MAX - 1, -1, 0, 1, 0xFFFF, 0x10000, -0x10000,
         0x7FFF, 0x8000, -0x8000, -0x8001, 0x7FFF8000, -0x7FFF8000, 0x55555555, -0x55555556)


def _operands(n_random: int, seed: int) -> list[int]:
    rng = random.Random(seed)
    vals = [(a, b) for a in EDGES for b in EDGES]
    vals += [(rng.randint(INT32_MIN, INT32_MAX), rng.randint(INT32_MIN, INT32_MAX))
             for _ in range(n_random)]
    return [x for pair in vals for x in pair]


def _sext16(c: int) -> int:
    return ((c & 0xFFFF) ^ 0x8000) - 0x8000


def _sext32(c: int) -> int:
    return ((c & 0xFFFFFFFF) ^ 0x80000000) - 0x80000000


def _helper_build(drop, work, cc: list[str], opt: str) -> CrossBuild:
    t = TARGETS["cortex-m0plus"]
    work.mkdir(parents=True, exist_ok=True)
    src = work / "helpers.c"
    src.write_text(HELPER_C)
    obj = work / "helpers.o"
    subprocess.run([*cc, opt, "-ffreestanding", "-Wall", "-Wextra", "-Werror", "-I", str(drop),
                    "-c", str(src), "-o", str(obj)], check=True, capture_output=True, text=True)
    (work / "link.ld").write_text(LINKER_SCRIPT)
    elf = work / "helpers.elf"
    subprocess.run([toolchain(), *t.cflags, "-nostdlib", "-nostartfiles", "-T",
                    str(work / "link.ld"), str(obj), "-lgcc", "-o", str(elf)], check=True,
                   capture_output=True, text=True)
    return CrossBuild(t, opt, elf, {"helpers.c": obj}, {}, {})


def _run(emu: Emulator, func: str, operands: list[int], per: int) -> list[int]:
    n = len(operands) // per
    src, dst = emu.alloc(4 * len(operands)), emu.alloc(8 * n)
    emu.write(src, struct.pack(f"<{len(operands)}i", *operands))
    emu.call(func, src, dst, n)
    return list(struct.unpack(f"<{n}q", emu.read_words(dst, 2 * n)))


COMPILERS = {"gcc": lambda: [toolchain(), *TARGETS["cortex-m0plus"].cflags],
             "clang": lambda: ["clang", "--target=thumbv6m-none-eabi", "-mcpu=cortex-m0plus",
                               "-mfloat-abi=soft"]}


@needs_arm
@pytest.mark.parametrize("compiler", COMPILERS)
@pytest.mark.parametrize("opt", ["-O0", "-O1", "-O2", "-O3", "-Os"])
def test_thumb1_multiply_exact_on_the_emulated_m0plus(drops, tmp_path, compiler, opt):
    """asmcgen_mul64, asmcgen_mac64, asmcgen_mul64_c16 and asmcgen_mac64_c16(s) (the inline
    assembly: no __aeabi_lmul) on edge operands and random ones, and sums of products, equal
    Python's exact products."""
    if compiler == "clang" and shutil.which("clang") is None:
        pytest.skip("clang not installed")
    b = _helper_build(drops["fixed"], tmp_path, COMPILERS[compiler](), opt)
    dis = subprocess.run(["arm-none-eabi-objdump", "-d", str(b.elf)], check=True,
                         capture_output=True, text=True).stdout
    assert "__aeabi_lmul" not in dis and "uxth" in dis  # the assembly, not a library call
    emu = Emulator(b)
    ops = _operands(400, seed=7)
    pairs = list(zip(ops[::2], ops[1::2]))
    assert _run(emu, "w_mul64", ops, 2) == [a * x for a, x in pairs]
    assert _run(emu, "w_mul64_c16", ops, 2) == [_sext16(c) * x * 65536 for c, x in pairs]
    quads = _operands(200, seed=8)[:4 * 300]
    want = [a * b_ + c * d + _sext16(b_) * c * 65536
            for a, b_, c, d in zip(quads[::4], quads[1::4], quads[2::4], quads[3::4])]
    assert _run(emu, "w_mac", quads, 4) == want
    # asmcgen_mac64 alone: accumulators up to +-2^62 (any sum with a product stays in int64)
    rng = random.Random(11)
    accs = [0, -1, 1, 2**62 - 1, -(2**62), 2**32 - 1, -(2**32)]
    accs += [rng.randint(-(2**62), 2**62 - 1) for _ in range(len(pairs) - len(accs))]
    macs = [w for acc, (a, x) in zip(accs, pairs)
            for w in (_sext32(acc & 0xFFFFFFFF), _sext32(acc >> 32), a, x)]
    assert _run(emu, "w_mac64", macs, 4) == [acc + a * x for acc, (a, x) in zip(accs, pairs)]
    small = [max(-(2**60), min(2**60, acc // 4)) for acc in accs]  # room for three products
    macs = [w for acc, (c, x) in zip(small, pairs)
            for w in (_sext32(acc & 0xFFFFFFFF), _sext32(acc >> 32), c, x)]
    assert _run(emu, "w_mac64_c16", macs, 4) == [
        acc + _sext16(c) * x * 65536 + _sext16(c) * x * 32768 + _sext16(x) * c
        for acc, (c, x) in zip(small, pairs)]


@needs_arm
def test_no_asm_switch_keeps_the_portable_form(drops, tmp_path):
    """ASMCGEN_NO_ASM: the portable C (no inline assembly), with the same exact products."""
    cc = [*COMPILERS["gcc"](), "-DASMCGEN_NO_ASM"]
    b = _helper_build(drops["fixed"], tmp_path, cc, "-O2")
    dis = subprocess.run(["arm-none-eabi-objdump", "-d", str(b.elf)], check=True,
                         capture_output=True, text=True).stdout
    assert "__aeabi_lmul" not in dis
    emu = Emulator(b)
    ops = _operands(100, seed=9)
    pairs = list(zip(ops[::2], ops[1::2]))
    assert _run(emu, "w_mul64", ops, 2) == [a * x for a, x in pairs]
    assert _run(emu, "w_mul64_c16", ops, 2) == [_sext16(c) * x * 65536 for c, x in pairs]


# -- the 16-bit coefficient drop --------------------------------------------------------------
def test_coefficients_are_int16_with_16_significant_bits(params16):
    for name in CONTROLLERS:
        prog = design.fixed_program(params16, name, EVIDENCE)
        assert prog.coef_bits == 16
        c16 = [n for n in prog.step if n.op == "param" and n.coef16]
        assert c16, name
        for n in c16:
            assert -(2**15) <= n.raw < 2**15
            value = prog.nominal(n)
            if value:  # at most half an LSB of an int16 with at least 14 significant bits
                assert abs(n.raw / 2.0**n.frac - value) <= 2.0 ** -(n.frac + 1)
                assert abs(n.raw) >= 2**13 or n.raw == round(value * 2.0**n.frac)
        for p in prog.params:
            assert p["bits"] in (16, 32)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_c16_drop_c_equals_python_model(params16, mod16, name):
    """2,000 one-step cases (declared ranges, outside them, extreme bit patterns) and the
    closed loop on paper-step: the C and the Python model bit for bit."""
    prog = design.fixed_program(params16, name, EVIDENCE)
    model, c = FixedModel(prog), CController(mod16, name)
    rng = np.random.default_rng(5)
    for _ in range(2000):
        inputs, state = fixed_random_case(rng, prog)
        model.state, model.ready = dict(state), True
        c.set_raw_state(state)
        assert model.step_raw(inputs) == c.step_raw(inputs), (inputs, state)
        assert model.state == c.raw_state()
    a = simulate(params16, "paper-step", name, make=lambda n, p: FixedModel(prog))
    b = simulate(params16, "paper-step", name, make=lambda n, p: CController(mod16, n))
    assert np.array_equal(a.torque, b.torque) and np.array_equal(a.force, b.force)


def test_c16_selftest_on_the_emulated_m0plus(drop16, tmp_path):
    """The golden vectors of the 16-bit drop pass on the emulated Cortex-M0+ (and M3), both
    optimisation levels: the assembly is bit-exact with the Python model."""
    if toolchain() is None:
        pytest.skip("arm-none-eabi-gcc not installed")
    for core in ("cortex-m0plus", "cortex-m3"):
        for opt in ("-O2", "-Os"):
            b = cross_build(drop16, core, opt, tmp_path / f"{core}{opt}")
            assert selftest_on_target(Emulator(b)) == (0, 0), (core, opt)


def test_c16_closed_loop_against_float64(params, params16):
    """paper-step, ASMC-DOB with 16-bit coefficients against the float64 reference: the same
    status bits at every step, and after settling the force within the 32-bit drop's
    tolerance (0.1 N, tests/test_fixed_point.py) plus the steady-state offset the quantised
    coefficients can cause: the prefilter's DC gain error times the set-point. The integral
    action and the disturbance observer remove a constant torque error (the per-step bound
    0.011 N*m is a worst case over the whole declared ranges), so the DC gain is what stays."""
    from firmware_sim.physics import axis_constants
    from firmware_sim.references import make_controller

    prog = design.fixed_program(params16, "asmc_dob", EVIDENCE)
    seen = {"fixed": [], "float64": []}

    def recorded(ctrl, key):
        step = ctrl.step

        def rec(*a):
            out = step(*a)
            seen[key].append(out.status)
            return out
        ctrl.step = rec
        return ctrl

    fx = simulate(params16, "paper-step", "asmc_dob",
                  make=lambda n, p: recorded(FixedModel(prog), "fixed"))
    fl = simulate(params, "paper-step", "asmc_dob",
                  make=lambda n, p: recorded(make_controller(n, p, axis_constants(p)), "float64"))
    assert len(seen["fixed"]) == len(fx.t) and seen["fixed"] == seen["float64"]
    gain_err = abs(prefilter_dc_gain(prog, False) / prefilter_dc_gain(prog, True) - 1.0)
    assert 0 < gain_err < 1e-4
    tol = 0.1 + gain_err * params["reference.force_step_n"]
    ss = fx.t >= fx.settle_start_s
    assert np.max(np.abs(fx.force - fl.force)[ss]) <= tol


def test_explain_prints_the_precision_cost(capsys, tmp_path):
    assert main(["generate", "--numeric", "fixed", "--coefficient-bits", "16", "--controller",
                 "pid", "--explain", "--out", str(tmp_path / "d")]) == 0
    out = capsys.readouterr().out
    assert "precision of 16-bit product coefficients" in out
    assert "prefilter DC gain" in out and "worst-case torque error" in out
    rel = [float(line.split()[-1]) for line in out.splitlines()
           if line.strip().endswith(tuple("0123456789")) and " int16 " in line]
    assert rel and max(rel) <= 2.0**-14  # at most half an LSB of >= 14 significant bits
    man = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert man["coefficient_bits"] == 16
    assert "--coefficient-bits 16" in man["regenerate"]["command"]
    assert "--coefficient-bits 16" in (tmp_path / "d" / "README.md").read_text()
    assert any(p.get("bits") == 16 and p["format"].endswith(" int16")
               for p in man["controllers"]["pid"]["params"])


def test_diff_reports_coefficient_bits_as_a_format_change(drops, drop16):
    d = diff_drops(drops["fixed"], drop16)
    texts = [c.text for c in d.changes if c.kind == "formats"]
    assert any(t.startswith("coefficient bits: 32 -> 16") for t in texts)
    assert d.breaking


def test_bad_coefficient_bits(tmp_path, capsys):
    assert main(["generate", "--numeric", "fixed", "--set", "fixed.coefficient_bits=24",
                 "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fixed.coefficient_bits" in err[0] and "16, 32" in err[0]
    assert not (tmp_path / "d").exists()
