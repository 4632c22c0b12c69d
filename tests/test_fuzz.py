"""Fuzzing the generated drops under ASan + UBSan, and the fixed-point helpers against the
Python semantics of firmware_sim/fixed_model.py (hypothesis, cffi API mode)."""
from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from fractions import Fraction

import pytest

from codegen.backends.fixed.qformat import INT32_MAX, INT32_MIN
from firmware_sim.fixed_model import align, rshift_round, sat32
from firmware_sim.fuzz import RUN_ENV, fuzz_drop, toolchain_problem

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

STEPS = 20_000
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
HYP = settings(max_examples=400, deadline=None, database=None)


@pytest.fixture(scope="session")
def sanitizers():
    problem = toolchain_problem()
    if problem:
        pytest.skip(problem)


# -- the fuzz -------------------------------------------------------------------------------
@pytest.mark.parametrize("numeric", ["float32", "float64", "fixed"])
def test_fuzz_drop(numeric, sanitizers, drops, params, tmp_path):
    drop = drops[numeric]
    res = fuzz_drop(drop, params, steps=STEPS, seed=20240606, workdir=tmp_path)
    assert res.sanitizer is None, res.sanitizer
    assert res.violation is None, res.violation
    assert res.ok, (res.returncode, res.stdout[-2000:], res.stderr[-2000:])
    assert res.compile_warnings == "", res.compile_warnings
    man = json.loads((drop / "manifest.json").read_text())
    assert list(res.counts) == list(man["controllers"])
    for name, c in res.counts.items():
        assert c["steps"] == STEPS, name
        # the bad-input paths were really taken, and so was the plain unsaturated path
        if numeric == "fixed":
            assert c["input_range"] > 0, name
            assert c["input_fault"] == 0 and c["numeric_fault"] == 0, name
        else:
            assert c["input_fault"] > 0, name
            assert c["bad_inputs"] > 0, name
        assert c["saturated"] > 0, name
        assert c["steps"] - c["saturated"] - c["input_fault"] - c["not_ready"] > STEPS // 10, name
        assert c["not_ready"] > 0 and c["resets"] > 0, name


PLANTS = {
    # a NaN speed is not flagged
    "float32-missing-input-fault": ("float32", "pid", """
    if (in->omega != in->omega) out->status = 0u;
""", "non-finite input: expected status INPUT_FAULT"),
    # one LSB above the limit while saturated
    "fixed-torque-over-limit": ("fixed", "smc", """
    if ((out->status & ASMCGEN_STATUS_SATURATED) && out->torque > 0) out->torque += 1;
""", "|torque| above the torque limit"),
    # signed overflow in the controller: a sanitizer report
    "float32-signed-overflow": ("float32", "asmc_dob", """
    if (in->force_ref > 600.0f) {
        static volatile int32_t big = INT32_MAX;
        int32_t x = big;
        x += (int32_t)(in->force_ref > 0.0f);
        big = x;
    }
""", None),
}


@pytest.mark.parametrize("plant", list(PLANTS))
def test_fuzz_finds_planted_bugs(plant, sanitizers, drops, params, tmp_path):
    """The checks are not vacuous: a wrapper around one step function (the drop otherwise as
    generated) with a planted bug makes the fuzz fail the way it should."""
    numeric, name, code, expect = PLANTS[plant]
    drop = tmp_path / "drop"
    shutil.copytree(drops[numeric], drop)
    src = drop / f"{name}.c"
    src.rename(drop / f"{name}_orig.c")
    src.write_text(
        f"#define {name}_step {name}_step_orig\n#include \"{name}_orig.c\"\n#undef {name}_step\n"
        f"void {name}_step({name}_state_t *st, const {name}_input_t *in, {name}_output_t *out);\n"
        f"void {name}_step({name}_state_t *st, const {name}_input_t *in, {name}_output_t *out)\n"
        f"{{\n    {name}_step_orig(st, in, out);{code}}}\n")
    res = fuzz_drop(drop, params, steps=STEPS, seed=3, workdir=tmp_path / "build")
    assert not res.ok
    assert res.failed_controller == name
    if expect is None:
        assert res.sanitizer and "signed integer overflow" in res.sanitizer, res.stderr[-2000:]
    else:
        assert res.sanitizer is None, res.sanitizer
        assert res.violation and expect in res.violation, res.stdout[-2000:]
        assert f"controller={name}" in res.violation


# -- the fixed-point helpers against the Python semantics ----------------------------------
HELPERS_CDEF = """
int32_t w_sat32(int64_t x);
int64_t w_rsr64(int64_t x, unsigned s);
int32_t w_rsr64_hi(int64_t x);
int64_t w_lsl64(int64_t x, unsigned s);
int32_t w_lsl_sat32(int32_t x, unsigned s);
int32_t w_clamp_i32(int32_t x, int32_t lo, int32_t hi);
int32_t w_min_i32(int32_t a, int32_t b);
int32_t w_max_i32(int32_t a, int32_t b);
int32_t w_abs_sat32(int32_t x);
int32_t w_sgn_i32(int32_t x);
int32_t w_rsr32(int32_t x, unsigned s);
int32_t w_abs32(int32_t x);
int32_t w_rsr32_small(int32_t x, unsigned s);
int64_t w_mul64(int32_t a, int32_t b);
int64_t w_mul64_halves(int32_t a, int32_t b);
int64_t w_mul64_c16s(int32_t c, int32_t x, unsigned s);
int64_t w_mul64_c16s_halves(int32_t c, int32_t x, unsigned s);
int64_t w_mac64(int64_t acc, int32_t a, int32_t b);
int64_t w_mac64_halves(int64_t acc, int32_t a, int32_t b);
int32_t w_add_sat32(int32_t a, int32_t b);
int32_t w_add_sat32_portable(int32_t a, int32_t b);
int64_t w_mulsgn64(int32_t x, int32_t sg);
int32_t w_mulsgn32(int32_t x, int32_t sg);
int64_t w_asr64_words(int64_t x, unsigned n);
int64_t w_asr64_words_halves(int64_t x, unsigned n);
"""
HELPERS_SRC = """
#include "asmcgen_fixed.h"
int32_t w_sat32(int64_t x) { return asmcgen_sat32(x); }
int64_t w_rsr64(int64_t x, unsigned s) { return asmcgen_rsr64(x, s); }
int32_t w_rsr64_hi(int64_t x) { return asmcgen_rsr64_hi(x); }
int64_t w_lsl64(int64_t x, unsigned s) { return asmcgen_lsl64(x, s); }
int32_t w_lsl_sat32(int32_t x, unsigned s) { return asmcgen_lsl_sat32(x, s); }
int32_t w_clamp_i32(int32_t x, int32_t lo, int32_t hi) { return asmcgen_clamp_i32(x, lo, hi); }
int32_t w_min_i32(int32_t a, int32_t b) { return asmcgen_min_i32(a, b); }
int32_t w_max_i32(int32_t a, int32_t b) { return asmcgen_max_i32(a, b); }
int32_t w_abs_sat32(int32_t x) { return asmcgen_abs_sat32(x); }
int32_t w_sgn_i32(int32_t x) { return asmcgen_sgn_i32(x); }
int32_t w_rsr32(int32_t x, unsigned s) { return asmcgen_rsr32(x, s); }
int32_t w_abs32(int32_t x) { return asmcgen_abs32(x); }
int32_t w_rsr32_small(int32_t x, unsigned s) { return asmcgen_rsr32_small(x, s); }
int64_t w_mul64(int32_t a, int32_t b) { return asmcgen_mul64(a, b); }
int64_t w_mul64_c16s(int32_t c, int32_t x, unsigned s) { return asmcgen_mul64_c16s(c, x, s); }
int64_t w_mac64(int64_t acc, int32_t a, int32_t b) { return asmcgen_mac64(acc, a, b); }
int32_t w_add_sat32(int32_t a, int32_t b) { return asmcgen_add_sat32(a, b); }
int64_t w_mulsgn64(int32_t x, int32_t sg) { return asmcgen_mulsgn64(x, sg); }
int32_t w_mulsgn32(int32_t x, int32_t sg) { return asmcgen_mulsgn32(x, sg); }
int64_t w_asr64_words(int64_t x, unsigned n) { return asmcgen_asr64_words(x, n); }
/* the Thumb-1 product and the non-GNU saturating add, built on the host */
#undef ASMCGEN_FIXED_H
#define ASMCGEN_MUL64_HALVES
#define asmcgen_sat32 h_sat32
#define asmcgen_rsr64 h_rsr64
#define asmcgen_rsr64_hi h_rsr64_hi
#define asmcgen_rsr32 h_rsr32
#define asmcgen_mul64 h_mul64
#define asmcgen_mul64_c16 h_mul64_c16
#define asmcgen_mul64_c16s h_mul64_c16s
#define asmcgen_mac64 h_mac64
#define asmcgen_mac64_c16 h_mac64_c16
#define asmcgen_mac64_c16s h_mac64_c16s
#undef ASMCGEN_REREAD
#define asmcgen_mulsgn64 h_mulsgn64
#define asmcgen_mulsgn32 h_mulsgn32
#define asmcgen_lsl64 h_lsl64
#define asmcgen_lsl_sat32 h_lsl_sat32
#define asmcgen_clamp_i32 h_clamp_i32
#define asmcgen_min_i32 h_min_i32
#define asmcgen_max_i32 h_max_i32
#define asmcgen_abs_sat32 h_abs_sat32
#define asmcgen_abs32 h_abs32
#define asmcgen_rsr32_small h_rsr32_small
#define asmcgen_sgn_i32 h_sgn_i32
#define asmcgen_add_sat32 h_add_sat32
#define asmcgen_asr32 h_asr32
#define asmcgen_asr64 h_asr64
#define asmcgen_asr64_words h_asr64_words
#define asmcgen_affine_raw h_affine_raw
#pragma push_macro("__GNUC__")
#undef __GNUC__
#include "asmcgen_fixed.h"
#pragma pop_macro("__GNUC__")
int64_t w_mul64_halves(int32_t a, int32_t b) { return h_mul64(a, b); }
int64_t w_mul64_c16s_halves(int32_t c, int32_t x, unsigned s) { return h_mul64_c16s(c, x, s); }
int64_t w_mac64_halves(int64_t acc, int32_t a, int32_t b) { return h_mac64(acc, a, b); }
int32_t w_add_sat32_portable(int32_t a, int32_t b) { return h_add_sat32(a, b); }
int64_t w_asr64_words_halves(int64_t x, unsigned n) { return h_asr64_words(x, n); }
"""


@pytest.fixture(scope="session")
def helpers(drops, tmp_path_factory):
    if shutil.which("gcc") is None:
        pytest.skip("gcc not installed")
    import cffi

    drop = drops["fixed"]
    out = tmp_path_factory.mktemp("fixed-helpers")
    modname = "_asmcgen_fixed_helpers_" + out.name.replace("-", "_")
    ffi = cffi.FFI()
    ffi.cdef(HELPERS_CDEF)
    ffi.set_source(modname, HELPERS_SRC, include_dirs=[str(drop)],
                   extra_compile_args=["-std=c99", "-O2"])
    so = ffi.compile(tmpdir=str(out), verbose=False)
    spec = importlib.util.spec_from_file_location(modname, so)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    sys.modules[modname] = mod
    return mod.lib


# The model's statement of each operation (firmware_sim/fixed_model.py): sat32 and
# rshift_round are functions there; lsl_sat32 is a "convert" to more fractional bits,
# sat32(align(x, 0, s)); abs, sgn, min, max and the input clamp are written inline in
# FixedModel._eval, restated here in the same words.
def model_abs(x):
    return INT32_MAX if x == INT32_MIN else abs(x)


def model_sgn(x):
    return (x > 0) - (x < 0)


def model_clamp(x, lo, hi):
    return min(max(x, lo), hi)


int32 = st.integers(INT32_MIN, INT32_MAX)
int64 = st.integers(INT64_MIN, INT64_MAX)
RSR_X = 2**62 - 1  # |x| < 2^62


@HYP
@given(x=st.integers(-RSR_X, RSR_X), s=st.integers(1, 62))
@example(x=RSR_X, s=62)
@example(x=-RSR_X, s=62)
@example(x=RSR_X, s=1)
@example(x=-RSR_X, s=1)
@example(x=-1, s=1)  # -1/2 rounds to 0 (ties toward +infinity)
@example(x=1, s=1)
@example(x=-3, s=1)  # -3/2 rounds to -1
def test_rsr64(helpers, x, s):
    got = helpers.w_rsr64(x, s)
    assert got == rshift_round(x, s) == align(x, s, 0)
    assert got == math.floor(Fraction(x, 2**s) + Fraction(1, 2))


@HYP
@given(x=st.integers(INT64_MIN, INT32_MAX * 2**32 + 2**31 - 1))
@example(x=INT64_MIN)  # INT32_MIN
@example(x=INT32_MAX * 2**32 + 2**31 - 1)  # rounds to INT32_MAX
@example(x=-(2**31))  # -1/2 rounds to 0
@example(x=2**31)  # 1/2 rounds to 1
def test_rsr64_hi(helpers, x):
    """The high word rounded (ties toward +infinity), for every int64 x whose result fits
    int32 (every x below 2^63 - 2^31: the high word of an int64 always fits)."""
    assert helpers.w_rsr64_hi(x) == rshift_round(x, 32) == math.floor(Fraction(x, 2**32) + Fraction(1, 2))


@HYP
@given(x=st.integers(-(2**63), 2**63 - 1), n=st.integers(0, 31))
@example(x=-(2**63), n=31)
@example(x=2**63 - 1, n=31)
@example(x=-1, n=1)
@example(x=-(2**32), n=0)
def test_asr64_words_is_floor(helpers, x, n):
    """The word-wise shift of the sensor helpers (no 64-bit shift by a variable count)."""
    assert helpers.w_asr64_words(x, n) == helpers.w_asr64_words_halves(x, n) == x >> n


EDGES32 = (INT32_MIN, INT32_MIN + 1, -65536, -65535, -1, 0, 1, 65535, 65536, INT32_MAX)


@HYP
@given(x=int32, s=st.integers(1, 31))
@example(x=INT32_MAX, s=1)
@example(x=INT32_MIN, s=1)
@example(x=INT32_MIN, s=31)
@example(x=INT32_MAX, s=31)
@example(x=-1, s=1)
@example(x=-3, s=1)
def test_rsr32_is_the_same_rounding(helpers, x, s):
    assert helpers.w_rsr32(x, s) == rshift_round(x, s)
    if x + 2 ** (s - 1) <= INT32_MAX:  # the only place the generator emits the short form
        assert helpers.w_rsr32_small(x, s) == rshift_round(x, s)


@HYP
@given(a=int32 | st.sampled_from(EDGES32), b=int32 | st.sampled_from(EDGES32))
def test_mul64_both_forms_exact(helpers, a, b):
    """The product is exact in both forms: (int64_t)a * b and the four 16x16 products of the
    Thumb-1 form (built here on the host with ASMCGEN_MUL64_HALVES)."""
    assert helpers.w_mul64(a, b) == a * b
    assert helpers.w_mul64_halves(a, b) == a * b


@HYP
@given(acc=st.integers(-(2**62), 2**62 - 1) | st.sampled_from([0, -1, 2**62 - 1, -(2**62)]),
       a=int32 | st.sampled_from(EDGES32), b=int32 | st.sampled_from(EDGES32))
def test_mac64_both_forms_exact(helpers, acc, a, b):
    """The product accumulated (the step's sums of products) is exact in both forms, for any
    accumulator whose sum with any product stays in int64 (|product| <= 2^62)."""
    assert helpers.w_mac64(acc, a, b) == acc + a * b
    assert helpers.w_mac64_halves(acc, a, b) == acc + a * b


@HYP
@given(c=int32 | st.sampled_from(EDGES32), x=int32 | st.sampled_from(EDGES32),
       s=st.integers(0, 16))
def test_mul64_c16s_both_forms_exact(helpers, c, x, s):
    """The 16-bit coefficient product c16 * x * 2^s (c16: c's low 16 bits, signed), in the
    host form and the two-MULS Thumb-1 form built on the host."""
    c16 = ((c & 0xFFFF) ^ 0x8000) - 0x8000
    assert helpers.w_mul64_c16s(c, x, s) == c16 * x * 2**s
    assert helpers.w_mul64_c16s_halves(c, x, s) == c16 * x * 2**s


@HYP
@given(a=int32 | st.sampled_from(EDGES32), b=int32 | st.sampled_from(EDGES32))
def test_add_sat32_both_forms(helpers, a, b):
    assert helpers.w_add_sat32(a, b) == sat32(a + b)
    assert helpers.w_add_sat32_portable(a, b) == sat32(a + b)


@HYP
@given(x=st.integers(INT32_MIN + 1, INT32_MAX))
@example(x=INT32_MIN + 1)
@example(x=INT32_MAX)
def test_abs32(helpers, x):
    assert helpers.w_abs32(x) == abs(x) == model_abs(x)


@HYP
@given(x=int32, sg=st.sampled_from((-1, 0, 1)))
@example(x=INT32_MIN, sg=-1)
def test_mulsgn(helpers, x, sg):
    assert helpers.w_mulsgn64(x, sg) == x * sg
    if x != INT32_MIN:  # the 32-bit form is emitted only where |x| < 2^31
        assert helpers.w_mulsgn32(x, sg) == x * sg


@HYP
@given(x=int64)
@example(x=INT64_MIN)
@example(x=INT64_MAX)
@example(x=INT32_MAX + 1)
@example(x=INT32_MIN - 1)
@example(x=INT32_MAX)
@example(x=INT32_MIN)
def test_sat32(helpers, x):
    assert helpers.w_sat32(x) == sat32(x)


@HYP
@given(x=int32, s=st.integers(0, 62))
@example(x=INT32_MIN, s=62)
@example(x=INT32_MAX, s=62)
@example(x=INT32_MIN, s=31)
@example(x=INT32_MIN, s=30)
@example(x=-1, s=31)
@example(x=1, s=30)
@example(x=0, s=62)
@example(x=-1, s=0)
def test_lsl_sat32(helpers, x, s):
    assert helpers.w_lsl_sat32(x, s) == sat32(align(x, 0, s)) == sat32(x * 2**s)


@HYP
@given(data=st.data(), s=st.integers(0, 62))
def test_lsl64(helpers, data, s):
    bound = 2 ** (63 - s) - 1  # |x| * 2^s < 2^63
    x = data.draw(st.one_of(st.integers(-bound, bound), st.sampled_from([bound, -bound, 0, 1, -1])))
    assert helpers.w_lsl64(x, s) == x * 2**s == align(x, 0, s)


@HYP
@given(x=int32)
@example(x=INT32_MIN)
@example(x=INT32_MIN + 1)
@example(x=INT32_MAX)
@example(x=0)
@example(x=-1)
def test_abs_sat32(helpers, x):
    assert helpers.w_abs_sat32(x) == model_abs(x)


@HYP
@given(x=int32)
@example(x=INT32_MIN)
@example(x=INT32_MAX)
@example(x=0)
@example(x=-1)
@example(x=1)
def test_sgn_i32(helpers, x):
    assert helpers.w_sgn_i32(x) == model_sgn(x)


@HYP
@given(x=int32, a=int32, b=int32)
@example(x=INT32_MIN, a=INT32_MIN, b=INT32_MAX)
@example(x=INT32_MAX, a=INT32_MIN, b=INT32_MAX)
@example(x=0, a=0, b=0)
@example(x=INT32_MIN, a=INT32_MAX, b=INT32_MAX)
def test_clamp_min_max(helpers, x, a, b):
    lo, hi = min(a, b), max(a, b)
    assert helpers.w_clamp_i32(x, lo, hi) == model_clamp(x, lo, hi)
    assert helpers.w_min_i32(x, a) == min(x, a)
    assert helpers.w_max_i32(x, a) == max(x, a)


# -- the helpers under UBSan on boundary values --------------------------------------------
def _boundary_cases():
    """(helper, args) at the edges of each helper's documented domain."""
    i32 = [INT32_MIN, INT32_MIN + 1, -2, -1, 0, 1, 2, INT32_MAX - 1, INT32_MAX]
    i64 = [INT64_MIN, INT64_MIN + 1, INT32_MIN - 1, *i32, INT32_MAX + 1, INT64_MAX - 1, INT64_MAX]
    cases = [("sat32", (x,)) for x in i64]
    for s in range(1, 63):
        xs = {RSR_X, -RSR_X, 2**61, -(2**61), 2**s - 1, -(2**s) + 1, 2 ** (s - 1), -(2 ** (s - 1)),
              2 ** (s - 1) - 1, -(2 ** (s - 1)) - 1, 0, 1, -1, INT32_MIN, INT32_MAX}
        cases += [("rsr64", (x, s)) for x in sorted(x for x in xs if abs(x) <= RSR_X)]
    for s in range(0, 63):
        b = 2 ** (63 - s) - 1
        cases += [("lsl64", (x, s)) for x in (b, -b, 0, 1, -1)]
        cases += [("lsl_sat32", (x, s)) for x in i32]
    pairs = [(INT32_MIN, INT32_MAX), (0, 0), (-1, 1), (INT32_MIN, INT32_MIN), (INT32_MAX, INT32_MAX),
             (INT32_MIN, 0), (0, INT32_MAX)]
    cases += [("clamp_i32", (x, lo, hi)) for x in i32 for lo, hi in pairs]
    cases += [(f, (a, b)) for f in ("min_i32", "max_i32") for a in i32 for b in i32]
    cases += [(f, (x,)) for f in ("abs_sat32", "sgn_i32") for x in i32]
    return cases


def _model(helper, args):
    return {
        "sat32": lambda x: sat32(x),
        "rsr64": lambda x, s: rshift_round(x, s),
        "lsl64": lambda x, s: x * 2**s,
        "lsl_sat32": lambda x, s: sat32(align(x, 0, s)),
        "clamp_i32": model_clamp,
        "min_i32": min,
        "max_i32": max,
        "abs_sat32": model_abs,
        "sgn_i32": model_sgn,
    }[helper](*args)


def _c_int(x: int) -> str:
    # INT64_MIN has no literal
    return "INT64_MIN" if x == INT64_MIN else f"INT64_C({x})"


@pytest.mark.parametrize("opt", ["-O0", "-O2"])
def test_helpers_ubsan_boundaries(opt, sanitizers, drops, tmp_path):
    drop = drops["fixed"]
    cases = _boundary_cases()
    calls = []
    for k, (helper, args) in enumerate(cases):
        cargs = ", ".join(
            f"(unsigned){a}" if (helper in ("rsr64", "lsl64", "lsl_sat32") and j == 1)
            else (f"v64[{k}][{j}]" if helper in ("sat32", "rsr64", "lsl64") else f"(int32_t)v64[{k}][{j}]")
            for j, a in enumerate(args))
        calls.append(f'    printf("%d %" PRId64 "\\n", {k}, (int64_t)asmcgen_{helper}({cargs}));')
    table = ",\n".join("    {" + ", ".join(_c_int(a) for a in (*args, 0, 0, 0)[:3]) + "}"
                       for _, args in cases)
    src = tmp_path / "helpers_ubsan.c"
    src.write_text(
        "#include <inttypes.h>\n#include <stdint.h>\n#include <stdio.h>\n#include \"asmcgen_fixed.h\"\n"
        f"static volatile int64_t v64[{len(cases)}][3] = {{\n{table}\n}};\n"
        "int main(void)\n{\n" + "\n".join(calls) + "\n    return 0;\n}\n")
    exe = tmp_path / "helpers_ubsan"
    cmd = ["gcc", "-std=c99", opt, "-g", "-fsanitize=undefined", "-fno-sanitize-recover=all",
           "-Wall", "-Wextra", f"-I{drop}", str(src), "-o", str(exe)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    r = subprocess.run([str(exe)], capture_output=True, text=True, env={**os.environ, **RUN_ENV})
    assert "runtime error" not in r.stderr and r.stderr == "", r.stderr
    assert r.returncode == 0
    got = dict(tuple(map(int, line.split())) for line in r.stdout.splitlines())
    assert len(got) == len(cases)
    bad = [(h, a, got[k], _model(h, a)) for k, (h, a) in enumerate(cases) if got[k] != _model(h, a)]
    assert not bad, bad[:10]
