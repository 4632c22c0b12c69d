"""The compiler-flag matrix: does a drop keep its guards under the flags a drive project uses?

A drive project builds the drop with its own flags: an optimisation level (-O0 ... -O3, -Os)
and often ``-ffast-math``, ``-ffinite-math-only`` or ``-ffp-contract=fast``. Under
``-ffinite-math-only`` (implied by ``-ffast-math``) GCC and clang may assume that no value is
NaN or infinite and delete a comparison-based NaN test; the drop's guards are tests on the
IEEE-754 bit patterns behind a barrier instead (``templates/controller.c.j2``). Here each
build is checked for what it does, not for what its source says:

- **host** (:func:`host_outcome`): the drop's sources, its self-test and a probe program
  (``templates/flags/probe.c.j2``, from :func:`probe_context`) built into one executable with
  gcc or clang, the drop's warning flags (``-Werror``), an optimisation level and a flag; run;
- **target** (:func:`target_outcome`): the drop cross-built for a Cortex-M core with
  ``firmware_sim.pil.cross_build`` and the same flags, its self-test run on the emulated core,
  and the same probe inputs stepped through ``firmware_sim.pil.PILController``.

Either a build refuses to compile with an ``#error`` that names the flag (:attr:`Outcome.refused`),
or it must pass :func:`judge`: the self-test passes (its guard vectors compare the status bit
for bit, so a lost guard fails it), and the probe inputs, stepped by the program itself, give
what the drop promises: a non-finite input (float) exactly ``INPUT_FAULT`` with torque +0.0
and the state bytes held, and a reset with it leaves the controller not ready; an input outside
its declared range ``INPUT_RANGE`` with a finite torque within the limit, and a reset with it
leaves the controller ready. :func:`nan_behaviour` says in words what a build does with a NaN
input, for the matrix table (:func:`matrix_markdown`, ``benchmarks/flag_matrix.py``).
"""
from __future__ import annotations

import json
import math
import re
import shutil
import struct
import subprocess
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from codegen.backends import get_backend
from codegen.backends.inputs import input_ranges
from codegen.status import STATUS_INPUT_FAULT, STATUS_INPUT_RANGE
from firmware_sim import drops
from firmware_sim.cbuild import host_cpu_flags
from firmware_sim.physics import axis_constants
from firmware_sim.pil import WARNINGS

COMPILERS = ("gcc", "clang")
OPT_LEVELS = ("-O0", "-O1", "-O2", "-O3", "-Os")
FLAGS = ("", "-ffast-math", "-ffinite-math-only", "-ffp-contract=fast")  # "": the level alone
PROBE_TEMPLATE = "flags/probe.c.j2"
NOMINAL_FORCE_N = 250.0  # the probes start from rest at this force (set-point and reading)


@dataclass(frozen=True)
class Config:
    """One build: compiler (a host compiler, or ``arm-none-eabi-gcc`` for a target),
    optimisation level and one flag ("" for none; "-ffp-contract=fast -mfma" counts as one)."""

    compiler: str
    opt: str
    flag: str = ""

    @property
    def flags(self) -> tuple[str, ...]:
        return (self.opt, *self.flag.split())

    @property
    def label(self) -> str:
        return " ".join((self.compiler, *self.flags))


def host_has_fma() -> bool:
    """The host is x86-64 with FMA: there ``-ffp-contract=fast`` contracts only with
    ``-mfma`` (the x86-64 baseline has no fused multiply-add)."""
    import platform

    return platform.machine() in ("x86_64", "AMD64") and "fma" in host_cpu_flags()


def full_configs(compilers: Sequence[str] = COMPILERS) -> list[Config]:
    """Every compiler x level x flag, and contraction that really fuses on an FMA host."""
    flags = FLAGS + (("-ffp-contract=fast -mfma",) if host_has_fma() else ())
    return ([Config(c, o, f) for c in compilers for o in OPT_LEVELS for f in flags]
            + [Config(c, "-Ofast") for c in compilers])


# The CI subset, per drop: every level with -ffast-math (the flag that implies the dangerous
# part of the others), -ffinite-math-only and -ffp-contract=fast at a low and a high level, one
# level alone and -Ofast (-O3 -ffast-math); the compilers take turns, so each builds every flag.
CI_PAIRS = (("-O0", "-ffast-math"), ("-O1", "-ffast-math"), ("-O2", "-ffast-math"),
            ("-O3", "-ffast-math"), ("-Os", "-ffast-math"), ("-O0", "-ffinite-math-only"),
            ("-O3", "-ffinite-math-only"), ("-O2", "-ffp-contract=fast"),
            ("-Os", "-ffp-contract=fast"), ("-O1", ""), ("-Ofast", ""))


def ci_configs(compilers: Sequence[str] = COMPILERS) -> list[Config]:
    """The subset CI builds for every drop (``CI_PAIRS``, compilers in turn): every flag and
    every level at least once per drop, each of the three flags with each compiler."""
    return [Config(compilers[i % len(compilers)], o, f) for i, (o, f) in enumerate(CI_PAIRS)]


# On a target (arm-none-eabi-gcc): the float32 drop on the M4F with every flag, the fixed drop
# on the M0+ and the M3 with the flags of the fast-math family.
TARGET_CI = (("cortex-m4f", "-O2", "-ffast-math"), ("cortex-m4f", "-O0", "-ffinite-math-only"),
             ("cortex-m4f", "-Os", "-ffp-contract=fast"), ("cortex-m4f", "-O3", ""),
             ("cortex-m0plus", "-O2", "-ffast-math"), ("cortex-m3", "-Os", "-ffinite-math-only"))


@dataclass
class Probe:
    """One probe input of one controller: what the step and a reset with it gave."""

    controller: str
    index: int
    label: str
    kind: str  # "non-finite" or "out-of-range"
    status: int
    torque: float | int  # the output field (raw int32 for fixed)
    torque_bits: int
    held: bool  # the state (bytes on the host, field values on a target) unchanged
    reset_ready: bool


@dataclass
class Outcome:
    """What one build of one drop did."""

    numeric: str
    config: Config
    where: str  # "host" or the target's name
    refused: str | None = None  # the #error text, if the build refused
    build_error: str | None = None  # any other build failure (compiler output)
    selftest_failures: int | None = None
    selftest_dev: float | int | None = None
    probes: list[Probe] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)  # filled by judge()

    @property
    def ok(self) -> bool:
        return self.build_error is None and not self.problems


# -- probe inputs ---------------------------------------------------------------------------
def _fixed_inputs(man: Mapping[str, Any], params) -> dict[str, dict[str, Any]]:
    """Raw declared range and format of every input of the fixed drop (the same for every
    controller: the formats come from the declared ranges)."""
    name = next(iter(man["controllers"]))
    return {i["name"]: i for i in drops.program(params, name, man["numeric"]).inputs}


def probe_inputs(man: Mapping[str, Any], params) -> tuple[list[float | int], list[dict[str, Any]]]:
    """(nominal input field values, probes): from rest at NOMINAL_FORCE_N, every input NaN,
    +inf and -inf (float) and outside its declared range on either side, at the type's
    extremes. Field values are physical for a float drop, raw int32 for the fixed drop."""
    backend = get_backend(man["numeric"])
    order = [f["name"] for f in next(iter(man["controllers"].values()))["inputs"]]
    force = NOMINAL_FORCE_N
    theta = force / axis_constants(params).force_per_rad_n
    phys = {"theta": theta, "omega": 0.0, "force_ref": force, "force": force}
    probes = []
    if backend.integer:
        ins = _fixed_inputs(man, params)
        nominal = [round(phys[k] * 2.0 ** ins[k]["frac"]) for k in order]
        for j, k in enumerate(order):
            for v, text in ((ins[k]["lo_raw"] - 1, "one LSB below its range"),
                            (ins[k]["hi_raw"] + 1, "one LSB above its range"),
                            (-(2**31), "INT32_MIN"), (2**31 - 1, "INT32_MAX")):
                vals = list(nominal)
                vals[j] = v
                probes.append({"label": f"{k} {text}", "kind": "out-of-range", "values": vals})
        return nominal, probes
    ranges = input_ranges(params)
    nominal = [backend.to_type(phys[k]) for k in order]
    for j, k in enumerate(order):
        lo, hi = ranges[k].lo, ranges[k].hi
        for v, text, kind in ((math.nan, "NaN", "non-finite"), (math.inf, "+inf", "non-finite"),
                              (-math.inf, "-inf", "non-finite"),
                              (lo - max(1.0, 0.25 * (hi - lo)), "below its range", "out-of-range"),
                              (hi + max(1.0, 0.25 * (hi - lo)), "above its range", "out-of-range"),
                              (-backend.max_value, "-max", "out-of-range"),
                              (backend.max_value, "+max", "out-of-range")):
            vals = list(nominal)
            vals[j] = backend.to_type(v)
            probes.append({"label": f"{k} = {text}" if kind == "non-finite" or "max" in text
                           else f"{k} {text}", "kind": kind, "values": vals})
    return nominal, probes


def _bits(backend, value: float | int) -> int:
    if backend.integer:
        return int(value) & 0xFFFFFFFF
    return backend.bits(value)


def _bits_literal(backend, value: float | int) -> str:
    b = _bits(backend, value)
    return f"{b:#010x}u" if backend.integer or backend.bits_ctype == "uint32_t" else f"{b:#018x}ull"


def probe_context(man: Mapping[str, Any], params) -> dict[str, Any]:
    """Plain data for templates/flags/probe.c.j2 from a drop's manifest."""
    backend = get_backend(man["numeric"])
    nominal, probes = probe_inputs(man, params)
    ctrls = []
    for name, c in man["controllers"].items():
        ctrls.append({"name": name, "header": c["header"], "state_type": c["state_type"],
                      "input_type": c["input_type"], "output_type": c["output_type"],
                      "init": c["init"], "reset": c["reset"], "step": c["step"],
                      "params_default": c["params_default"],
                      "inputs": [f["name"] for f in c["inputs"]]})
    return {"numeric": man["numeric"], "ctype": backend.ctype,
            "bits_ctype": "uint32_t" if backend.integer else backend.bits_ctype,
            "n_inputs": len(nominal),
            "nominal": [_bits_literal(backend, v) for v in nominal],
            "probes": [{"label": p["label"],
                        "bits": [_bits_literal(backend, v) for v in p["values"]]} for p in probes],
            "controllers": ctrls}


def render_probe(ctx: Mapping[str, Any]) -> str:
    from codegen.generate import _environment

    return _environment().get_template(PROBE_TEMPLATE).render(**ctx)


# -- host builds ------------------------------------------------------------------------------
_ERROR_RE = re.compile(r"#error\s+\"?([^\"\n]*)")


def _refusal(stderr: str) -> str | None:
    m = _ERROR_RE.search(stderr)
    return m.group(1).strip() if m else None


def _value(backend, bits: int) -> float | int:
    if backend.integer:
        return struct.unpack("<i", struct.pack("<I", bits & 0xFFFFFFFF))[0]
    w = "I" if backend.bits_ctype == "uint32_t" else "Q"
    return struct.unpack(f"<{backend.struct_code}", struct.pack(f"<{w}", bits))[0]


def parse_probe_output(text: str, man: Mapping[str, Any], params, outcome: Outcome) -> Outcome:
    backend = get_backend(man["numeric"])
    _, probes = probe_inputs(man, params)
    steps: dict[tuple[str, int], tuple[int, int, bool]] = {}
    resets: dict[tuple[str, int], bool] = {}
    for line in text.splitlines():
        tok = line.split()
        if tok[:1] == ["SELFTEST"]:
            outcome.selftest_failures = int(tok[1])
            outcome.selftest_dev = _value(backend, int(tok[2], 16))
        elif tok[:1] == ["STEP"]:
            steps[(tok[1], int(tok[2]))] = (int(tok[3]), int(tok[4], 16), tok[5] == "1")
        elif tok[:1] == ["RESET"]:
            resets[(tok[1], int(tok[2]))] = tok[3] == "1"
    for name in man["controllers"]:
        for i, p in enumerate(probes):
            if (name, i) not in steps or (name, i) not in resets:
                continue  # judge() reports the missing line
            status, tbits, held = steps[(name, i)]
            outcome.probes.append(Probe(name, i, p["label"], p["kind"], status,
                                        _value(backend, tbits), tbits, held, resets[(name, i)]))
    return outcome


def host_outcome(drop: Path | str, params, config: Config, work: Path | str,
                 timeout: float = 120.0) -> Outcome:
    """Build the drop with ``config`` on the host, run the probe, and judge it."""
    drop = Path(drop).resolve()
    man = json.loads((drop / "manifest.json").read_text())
    out = Outcome(man["numeric"], config, "host")
    if shutil.which(config.compiler) is None:
        out.build_error = f"{config.compiler} not installed"
        return out
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    src = work / "probe.c"
    src.write_text(render_probe(probe_context(man, params)))
    exe = work / "probe"
    cmd = [config.compiler, *WARNINGS, *config.flags, "-I", str(drop), str(src),
           *[str(drop / s) for s in man["sources"] + man["selftest_sources"]], "-o", str(exe)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        out.refused = _refusal(r.stderr)
        if out.refused is None:
            out.build_error = f"{' '.join(cmd)}\n{r.stderr[-3000:]}"
        return judge(out, man, params)
    r = subprocess.run([str(exe)], capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        out.build_error = f"probe exited with {r.returncode}: {r.stderr[-2000:]}"
        return out
    return judge(parse_probe_output(r.stdout, man, params, out), man, params)


# -- target builds ----------------------------------------------------------------------------
def target_outcome(drop: Path | str, params, target: str, config: Config,
                   work: Path | str) -> Outcome:
    """Cross-build the drop for ``target`` (``firmware_sim.pil.TARGETS``) with ``config``'s
    level and flag, run its self-test on the emulated core and step the probe inputs there."""
    from firmware_sim.pil import Emulator, PILController, cross_build, selftest_on_target

    drop = Path(drop).resolve()
    man = json.loads((drop / "manifest.json").read_text())
    backend = get_backend(man["numeric"])
    out = Outcome(man["numeric"], config, target)
    contract = config.flag.split("=", 1)[1] if config.flag.startswith("-ffp-contract=") else "off"
    extra = () if config.flag.startswith("-ffp-contract=") or not config.flag else (config.flag,)
    try:
        build = cross_build(drop, target, config.opt, Path(work), fp_contract=contract,
                            extra_flags=extra)
    except subprocess.CalledProcessError as exc:
        out.refused = _refusal(exc.stderr or "")
        if out.refused is None:
            out.build_error = f"{exc.cmd}\n{(exc.stderr or '')[-3000:]}"
        return judge(out, man, params)
    emu = Emulator(build)
    out.selftest_failures, out.selftest_dev = selftest_on_target(emu)
    nominal, probes = probe_inputs(man, params)
    fmt = "<" + backend.struct_code
    for name in man["controllers"]:
        for i, p in enumerate(probes):
            ctrl = PILController(emu, name)
            ctrl._put_inputs(nominal)
            ctrl._call_reset()
            ctrl.step_values(nominal)
            before = [struct.pack(fmt, v) for v in ctrl.state_values()]
            outs, status = ctrl.step_values(p["values"])
            held = before == [struct.pack(fmt, v) for v in ctrl.state_values()]
            torque = outs[ctrl.outputs.index("torque")]
            ready = PILController(emu, name)
            ready._put_inputs(p["values"])
            ready._call_reset()
            ready_flag = struct.unpack_from("<I", emu.read_words(
                ready.st + 4 + 4 * len(ready.states), 1))[0] & 0xFF
            out.probes.append(Probe(name, i, p["label"], p["kind"], status, torque,
                                    _bits(backend, torque), held, bool(ready_flag)))
    return judge(out, man, params)


# -- judging ----------------------------------------------------------------------------------
def _torque_limit(man: Mapping[str, Any], params, name: str) -> float:
    limit = float(params["drive.torque_limit_nm"])
    if get_backend(man["numeric"]).integer:
        torque = next(f for f in man["controllers"][name]["outputs"] if f["name"] == "torque")
        return round(limit * 2.0 ** torque["frac_bits"])
    return limit


def judge(out: Outcome, man: Mapping[str, Any], params) -> Outcome:
    """Fill ``out.problems``: empty when the build refused with an ``#error`` that names its
    flag, or when its self-test passed and every probe gave what the drop promises."""
    out.problems = []
    if out.build_error is not None:
        out.problems.append(f"build failed: {out.build_error}")
        return out
    if out.refused is not None:
        if not out.config.flag or out.config.flag not in out.refused:
            out.problems.append(f"refused without naming the flag: {out.refused!r}")
        return out
    if out.selftest_failures != 0:
        out.problems.append(f"self-test: {out.selftest_failures} failing cases "
                            f"(worst deviation {out.selftest_dev})")
    _, probes = probe_inputs(man, params)
    seen = {(p.controller, p.index) for p in out.probes}
    for name in man["controllers"]:
        missing = [i for i in range(len(probes)) if (name, i) not in seen]
        if missing:
            out.problems.append(f"{name}: no result for {len(missing)} probes")
    for p in out.probes:
        where = f"{p.controller}, {p.label}"
        if p.kind == "non-finite":
            if p.status != STATUS_INPUT_FAULT:
                out.problems.append(f"{where}: status {p.status}, expected INPUT_FAULT "
                                    f"({STATUS_INPUT_FAULT}) alone")
            if p.torque_bits != 0:
                out.problems.append(f"{where}: torque {p.torque!r}, expected +0.0")
            if not p.held:
                out.problems.append(f"{where}: state not held")
            if p.reset_ready:
                out.problems.append(f"{where}: a reset with it left the controller ready")
        else:
            limit = _torque_limit(man, params, p.controller)
            if not p.status & STATUS_INPUT_RANGE:
                out.problems.append(f"{where}: status {p.status} without INPUT_RANGE")
            if not (isinstance(p.torque, int) or math.isfinite(p.torque)) or abs(p.torque) > limit:
                out.problems.append(f"{where}: torque {p.torque!r} outside +-{limit}")
            if not p.reset_ready:
                out.problems.append(f"{where}: a reset with it left the controller not ready")
    return out


def nan_behaviour(out: Outcome) -> str:
    """What the build does with a NaN input, in words (the matrix table)."""
    if out.refused is not None:
        return f"refuses to compile: #error {out.refused}"
    if out.build_error is not None:
        return "build failed"
    nan = [p for p in out.probes if p.label.endswith("= NaN")]
    if not nan:
        return "no NaN input (integer inputs)" if not out.problems else "; ".join(out.problems[:2])
    statuses = sorted({p.status for p in nan})
    torques = sorted({repr(p.torque) for p in nan})
    held = all(p.held for p in nan)
    if statuses == [STATUS_INPUT_FAULT] and torques == ["0.0"] and held:
        return "INPUT_FAULT, torque 0, state held"
    return (f"status {statuses}, torque {', '.join(torques)}, "
            f"state {'held' if held else 'changed'}")


# -- the matrix -------------------------------------------------------------------------------
def run_matrix(drop_dirs: Mapping[str, Path], params, configs: Iterable[Config], work: Path,
               jobs: int = 2) -> list[Outcome]:
    """Host outcome of every (drop, config), ``jobs`` builds at a time, in a stable order."""
    work = Path(work)
    tasks = [(numeric, d, c) for numeric, d in drop_dirs.items() for c in configs]

    def one(task):
        numeric, d, c = task
        slug = re.sub(r"[^\w]+", "_", f"{numeric}_{c.label}")
        return host_outcome(d, params, c, work / slug)

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        return list(pool.map(one, tasks))


def matrix_markdown(outcomes: Sequence[Outcome]) -> str:
    """The flag matrix as a Markdown table: one row per build."""
    rows = ["| drop | where | compiler and flags | self-test | NaN input | verdict |",
            "|---|---|---|---|---|---|"]
    for o in outcomes:
        st = ("-" if o.selftest_failures is None else
              "pass" if o.selftest_failures == 0 else f"{o.selftest_failures} failing")
        verdict = "ok" if o.ok else "FAIL: " + "; ".join(o.problems[:3])
        rows.append(f"| {o.numeric} | {o.where} | `{o.config.label}` | {st} | "
                    f"{nan_behaviour(o)} | {verdict} |")
    return "\n".join(rows)
