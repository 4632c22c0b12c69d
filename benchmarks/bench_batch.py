"""The batch C loop against the scalar C loop: plant-steps per second per core (CPU time).

    python benchmarks/bench_batch.py [--runs N] [--repeat N] [--controller NAME]

One line per configuration, measured in the same process: the scalar loop (``CLoop.run``),
the batch loop (``firmware_sim.c_batch``) with the Python side of each run included, and the C call alone with 1, 5, 10 and 20 RK4 sub-steps per sample (the slope is the plant's cost per
sub-step, the rest the cost per sample: sensors, the controller's step, the delay line). A
plant-step is one closed-loop sample, as in ``asmcgen bench``. Then, for the record, the
largest force difference batch vs scalar over these runs (0: the batch loop is the scalar
loop bit for bit) and how many runs differ at all.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from codegen.params import load_params
from firmware_sim.c_batch import WIDTH, batch_for
from firmware_sim.c_loop import CLoop


def best_rate(run, repeat: int) -> float:
    """Best steps per CPU-second of ``run()`` (which returns its steps)."""
    best = 0.0
    for _ in range(repeat):
        t0 = time.process_time()
        steps = run()
        best = max(best, steps / (time.process_time() - t0))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=4 * WIDTH)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--controller", default="asmc_dob")
    args = ap.parse_args()
    loop = CLoop(load_params(), "float64")
    c = args.controller
    runs = [{"scenario": "paper-step", "seed": s} for s in range(args.runs)]
    scalar_runs = [loop.run(controller=c, **r) for r in runs]
    n = len(scalar_runs[0]["force"])
    scalar = best_rate(lambda: sum(len(loop.run(controller=c, **r)["force"])
                                   for r in runs[:8]), args.repeat)
    print(f"{c}, paper-step, {args.runs} runs of {n} samples, blocks of {WIDTH}")
    print(f"  scalar C loop            {scalar / 1e6:7.3f} M plant-steps/s per core")
    prepared = [loop.prepare(controller=c, **r) for r in runs]
    batch = batch_for(loop)
    got = batch.run(c, runs)
    whole = best_rate(lambda: sum(len(r["force"]) for r in batch.run(c, runs)), args.repeat)
    print(f"  batch loop               {whole / 1e6:7.3f} M  ({whole / scalar:.1f}x)")
    for k in (1, 5, 10, 20):
        rate = best_rate(lambda: (batch._call(c, prepared, k), args.runs * n)[1], args.repeat)
        print(f"    C only, {k:2d} sub-steps {rate / 1e6:7.3f} M  "
              f"({1e9 / rate:6.1f} ns per plant-step)")
    diffs = np.array([float(np.max(np.abs(s["force"] - g["force"])))
                      for s, g in zip(scalar_runs, got)])
    print(f"    max |F_batch - F_scalar| {diffs.max():.2e} N; runs that differ: "
          f"{int(np.sum(diffs > 0))} of {len(diffs)}")

if __name__ == "__main__":
    main()
