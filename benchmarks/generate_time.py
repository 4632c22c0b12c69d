"""Cold `asmcgen generate`: seconds per drop of every controller, at the default and at higher
sample rates.

    python benchmarks/generate_time.py [--repeat N] [--rate HZ ...]

Each run is a new Python process with a fresh output folder (nothing of the derivation is
kept between runs: there is no disk cache); it prints the wall-clock and the CPU seconds (user
+ system) of the best of ``--repeat`` runs, and whether the drop was made. On a shared
machine the CPU figure is the steadier one. The cases: float32, fixed, fixed at 10 kHz and
20 kHz (the issue's table rows; `asmcgen bench` prints them too), float64 and fixed at
100 kHz, and fixed at every ``--rate`` given.
"""
from __future__ import annotations

import argparse

from firmware_sim.bench import GENERATE_CASES, generate_time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--rate", type=float, action="append", default=[],
                    help="also fixed at this sample rate (Hz); repeatable")
    args = ap.parse_args()
    cases = list(GENERATE_CASES) + [
        (f"fixed at {r:g} Hz", "fixed", (f"controller.sample_time_s={1.0 / r!r}",))
        for r in args.rate]
    print(f"cold asmcgen generate, all controllers, best of {args.repeat}")
    print(f"  {'drop':<22}{'wall (s)':>10}{'CPU (s)':>10}  result")
    for label, numeric, overrides in cases:
        runs = [generate_time(numeric, overrides) for _ in range(args.repeat)]
        best = min(runs, key=lambda r: r["cpu_s"])
        result = "ok" if best["ok"] else f"failed: {best['last']}"
        print(f"  {label:<22}{best['wall_s']:>10.2f}{best['cpu_s']:>10.2f}  {result}")


if __name__ == "__main__":
    main()
