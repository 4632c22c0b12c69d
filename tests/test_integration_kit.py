"""Issue 11, part 5: the integration kit of every drop. The Make fragment builds, links and
drops the unused golden vectors (host gcc; arm-none-eabi-gcc for the size); the example has a
header and compiles with -Wmissing-prototypes, and its enable/disable requests work; the
inputs' declared ranges are in every header and manifest; the README's integration section,
with the status table of the bits the back end can set; the fixed drop's integer sensor
helpers agree with to_raw of the physical value; the self-test's wording and figures."""
from __future__ import annotations

import json
import math
import re
import shutil
import struct
import subprocess
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from asmcgen.cli import main
from codegen import build_flags, controllers
from codegen.backends import get_backend
from codegen.backends.fixed.sensors import INT32_MAX, INT32_MIN, affine_helper
from codegen.backends.inputs import input_ranges
from codegen.cost_table import read_cost_table
from codegen.status import BY_NAME, STATUS_BITS, trip_mask
from firmware_sim.cbuild import CController
from firmware_sim.fixed_model import to_raw
from firmware_sim.pil import TARGETS, Emulator, cross_build, selftest_cost, step_cost, toolchain

ROOT = Path(__file__).resolve().parent.parent
CONTROLLERS = controllers.names()
STRICT = list(build_flags.WARNINGS)
PROTOTYPES = ["-Wmissing-prototypes", "-Wstrict-prototypes", "-Wold-style-definition",
              "-Wredundant-decls"]
NUMERICS = ("float32", "float64", "fixed")
needs_arm = pytest.mark.skipif(toolchain() is None,
                               reason="arm-none-eabi-gcc not installed (CI installs it)")
needs_make = pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")


def _run(cmd, **kw):
    p = subprocess.run(cmd, capture_output=True, text=True, **kw)
    assert p.returncode == 0, f"{' '.join(map(str, cmd))}\n{p.stdout}\n{p.stderr}"
    return p.stdout


def _manifest(drop: Path) -> dict:
    return json.loads((drop / "manifest.json").read_text())


def _vector_rows(drop: Path, name: str, guards: bool = False) -> list[dict]:
    """The golden vectors of a drop's controller, read back from <name>_vectors.h (``guards``:
    its guard cases instead, whose float values are IEEE-754 bit patterns)."""
    text = (drop / f"{name}_vectors.h").read_text()
    cut = text.index("_GUARD_COUNT")
    text = text[cut:] if guards else text[:cut]

    def num(v):
        if v.startswith("0x"):  # a bit pattern: binary32 (8 hex digits) or binary64 (16)
            digits = v[2:].rstrip("ul")
            fmt = ("<I", "<f") if len(digits) == 8 else ("<Q", "<d")
            return struct.unpack(fmt[1], struct.pack(fmt[0], int(digits, 16)))[0]
        return float(v.rstrip("f")) if re.search(r"[.ef]", v) else int(v)

    def nums(t):
        return [num(x.strip()) for x in t.split(",")]

    return [{"inputs": nums(m.group(1)), "state": nums(m.group(2)), "outputs": nums(m.group(3)),
             "status": int(m.group(4)), "next": nums(m.group(5))}
            for m in re.finditer(r"^\s*\{\{(.*?)\}, \{(.*?)\}, \{(.*?)\}, (\d+)u, \{(.*?)\}\},?$",
                                 text, re.M)]


def _vector_symbols(nm: str, exe: Path) -> set[str]:
    """The controllers whose golden or guard vectors the image holds."""
    return {m for m in re.findall(r"\b(\w+)_(?:vectors|guards)\b", _run([nm, str(exe)]))}


# -- the Make fragment ----------------------------------------------------------------------
APP = r"""
#include <stdint.h>
#include "asmc_dob.h"
#include "asmcgen_selftest.h"
#ifdef HOSTED
#include <stdio.h>
#endif

volatile uint32_t sink;
void app_entry(void);

void app_entry(void)
{
    static asmc_dob_state_t st;
    static asmc_dob_input_t in;
    asmc_dob_output_t out;
#if USE_SENSORS
    in.theta = asmc_dob_theta_from_counts((int32_t)sink);
    in.omega = asmc_dob_omega_from_counts_per_sample((int32_t)sink);
    in.force = asmc_dob_force_from_adc((int32_t)sink);
#endif
    asmc_dob_init(&st, &asmc_dob_params_default);
    asmc_dob_reset(&st, &in);
    asmc_dob_step(&st, &in, &out);
    sink = out.status;
#if CALL_SELFTEST
    {
        DEV_T dev;
        const int32_t failures = asmc_dob_selftest(&dev);
        sink += (uint32_t)failures;
#ifdef HOSTED
        printf("selftest %d\n", (int)failures);
#endif
    }
#endif
}

#ifdef HOSTED
int main(void)
{
    app_entry();
    printf("status %u\n", (unsigned)sink);
    return 0;
}
#endif
"""

MAKEFILE = """\
ASMCGEN_DIR := {drop}
include $(ASMCGEN_DIR)/asmcgen.mk
CFLAGS := {cflags} $(ASMCGEN_WARNINGS)
APP_FLAGS = $(CFLAGS) $(ASMCGEN_CFLAGS) $(ASMCGEN_INCLUDES) -DCALL_SELFTEST=$(CALL) \\
    -DUSE_SENSORS=$(SENSORS) -DDEV_T=$(DEV_T) $(EXTRA)

# the drop's objects, the self-test linked whether it is called or not
app.elf: app.c $(ASMCGEN_OBJECTS) $(ASMCGEN_SELFTEST_OBJECTS)
\t$(CC) $(APP_FLAGS) $^ $(LDFLAGS) $(ASMCGEN_LDFLAGS) -o $@

# the fragment's static libraries
applib.elf: app.c $(ASMCGEN_LIB) $(ASMCGEN_SELFTEST_LIB)
\t$(CC) $(APP_FLAGS) app.c $(ASMCGEN_LIB) $(ASMCGEN_SELFTEST_LIB) $(LDFLAGS) \\
\t    $(ASMCGEN_LDFLAGS) -o $@
"""


def _make(work: Path, target: str, variant: str, *, call: int, drop: Path, cc="gcc",
          cflags="-O2", ldflags="", extra="", sensors=0, overrides=(), default_goal=False):
    """Build ``target`` with the fragment in its own folder (one per variant: make does not
    rebuild on a change of flags); ``default_goal``: by a plain ``make``, ``target`` being the
    first rule of the project's Makefile (the fragment, included before it, must not take
    the default goal)."""
    d = work / variant
    d.mkdir(parents=True, exist_ok=True)
    (d / "app.c").write_text(APP)
    (d / "Makefile").write_text(MAKEFILE.format(drop=drop, cflags=cflags))
    ctype = _manifest(drop)["controllers"]["asmc_dob"]["inputs"][0]["ctype"]
    ar = "ar" if cc == "gcc" else cc.replace("gcc", "ar")
    goal = [] if default_goal else [target]
    _run(["make", "-s", "-C", str(d), *goal, f"CC={cc}", f"AR={ar}", f"CALL={call}",
          f"SENSORS={sensors}", f"DEV_T={ctype}", f"LDFLAGS={ldflags}", f"EXTRA={extra}",
          *overrides])
    return d / target


@needs_make
@pytest.mark.parametrize("numeric", ["float32", "fixed"])
def test_make_fragment_links_and_drops_the_unused_vectors_on_the_host(drops, tmp_path, numeric):
    """Built with the fragment's flags the app links and runs (the self-test passes); the
    self-test's vectors are dropped when it is not called, only the called controller's stay
    when one is. Without the flags the vectors stay: the check can fail."""
    drop = drops[numeric]
    kw = dict(drop=drop, extra="-DHOSTED")
    backend_flags = " ".join(f for f, _, _ in get_backend(numeric).cflags)

    exe = _make(tmp_path, "app.elf", "none", call=0, default_goal=True, **kw)
    assert _vector_symbols("nm", exe) == set()
    exe = _make(tmp_path, "app.elf", "one", call=1, **kw)
    assert _vector_symbols("nm", exe) == {"asmc_dob"}
    assert "selftest 0" in _run([str(exe)])
    exe = _make(tmp_path, "applib.elf", "lib", call=1, **kw)
    assert _vector_symbols("nm", exe) == {"asmc_dob"}
    assert "selftest 0" in _run([str(exe)])

    # without --gc-sections everything linked stays; without -ffunction-sections
    # -fdata-sections one self-test keeps every controller's vectors
    exe = _make(tmp_path, "app.elf", "no-gc", call=0, overrides=["ASMCGEN_LDFLAGS="], **kw)
    assert _vector_symbols("nm", exe) == set(CONTROLLERS)
    exe = _make(tmp_path, "app.elf", "no-sections", call=1,
                overrides=[f"ASMCGEN_CFLAGS={backend_flags}"], **kw)
    assert _vector_symbols("nm", exe) == set(CONTROLLERS)


def _flash(elf: Path) -> int:
    size = Path(toolchain()).with_name("arm-none-eabi-size")
    out = _run([str(size), "-A", str(elf)])
    return sum(int(m.group(2)) for m in re.finditer(r"^\.(text|rodata|data)\S*\s+(\d+)", out, re.M))


@needs_arm
@needs_make
@pytest.mark.parametrize("numeric", ["float32", "fixed"])
def test_make_fragment_on_the_target_links_without_libraries(drops, tmp_path, numeric):
    """The fragment with arm-none-eabi-gcc for the drop's smallest core (M4F for float32,
    M0+ for fixed), linked with -nostdlib (no libc, no libgcc: the fixed drop's sensor helpers
    included): without the self-test the image holds no vector; calling one controller's
    self-test adds its vectors and not the others'."""
    target = {"float32": "cortex-m4f", "fixed": "cortex-m0plus"}[numeric]
    gcc = toolchain()
    nm = str(Path(gcc).with_name("arm-none-eabi-nm"))
    cpu = " ".join(TARGETS[target].cflags)
    kw = dict(drop=drops[numeric], cc=gcc, cflags=f"{cpu} -Os -ffreestanding",
              ldflags=f"{cpu} -nostdlib -nostartfiles -Wl,-e,app_entry",
              sensors=int(numeric == "fixed"))
    base = _make(tmp_path, "applib.elf", "none", call=0, **kw)
    one = _make(tmp_path, "applib.elf", "one", call=1, **kw)
    assert _vector_symbols(nm, base) == set()
    assert _vector_symbols(nm, one) == {"asmc_dob"}
    sizes = {m.group(2): int(m.group(1), 16) for m in re.finditer(
        r"^[0-9a-f]+ ([0-9a-f]+) \w (\w+_(?:vectors|guards))$",
        _run([nm, "-S", str(_make(tmp_path, "app.elf", "all", call=1,
                                    overrides=["ASMCGEN_LDFLAGS="], **kw))]), re.M)}
    assert set(sizes) == {f"{n}_{t}" for n in CONTROLLERS for t in ("vectors", "guards")}
    grown = _flash(one) - _flash(base)
    tables = sizes["asmc_dob_vectors"] + sizes["asmc_dob_guards"]
    assert tables <= grown < tables + 4096
    # the controller alone: less than any controller's vectors
    assert _flash(base) < min(v for k, v in sizes.items() if k.endswith("_vectors"))


def test_fragment_flags_are_the_manifests_and_the_readmes(drops):
    for numeric in NUMERICS:
        d = drops[numeric]
        mk = (d / "asmcgen.mk").read_text()
        ctx = build_flags.context(get_backend(numeric))
        assert f"ASMCGEN_CFLAGS := {ctx['cflags_text']}\n" in mk
        assert f"ASMCGEN_LDFLAGS := {ctx['ldflags_text']}\n" in mk
        man = _manifest(d)
        assert man["build"]["cflags"] == ctx["cflags_text"].split()
        assert man["build"]["ldflags"] == ["-Wl,--gc-sections"]
        srcs = re.search(r"^ASMCGEN_SOURCES := \$\(addprefix \$\(ASMCGEN_DIR\)/,(.*)\)$", mk,
                         re.M).group(1).split()
        assert srcs == man["sources"]
        readme = (d / "README.md").read_text()
        for row in ctx["cflags"] + ctx["ldflags"]:
            assert f"| `{row['flag']}` | {row['why']} | {row['omitted']} |" in readme
        assert ("-ffp-contract=off" in ctx["cflags_text"]) == (numeric != "fixed")
        assert "-ffunction-sections -fdata-sections" in ctx["cflags_text"]


# -- the example ----------------------------------------------------------------------------
@pytest.mark.parametrize("compiler", ["gcc", "clang"])
@pytest.mark.parametrize("numeric", NUMERICS)
def test_every_source_has_prototypes(drops, tmp_path, compiler, numeric):
    """Every .c of the drop, the example included, under the strict warnings plus
    -Wmissing-prototypes -Wstrict-prototypes; every header from C++ as well."""
    if shutil.which(compiler) is None:
        pytest.skip(f"{compiler} not installed")
    d = drops[numeric]
    assert (d / "example_integration.h").exists()
    for src in sorted(d.glob("*.c")):
        _run([compiler, *STRICT, *PROTOTYPES, "-O2", "-c", str(src), "-o",
              str(tmp_path / "x.o")])
    cxx = {"gcc": "g++", "clang": "clang++"}[compiler]
    if shutil.which(cxx):
        man = _manifest(d)
        src = tmp_path / "all.cpp"
        src.write_text("".join(f'#include "{h}"\n' for h in man["headers"] + man["example_headers"]
                               if not h.endswith("_vectors.h")) + "int main() { return 0; }\n")
        _run([cxx, "-std=c++11", "-Wall", "-Wextra", "-Wpedantic", "-Wconversion", "-Werror",
              "-I", str(d), "-c", str(src), "-o", str(tmp_path / "x.o")])


def test_example_without_its_header_fails_missing_prototypes(drops, tmp_path):
    """The prototype check can fail: the example without its header's declarations."""
    d = tmp_path / "d"
    shutil.copytree(drops["float32"], d)
    h = (d / "example_integration.h").read_text()
    (d / "example_integration.h").write_text(re.sub(r"void axis_controller_\w+\(void\);", "", h))
    p = subprocess.run(["gcc", *STRICT, *PROTOTYPES, "-c", str(d / "example_integration.c"),
                        "-o", str(tmp_path / "x.o")], capture_output=True, text=True)
    assert p.returncode != 0 and "missing-prototypes" in p.stderr


HOOKS = r"""
#include <stdint.h>
#include <stdio.h>
#include "example_integration.h"
#include "asmc_dob.h"

static CTYPE g_theta, g_omega, g_force, g_ref, g_torque;
static uint32_t g_status;

CTYPE drive_encoder_angle_rad(void) { return g_theta; }
CTYPE drive_speed_rad_s(void) { return g_omega; }
CTYPE drive_load_cell_n(void) { return g_force; }
CTYPE drive_force_setpoint_n(void) { return g_ref; }
void drive_set_torque_nm(CTYPE torque) { g_torque = torque; }
void drive_report_status(uint32_t status) { g_status = status; }

static void tick(const char *what)
{
    axis_controller_timer_isr();
    printf("%s %u %d\n", what, (unsigned)g_status, (g_torque != 0) ? 1 : 0);
}

int main(void)
{
    g_theta = THETA(0.5); g_omega = OMEGA(0.0); g_force = FORCE(100.0); g_ref = FORCE(300.0);
    axis_controller_setup();
    tick("setup");
    axis_controller_enable();
    tick("enabled");
    tick("running");
    axis_controller_disable();
    tick("disabled");
    tick("still-disabled");
    axis_controller_enable();
    tick("re-enabled");
    g_theta = THETA(1.5);
    tick("jump");
    tick("jump-lasts");
    axis_controller_disable();
    axis_controller_enable();
    tick("off-on-between-samples");
    axis_controller_enable();
    g_theta = THETA(1.0);
    tick("enable-while-enabled");
    return 0;
}
"""


@pytest.mark.parametrize("numeric", ["float32", "fixed"])
def test_example_enable_and_disable_requests(drops, tmp_path, numeric):
    """The example's requests, served by the interrupt: disabled it commands 0 and reports
    NOT_READY; an enable resets at the next sample; a lasting encoder jump keeps the torque
    at 0 until a disable and an enable, even when both fall between two samples; an enable
    while enabled resets again (so the jump it would see is none)."""
    d = drops[numeric]
    if numeric == "fixed":
        defs = ["-DCTYPE=int32_t", "-DTHETA(x)=ASMC_DOB_THETA_TO_RAW(x)",
                "-DOMEGA(x)=ASMC_DOB_OMEGA_TO_RAW(x)", "-DFORCE(x)=ASMC_DOB_FORCE_TO_RAW(x)"]
    else:
        defs = ["-DCTYPE=float", "-DTHETA(x)=(float)(x)", "-DOMEGA(x)=(float)(x)",
                "-DFORCE(x)=(float)(x)"]
    (tmp_path / "hooks.c").write_text(HOOKS)
    exe = tmp_path / "example"
    man = _manifest(d)
    _run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Wmissing-prototypes", "-Werror", *defs, "-I",
          str(d), str(tmp_path / "hooks.c"), str(d / "example_integration.c"),
          *[str(d / s) for s in man["sources"]], "-o", str(exe)])
    lines = _run([str(exe)]).splitlines()
    rows = {w: (int(s), int(t)) for w, s, t in (line.split() for line in lines)}
    ready, enc = BY_NAME["not_ready"].mask, BY_NAME["encoder_fault"].mask
    trips = trip_mask()
    for off in ("setup", "disabled", "still-disabled"):
        assert rows[off] == (ready, 0), off
    for on in ("enabled", "running", "re-enabled", "off-on-between-samples",
               "enable-while-enabled"):
        status, torque = rows[on]
        assert status & trips == 0 and torque == 1, (on, rows[on])
    for jump in ("jump", "jump-lasts"):
        assert rows[jump][0] & enc and rows[jump][1] == 0, (jump, rows[jump])


# -- declared input ranges --------------------------------------------------------------------
@pytest.mark.parametrize("numeric", NUMERICS)
def test_input_ranges_in_every_header_and_manifest(drops, params, numeric):
    d = drops[numeric]
    man = _manifest(d)
    ranges = input_ranges(params)
    for name, c in man["controllers"].items():
        header = (d / c["header"]).read_text()
        for f in c["inputs"]:
            lo, hi = ranges[f["name"]].lo, ranges[f["name"]].hi
            assert f["range"] == [lo, hi], (name, f)
            line = next(l for l in header.splitlines() if re.search(rf" {f['name']}; /\*\*<", l))
            assert f"declared range [{lo!r}, {hi!r}]" in line, line


# -- status bits ------------------------------------------------------------------------------
def test_every_status_bit_has_its_readme_columns():
    for b in STATUS_BITS:
        for field in ("summary", "trips", "torque", "latched", "ignore", "reaction"):
            assert getattr(b, field) is not None, (b.name, field)
    assert trip_mask() == sum(b.mask for b in STATUS_BITS if b.trips)


@pytest.mark.parametrize("numeric", NUMERICS)
def test_the_bits_a_drop_sets_are_the_ones_its_back_end_declares(drops, numeric):
    """The step code sets exactly the bits the back end does not exclude: the README's table
    lists those, the others are named as never set (fixed: INPUT_FAULT, NUMERIC_FAULT)."""
    backend = get_backend(numeric)
    never = dict(backend.status_never)
    assert set(never) <= set(BY_NAME)
    d = drops[numeric]
    man = _manifest(d)
    used = set()
    for src in man["sources"]:
        code = re.sub(r"/\*.*?\*/", "", (d / src).read_text(), flags=re.S)
        used |= set(re.findall(r"ASMCGEN_STATUS_(\w+)", code))
    assert {u.lower() for u in used} == set(BY_NAME) - set(never)
    assert (numeric == "fixed") == (set(never) == {"input_fault", "numeric_fault"})
    readme = (d / "README.md").read_text()
    table = readme[readme.index("### Status bits"):readme.index("### Sensor inputs")]
    rows = re.findall(r"^\| (\d+) \| `(ASMCGEN_STATUS_\w+)` \|", table, re.M)
    assert [m for _, m in rows] == [b.macro for b in STATUS_BITS if b.name not in never]
    for b in STATUS_BITS:
        row = next((line for line in table.splitlines()
                    if line.startswith(f"| {b.bit} | `{b.macro}`")), None)
        if b.name in never:
            assert row is None and f"- `{b.macro}` (bit {b.bit}): {never[b.name]}." in table
        else:
            assert row == (f"| {b.bit} | `{b.macro}` | {b.summary} | {b.torque} | "
                           f"{'yes' if b.trips else 'no'} | {b.latched} | {b.ignore} | "
                           f"{b.reaction} |")
    header = (d / "asmcgen_status.h").read_text()
    assert header.count("Never set by this drop") == len(never)


def test_trip_mask_in_c_and_the_torque_of_the_golden_cases(drops, tmp_path):
    """ASMCGEN_STATUS_TRIPS in C is the mask of status.py, and every golden case with a trip
    bit commands torque 0 (float32 and fixed); the other bits leave a torque."""
    src = tmp_path / "m.c"
    src.write_text('#include <stdio.h>\n#include "asmcgen_status.h"\n'
                   'int main(void) { printf("%u\\n", (unsigned)ASMCGEN_STATUS_TRIPS); '
                   'return 0; }\n')
    _run(["gcc", "-I", str(drops["fixed"]), str(src), "-o", str(tmp_path / "m")])
    assert int(_run([str(tmp_path / "m")])) == trip_mask()
    tripped = torque_with_bits = 0
    for numeric in ("float32", "fixed"):
        for name in CONTROLLERS:
            rows = _vector_rows(drops[numeric], name)
            guards = _vector_rows(drops[numeric], name, guards=True)
            c = _manifest(drops[numeric])["controllers"][name]
            assert len(rows) == c["vectors"] and len(guards) == c["guard_vectors"]
            for r in rows + guards:
                if r["status"] & trip_mask():
                    tripped += 1
                    assert r["outputs"][0] == 0, (numeric, name, r)
                elif r["status"] and r["outputs"][0] != 0:
                    torque_with_bits += 1
    assert tripped > 0 and torque_with_bits > 0


# -- the fixed drop's sensor helpers -----------------------------------------------------------
HELPER_DUMP = r"""
#include <stdint.h>
#include <stdio.h>
#include "{name}.h"

int main(int argc, char **argv)
{{
    FILE *f = fopen(argv[1], "wb");
    (void)argc;
{loops}
    fclose(f);
    return 0;
}}
"""


def _helpers(drop: Path, name: str) -> list[dict]:
    """The helpers of one controller header: function, argument range, shown error bound."""
    text = (drop / f"{name}.h").read_text()
    out = []
    for m in re.finditer(r"/\*\* (\w+) \(\w+_FRAC_BITS\) from (.*?)\*/\s*static inline int32_t "
                         rf"({name}_\w+)\(int32_t \w+\)", text, re.S):
        doc = " ".join(m.group(2).replace("*", " ").split())
        lo, hi = map(int, re.search(r"in \[(-?\d+), (-?\d+)\] is the declared range", doc).groups())
        err = float(re.search(r"within ([\d.e+-]+) LSB", doc).group(1))
        out.append({"field": m.group(1), "func": m.group(3), "lo": lo, "hi": hi, "err": err})
    return out


@pytest.mark.parametrize("halves", [False, True])
def test_sensor_helpers_agree_with_to_raw_over_the_declared_ranges(drops, params, tmp_path,
                                                                   halves):
    """Every helper of every controller, called in C for every sensor value of its declared
    range (and at the int32 ends, under UBSan): equal to to_raw() of the physical value
    (computed in double) and within 0.5 LSB plus the stated scale error of the exact value;
    saturated beyond the format. ``halves``: the Thumb-1 product (ASMCGEN_MUL64_HALVES)."""
    d = drops["fixed"]
    man = _manifest(d)
    n_counts = params["sensors.encoder_counts_per_rev"]
    ts = params["controller.sample_time_s"]
    lsb, off = params["sensors.load_cell_n_per_lsb"], params["sensors.load_cell_offset_lsb"]
    physical = {  # the physical value of a sensor value, as a double (what to_raw is given)
        "theta_from_counts": lambda x: x * (2.0 * math.pi / n_counts),
        "omega_from_counts_per_sample": lambda x: x * (2.0 * math.pi / n_counts) / ts,
        "omega_from_counts_per_s": lambda x: x * (2.0 * math.pi / n_counts),
        "force_from_adc": lambda x: (x - off) * lsb,
    }
    checked = 0
    for name in CONTROLLERS:
        helpers = _helpers(d, name)
        assert sorted(h["func"] for h in helpers) == sorted(f"{name}_{k}" for k in physical)
        fracs = {f["name"]: f["frac_bits"] for f in man["controllers"][name]["inputs"]}
        loops = []
        for h in helpers:
            edges = ["INT32_MIN", "INT32_MIN + 1", "-1", "0", "1", "INT32_MAX - 1", "INT32_MAX"]
            loops.append(f"    for (int64_t x = {h['lo']}; x <= {h['hi']}; ++x) {{ int32_t r = "
                         f"{h['func']}((int32_t)x); fwrite(&r, 4, 1, f); }}")
            loops.append(f"    {{ static const int32_t e[] = {{{', '.join(edges)}}}; "
                         f"for (unsigned i = 0; i < 7u; ++i) {{ int32_t r = {h['func']}(e[i]); "
                         "fwrite(&r, 4, 1, f); } }")
        src = tmp_path / f"{name}.c"
        src.write_text(HELPER_DUMP.format(name=name, loops="\n".join(loops)))
        exe = tmp_path / name
        _run(["gcc", "-std=c99", "-O1", "-Wall", "-Wextra", "-Wconversion", "-Werror",
              "-fsanitize=undefined", "-fno-sanitize-recover=all",
              *(["-DASMCGEN_MUL64_HALVES"] if halves else []), "-I", str(d), str(src), "-o",
              str(exe)])
        _run([str(exe), str(tmp_path / f"{name}.bin")])
        raw = np.fromfile(tmp_path / f"{name}.bin", dtype="<i4")
        pos = 0
        for h in helpers:
            kind = h["func"][len(name) + 1:]
            frac = fracs[h["field"]]
            xs = np.arange(h["lo"], h["hi"] + 1, dtype=np.int64)
            got = raw[pos:pos + len(xs)].astype(np.int64)
            pos += len(xs)
            edges = raw[pos:pos + 7].astype(np.int64)
            pos += 7
            # to_raw of the physical value, vectorised: floor(value * 2^frac + 0.5)
            value = physical[kind](xs.astype(np.float64))
            want = np.floor(value * 2.0**frac + 0.5).astype(np.int64)
            for x in (h["lo"], h["hi"], 0):  # the vectorised form is to_raw itself
                assert want[x - h["lo"]] == to_raw(physical[kind](float(x)), frac)
            exact = value * 2.0**frac
            assert np.all(np.abs(got - exact) <= 0.5 + h["err"] + 1e-6), (name, kind)
            differ = got != want  # allowed only at a tie within the scale error
            near_tie = np.abs(exact - np.floor(exact) - 0.5) <= h["err"] + 1e-6
            assert np.all(near_tie[differ]) and np.all(np.abs(got - want) <= 1), (
                name, kind, xs[differ][:5])
            # the declared range is covered, one more sensor value on each side is outside
            r = input_ranges(params)[h["field"]]
            for x in (h["lo"] - 1, h["hi"] + 1):
                v = physical[kind](float(x))
                assert not (r.lo <= to_raw(v, frac) / 2.0**frac <= r.hi), (name, kind, x)
            assert edges[0] == INT32_MIN and edges[-1] == INT32_MAX, (name, kind)
            checked += len(xs)
        assert pos == len(raw)
    assert checked > 4 * 1_000_000


AFFINE = r"""
#include <stdint.h>
#include <stdio.h>
#include "asmcgen_fixed.h"

int main(void)
{
    static const int32_t xs[] = {XS};
    for (unsigned i = 0; i < sizeof xs / sizeof xs[0]; ++i) {
        printf("%ld\n", (long)asmcgen_affine_raw(xs[i], XLO, XHI, MH, ML, INT64_C(BH), BL, S));
    }
    return 0;
}
"""


@pytest.mark.parametrize("k,c,frac,lo,hi", [
    (Fraction(1, 2), Fraction(0), 20, -100.0, 100.0),  # ties everywhere: rounded up
    (Fraction(3, 7), Fraction(-5, 2), 10, -1e5, 1e5),  # ties where 3x/7 - 5/2 + 1/2 is whole
    (Fraction(0.0123) * 2**21, Fraction(1234.5) * Fraction(0.0123) * 2**21, 21, -100.0, 1000.0),
    (Fraction(1, 1000), Fraction(7, 3), 28, -1.0, 7.0),  # K < 1: no clamp of x needed
    (Fraction(2**30) + Fraction(1, 3), Fraction(0), 0, -3.0, 3.0),  # coarse: K near 2^30
])
def test_affine_helper_rounds_like_to_raw_and_saturates(drops, tmp_path, k, c, frac, lo, hi):
    """asmcgen_affine_raw in C, its Python model and floor(x*K + C + 1/2) with exact
    fractions agree at sample points over all of int32 (ties rounded up, ends saturated)."""
    h = affine_helper("t", "f", "x", "x", "x", k, c, frac, lo, hi)
    rng = np.random.default_rng(1)
    xs = sorted({INT32_MIN, INT32_MIN + 1, INT32_MAX, INT32_MAX - 1, 0, 1, -1, h.x_lo, h.x_hi,
                 h.x_lo + 1, h.x_hi - 1, h.range_lo, h.range_hi, h.range_lo - 1, h.range_hi + 1,
                 *range(-50, 51),
                 *(int(v) for v in rng.integers(h.range_lo, h.range_hi + 1, 2000)),
                 *(int(v) for v in rng.integers(INT32_MIN, INT32_MAX, 500))})
    xs = [x for x in xs if INT32_MIN <= x <= INT32_MAX]
    src = tmp_path / "a.c"
    src.write_text(AFFINE.replace("XS", ", ".join(f"(int32_t){x}" if x != INT32_MIN
                                                   else "INT32_MIN" for x in xs))
                   .replace("XLO", str(h.x_lo) if h.x_lo != INT32_MIN else "INT32_MIN")
                   .replace("XHI", str(h.x_hi)).replace("MH", str(h.mh)).replace("ML", str(h.ml))
                   .replace("BH", str(h.bh)).replace("BL", str(h.bl)).replace(" S)", f" {h.s}u)"))
    _run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Wconversion", "-Werror",
          "-fsanitize=undefined", "-fno-sanitize-recover=all", "-I", str(drops["fixed"]),
          str(src), "-o", str(tmp_path / "a")])
    got = [int(v) for v in _run([str(tmp_path / "a")]).split()]
    for x, g in zip(xs, got, strict=True):
        want = min(max(math.floor(x * k + c + Fraction(1, 2)), INT32_MIN), INT32_MAX)
        assert g == h.computed(x), x
        if h.range_lo <= x <= h.range_hi:
            exact = x * k + c
            near_tie = abs(exact - math.floor(exact) - Fraction(1, 2)) <= h.error_lsb
            assert g == want or near_tie, (x, g, want)
        else:
            assert abs(g - want) <= 1, (x, g, want)
    assert h.error_lsb < 1e-4


def test_sensor_helpers_refuse_a_scale_no_int32_holds(tmp_path, capsys):
    """An ADC so coarse that one code exceeds int32 in the force format: one line naming the
    key, exit 2, nothing written."""
    out = tmp_path / "drop"
    rc = main(["generate", "--numeric", "fixed", "--controller", "pid", "--out", str(out),
               "--set", "fixed.force_min_n=-1", "--set", "fixed.force_max_n=10",
               "--set", "sensors.load_cell_n_per_lsb=500"])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "sensors.load_cell_n_per_lsb" in err and "expected a finer sensor scale" in err


# -- the self-test ------------------------------------------------------------------------------
@pytest.mark.parametrize("numeric", NUMERICS)
def test_selftest_wording_agrees_between_header_and_readme(drops, numeric):
    d = drops[numeric]
    header = " ".join((d / "asmcgen_selftest.h").read_text().replace("*", " ").split())
    readme = " ".join((d / "README.md").read_text().split())
    selftest = readme[readme.index("## Self-test"):readme.index("## Cost on target")]
    if get_backend(numeric).bit_exact:
        assert "in LSB (0 passes: bit for bit)" in header
        assert "in LSB (0 passes: bit for bit)" in selftest
        assert "tolerance" not in header and "tolerance" not in selftest
    else:
        assert "in units of the tolerance (<= 1 passes)" in header
        assert "in units of the tolerance (<= 1 passes)" in selftest


def test_fixed_selftest_passes_bit_for_bit_on_the_host(built):
    """The fixed self-test's deviation is in LSB and 0 on a pass, as its header says."""
    mod = built["fixed"]
    dev = mod.ffi.new("int32_t *")
    assert mod.lib.asmcgen_selftest(dev) == 0 and dev[0] == 0


# -- the README's integration section ------------------------------------------------------------
SECTIONS = ("## Integration", "### Build", "### Call rate", "### Interrupt priority",
            "### Enable, reset and parameter changes: masking", "### Disable",
            "### Status bits and reactions", "### Sensor inputs", "### Flash, RAM and stack")


@pytest.mark.parametrize("numeric", NUMERICS)
def test_readme_integration_section(drops, params, numeric):
    readme = (drops[numeric] / "README.md").read_text()
    at = [readme.index(s) for s in SECTIONS]
    assert at == sorted(at)
    integration = readme[at[0]:readme.index("## Self-test")]
    backend = get_backend(numeric)
    assert ("CPACR" in integration) == (not backend.integer)
    assert ("ffp-contract" in readme) == (not backend.integer)
    assert "example_integration.h" in readme and "asmcgen.mk" in readme
    for h, _ in backend.support_headers:
        assert f"| `{h}` |" in readme
    if backend.integer:
        assert "_theta_from_counts()" in integration and "_force_from_adc()" in integration
        for b in ("INPUT_FAULT", "NUMERIC_FAULT"):
            assert not re.search(rf"^\| \d+ \| `ASMCGEN_STATUS_{b}`", readme, re.M)
    else:
        assert f"{2 * math.pi / params['sensors.encoder_counts_per_rev']:.9g}" in integration
    memory = integration[integration.index("### Flash, RAM and stack"):]
    if numeric == "float64":  # generated without a cost table: how to measure
        assert "-fstack-usage" in memory and "asmcgen bench --cost-md" in " ".join(memory.split())
        return
    cost = [r for r in read_cost_table(ROOT / "generated" / "COST.md", params)
            if r["numeric"] == numeric]
    assert cost
    for r in cost:
        stack = r["stack static / measured (B)"].split(" / ")[-1]
        assert (f"| {r['core']} | {r['opt']} | {r['controller']} | {r['ROM (B)']} | "
                f"{r['RAM (B)']} | {stack} | {r['self-test ROM (B)']} | "
                f"{r['self-test stack (B)']} |") in memory


# -- the self-test's figures in the cost table -----------------------------------------------------
def test_cost_table_selftest_columns(drops, params):
    rows = read_cost_table(ROOT / "generated" / "COST.md", params)
    assert rows
    for r in rows:
        man = _manifest(drops[r["numeric"]])
        c = man["controllers"][r["controller"]]
        be = get_backend(r["numeric"])
        vector_bytes = (c["vectors"] + c["guard_vectors"]) * (
            be.field_bytes * (len(c["inputs"]) + 2 * len(c["state"]) + len(c["outputs"]) - 1) + 4)
        rom = int(r["self-test ROM (B)"])
        assert vector_bytes <= rom < vector_bytes + 2048, r
        step_stack = int(r["stack static / measured (B)"].split(" / ")[-1])
        assert int(r["self-test stack (B)"]) > step_stack, r


@needs_arm
@pytest.mark.parametrize("target", ["cortex-m4f", "cortex-m3"])
def test_selftest_stack_equals_the_traced_stack_pointer(drops, tmp_path, target):
    """The self-test stack of the cost table (the stack at the step's entry plus the step's
    traced stack, or the painted depth) equals the stack pointer traced over the whole
    self-test, instruction by instruction (pid: short enough to trace)."""
    drop = drops[TARGETS[target].numeric]
    b = cross_build(drop, target, "-O2", tmp_path / "b")
    step = step_cost(b, "pid", _vector_rows(drop, "pid"))
    cost = selftest_cost(b, "pid", step["stack_measured"])
    emu = Emulator(b)
    failures, _, traced = emu.call("pid_selftest", emu.alloc(8), count=True)
    assert failures == 0 and cost["failures"] == 0
    assert cost["stack_bytes"] == traced


@needs_arm
def test_fp_contract_cost_stated_in_the_readme(drops, built, tmp_path):
    """What the float32 README says -ffp-contract=off costs if omitted, on the M4F at -O2:
    the fused build differs in at most two thirds of the golden cases, by less than 5 % of
    the self-test tolerance, and its step is not longer."""
    from firmware_sim.pil import PILController

    readme = " ".join((drops["float32"] / "README.md").read_text().split())
    assert ("up to two thirds of the golden cases, by less than 5 % of the self-test "
            "tolerance") in readme
    off = cross_build(drops["float32"], "cortex-m4f", "-O2", tmp_path / "off")
    fast = cross_build(drops["float32"], "cortex-m4f", "-O2", tmp_path / "fast", fp_contract="fast")
    emu = Emulator(fast)
    rtol = get_backend("float32").vector_rtol
    fused_somewhere = False
    for name in CONTROLLERS:
        cases = _vector_rows(drops["float32"], name)
        pil, host = PILController(emu, name), CController(built["float32"], name)
        got, want = [], []
        for case in cases:
            pil.set_state_values(case["state"])
            host.set_state_values(case["state"])
            got.append(pil.step_values(case["inputs"])[0])
            want.append(host.step_values(case["inputs"])[0])
        got, want = np.array(got, dtype=np.float64), np.array(want, dtype=np.float64)
        scale = np.maximum(np.abs(want).max(axis=0), 1e-30)
        differing = np.any(got != want, axis=1).mean()
        fused_somewhere |= differing > 0
        assert differing <= 2 / 3, name
        assert np.all(np.abs(got - want) <= 0.05 * rtol * scale), name
        assert step_cost(fast, name, cases)["worst"] <= step_cost(off, name, cases)["worst"], name
    assert fused_somewhere
