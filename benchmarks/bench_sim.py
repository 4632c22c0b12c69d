"""Closed-loop simulation throughput: simulated controller steps per second (wall clock).

    python benchmarks/bench_sim.py [--repeat N]

Prints one line per controller for the paper-step scenario (plant RK4 with 10 sub-steps per
controller period, sensors, Python reference controller) and the total for `asmcgen simulate`.
"""
from __future__ import annotations

import argparse
import time

from codegen.params import load_params
from firmware_sim.closed_loop import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--scenario", default="paper-step")
    args = ap.parse_args()
    params = load_params()
    total = 0.0
    print(f"scenario {args.scenario}, best of {args.repeat}")
    for name in ("pid", "smc", "asmc_dob"):
        best = float("inf")
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            tr = simulate(params, args.scenario, name)
            best = min(best, time.perf_counter() - t0)
        steps = len(tr.t)
        total += best
        print(f"  {name:<9} {steps} steps in {best * 1e3:7.1f} ms = {steps / best:10.0f} steps/s")
    print(f"  all three controllers: {total:.3f} s")


if __name__ == "__main__":
    main()
