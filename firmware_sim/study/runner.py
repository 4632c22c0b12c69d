"""The study's runs: one job per (bandwidth, controller variant), each over every scenario and
seed (a job computes its controller's parameter structs once, so no two workers repeat that
SymPy work), plant and controller in C (``firmware_sim.c_loop.CLoop``, float64 drop; a job's runs
stepped together by its batch loop, ``firmware_sim.c_batch``). The jobs are
independent; they run in this process (``jobs=1``), on local processes
(``concurrent.futures.ProcessPoolExecutor``) or on a Dask cluster (``distributed``, the extra
``asmcgen[cluster]``). The results are put back in job order, so the outcome does not depend on
where or in which order the jobs ran. A progress bar (tqdm) on stderr when it is a terminal.

The C loops are built once per law structure (load-cell trim off and on) from the base
parameters, before any job starts, so that the workers find them in the build cache; each
cell's controller parameters (bandwidth, switching gain, sample time, nominal stiffness) are
passed at run time (``CLoop.run(controller_params=...)``): what a drop generated from them
holds.
"""
from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence, TextIO

from tqdm import tqdm

from codegen import controllers as registry
from codegen.derive_control import derive_controller
from codegen.params import Params
from firmware_sim.c_batch import batch_for
from firmware_sim.c_loop import CLoop
from firmware_sim.physics import axis_constants
from firmware_sim.plant import Disturbances
from firmware_sim.scenarios import Scenario
from firmware_sim.study import tuning
from firmware_sim.study.metrics import run_metrics
from firmware_sim.study.suite import StudyScenario, Suite, build, nominal_params

MAX_SUBSTEP_S = 1e-4  # RK4 sub-steps of at most 0.1 ms, whatever the sample time


@dataclass(frozen=True)
class Job:
    index: int
    base: Params
    scenarios: tuple[StudyScenario, ...]
    lam: float
    variant: str
    controller: str
    bound_unknown: bool
    seeds: tuple[int, ...]
    controller_files: tuple[str, ...] = ()


_LOOPS: dict[tuple[Any, ...], CLoop] = {}


def loop_for(base: Params, trim: int) -> CLoop:
    """The C loop of the law structure with the trim on or off (built once per process)."""
    params = base.replace({"trim.enabled": trim})
    key = (params.sha256(),)
    if key not in _LOOPS:
        _LOOPS[key] = CLoop(params, "float64")
    return _LOOPS[key]


def substeps_for(ts: float) -> int:
    return max(10, math.ceil(ts / MAX_SUBSTEP_S - 1e-9))


def nominal_scenario(nominal: Params, sc: Scenario) -> Scenario:
    """The scenario's reference on the nominal plant without disturbances: the plant the
    nominal bound is declared for."""
    from dataclasses import replace

    return replace(sc, plant=axis_constants(nominal), disturbances=Disturbances(),
                   command_delay_samples=0, torque_quantum_nm=0.0, events=())


def gains_of(base: Params, sc: StudyScenario) -> dict[str, float]:
    """The declared bound of a scenario, the nominal one, and the two switching gains."""
    nominal = nominal_params(sc, base)
    true = build(sc, nominal, 0)
    bound = tuning.declared_bound(nominal, true)["bound_nm"]
    nominal_bound = tuning.declared_bound(nominal, nominal_scenario(nominal, true))["bound_nm"]
    return {"declared_bound_nm": bound, "nominal_bound_nm": nominal_bound,
            "terms": {k: v for k, v in tuning.declared_bound(nominal, true).items()
                      if k != "bound_nm"},
            "switching_gain_nm": tuning.BOUND_FACTOR * bound,
            "switching_gain_bound_unknown_nm": tuning.BOUND_FACTOR * nominal_bound}


def run_job(job: Job) -> dict[str, list[dict[str, Any]]]:
    """Every scenario and seed of one job: scenario name -> the metrics of each run, in seed
    order."""
    if job.controller_files:
        registry.load_files(job.controller_files)
    # every run of the job, then one call of the batch loop per law structure and sub-steps
    todo: dict[tuple[int, int], list[tuple[str, Scenario, dict[str, Any]]]] = {}
    for scenario in job.scenarios:
        nominal = nominal_params(scenario, job.base)
        g = gains_of(job.base, scenario)
        k = g["switching_gain_bound_unknown_nm" if job.bound_unknown else "switching_gain_nm"]
        ctrl = tuning.cell_params(nominal, job.lam, k)
        steps = substeps_for(ctrl["controller.sample_time_s"])
        for seed in job.seeds:
            sc = build(scenario, nominal, seed)
            todo.setdefault((scenario.trim, steps), []).append(
                (scenario.name, sc, {"scenario": sc, "seed": seed, "controller_params": ctrl}))
    out: dict[str, list[dict[str, Any]]] = {sc.name: [] for sc in job.scenarios}
    for (trim, steps), runs in todo.items():
        records = batch_for(loop_for(job.base, trim)).run(job.controller,
                                                          [kw for _, _, kw in runs], steps)
        for (name, sc, _), r in zip(runs, records):
            out[name].append(run_metrics(r, sc.force_step_n, sc.settle_start_s, sc.events))
    return out


def make_jobs(base: Params, suite: Suite, controllers: Sequence[str],
              controller_files: Sequence[str] = ()) -> list[Job]:
    jobs = []
    seeds = tuple(range(suite.seeds))
    for lam in suite.lambdas:
        for variant, name, unknown in tuning.variants(tuple(controllers)):
            jobs.append(Job(len(jobs), base, suite.scenarios, lam, variant, name, unknown, seeds,
                            tuple(controller_files)))
    return jobs


def job_runs(job: Job) -> int:
    return len(job.seeds) * len(job.scenarios)


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _init_worker(controller_files: Sequence[str]) -> None:
    if controller_files:
        registry.load_files(controller_files)


def execute(jobs: Sequence[Job], n_jobs: int | None = None, dask: str | Any | None = None,
            progress: bool = True, stream: TextIO | None = None,
            on_result: Callable[[Job, dict], None] | None = None) -> list[dict[str, list]]:
    """Run the jobs; their results in job order. ``n_jobs``: local processes (default all
    cores; 1 runs here); ``dask``: a scheduler address or a ``distributed.Client``."""
    stream = stream if stream is not None else sys.stderr
    for trim in sorted({sc.trim for j in jobs for sc in j.scenarios}):  # before any worker
        loop = loop_for(jobs[0].base, trim)
        batch_for(loop)  # its batch loop too: the workers find it in the build cache
        if dask is None and n_jobs != 1:  # forked workers inherit the derived laws
            for name in sorted({j.controller for j in jobs}):
                derive_controller(name, loop.params["controller.discretisation"],
                                  loop.params["controller.sample_time_s"], bool(trim))
    results: dict[int, dict] = {}
    runs = sum(job_runs(j) for j in jobs)
    with tqdm(total=runs, desc="study", unit="run", file=stream,
              disable=not (progress and _isatty(stream))) as bar:
        def done(job: Job, res: dict) -> None:
            results[job.index] = res
            bar.update(job_runs(job))
            if on_result is not None:
                on_result(job, res)

        if dask is not None:
            _run_dask(jobs, dask, done)
        else:
            n = (os.cpu_count() or 1) if n_jobs is None else int(n_jobs)
            if n <= 1:
                for job in jobs:
                    done(job, run_job(job))
            else:
                from concurrent.futures import ProcessPoolExecutor, as_completed

                files = jobs[0].controller_files if jobs else ()
                with ProcessPoolExecutor(max_workers=n, initializer=_init_worker,
                                         initargs=(files,)) as pool:
                    futures = {pool.submit(run_job, job): job for job in jobs}
                    for fut in as_completed(futures):
                        done(futures[fut], fut.result())
    return [results[j.index] for j in jobs]


def _run_dask(jobs: Sequence[Job], dask: str | Any, done: Callable[[Job, dict], None]) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:  # pragma: no cover - the extra is missing
        raise RuntimeError("--dask needs the package distributed: pip install "
                           "'asmcgen[cluster]'") from None
    client = dask if isinstance(dask, Client) else Client(dask)
    try:
        futures = client.map(run_job, list(jobs), pure=False)
        by_key = {f.key: job for f, job in zip(futures, jobs)}
        for fut in as_completed(futures):
            done(by_key[fut.key], fut.result())
    finally:
        if client is not dask:
            client.close()


def run_suite(base: Params, suite: Suite, controllers: Sequence[str] | None = None,
              n_jobs: int | None = None, dask: str | Any | None = None, progress: bool = True,
              stream: TextIO | None = None, controller_files: Sequence[str] = ()
              ) -> tuple[list[Job], list[dict[str, list]], float]:
    """The jobs of a suite, their results (job order) and the wall time (s)."""
    controllers = registry.names() if controllers is None else tuple(controllers)
    jobs = make_jobs(base, suite, controllers, controller_files)
    t0 = time.perf_counter()
    results = execute(jobs, n_jobs, dask, progress, stream)
    return jobs, results, time.perf_counter() - t0


def run_study(base: Params, suite: Suite, controllers: Sequence[str] | None = None,
              n_jobs: int | None = None, dask: str | Any | None = None, progress: bool = True,
              stream: TextIO | None = None, controller_files: Sequence[str] = ()
              ) -> tuple[dict[str, Any], float]:
    """The whole study: the runs, the protocol's gains, the margins; (JSON document, wall
    time of the runs in s)."""
    from firmware_sim.study.margins import suite_margins
    from firmware_sim.study.report import result_doc

    controllers = registry.names() if controllers is None else tuple(controllers)
    jobs, results, elapsed = run_suite(base, suite, controllers, n_jobs, dask, progress, stream,
                                       controller_files)
    gains = {sc.name: gains_of(base, sc) for sc in suite.scenarios}
    margins = suite_margins(base, suite, controllers)
    return result_doc(base, suite, jobs, results, gains, margins), elapsed
