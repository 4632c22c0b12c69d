"""The least cost any implementation of a float32 step could have on the Cortex-M4F.

    python benchmarks/m4f_floor.py [--controller asmc_dob] [--set key=value ...]

Prints, per path of the step's flow structure, the lower bound of firmware_sim/floor.py (its
docstring gives the rules; "fpu": the bound for code that compares and selects in the FPU)
next to what the committed-style drop costs (GCC, -O2 and -Os, the
bench's cycle model), and both averaged over the bench's golden cases. The gap is what a
better implementation could at most win; the floor is what no implementation can go below.
"""
from __future__ import annotations

import argparse
import collections
import tempfile
from pathlib import Path

from codegen.derive_control import system_for
from codegen.params import load_params
from firmware_sim import drops
from firmware_sim.floor import floor_of, mean_floor, path_floors
from firmware_sim.pil import OPT_LEVELS, cross_build, step_cost


def measured(params, name: str, floors, work: Path):
    """Per optimisation level: per path (cycles, instructions, cases) means, the overall
    means and the case statuses."""
    drop = work / "drop"
    drops.generate(params, "float32", [name], out=drop)
    cases = drops.vector_cases(params, name, "float32")
    out = {}
    for opt in OPT_LEVELS:
        cost = step_cost(cross_build(drop, "cortex-m4f", opt, work / opt), name, cases)
        per = collections.defaultdict(list)
        for status, instructions, cycles in cost["per_case"]:
            f = floor_of(floors, status)
            per[f.label if f else "fault"].append((cycles, instructions))
        out[opt] = ({k: (sum(c for c, _ in v) / len(v), sum(i for _, i in v) / len(v), len(v))
                     for k, v in per.items()},
                    (cost["cycles_mean"], cost["mean"]),
                    collections.Counter(status for status, _, _ in cost["per_case"]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="asmc_dob")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    params = load_params(overrides=args.set)
    floors = path_floors(system_for(params, args.controller))
    with tempfile.TemporaryDirectory() as tmp:
        got = measured(params, args.controller, floors, Path(tmp))
    print(f"{args.controller} float32, Cortex-M4F, 0 wait states: floor (any implementation) "
          f"and GCC")
    head = "".join(f"{'cyc ' + o:>10}{'ins ' + o:>10}" for o in OPT_LEVELS)
    print(f"  {'path':<38}{'cases':>6}{'floor cyc':>10}{'fpu cyc':>10}{'floor ins':>10}{head}")
    for f in floors:
        n = got[OPT_LEVELS[0]][0].get(f.label, (0, 0, 0))[2]
        cells = "".join(f"{got[o][0][f.label][0]:>10.1f}{got[o][0][f.label][1]:>10.1f}"
                        if f.label in got[o][0] else f"{'-':>10}{'-':>10}" for o in OPT_LEVELS)
        print(f"  {f.label:<38}{n:>6}{f.cycles:>10}{f.cycles_fpu:>10}{f.instructions:>10}{cells}")
    statuses = got[OPT_LEVELS[0]][2]
    fc, fi, ff = mean_floor(floors, statuses)
    cells = "".join(f"{got[o][1][0]:>10.1f}{got[o][1][1]:>10.1f}" for o in OPT_LEVELS)
    print(f"  {'mean over the golden cases':<38}{sum(statuses.values()):>6}{fc:>10.1f}"
          f"{ff:>10.1f}{fi:>10.1f}{cells}")
    print("  per path: read/written words, arithmetic, comparisons, selections, VMLA folds")
    for f in floors:
        print(f"    {f.label:<36}{f.words_read:>4}{f.words_written:>4}{f.arith:>5}"
              f"{f.compares:>4}{f.selects:>4}{f.vmla:>4}")


if __name__ == "__main__":
    main()
