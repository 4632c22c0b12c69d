"""The sweep: every controller on the same plants, plant and controller in C
(``firmware_sim.c_loop.CLoop``, float64 drop, the runs stepped together by its batch loop
``firmware_sim.c_batch``), scenario paper-step (300 N step at 0.05 s, 1.5 s); records and pass
rates. A progress bar (tqdm) on stderr when it is a terminal."""
from __future__ import annotations

import math
import sys
import time
from typing import Any, Sequence, TextIO

import numpy as np
from tqdm import tqdm

from codegen import controllers as registry
from firmware_sim.c_batch import WIDTH, batch_for
from firmware_sim.c_loop import CLoop
from firmware_sim.metrics import step_metrics
from firmware_sim.scenarios import build_scenario
from firmware_sim.robustness.sampling import (PERTURBATION_KEYS, UNIFORM_RANGES, classify,
                                              criteria, distribution, perturbations)

SCENARIO = "paper-step"
CHUNK = 4 * WIDTH  # runs per call of the batch loop (the progress bar moves per call)
# steady-state metrics of firmware_sim.metrics.step_metrics kept in each record
RECORD_METRICS = ("ss_rms_error_n", "overshoot_pct", "settling_time_s", "chattering_tv_per_s")


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def pass_rates(records: Sequence[dict[str, Any]],
               controllers: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per controller: the fractions of its records classified stable / within error / within
    error raw, the counts, and the worst error and settling figure among the stable ones."""
    rates = {}
    for c in controllers:
        rs = [r for r in records if r["controller"] == c]
        stable = [r for r in rs if r["stable"]]
        errs = [abs(r["error_pct"]) for r in stable if r["error_pct"] is not None]
        rates[c] = {
            "stable": sum(r["stable"] for r in rs) / len(rs),
            "within_error": sum(r["within_error"] for r in rs) / len(rs),
            "within_error_raw": sum(r["within_error_raw"] for r in rs) / len(rs),
            "n_stable": sum(r["stable"] for r in rs),
            "n_within_error": sum(r["within_error"] for r in rs),
            "n_within_error_raw": sum(r["within_error_raw"] for r in rs),
            "worst_error_pct_stable": max(errs) if errs else None,
            "worst_p2p_last_n_stable": max((r["p2p_last_n"] for r in stable), default=None),
        }
    return rates


def run_robustness(params, runs: int, seed: int = 0,
                   controllers: Sequence[str] | None = None, progress: bool = True,
                   loop=None, stream: TextIO | None = None,
                   plants: Sequence[dict[str, float | int]] | None = None) -> dict[str, Any]:
    """Run every controller on the same ``runs`` random plants (paper-step, CLoop float64).

    ``progress``: draw a progress bar (tqdm) on ``stream`` (default stderr) when it is a
    terminal; False never draws. ``loop``: an existing ``CLoop`` for these parameters (else
    one is built). ``plants``: explicit plants (dicts with the keys of
    :func:`~firmware_sim.robustness.sampling.perturbations`; missing keys are nominal,
    ``delay_samples`` up to ``c_loop.MAX_DELAY_SAMPLES``) instead of ``runs`` random ones;
    ``runs`` is then ignored.

    Returns a JSON-ready dict: ``scenario``, ``runs``, ``seed``, ``controllers``,
    ``criteria``, ``distribution``, ``pass_rates`` (controller -> ``stable``,
    ``within_error``, ``within_error_raw`` fractions in [0, 1], with counts), ``plants``
    (the random plants), ``records`` (one per run and controller: the plant, the
    classification of :func:`~firmware_sim.robustness.sampling.classify`, ``target_force_n``
    and steady-state metrics against the target) and ``elapsed_s``.
    """

    if plants is not None:
        nominal = {k: 1.0 for k in UNIFORM_RANGES} | {"delay_samples": 0}
        for pl in plants:
            bad = set(pl) - set(PERTURBATION_KEYS)
            if bad:
                raise ValueError(f"plant keys {sorted(bad)}: expected {PERTURBATION_KEYS}")
        plants = [nominal | dict(pl) for pl in plants]
        runs = len(plants)
    runs = int(runs)
    if runs < 1:
        raise ValueError(f"runs = {runs}: expected >= 1")
    controllers = registry.names() if controllers is None else tuple(controllers)
    for c in controllers:
        if c not in registry.names():
            raise ValueError(f"controller '{c}': expected one of {', '.join(registry.names())}")
    t_start = time.perf_counter()
    if loop is None:
        loop = CLoop(params, "float64")
    sc = build_scenario(SCENARIO, params)
    fstep = float(sc.force_step_n)
    source = "explicit" if plants is not None else "random"
    trim = bool(params["trim.enabled"])
    if plants is None:
        plants = perturbations(np.random.default_rng(seed), runs)
    stream = stream if stream is not None else sys.stderr
    records: list[dict[str, Any]] = []
    batch = batch_for(loop)
    kwargs = [{"scenario": SCENARIO, "noise_scale": plant["noise_scale"],
               "delay_samples": plant["delay_samples"],
               **{k: plant[k] for k in ("inertia", "damping", "stiffness", "friction")}}
              for plant in plants]
    with tqdm(total=runs * len(controllers), desc="robustness", unit="run", file=stream,
              disable=not (progress and _isatty(stream))) as bar:
        # every controller on all plants through the batch loop, a few blocks per call
        results: dict[str, list[dict[str, np.ndarray]]] = {c: [] for c in controllers}
        for c in controllers:
            for j in range(0, runs, CHUNK):
                results[c] += batch.run(c, kwargs[j:j + CHUNK])
                bar.update(len(kwargs[j:j + CHUNK]))
        for i, plant in enumerate(plants):
            # the force the controller steers to: with the load-cell trim the set-point itself,
            # without it the angle of the nominal contact model on this plant's stiffness
            target = fstep if trim else plant["stiffness"] * fstep
            for c in controllers:
                r = results[c][i]
                rec: dict[str, Any] = {"run": i, "controller": c, **plant,
                                       "target_force_n": target}
                rec.update(classify(r["t"], r["force"], target, force_step_n=fstep,
                                    settle_start_s=sc.settle_start_s))
                m = None
                if rec["finite"] and np.all(np.isfinite(r["torque"])):
                    m = step_metrics(r["t"], r["force"], r["torque"], step_time_s=sc.step_time_s,
                                     force_step_n=target, settle_start_s=sc.settle_start_s)
                for k in RECORD_METRICS:
                    rec[k] = _finite_or_none(m[k]) if m else None
                records.append(rec)
    return {
        "scenario": SCENARIO,
        "runs": runs,
        "seed": int(seed),
        "plants_source": source,
        "controllers": list(controllers),
        "parameters_sha256": params.sha256() if hasattr(params, "sha256") else None,
        "force_step_n": fstep,
        "criteria": criteria(fstep, sc.settle_start_s, trim),
        "distribution": distribution(),
        "pass_rates": pass_rates(records, controllers),
        "plants": plants,
        "records": records,
        "elapsed_s": time.perf_counter() - t_start,
    }
