"""A law from outside the package (--controller-file): examples/controllers/pd_dob.py goes
through every command, and a bad controller file gets one line, exit 2, nothing written."""
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from asmcgen.cli import main
from codegen import controllers
from codegen.derive_control import param_values, system_for
from firmware_sim.cbuild import CController, build
from firmware_sim.closed_loop import simulate
from firmware_sim.metrics import trace_metrics
from firmware_sim.references import SymPyReference, make_controller

ROOT = Path(__file__).resolve().parent.parent
PD_DOB = ROOT / "examples" / "controllers" / "pd_dob.py"


@pytest.fixture
def pd_dob():
    """pd_dob registered for one test, and gone again after it."""
    controllers.load_file(PD_DOB)
    yield "pd_dob"
    controllers.unregister("pd_dob")


def test_registry_lists_the_builtins_in_table_order():
    assert controllers.builtin_names() == ("pid", "pid_ff", "smc", "asmc_dob")
    assert "pd_dob" not in controllers.names()


def test_loaded_law_has_a_section_with_defaults_and_sources(pd_dob, params):
    from codegen.params import load_params

    p = load_params()
    assert p["pd_dob.lambda_rad_s"] == 40.0
    assert "pd_dob.py: assumed" in p.sources["pd_dob"]["lambda_rad_s"]
    tuned = load_params(overrides=["pd_dob.lambda_rad_s=20"])
    v40, v20 = param_values("pd_dob", p), param_values("pd_dob", tuned)
    assert v20["kp"] == pytest.approx(v40["kp"] / 4, rel=1e-12)


def test_reference_is_the_sympy_system(pd_dob, params):
    from codegen.params import load_params

    p = load_params()
    ref = make_controller("pd_dob", p)
    assert isinstance(ref, SymPyReference)
    tr = simulate(p, "paper-step", "pd_dob")
    m = trace_metrics(tr)
    assert m["ss_rms_error_n"] < 0.05 and abs(m["ss_mean_error_n"]) < 0.05
    assert math.isfinite(tr.td_hat[-1]) and abs(tr.td_hat[-1]) > 0.1  # it sees the load


@pytest.mark.parametrize("numeric", ["float32", "float64", "fixed"])
def test_generate_build_selftest_and_loop(pd_dob, tmp_path, numeric):
    out = tmp_path / numeric
    assert main(["generate", "--controller-file", str(PD_DOB), "--numeric", numeric,
                 "--out", str(out)]) == 0
    man = json.loads((out / "manifest.json").read_text())
    assert list(man["controllers"]) == ["pd_dob"]
    assert man["controllers"]["pd_dob"]["vectors"] > 400
    mod = build(out, cache=tmp_path / "cffi")
    dev = mod.ffi.new(f"{man['controllers']['pd_dob']['inputs'][0]['ctype']} *")
    assert mod.lib.asmcgen_selftest(dev) == 0
    from codegen.params import load_params

    p = load_params()
    tr = simulate(p, "paper-step", "pd_dob", make=lambda n, _p: CController(mod, n))
    ref = simulate(p, "paper-step", "pd_dob")
    settled = tr.t >= tr.settle_start_s
    assert abs(tr.force[settled] - ref.force[settled]).max() < 0.1


@pytest.mark.parametrize("argv", [
    ["derive"],
    ["simulate", "--impl", "python"],
    ["simulate", "--impl", "c", "--numeric", "float64"],
    ["simulate", "--impl", "fixed"],
    ["simulate", "--scenario", "layup"],
    ["faults"],
    ["robustness", "--runs", "2", "--no-progress"],
])
def test_every_command_runs_it(pd_dob, argv, tmp_path, capsys):
    extra = ["--out", ""] if argv[0] == "simulate" else []
    assert main([*argv, "--controller-file", str(PD_DOB), *extra]) == 0
    out = capsys.readouterr().out
    assert "pd_dob" in out or "PD-DOB" in out


def test_bench_runs_it(pd_dob, tmp_path, capsys):
    if shutil.which("arm-none-eabi-gcc") is None:
        pytest.skip("arm-none-eabi-gcc not installed")
    pytest.importorskip("unicorn")
    assert main(["bench", "--controller-file", str(PD_DOB), "--targets-only",
                 "--json", str(tmp_path / "b.json")]) == 0
    rows = json.loads((tmp_path / "b.json").read_text())["targets"]
    assert {r["controller"] for r in rows} == {"pd_dob"}
    assert all(r["instructions_mean"] > 50 for r in rows)
    m4f = [r for r in rows if r["target"] == "cortex-m4f"]
    assert m4f and all(r["floor_fpu_cycles_mean"] <= r["cycles_mean"]
                       and r["floor_instructions_mean"] <= r["instructions_mean"] for r in m4f)


# -- bad controller files ---------------------------------------------------------------------
def _variant(tmp_path, name, old, new):
    text = PD_DOB.read_text()
    assert old in text, old
    path = tmp_path / f"{name}.py"
    path.write_text(text.replace(old, new))
    return path


def _file(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


BAD = {
    "syntax": (lambda t: _file(t, "syntax.py", "class X(:\n    pass\n"),
               ["syntax.py", "line 1", "syntax error"]),
    "no-law": (lambda t: _file(t, "nolaw.py", "x = 1\n"), ["nolaw.py", "no law", "CONTROLLER"]),
    "undeclared": (lambda t: _variant(t, "undeclared", "kp * e + kd", 'kp * e + sym("foo") * e + kd'),
                   ["undeclared.py", "'foo'", "neither an input, a state"]),
    "loop-intermediates": (lambda t: _variant(
        t, "loop", '[("td_hat", z - L * A * omega)]',
        '[("td_hat", z - L * A * omega + sym("u2")), ("u2", 0.1 * td_hat)]'),
        ["loop.py", "algebraic loop", "td_hat -> u2 -> td_hat"]),
    "loop-torque": (lambda t: _variant(t, "loop2", "kp * e + kd", "kp * e + 0.01 * applied_torque + kd"),
                    ["loop2.py", "algebraic loop", "y_torque"]),
    "clash": (lambda t: _variant(t, "clash", 'name = "pd_dob"', 'name = "smc"'),
              ["clash.py", "'smc' clashes with the built-in controller"]),
    "clash-section": (lambda t: _variant(t, "clash3", 'name = "pd_dob"', 'name = "motor"'),
                      ["clash3.py", "'motor' clashes with the parameter section [motor]"]),
    "clash-state": (lambda t: _variant(t, "clash2", 'Signal("z", "N*m"', 'Signal("anchor", "N*m"'),
                    ["clash2.py", "state 'anchor'", "clashes"]),
    "missing": (lambda t: t / "nope.py", ["nope.py", "not found"]),
    "no-gain": (lambda t: _variant(t, "nogain", '"kp": a * lam**2, ', ""),
                ["nogain.py", "gains() of 'pd_dob' gives no value for kp"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_controller_file(case, tmp_path):
    make, words = BAD[case]
    path = make(tmp_path)
    out = tmp_path / "drop"
    p = subprocess.run([sys.executable, "-m", "asmcgen", "generate", "--controller-file", str(path),
                        "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert p.stderr.startswith("asmcgen: error: ")
    for w in words:
        assert w in p.stderr, p.stderr
    assert not out.exists()


def test_unknown_controller_name_is_refused(capsys):
    assert main(["simulate", "--controller", "lqr", "--out", ""]) == 2
    assert "invalid choice: 'lqr'" in capsys.readouterr().err


def test_discrete_system_of_the_law(pd_dob, params):
    from codegen.params import load_params

    system = system_for(load_params(), "pd_dob")
    assert [s.name for s in system.states][-1] == "z"
    assert {s.name for s in system.outputs} == {"y_torque", "y_theta_d", "y_error", "y_td_hat"}


def test_integrator_without_a_band_takes_the_simulated_envelope(tmp_path):
    """A state the law's structure does not bound (an integrator with no clamp and no band in
    its freeze condition): the range analysis says so, and the fixed design falls back to the
    simulated envelope for it alone."""
    from codegen.backends.fixed import design
    from codegen.backends.fixed.ranges import state_ranges
    from codegen.backends.inputs import input_ranges
    from codegen.params import load_params
    from firmware_sim.evidence import EVIDENCE

    path = _variant(tmp_path, "pd_int", 'block="observer", freeze=encoder_fault)]',
                    'block="observer", freeze=encoder_fault),\n'
                    '                    StateLaw(Signal("acc", "rad*s", "integral of e"), e, 0 * e,'
                    ' freeze=encoder_fault)]')
    controllers.load_file(path)
    try:
        p = load_params()
        with pytest.raises(ValueError, match="state acc: no range from the law's structure"):
            state_ranges(system_for(p, "pd_dob"), param_values("pd_dob", p), input_ranges(p))
        prog = design.fixed_program(p, "pd_dob", EVIDENCE)
        src = {s["name"]: s["source"] for s in prog.states}
        assert src["acc"] == "simulated envelope x8"
        assert src["z"] == "bounded-input bound"
    finally:
        controllers.unregister("pd_dob")
