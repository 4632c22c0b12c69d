"""The Cortex-M4F floor (firmware_sim/floor.py) is a lower bound: no golden case of any
controller, built at either optimisation level and run on the emulated core, costs less
than the floor of the path it took, in cycles or in instructions."""
import pytest
import sympy as sp

from codegen import controllers
from codegen.derive_control import system_for
from firmware_sim import drops as drops_mod
from firmware_sim.floor import FAULT_BITS, _Ops, floor_of, mean_floor, path_floors
from firmware_sim.pil import OPT_LEVELS, cross_build, step_cost, toolchain

CONTROLLERS = controllers.names()


@pytest.fixture(scope="module")
def m4f_builds(drops, tmp_path_factory):
    if toolchain() is None:
        pytest.skip("arm-none-eabi-gcc not installed (CI installs it)")
    work = tmp_path_factory.mktemp("floor")
    return {o: cross_build(drops["float32"], "cortex-m4f", o, work / o) for o in OPT_LEVELS}


@pytest.mark.parametrize("name", CONTROLLERS)
def test_no_case_costs_less_than_its_floor(m4f_builds, params, name):
    floors = path_floors(system_for(params, name))
    assert len(floors) >= 2  # the gates split the step
    cases = drops_mod.vector_cases(params, name, "float32")
    for opt, build in m4f_builds.items():
        taken = set()
        for i, (status, instructions, cycles) in enumerate(step_cost(build, name, cases)
                                                           ["per_case"]):
            f = floor_of(floors, status)
            if f is None:
                assert status & FAULT_BITS
                continue
            taken.add(f.label)
            assert cycles >= f.cycles_fpu >= f.cycles, (opt, i, f.label, cycles, f.cycles_fpu)
            assert instructions >= f.instructions, (opt, i, f.label, instructions,
                                                    f.instructions)
        assert taken == {f.label for f in floors}, (opt, taken)  # every path was held to it


def test_floor_counts_each_operation_once(params):
    """The rules on a small expression: a repeated subexpression and a swapped comparison
    are one operation each, a negation is free, y*sign(x) is two comparisons and two
    selections, the symmetric clamp is |u| and one comparison on its common path."""
    a, b, c, y, x, u, lim = sp.symbols("a b c y x u L")
    ops = _Ops()
    s = a * b + c
    for e in (s, sp.Abs(s) + a, sp.StrictLessThan(a, c), sp.StrictGreaterThan(c, a),
              -y * sp.sign(x), sp.Min(sp.Max(u, -lim), lim)):
        ops.walk(e)
    assert ops.n["mul"] == 1  # a*b; -y*sign(x) is a selection
    assert ops.n["add"] == 2  # a*b + c, then |that| + a
    assert ops.n["vmla"] == 1
    assert ops.n["compare_read"] == 1 + 2  # c > a once; x > 0 and x < 0
    assert ops.n["compare"] == 1  # |u| > L
    assert ops.n["select"] == 2
    assert ops.n["abs"] == 2  # |a*b + c| and the clamp's |u|
    assert ops.reads == {"a", "b", "c", "y", "x", "u", "L"}


def test_floor_counts_what_the_printer_prints_for_powers_and_sign():
    x, y = sp.symbols("x y")
    ops = _Ops()
    ops.walk(x**3 + sp.sign(y))  # x*x*x, and sgn(y): two comparisons, two selections
    assert (ops.n["mul"], ops.n["add"], ops.n["compare_read"], ops.n["select"]) == (2, 1, 2, 2)


def test_floor_refuses_an_operation_it_has_no_rule_for():
    with pytest.raises(ValueError, match="no cost rule for sin"):
        _Ops().walk(sp.sin(sp.Symbol("x")))


def test_bench_leaves_the_floor_out_for_a_law_it_cannot_count(params, monkeypatch):
    from firmware_sim import bench

    def refuse(system):
        raise ValueError("floor: no cost rule for sin: sin(x)")
    monkeypatch.setattr(bench, "path_floors", refuse)
    assert bench._floor_fields(params, "asmc_dob", [(0, 200, 300)], {}) == {}


def test_mean_floor_weights_the_paths(params):
    floors = path_floors(system_for(params, "asmc_dob"))
    nominal = next(f for f in floors if all(not v for _, v in f.gates))
    fault = 1 << 3  # numeric fault: charged nothing
    assert mean_floor(floors, {0: 3, fault: 1}) == (3 * nominal.cycles / 4,
                                                    3 * nominal.instructions / 4,
                                                    3 * nominal.cycles_fpu / 4)
    with pytest.raises(ValueError, match="no path"):
        floor_of([nominal], 1)  # saturated: not this path


def test_bench_prints_the_floor_under_the_m4f_rows(m4f_builds, params, drops, tmp_path):
    from firmware_sim import bench
    rows = bench.target_costs(params, drops, tmp_path, ["asmc_dob"], ["cortex-m4f"])
    assert {r["opt"] for r in rows} == set(OPT_LEVELS)
    for r in rows:  # the same cases at both levels: the same floor, under either
        assert r["floor_cycles_mean"] < r["floor_fpu_cycles_mean"] < r["cycles_mean"]
        assert r["floor_instructions_mean"] < r["instructions_mean"]
        assert r["floor_cycles_mean"] == rows[0]["floor_cycles_mean"]
    labels = [label for label, _ in bench.target_summary(rows)]
    i = labels.index("M4F float32, cycles mean at 0 wait states (better of -O2/-Os)")
    assert labels[i + 1].strip().startswith("floor, same cases: any implementation")
