"""Cost of the drops on their targets, and host simulation throughput: ``asmcgen bench``.

Target figures (deterministic for a given toolchain): for each core, numeric type and
optimisation level, instructions per ``step`` (mean and worst over the golden vectors, counted
on the emulated core), cycles (the cycle model of ``firmware_sim.cycles`` on the same run, at
zero wait states and at the target's flash wait states), ROM (.text + .rodata of the
controller's object), RAM (.data + .bss + the state struct), stack of ``step`` (static, from
-fstack-usage, and the deepest measured in the emulator), the CPU load at the sample time from
the worst-case cycles at the stated clock, and the controller's self-test: flash (its function
and its golden vectors as linked) and stack (at the step's entry plus the step's own).
``choose_opt`` marks, per core and controller, the optimisation level with fewer worst-case
cycles at the stated wait states. On the M4F rows (runtime parameters) the floor of the same
step over the same cases (``firmware_sim.floor``): what no implementation goes below.

Host figures (this machine): closed-loop controller steps per second with the Python
reference, the generated C through cffi (software in the loop), and plant and controller both
in C; plant-steps per second per core of the scalar C loop and of the batch loop
(``firmware_sim.c_batch``) in the same run, and their ratio.
"""
from __future__ import annotations

import collections
import os
import time
from pathlib import Path
from typing import Any, Sequence

from codegen import controllers as registry
from codegen.derive_control import system_for
from codegen.generate import render_drop, write_drop
from codegen.params import Params
from firmware_sim import drops
from firmware_sim.c_loop import CLoop, host_isa_flags
from firmware_sim.cbuild import c_controllers
from firmware_sim.closed_loop import simulate
from firmware_sim.floor import mean_floor, path_floors
from firmware_sim.pil import (OPT_LEVELS, TARGETS, cross_build, section_sizes, selftest_cost,
                              step_cost)


def vector_cases(params: Params, name: str, numeric: str) -> list[dict[str, list]]:
    """The drop's golden cases as raw struct values (state, inputs)."""
    return drops.vector_cases(params, name, numeric)


def target_costs(params: Params, drops: dict[str, Path], work: Path,
                 controllers: Sequence[str] | None = None,
                 cores: Sequence[str] | None = None,
                 params_binding: str = "runtime") -> list[dict[str, Any]]:
    """The target rows of ``drops`` (made with ``params_binding``: ``generate --params``) on
    ``cores`` (default: every target)."""
    controllers = registry.names() if controllers is None else controllers
    cores = list(TARGETS) if cores is None else cores

    ts = params["controller.sample_time_s"]
    rows = []
    cases = {}
    floors: dict[str, Any] = {}
    for tname in cores:
        target = TARGETS[tname]
        for opt in OPT_LEVELS:
            build = cross_build(drops[target.numeric], tname, opt, work / f"{tname}{opt}")
            for name in controllers:
                key = (target.numeric, name)
                if key not in cases:
                    cases[key] = vector_cases(params, name, target.numeric)
                cost = step_cost(build, name, cases[key])
                st = selftest_cost(build, name, cost["stack_measured"])
                sizes = section_sizes(build.objects[f"{name}.c"])
                n_state = len(build.manifest["controllers"][name]["state"])
                state_bytes = 4 * n_state + 8  # parameter pointer, fields, ready (padded)
                period_cycles = target.clock_hz * ts
                rows.append({
                    "target": tname, "numeric": target.numeric, "opt": opt, "controller": name,
                    "params": params_binding,
                    "instructions_mean": round(cost["mean"], 1),
                    "instructions_worst": cost["worst"],
                    "cycles_mean": round(cost["cycles_mean"], 1),
                    "cycles_worst": cost["cycles_worst"],
                    "wait_states": cost["wait_states"],
                    "cycles_mean_ws": round(cost["cycles_mean_ws"], 1),
                    "cycles_worst_ws": cost["cycles_worst_ws"],
                    "rom_bytes": sizes["text"] + sizes["rodata"],
                    "ram_bytes": sizes["data"] + sizes["bss"] + state_bytes,
                    "state_bytes": state_bytes,
                    "stack_static_bytes": build.stack_usage.get(f"{name}_step"),
                    "stack_measured_bytes": cost["stack_measured"],
                    "clock_hz": target.clock_hz,
                    "part": target.part,
                    "cpu_load_0ws_pct": round(100.0 * cost["cycles_worst"] / period_cycles, 3),
                    "cpu_load_pct": round(100.0 * cost["cycles_worst_ws"] / period_cycles, 3),
                    "selftest_rom_bytes": st["rom_bytes"],
                    "selftest_stack_bytes": st["stack_bytes"],
                    **(_floor_fields(params, name, cost["per_case"], floors)
                       if tname == "cortex-m4f" and target.numeric == "float32"
                       and params_binding == "runtime" else {}),
                })
    return choose_opt(rows)


def _floor_fields(params: Params, name: str, per_case: Sequence[tuple[int, int, int]],
                  cache: dict[str, Any]) -> dict[str, float]:
    """The M4F floor of the float32 step (firmware_sim/floor.py) over the same cases: what
    no implementation goes below, and what code that compares and selects in the FPU does
    not go below. Runtime parameters only: with --params const a compiler may fold a
    coefficient (x*1.0 is x), which the floor's count does not know."""
    if name not in cache:
        try:
            cache[name] = path_floors(system_for(params, name))
        except ValueError:  # a law (from a controller file) with an operation it has no rule for
            cache[name] = None
    if cache[name] is None:
        return {}
    statuses = collections.Counter(status for status, _, _ in per_case)
    cycles, instructions, cycles_fpu = mean_floor(cache[name], statuses)
    return {"floor_cycles_mean": round(cycles, 1), "floor_fpu_cycles_mean": round(cycles_fpu, 1),
            "floor_instructions_mean": round(instructions, 1)}


# Variant drops the bench measures besides the default ones: (label, parameter overrides,
# cores), each row marked with its label. fixed.coefficient_bits = 16: the M0+ row.
VARIANTS = (("coefficient-bits 16", {"fixed.coefficient_bits": 16}, ("cortex-m0plus",)),)


def variant_costs(params: Params, work: Path, controllers: Sequence[str] = ("asmc_dob",)
                  ) -> list[dict[str, Any]]:
    """The rows of each variant drop (``VARIANTS``) on its cores, both optimisation levels."""
    rows = []
    for i, (label, changes, cores) in enumerate(VARIANTS):
        vparams = params.replace(changes)
        numeric = {TARGETS[c].numeric for c in cores}
        d = {}
        for n in numeric:
            d[n] = work / f"variant{i}-{n}"
            write_drop(render_drop(drops.drop_context(vparams, n)), d[n])
        sub = target_costs(vparams, d, work / f"variant{i}", controllers, cores)
        rows += [{**r, "variant": label} for r in sub]
    return rows


def choose_opt(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mark (``opt_chosen``) per core and controller the optimisation level with fewer
    worst-case cycles at the target's wait states (then fewer mean cycles; -Os on a tie)."""
    best: dict[tuple[str, str, str], tuple[tuple, dict[str, Any]]] = {}
    for r in rows:
        key = (r["target"], r["controller"], r.get("params", "runtime"))
        rank = (r["cycles_worst_ws"], r["cycles_mean_ws"], r["opt"] != "-Os")
        if key not in best or rank < best[key][0]:
            best[key] = (rank, r)
    chosen = {id(r) for _, r in best.values()}
    for r in rows:
        r["opt_chosen"] = id(r) in chosen
    return rows


def target_summary(rows: list[dict[str, Any]], variants: Sequence[dict[str, Any]] = ()
                   ) -> list[tuple[str, str]]:
    """The issue's target rows that the target figures give (ASMC-DOB, every guard)."""
    def pick(core, field, opt=None, among=rows):
        vals = [r[field] for r in among if r["target"] == core and r["controller"] == "asmc_dob"
                and (opt is None or r["opt"] == opt) and field in r]
        return min(vals) if vals else None

    out = []
    for label, core, field in (
            ("M4F float32, instructions mean (better of -O2/-Os)", "cortex-m4f",
             "instructions_mean"),
            ("M4F float32, cycles mean at 0 wait states (better of -O2/-Os)", "cortex-m4f",
             "cycles_mean"),
            ("M3 fixed, instructions mean (better of -O2/-Os)", "cortex-m3", "instructions_mean"),
            ("M3 fixed, cycles mean at 0 wait states (better of -O2/-Os)", "cortex-m3",
             "cycles_mean"),
            ("M0+ fixed, instructions mean (better of -O2/-Os)", "cortex-m0plus",
             "instructions_mean"),
            ("M0+ fixed, cycles mean at 0 wait states (better of -O2/-Os)", "cortex-m0plus",
             "cycles_mean")):
        v = pick(core, field)
        if v is not None:
            out.append((label, f"{v:,.0f}"))
        floor = {"instructions_mean": ("floor_instructions_mean",),
                 "cycles_mean": ("floor_cycles_mean", "floor_fpu_cycles_mean")}[field]
        got = [pick(core, f) for f in floor] if core == "cortex-m4f" else [None]
        if all(g is not None for g in got):
            what = "" if field == "instructions_mean" else " / FPU-resident code"
            out.append((f"  floor, same cases: any implementation{what}",
                        " / ".join(f"{g:,.1f}" for g in got)))
    for label, field in (("instructions mean", "instructions_mean"),
                         ("cycles mean at 0 WS", "cycles_mean")):
        v = pick("cortex-m0plus", field,
                 among=[r for r in variants if r["variant"] == "coefficient-bits 16"])
        if v is not None:
            out.append((f"M0+ fixed --coefficient-bits 16, {label} (better)",
                         f"{v:,.0f}"))
    stack = [(pick(c, "stack_measured_bytes", "-Os"), pick(c, "stack_measured_bytes", "-O2"))
             for c in ("cortex-m3", "cortex-m0plus")]
    if all(a is not None for pair in stack for a in pair):
        out.append(("fixed step stack measured, M3 / M0+ (-Os, -O2) (B)",
                    f"{stack[0][0]}, {stack[0][1]} / {stack[1][0]}, {stack[1][1]}"))
    return out


def host_throughput(params: Params, repeat: int = 3) -> dict[str, float]:
    """Closed-loop controller steps per second on paper-step for ASMC-DOB (best of ``repeat``)."""

    def best(run) -> float:
        rates = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            steps = run()
            rates.append(steps / (time.perf_counter() - t0))
        return max(rates)

    make = c_controllers(params, "float32", registry.names())
    loop = CLoop(params, "float64")
    loop.run("paper-step", "asmc_dob")  # build and warm up
    out = {
        "python_reference_steps_per_s": best(
            lambda: len(simulate(params, "paper-step", "asmc_dob").t)),
        "cffi_sil_steps_per_s": best(
            lambda: len(simulate(params, "paper-step", "asmc_dob", make=make).t)),
        "c_loop_steps_per_s": best(
            lambda: sum(len(loop.run("paper-step", "asmc_dob")["force"]) for _ in range(20))),
    }
    out["c_loop_speedup_vs_python"] = out["c_loop_steps_per_s"] / out["python_reference_steps_per_s"]
    return out | batch_throughput(loop, repeat)


BATCH_RUNS = 64  # runs per call of the batch loop in the bench (2 blocks of c_batch.WIDTH = 32)


def batch_throughput(loop: CLoop, repeat: int = 3) -> dict[str, float]:
    """Plant-steps per second per core of the scalar C loop and of the batch loop (its results
    bit for bit), measured in the same run (alternately, best of ``repeat``), and the ratio.
    A plant-step is one closed-loop sample, as in ``c_loop_steps_per_s`` (one controller step
    and the plant's RK4 over the sample, 10 sub-steps); per core: CPU time of this process
    (``process_time``, one thread), so other load on the machine counts less. ASMC-DOB on
    paper-step, noise seeds 0 to ``BATCH_RUNS`` - 1; each figure includes the Python side of
    a run (the scenario, the noise)."""
    from firmware_sim.c_batch import batch_for

    batch = batch_for(loop)
    runs = [{"scenario": "paper-step", "seed": s} for s in range(BATCH_RUNS)]
    batch.run("asmc_dob", runs)  # build and warm up
    rates = {"scalar": 0.0, "batch": 0.0}

    def rate(run) -> float:
        t0 = time.process_time()
        steps = run()
        return steps / (time.process_time() - t0)

    for _ in range(repeat):
        rates["scalar"] = max(rates["scalar"], rate(lambda: sum(
            len(loop.run("paper-step", "asmc_dob", seed=s)["force"]) for s in range(8))))
        rates["batch"] = max(rates["batch"], rate(
            lambda: sum(len(r["force"]) for r in batch.run("asmc_dob", runs))))
    return {"scalar_c_loop_plant_steps_per_s_core": rates["scalar"],
            "batch_plant_steps_per_s_core": rates["batch"],
            "batch_speedup_vs_scalar": rates["batch"] / rates["scalar"]}


BATCH_TARGET = (5e6, 8.0)  # issue 13: plant-steps/s per core, and the ratio to the scalar loop


def host_text(host: dict[str, float]) -> str:
    """The host figures as ``asmcgen bench`` prints them, with the issue's target row."""
    out = [f"{k:<40}{v:>14.1f}" for k, v in host.items()]
    if "batch_plant_steps_per_s_core" in host:
        scalar, batch = (host[k] / 1e6 for k in ("scalar_c_loop_plant_steps_per_s_core",
                                                 "batch_plant_steps_per_s_core"))
        ratio = host["batch_speedup_vs_scalar"]
        met = batch * 1e6 >= BATCH_TARGET[0] and ratio >= BATCH_TARGET[1]
        out += ["", "issue target (batch loop, plant-steps/s per core, vs the scalar C loop "
                "in the same run):",
                f"  scalar {scalar:.2f} M; batch (bit for bit) {batch:.2f} M, {ratio:.1f}x; "
                f"target >= {BATCH_TARGET[0] / 1e6:.0f} M and >= {BATCH_TARGET[1]:.0f}x: "
                + ("met" if met else "not met"),
                f"  both loops built with {' '.join(host_isa_flags()) or 'no vector ISA flags'}"
                " (c_loop.host_isa_flags: AVX-512 where the CPU has it, else AVX2 + FMA)"]
    return "\n".join(out)


# Cold generation cases: (label, numeric type, --set overrides). The first four are the
# issue's table rows (``asmcgen bench`` prints them); benchmarks/generate_time.py runs all.
GENERATE_CASES = (
    ("float32", "float32", ()),
    ("fixed", "fixed", ()),
    ("fixed at 10 kHz", "fixed", ("controller.sample_time_s=1e-4",)),
    # At 20 kHz the default [tuning] box (lambda down to 20 rad/s) needs int(e) in, too
    # coarse for one encoder count of error over one sample (the generator refuses it in one
    # line, tests/test_fixed_point.py): the row narrows the SMC and ASMC-DOB lambda box to 25.
    ("fixed at 20 kHz, lambda box [25, 60]", "fixed",
     ("controller.sample_time_s=5e-5", "tuning.smc.lambda_rad_s=[25,60]",
      "tuning.asmc_dob.lambda_rad_s=[25,60]")),
    ("float64", "float64", ()),
    ("fixed at 20 kHz, default box", "fixed", ("controller.sample_time_s=5e-5",)),
    ("fixed at 100 kHz", "fixed", ("controller.sample_time_s=1e-5",)),
)


def generate_time(numeric: str, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """One cold ``asmcgen generate`` of every controller: a new Python process (nothing of the
    derivation kept), a fresh output folder; its wall-clock and CPU (user + system) seconds,
    and whether it succeeded (with its last line)."""
    import resource
    import subprocess
    import sys
    import tempfile

    root = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(root)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    with tempfile.TemporaryDirectory(prefix="asmcgen-gen-") as tmp:
        cmd = [sys.executable, "-m", "asmcgen", "generate", "--numeric", numeric,
               "--out", str(Path(tmp) / "drop")]
        for o in overrides:
            cmd += ["--set", o]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        run = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    lines = (run.stdout + run.stderr).strip().splitlines()
    return {"wall_s": wall, "cpu_s": cpu, "ok": run.returncode == 0,
            "last": lines[-1] if lines else ""}


def table_text(rows: list[dict[str, Any]], variants: Sequence[dict[str, Any]] = ()) -> str:
    """The target figures as printed by ``asmcgen bench``: the table, the variant rows, the
    chosen optimisation per core, the issue's target rows."""
    from codegen.cost_table import chosen_lines

    head = (f"{'core':<14}{'numeric':<9}{'opt':<5}{'controller':<11}{'params':<8}{'instr mean':>11}"
            f"{'worst':>7}{'cyc mean':>9}{'worst':>7}{'WS':>3}{'worst@WS':>9}{'ROM B':>7}"
            f"{'RAM B':>7}{'stack B':>9}{'CPU% 0WS':>9}{'@WS':>7}  chosen")
    out = [head]
    for r in [*rows, *variants]:
        if "variant" in r and r is variants[0]:
            out += ["", "variants:"]
        tag = f"  ({r['variant']})" if "variant" in r else ""
        out.append(f"{r['target']:<14}{r['numeric']:<9}{r['opt']:<5}{r['controller']:<11}"
                   f"{r.get('params', 'runtime'):<8}"
                   f"{r['instructions_mean']:>11.0f}{r['instructions_worst']:>7}"
                   f"{r['cycles_mean']:>9.0f}{r['cycles_worst']:>7}{r['wait_states']:>3}"
                   f"{r['cycles_worst_ws']:>9}{r['rom_bytes']:>7}{r['ram_bytes']:>7}"
                   f"{r['stack_measured_bytes']:>9}{r['cpu_load_0ws_pct']:>9.2f}"
                   f"{r['cpu_load_pct']:>7.2f}  {'yes' if r['opt_chosen'] else ''}{tag}")
    for binding in dict.fromkeys(r.get("params", "runtime") for r in rows):
        these = [r for r in rows if r.get("params", "runtime") == binding]
        out += ["", f"chosen by worst-case cycles at the stated wait states ({binding} "
                "parameters):"]
        out += [f"  {line}" for line in chosen_lines(these)]
        summary = target_summary(these, variants if binding == "runtime" else ())
        if summary:
            out += ["", f"issue targets (ASMC-DOB, {binding} parameters):"]
            out += [f"  {label:<66}{value:>14}" for label, value in summary]
    return "\n".join(out)


def generate_drops(params: Params, work: Path,
                   params_binding: str = "runtime") -> dict[str, Path]:
    """The drops the targets run (``firmware_sim.pil.TARGETS``), one per numeric type."""
    out = {}
    for numeric in dict.fromkeys(t.numeric for t in TARGETS.values()):
        d = work / f"drop-{numeric}"
        write_drop(render_drop(drops.drop_context(params, numeric,
                                                  params_binding=params_binding)), d)
        out[numeric] = d
    return out
