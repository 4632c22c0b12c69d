"""The ``asmcgen`` command: derive, simulate (and, in later stages, generate and verify).

Every user error (bad parameter file, bad override, unknown scenario, unwritable output)
ends in one line ``asmcgen: error: ...`` on stderr and exit status 2, without a traceback.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Sequence

from codegen import __version__, controllers
from codegen.backends import BACKENDS, BackendError, get_backend
from codegen.controllers import ControllerError
from codegen.errors import GenerateError
from codegen.generate import PARAMS_BINDINGS
from codegen.files import atomic_write
from codegen.params import ConfigError, Params, load_params

NUMERIC_CHOICES = tuple(BACKENDS)
# simulate --impl: the Python reference, the generated C, or the Python model of the program of
# an integer back end (fixed point: bit for bit the C), named after the back end
MODEL_IMPLS = tuple(n for n, b in BACKENDS.items() if b.integer)


class UserError(Exception):
    pass


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="parameter file (default: the packaged one)")
    p.add_argument("--set", dest="overrides", metavar="SECTION.KEY=VALUE", action="append",
                   default=[], help="override one value; repeatable")


def _add_controller_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", metavar="NAME[,NAME...]|all",
                   help="controllers to run: built-in pid, pid_ff, smc, asmc_dob, those of "
                        "--controller-file, or all (default: all; with --controller-file, its "
                        "controllers)")
    p.add_argument("--controller-file", dest="controller_files", metavar="PATH",
                   action="append", default=[],
                   help="load a control law from a Python module (see "
                        "docs/adding-a-controller.md); repeatable")


def _controllers(args: argparse.Namespace) -> tuple[str, ...]:
    """The controllers a command runs, in table order."""
    choice = args.controller
    if choice is None:
        loaded = getattr(args, "loaded_controllers", ())
        return tuple(loaded) if loaded else controllers.names()
    if choice == "all":
        return controllers.names()
    wanted = [c.strip() for c in choice.split(",") if c.strip()]
    for c in wanted:
        if c not in controllers.names():
            raise UserError(f"--controller: invalid choice: '{c}' (choose from "
                            f"{', '.join(controllers.names())}, all; or load a law with "
                            "--controller-file)")
    return tuple(n for n in controllers.names() if n in wanted)


def _load(args: argparse.Namespace) -> Params:
    bits = getattr(args, "coefficient_bits", None)  # generate, bench: fixed.coefficient_bits
    extra = [f"fixed.coefficient_bits={bits}"] if bits is not None else []
    return load_params(args.config, [*args.overrides, *extra])


def _refuse(params: Params, names: Sequence[str], backend=None) -> None:
    """Parameters that cannot work (codegen.checks) end the command: one line, exit 2.
    ``backend``: the numeric type of the drop it builds (None: the rules that hold for all)."""
    from codegen.checks import check, refusal

    problems = check(params, names, backend)
    if problems:
        raise UserError(refusal(problems))


def _warn(params: Params, names: Sequence[str]) -> None:
    """The same problems as warnings on stderr, one line each; the command goes on."""
    from codegen.checks import check

    for problem in check(params, names):
        print(f"asmcgen: warning: {problem.line()}", file=sys.stderr)


# -- simulate -------------------------------------------------------------------------------
ROWS = (
    ("ss_rms_error_n", "steady-state RMS force error (N)", "{:.4f}"),
    ("ss_peak_error_n", "steady-state peak force error (N)", "{:.4f}"),
    ("ss_mean_error_n", "steady-state mean force error (N)", "{:+.4f}"),
    ("tracking_peak_error_n", "peak error vs prefiltered ref (N)", "{:.3f}"),
    ("overshoot_pct", "overshoot (%)", "{:.3f}"),
    ("rise_time_s", "rise time 10-90 % (s)", "{:.4f}"),
    ("settling_time_s", "settling time 2 % (s)", "{:.4f}"),
    ("iae_n_s", "IAE (N*s)", "{:.3f}"),
    ("chattering_tv_per_s", "chattering TV(u)/s (N*m/s)", "{:.2f}"),
)


def format_table(scenario: str, summary: str, metrics: dict[str, dict[str, float]],
                 paper: bool, trim: bool) -> str:
    names = list(metrics)
    width = 36
    lines = [f"scenario {scenario}: {summary}",
             "load-cell trim: " + ("on" if trim else "off (the paper's law)"), ""]
    lines.append(f"{'metric':<{width}}" + "".join(f"{controllers.label(n):>12}" for n in names))
    for key, label, fmt in ROWS:
        cells = []
        for n in names:
            v = metrics[n][key]
            cells.append(f"{'never' if v == float('inf') else fmt.format(v):>12}")
        lines.append(f"{label:<{width}}" + "".join(cells))
    if paper:
        rows = {n: controllers.get(n).paper_table2 for n in names}

        def cell(n: str, fmt: str, field: str) -> str:
            return f"{'-':>12}" if rows[n] is None else format(getattr(rows[n], field), fmt)

        lines.append(f"{'paper Table 2, control error sim (N)':<{width}}"
                     + "".join(cell(n, ">12.2f", "sim_error_n") for n in names))
        lines.append(f"{'paper Table 2, control error exp (N)':<{width}}"
                     + "".join(cell(n, ">12.2f", "exp_error_n") for n in names))
        lines.append(f"{'paper Table 2, chattering':<{width}}"
                     + "".join(cell(n, ">12", "chattering") for n in names))
    return "\n".join(lines)


def format_ply_table(summary: str, plies: dict[str, list[dict[str, float]]], trim: bool) -> str:
    names = list(plies)
    lines = [f"scenario layup: {summary}", f"load-cell trim: {'on' if trim else 'off'}; error = "
             "set-point - force over the second half of each ply (mean / RMS, N)", ""]
    lines.append(f"{'ply':>4}{'set-point':>11}" + "".join(f"{controllers.label(n):>20}" for n in names))
    for i, row in enumerate(plies[names[0]]):
        cells = "".join(f"{plies[n][i]['mean_error_n']:>+10.2f} /{plies[n][i]['rms_error_n']:>7.2f} "
                        for n in names)
        lines.append(f"{row['ply']:>4}{row['set_point_n']:>11.1f}  {cells}")
    worst = "".join(f"{max(abs(r['mean_error_n']) for r in plies[n]):>20.2f}" for n in names)
    lines.append(f"{'worst |mean| (N)':>15}{worst}")
    tv = "".join(f"{max(r['chattering_tv_per_s'] for r in plies[n]):>20.1f}" for n in names)
    lines.append(f"{'worst TV(u)/s':>15}{tv}")
    return "\n".join(lines)


def cmd_simulate(args: argparse.Namespace) -> int:
    from firmware_sim.scenarios import SCENARIOS

    if args.list:
        for name, summary in SCENARIOS.items():
            print(f"{name:<12} {summary}")
        return 0
    if args.scenario not in SCENARIOS:
        raise UserError(f"--scenario '{args.scenario}': expected one of {', '.join(SCENARIOS)}")
    from firmware_sim.scenarios import scenario_params

    params = scenario_params(_load(args), args.scenario)  # paper-step: the paper's law
    if args.impl == "python":
        _warn(params, _controllers(args))  # the reference runs whatever the parameters
    else:  # the loop needs the drop, which the generator refuses
        _refuse(params, _controllers(args),
                get_backend(args.numeric if args.impl == "c" else args.impl))

    from firmware_sim.closed_loop import simulate
    from firmware_sim.metrics import metrics_for_json, trace_metrics

    make = None
    if args.impl == "c":
        from firmware_sim.cbuild import c_controllers

        make = c_controllers(params, args.numeric, _controllers(args))
    elif args.impl in MODEL_IMPLS:
        from firmware_sim import drops
        from firmware_sim.fixed_model import FixedModel

        backend = get_backend(args.impl)
        make = lambda name, p: FixedModel(drops.program(p, name, backend.name))  # noqa: E731
    traces = [simulate(params, args.scenario, c, make=make) for c in _controllers(args)]
    plies = None
    if args.scenario == "layup":
        import numpy as np

        from firmware_sim.scenarios import build_scenario, ply_errors

        sc = build_scenario("layup", params)
        plies = {tr.controller: ply_errors(tr, sc) for tr in traces}
        table = format_ply_table(SCENARIOS["layup"], plies, bool(params["trim.enabled"]))
        tv = {tr.controller: float(np.sum(np.abs(np.diff(tr.torque))) / (tr.t[-1] - tr.t[0]))
              for tr in traces}
        metrics = {n: {"plies": rows, "chattering_tv_per_s": tv[n]} for n, rows in plies.items()}
    else:
        metrics = {tr.controller: trace_metrics(tr) for tr in traces}
        table = format_table(args.scenario, SCENARIOS[args.scenario], metrics,
                             paper=args.scenario == "paper-step",
                             trim=bool(params["trim.enabled"]))
    print(table)

    out = Path(args.out) if args.out else None
    json_path = Path(args.json) if args.json else (out / f"{args.scenario}.json" if out else None)
    plot_dir = Path(args.plot) if args.plot else out
    if json_path is not None:
        doc = {
            "scenario": args.scenario,
            "impl": f"c-{args.numeric}" if args.impl == "c" else args.impl,
            "parameters_sha256": params.sha256(),
            "trim": bool(params["trim.enabled"]),
            "controllers": {n: (m if "plies" in m else metrics_for_json(m))
                            for n, m in metrics.items()},
        }
        atomic_write(json_path, (json.dumps(doc, indent=2, sort_keys=False) + "\n").encode())
        print(f"\nmetrics: {json_path}")
    if out is not None:
        report = out / f"{args.scenario}_report.txt"
        atomic_write(report, (table + "\n").encode())
        print(f"report:  {report}")
    if plot_dir is not None:
        from firmware_sim.plots import write_plots

        paths = write_plots(traces, plot_dir, plies if args.scenario == "layup" else None)
        print(f"plots:   {', '.join(str(p) for p in paths)}")
    return 0


# -- generate -------------------------------------------------------------------------------
def cmd_generate(args: argparse.Namespace) -> int:
    import time

    from codegen.cost_table import read_cost_table
    from firmware_sim.drops import explain, generate

    params = _load(args)
    backend = get_backend(args.numeric)
    if args.explain and not backend.has_formats:
        formats = " or ".join(n for n, b in BACKENDS.items() if b.has_formats)
        raise UserError(f"--explain: expected --numeric {formats} (float drops have no formats)")
    _refuse(params, _controllers(args), backend)  # before anything is printed or written
    out = Path(args.out) if args.out else Path("generated") / args.numeric
    t0 = time.perf_counter()
    try:
        if args.explain:
            for name in _controllers(args):
                print(explain(params, name, backend.name))
                print()
        cost = read_cost_table(Path(args.cost), params) if args.cost else None
        files = generate(params, args.numeric, _controllers(args), out,
                         schedule=args.schedule, cost=cost, cost_file=args.cost,
                         params_binding=args.params)
    except (GenerateError, BackendError) as exc:
        raise UserError(str(exc)) from None
    size = sum(len(t.encode()) for t in files.values())
    print(f"{out}: {len(files)} files, {size} bytes ({args.numeric}, "
          f"{', '.join(_controllers(args))}) in {time.perf_counter() - t0:.1f} s")
    return 0


# -- schedule -------------------------------------------------------------------------------
def cmd_schedule(args: argparse.Namespace) -> int:
    from codegen.schedule import schedule, schedule_csv, schedule_text

    params = _load(args)
    plies = schedule(params)
    print(schedule_text(plies))
    if args.csv:
        atomic_write(Path(args.csv), schedule_csv(plies).encode())
        print(f"csv:  {args.csv}")
    if args.json:
        doc = {"layup": dict(params.section("layup")),
               "plies": [{"ply": p.index, "surface_mm": p.surface_mm, "force_n": p.force_n,
                          "ratio": p.ratio} for p in plies]}
        atomic_write(Path(args.json), (json.dumps(doc, indent=2) + "\n").encode())
        print(f"json: {args.json}")
    return 0


# -- faults ---------------------------------------------------------------------------------
def cmd_faults(args: argparse.Namespace) -> int:
    from firmware_sim.faults import fault_table, format_fault_table

    params = _load(args)
    _warn(params, _controllers(args))  # the Python reference in the loop, as simulate
    table = fault_table(params, _controllers(args))
    print(format_fault_table(table, bool(params["trim.enabled"])))
    if args.json:
        doc = {"trim": bool(params["trim.enabled"]),
               "faults": {f: {c: {k: (v if not (isinstance(v, float) and v == float("inf"))
                                      else None) for k, v in r.items()}
                              for c, r in row.items()} for f, row in table.items()}}
        atomic_write(Path(args.json), (json.dumps(doc, indent=2) + "\n").encode())
        print(f"json: {args.json}")
    return 0


# -- bench ----------------------------------------------------------------------------------
# Python modules the target figures need (import name, pip name): the extra asmcgen[target].
TARGET_MODULES = (("unicorn", "unicorn"), ("elftools", "pyelftools"),
                  ("capstone", "capstone"))


def _target_tools_missing() -> str | None:
    """One line naming what the cross builds and the emulator lack and how to install it."""
    import importlib.util

    from firmware_sim.pil import toolchain

    missing, install = [], []
    if toolchain() is None:
        missing.append("arm-none-eabi-gcc")
        install.append("apt-get install gcc-arm-none-eabi")
    pips = [pip for mod, pip in TARGET_MODULES if importlib.util.find_spec(mod) is None]
    if pips:
        missing += pips
        install.append(f"pip install {' '.join(pips)}")
    if not missing:
        return None
    return (f"bench: {', '.join(missing)} not found: {' and '.join(install)} "
            "(or use --host-only)")


def cmd_bench(args: argparse.Namespace) -> int:
    if not args.host_only:
        missing = _target_tools_missing()
        if missing:
            raise UserError(missing)

    try:
        return _bench(args)
    except GenerateError as exc:  # e.g. no template folder: a broken install
        raise UserError(str(exc)) from None


def _bench(args: argparse.Namespace) -> int:
    import tempfile

    from codegen.cost_table import cost_markdown
    from firmware_sim import bench

    params = _load(args)
    _refuse(params, _controllers(args))  # it builds drops (each type: the generator's check)
    doc: dict = {"parameters_sha256": params.sha256()}
    if not args.host_only:
        bindings = PARAMS_BINDINGS if args.params == "both" else (args.params,)
        if args.cost_md and "runtime" not in bindings:
            raise UserError("bench --cost-md: the cost table is of the runtime-parameter "
                            "drops: expected --params runtime or both")
        rows = []
        with tempfile.TemporaryDirectory(prefix="asmcgen-bench-") as tmp:
            for binding in bindings:
                work = Path(tmp) / binding
                drops = bench.generate_drops(params, work, binding)
                rows += bench.target_costs(params, drops, work, _controllers(args),
                                           params_binding=binding)
            variants = [] if args.no_variants else bench.variant_costs(params, Path(tmp))
        doc["targets"] = rows
        doc["variants"] = variants
        print(bench.table_text(rows, variants))
        if args.cost_md:
            runtime = [r for r in rows if r["params"] == "runtime"]
            atomic_write(Path(args.cost_md),
                         cost_markdown(runtime, params["controller.sample_time_s"],
                                       params.sha256()).encode())
            print(f"cost table: {args.cost_md}")
    if not args.targets_only:
        host = bench.host_throughput(params)
        doc["host"] = host
        print()
        print(bench.host_text(host))
        doc["generate"] = {label: bench.generate_time(numeric, overrides)
                           for label, numeric, overrides in bench.GENERATE_CASES[:4]}
        print("\nasmcgen generate, cold (new process), all controllers: wall / CPU (s)")
        width = max(len(label) for label in doc["generate"]) + 2
        for label, r in doc["generate"].items():
            print(f"  {label:<{width}}{r['wall_s']:>8.2f}{r['cpu_s']:>8.2f}"
                  + ("" if r["ok"] else f"  failed: {r['last']}"))
    if args.json:
        atomic_write(Path(args.json), (json.dumps(doc, indent=2) + "\n").encode())
        print(f"json: {args.json}")
    return 0


# -- robustness -----------------------------------------------------------------------------
def cmd_robustness(args: argparse.Namespace) -> int:
    from firmware_sim.robustness import format_table as robustness_table
    from firmware_sim.robustness import plot_robustness, result_json, run_robustness

    if args.runs < 1:
        raise UserError(f"--runs {args.runs}: expected >= 1")
    params = _load(args)
    _refuse(params, _controllers(args))  # it builds the drops of the C loop
    result = run_robustness(params, args.runs, seed=args.seed,
                            controllers=_controllers(args),
                            progress=not args.no_progress)
    print(robustness_table(result))
    if args.json:
        atomic_write(Path(args.json), result_json(result).encode())
        print(f"\njson: {args.json}")
    if args.plot:
        plot_robustness(result, args.plot)
        print(f"plot: {args.plot}")
    return 0


# -- study ----------------------------------------------------------------------------------
def _floats(text: str, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        vals = ()
    if not vals or not all(v > 0 and v == v and v != float("inf") for v in vals):
        raise UserError(f"{what} '{text}': expected positive numbers separated by commas, "
                        "e.g. 10,20,40")
    return vals


def cmd_study(args: argparse.Namespace) -> int:
    from firmware_sim.study import suite as suites

    if args.suite not in suites.SUITES:
        raise UserError(f"--suite '{args.suite}': expected one of {', '.join(suites.SUITES)}")
    if args.jobs is not None and args.jobs < 1:
        raise UserError(f"--jobs {args.jobs}: expected >= 1")
    if args.seeds is not None and args.seeds < 1:
        raise UserError(f"--seeds {args.seeds}: expected >= 1")
    lambdas = _floats(args.lambdas, "--lambdas") if args.lambdas else None
    names = None
    if args.scenario:
        names = tuple(n.strip() for n in args.scenario.split(",") if n.strip())
        known = [sc.name for sc in suites.SUITES[args.suite].scenarios]
        for n in names:
            if n not in known:
                raise UserError(f"--scenario '{n}': expected one of {', '.join(known)}")
    if args.dask:
        import importlib.util

        if importlib.util.find_spec("distributed") is None:
            raise UserError("--dask: the package distributed is not installed: pip install "
                            "'asmcgen[cluster]'")
    params = _load(args)
    suite = suites.suite(args.suite, lambdas, args.seeds, names)
    from firmware_sim.study import report
    from firmware_sim.study.runner import run_study

    out = Path(args.out) if args.out else None
    json_path = Path(args.json) if args.json else (out / "study.json" if out else None)
    doc, elapsed = run_study(params, suite, _controllers(args), n_jobs=args.jobs,
                             dask=args.dask, progress=not args.no_progress,
                             controller_files=tuple(args.controller_files))
    tables = report.tables_text(doc)
    print(tables)
    print(f"{doc['runs']} runs in {elapsed:.1f} s: {doc['runs'] / elapsed:.1f} runs/s "
          f"({'dask ' + args.dask if args.dask else f'{args.jobs or os.cpu_count()} jobs'}, "
          "C-loop builds included)")
    if json_path is not None:
        atomic_write(json_path, report.result_json(doc).encode())
        print(f"json:   {json_path}")
    if out is not None:
        from firmware_sim.study.plot import plot_study

        atomic_write(out / "study_tables.txt", tables.encode())
        png = plot_study(doc, out / "study.png")
        atomic_write(out / "study.md", report.study_markdown(doc, png.name).encode())
        print(f"report: {out / 'study.md'}, {out / 'study_tables.txt'}, {png}")
    return 0


# -- results-table --------------------------------------------------------------------------
def cmd_results_table(args: argparse.Namespace) -> int:
    from firmware_sim.results_table import results_markdown

    try:
        doc = json.loads(Path(args.json_file).read_text(encoding="utf-8"))
        table = results_markdown(doc)
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"{args.json_file}: not a results JSON of `asmcgen simulate` ({exc})") \
            from None
    print(table, end="")
    return 0


# -- diff -----------------------------------------------------------------------------------
def cmd_diff(args: argparse.Namespace) -> int:
    from codegen.drop_diff import DropError, diff_drops

    try:
        result = diff_drops(Path(args.old), Path(args.new))
    except DropError as exc:
        raise UserError(str(exc)) from None
    print(result.text(), end="")
    return result.exit_code


# -- derive ---------------------------------------------------------------------------------
def cmd_derive(args: argparse.Namespace) -> int:
    params = _load(args)
    from codegen.derive_report import derive_report

    print(derive_report(params, _controllers(args), args.method
                        or params["controller.discretisation"], latex=args.latex))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="asmcgen", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"asmcgen {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="closed-loop simulation of the controllers")
    _add_config_args(s)
    s.add_argument("--scenario", default="paper-step", help="scenario name (see --list)")
    s.add_argument("--list", action="store_true", help="list the scenarios and exit")
    _add_controller_args(s)
    s.add_argument("--impl", choices=("python", "c", *MODEL_IMPLS), default="python",
                   help="controller in the loop: the Python reference, the generated C built "
                        "with cffi (software in the loop), or the bit-exact Python model of "
                        "the fixed-point controller")
    s.add_argument("--numeric", choices=NUMERIC_CHOICES, default=NUMERIC_CHOICES[0],
                   help="numeric type of the generated C for --impl c (default: float32)")
    s.add_argument("--out", default="results", metavar="DIR",
                   help="folder for the JSON metrics, the report and the plots (default: "
                        "results); '' writes nothing unless --json/--plot say so")
    s.add_argument("--json", metavar="FILE", help="write the metrics here")
    s.add_argument("--plot", metavar="DIR", help="write the PNG plots here")
    s.set_defaults(func=cmd_simulate)

    g = sub.add_parser("generate", help="generate the C source drop")
    _add_config_args(g)
    g.add_argument("--numeric", choices=NUMERIC_CHOICES, default=NUMERIC_CHOICES[0])
    g.add_argument("--coefficient-bits", type=int, choices=(16, 32), metavar="{16,32}",
                   help="fixed drop: significant bits of every product coefficient (sets "
                        "fixed.coefficient_bits; default: the parameter file's, 32): 16 stores "
                        "them as int16, two MULS per product on Cortex-M0/M0+; --explain prints "
                        "the precision it costs")
    g.add_argument("--schedule", action="store_true",
                   help="also emit the layup pressure schedule ([layup]) as a const table "
                        "with a lookup function (asmcgen_schedule.[ch])")
    g.add_argument("--explain", action="store_true",
                   help="with --numeric fixed: print the format table (signal, range, format, "
                        "resolution, worst-case error) of every controller")
    g.add_argument("--cost", metavar="FILE",
                   help="put the measured cost of the drop's controllers (the table `asmcgen "
                        "bench --cost-md FILE` wrote for the same parameters, e.g. "
                        "generated/COST.md) into the drop's README")
    g.add_argument("--params", choices=PARAMS_BINDINGS, default=PARAMS_BINDINGS[0],
                   help="runtime (default): the step reads the parameter struct given to init, "
                        "which commissioning may change; const: the default values bound at "
                        "compile time (the compiler folds them; the struct given to init is "
                        "not read)")
    _add_controller_args(g)
    g.add_argument("--out", metavar="DIR",
                   help="output folder (default: generated/<numeric>); an existing folder is "
                        "replaced only if it holds an asmcgen drop")
    g.set_defaults(func=cmd_generate)

    sc = sub.add_parser("schedule", help="ply-by-ply pressure of a variable-pressure layup")
    _add_config_args(sc)
    sc.add_argument("--csv", metavar="FILE", help="write the schedule as CSV")
    sc.add_argument("--json", metavar="FILE", help="write the schedule as JSON")
    sc.set_defaults(func=cmd_schedule)

    fa = sub.add_parser("faults", help="fault injection on paper-step: what each fault does")
    _add_config_args(fa)
    _add_controller_args(fa)
    fa.add_argument("--json", metavar="FILE", help="write the table as JSON")
    fa.set_defaults(func=cmd_faults)

    b = sub.add_parser("bench", help="cost on Cortex-M targets (emulated) and host throughput")
    _add_config_args(b)
    _add_controller_args(b)
    b.add_argument("--json", metavar="FILE", default="results/bench.json",
                   help="write the figures here (default: results/bench.json; '' for none)")
    b.add_argument("--cost-md", metavar="FILE",
                   help="also write the target table as Markdown (generated/COST.md is the "
                        "committed one)")
    b.add_argument("--params", choices=(*PARAMS_BINDINGS, "both"), default=PARAMS_BINDINGS[0],
                   help="the drops' parameter binding (see generate --params; default "
                        "runtime); both: measure each (--cost-md takes the runtime rows)")
    b.add_argument("--targets-only", action="store_true", help="skip the host throughput")
    b.add_argument("--no-variants", action="store_true",
                   help="skip the variant rows (the fixed drop with fixed.coefficient_bits = "
                        "16 on Cortex-M0+)")
    b.add_argument("--host-only", action="store_true", help="skip the cross builds")
    b.set_defaults(func=cmd_bench)

    d = sub.add_parser("derive", help="print the continuous and discrete equations")
    _add_config_args(d)
    _add_controller_args(d)
    d.add_argument("--method", choices=("euler", "tustin"),
                   help="discretisation (default: controller.discretisation)")
    d.add_argument("--latex", action="store_true", help="print LaTeX instead of text")
    d.set_defaults(func=cmd_derive)

    rt = sub.add_parser("results-table",
                        help="the README's results table (Markdown) from a results JSON")
    rt.add_argument("json_file", metavar="JSON", help="e.g. results/paper-step.json")
    rt.set_defaults(func=cmd_results_table)

    df = sub.add_parser("diff", help="what changed between two drops; exit 1 when the change "
                                     "breaks the integration (a format or API change)")
    df.add_argument("old", metavar="OLD", help="the drop folder the drive code was written for")
    df.add_argument("new", metavar="NEW", help="the regenerated drop folder")
    df.set_defaults(func=cmd_diff)

    r = sub.add_parser("robustness", help="Monte Carlo robustness: random plants, pass rates")
    _add_config_args(r)
    r.add_argument("--runs", type=int, default=1000, metavar="N",
                   help="random plants (default 1000); every controller runs on each")
    r.add_argument("--seed", type=int, default=0, help="seed of the random plants (default 0)")
    _add_controller_args(r)
    r.add_argument("--json", metavar="FILE", help="write pass rates, criteria and runs here")
    r.add_argument("--plot", metavar="FILE", help="write the PNG figure here")
    r.add_argument("--no-progress", action="store_true",
                   help="no progress bar (it is drawn only when stderr is a terminal)")
    r.set_defaults(func=cmd_robustness)

    st = sub.add_parser("study", help="the paper's claims tested: every controller by one "
                                      "tuning protocol on realistic scenarios, a report")
    _add_config_args(st)
    st.add_argument("--suite", default="paper",
                    help="paper (the full study) or ci (one bandwidth, two seeds)")
    st.add_argument("--seeds", type=int, metavar="N", help="noise seeds per cell (default: the "
                                                           "suite's)")
    st.add_argument("--lambdas", metavar="L[,L...]",
                    help="bandwidths in rad/s (default: the suite's, 10,20,40 for paper)")
    st.add_argument("--scenario", metavar="NAME[,NAME...]", help="only these scenarios")
    _add_controller_args(st)
    st.add_argument("--jobs", type=int, metavar="N",
                    help="local processes (default: all cores; 1 runs in this process)")
    st.add_argument("--dask", metavar="ADDRESS",
                    help="run on a Dask cluster (scheduler address; needs asmcgen[cluster])")
    st.add_argument("--out", default="results/study", metavar="DIR",
                    help="folder for study.json, study_tables.txt, study.png and study.md "
                         "(default: results/study; '' writes nothing unless --json says so)")
    st.add_argument("--json", metavar="FILE", help="write the JSON here")
    st.add_argument("--no-progress", action="store_true",
                    help="no progress bar (it is drawn only when stderr is a terminal)")
    st.set_defaults(func=cmd_study)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.loaded_controllers = controllers.load_files(getattr(args, "controller_files", ()))
        return args.func(args)
    except (ConfigError, UserError, ControllerError, GenerateError) as exc:
        print(f"asmcgen: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into head & co.: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"asmcgen: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
