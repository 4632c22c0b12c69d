"""Parameters that cannot work are refused before anything is written (issue 11, part 7):
the rules of codegen.checks on the discrete system of every controller, the one-line refusal
of `asmcgen generate` (and the commands that build drops), the warning of `asmcgen simulate`,
and the physics behind the bounds (the refused parameters do not work in the loop)."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from asmcgen.cli import main
from codegen import checks, controllers
from codegen.backends import BACKENDS, BackendError, get_backend
from codegen.derive_control import system_for
from codegen.discrete import METHODS
from codegen.errors import GenerateError
from codegen.params import load_params

ROOT = Path(__file__).resolve().parent.parent
PD_DOB = ROOT / "examples" / "controllers" / "pd_dob.py"
ISSUE = ["--set", "controller.discretisation=euler", "--set", "asmc_dob.observer_gain_rad_s=3000"]


def run(capsys, *args):
    """The command in this process: exit status, stdout and the stderr lines."""
    rc = main(list(args))
    out, err = capsys.readouterr()
    return rc, out, err.splitlines()


def overrides(args):
    return [a for a in args if a != "--set"]


def assert_refused(rc, err, tmp_path, *words):
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("asmcgen: error: "), err
    for w in words:
        assert w in err[0], err[0]
    assert list(tmp_path.iterdir()) == [], "something was written"


# -- the issue's case ---------------------------------------------------------------------------
def test_issue_example_is_refused_with_key_value_and_fix(tmp_path, capsys):
    """`generate --set controller.discretisation=euler --set asmc_dob.observer_gain_rad_s=3000`
    ended in a traceback (a golden vector overflowing float32): now one line naming the block,
    the pole, L*Ts against the Euler bound and the fix, exit 2, nothing written."""
    rc, _, err = run(capsys, "generate", *ISSUE, "--out", str(tmp_path / "drop"))
    assert_refused(rc, err, tmp_path, "asmc_dob: observer pole z = -2 outside the unit circle",
                   "L_obs*Ts = 3 > 2 with euler",
                   "lower asmc_dob.observer_gain_rad_s below 2000",
                   "lower controller.sample_time_s below 0.000667")
    # with tustin the same L is stable but beyond the warping limit: no "or use tustin"
    assert "use tustin" not in err[0]


def test_issue_example_refused_for_every_numeric_type_and_explain(tmp_path, capsys):
    for numeric in BACKENDS:
        rc, out, err = run(capsys, "generate", *ISSUE, "--numeric", numeric,
                           "--out", str(tmp_path / "drop"))
        assert_refused(rc, err, tmp_path, "asmc_dob.observer_gain_rad_s below 2000")
    rc, out, err = run(capsys, "generate", *ISSUE, "--numeric", "fixed", "--explain",
                       "--out", str(tmp_path / "drop"))
    assert_refused(rc, err, tmp_path, "asmc_dob: observer pole")
    assert out == ""  # the format table is not printed either


def test_an_existing_drop_is_left_as_it_was(tmp_path, capsys):
    drop = tmp_path / "drop"
    rc, _, _ = run(capsys, "generate", "--controller", "pid", "--numeric", "float64",
                   "--out", str(drop))
    assert rc == 0
    before = {p.name: p.read_bytes() for p in drop.iterdir()}
    rc, _, err = run(capsys, "generate", "--controller", "pid", "--numeric", "float64",
                     "--set", "controller.prefilter_bandwidth_rad_s=2500", "--out", str(drop))
    assert rc == 2 and "controller.prefilter_bandwidth_rad_s" in err[0]
    assert {p.name: p.read_bytes() for p in drop.iterdir()} == before


def test_tustin_keeps_the_observer_stable_but_beyond_the_warping_limit(params):
    """What the physics says about L = 3000 with tustin: the discrete pole is
    (1 - L Ts/2) / (1 + L Ts/2) = -0.2, inside the unit circle (the pole rule passes), but
    negative: a mode that changes sign every sample. The warping rule (L*Ts < 2) refuses it."""
    p = load_params(None, ["asmc_dob.observer_gain_rad_s=3000"])
    probs = checks.check(p, ["asmc_dob"], get_backend("float32"))
    assert [(x.rule, x.subject) for x in probs] == [("warping", "observer")]
    assert probs[0].value == pytest.approx(-3000.0)
    line = probs[0].line()
    assert "L_obs*Ts = 3 >= 2" in line and "z = -0.2" in line
    assert "lower asmc_dob.observer_gain_rad_s below 2000" in line
    # just inside the bound both methods pass
    for m in METHODS:
        ok = load_params(None, [f"controller.discretisation={m}",
                                "asmc_dob.observer_gain_rad_s=1900"])
        assert checks.check(ok, ["asmc_dob"], get_backend("float32"), fixes=False) == []


def test_the_refused_observer_gains_do_not_work_in_the_loop(params):
    """The bounds are not arbitrary: in the closed loop (Python reference, paper-step) the
    refused gains are far worse than the default. (A necessary condition only: gains the
    checks pass can be poor too; L = 1900 is, through the speed estimate's lag and noise.)"""
    from firmware_sim.closed_loop import simulate
    from firmware_sim.metrics import trace_metrics

    def rms(*sets):
        p = load_params(None, list(sets))
        return trace_metrics(simulate(p, "paper-step", "asmc_dob"))["ss_rms_error_n"]

    default = rms()
    euler = rms("controller.discretisation=euler", "asmc_dob.observer_gain_rad_s=3000")
    tustin = rms("asmc_dob.observer_gain_rad_s=3000")
    assert default < 0.05
    assert euler > 30 * default  # issue: 85 N; 2.4 N with the anti-windup band
    assert tustin > 30 * default  # 1.8 N (4.0 N with the band) against 0.01 N


# -- prefilter, closed loop -----------------------------------------------------------------
@pytest.mark.parametrize("method,words", [
    ("tustin", ["prefilter pole s = -2500 rad/s", "wn*Ts = 2.5 >= 2"]),
    ("euler", ["prefilter pole z = -1.5 outside the unit circle", "wn*Ts = 2.5 > 2 with euler"]),
])
def test_prefilter_too_fast_for_the_sample_time_is_refused(method, words, tmp_path, capsys):
    rc, _, err = run(capsys, "generate", "--set", f"controller.discretisation={method}",
                     "--set", "controller.prefilter_bandwidth_rad_s=2500",
                     "--out", str(tmp_path / "drop"))
    # the prefilter is shared: one line for every controller
    assert_refused(rc, err, tmp_path, "pid, pid_ff, smc, asmc_dob: ", *words,
                   "lower controller.prefilter_bandwidth_rad_s below 2000",
                   "lower controller.sample_time_s below 0.0008")


def test_closed_loop_of_the_linear_part_is_checked(params):
    """PID's triple pole at -lambda on the sampled nominal plant: unstable beyond
    lambda = 669 rad/s at 1 kHz (K_d Ts / A = 3 lambda Ts < 2, the speed measured exactly)."""
    p = load_params(None, ["pid.lambda_rad_s=1000"])
    probs = checks.check(p, ["pid"], None)
    assert [(x.rule, x.controller) for x in probs] == [("closed loop", "pid")]
    assert "lower pid.lambda_rad_s below 669" in probs[0].line()
    assert checks.check(load_params(None, ["pid.lambda_rad_s=650"]), ["pid"], fixes=False) == []


def test_a_state_that_feeds_nothing_is_not_in_the_loop(params):
    """SMC's integral of e reaches the torque only through sgn(s): without the switching term
    it feeds nothing, and its pole at 1 is no instability of the loop."""
    system = system_for(params, "smc")
    loop = checks._analysis(system).loop
    assert "ie" not in loop.states and "pf_acc" in loop.states
    assert "xi" in checks._analysis(system_for(params, "pid")).loop.states


# -- coefficients against the numeric type --------------------------------------------------
def test_constant_problems_are_the_back_ends_rules():
    f32, f64, fixed = (get_backend(n) for n in ("float32", "float64", "fixed"))
    assert "overflows float32" in f32.constant_problem(1e39)
    assert f64.constant_problem(1e39) is None
    assert "underflows float32" in f32.constant_problem(1e-40)
    assert f64.constant_problem(1e-40) is None and f32.constant_problem(0.0) is None
    assert "int32" in fixed.constant_problem(3e9) and fixed.constant_problem(2e9) is None
    assert "rounds to zero" in fixed.constant_problem(1e-20)
    for b in BACKENDS.values():
        assert b.constant_problem(math.inf) == "is not finite"


def test_a_coefficient_that_overflows_float32_refused_for_float32_only(params):
    """A contact stiffness of 1e-36 N/m makes the prefilter's force-to-angle coefficient
    8 Ts wn^3 / (K_c b/2pi (...)) = 6.1e39: beyond float32, inside float64."""
    p = load_params(None, ["contact.stiffness_n_per_m=1e-36"])
    f32 = checks.check(p, ["pid"], get_backend("float32"))
    over = [x for x in f32 if "overflows float32" in x.line()]
    assert over and over[0].rule == "coefficient"
    assert "use --numeric float64" in over[0].line()
    assert checks.check(p, ["pid"], get_backend("float64")) == []


def test_a_parameter_below_float32s_range_refused_for_float32_not_float64(tmp_path, capsys):
    """asmc_dob.adapt_rate = 1e-40: a subnormal float32 (zero under flush-to-zero); float64
    holds it, and that drop is generated."""
    rc, _, err = run(capsys, "generate", "--controller", "asmc_dob", "--numeric", "float32",
                     "--set", "asmc_dob.adapt_rate=1e-40", "--out", str(tmp_path / "drop"))
    assert_refused(rc, err, tmp_path, "asmc_dob: parameter adapt_rate = 1e-40 underflows float32",
                   "raise asmc_dob.adapt_rate above 1.18e-38", "use --numeric float64")
    rc, _, err = run(capsys, "generate", "--controller", "asmc_dob", "--numeric", "float64",
                     "--set", "asmc_dob.adapt_rate=1e-40", "--set",  # its commissioning range
                     "tuning.asmc_dob.adapt_rate=[1e-40,10]", "--out", str(tmp_path / "drop"))
    assert rc == 0, err
    assert (tmp_path / "drop" / "asmc_dob.c").exists()


def test_a_fixed_point_design_error_is_one_line(tmp_path, capsys, monkeypatch):
    """What the format design raises (a ValueError deep in it) reaches the user as one line
    naming the controller, not a traceback."""
    from codegen.backends.fixed import design

    def broken(params, name, evidence):
        raise ValueError("state xi: simulated [0, 9] outside the analysed range [0, 1]")

    monkeypatch.setattr(design, "fixed_program", broken)
    rc, _, err = run(capsys, "generate", "--controller", "pid", "--numeric", "fixed",
                     "--out", str(tmp_path / "drop"))
    assert_refused(rc, err, tmp_path, "pid: state xi: simulated", "(fixed-point design)")
    with pytest.raises(BackendError, match="^pid: state xi"):
        get_backend("fixed").explain(load_params(), "pid", None)


# -- simulate warns, the other commands --------------------------------------------------------
def test_simulate_warns_one_line_per_problem_and_runs(capsys):
    rc, out, err = run(capsys, "simulate", "--controller", "asmc_dob,pid", *ISSUE,
                       "--set", "pid.lambda_rad_s=1000", "--out", "")
    assert rc == 0
    assert len(err) == 2 and all(e.startswith("asmcgen: warning: ") for e in err), err
    # in table order
    assert "pid: closed loop" in err[0] and "asmc_dob: observer pole z = -2" in err[1]
    assert "steady-state RMS force error" in out


def test_simulate_of_the_c_drop_is_refused(tmp_path, capsys):
    rc, out, err = run(capsys, "simulate", "--controller", "asmc_dob", "--impl", "c", *ISSUE,
                       "--out", str(tmp_path / "r"))
    assert_refused(rc, err, tmp_path, "asmc_dob: observer pole z = -2")


@pytest.mark.parametrize("command", [["robustness", "--runs", "1", "--no-progress"],
                                     ["bench", "--host-only", "--json", ""]])
def test_commands_that_build_drops_refuse(command, tmp_path, capsys):
    rc, out, err = run(capsys, *command, *ISSUE)
    assert_refused(rc, err, tmp_path, "asmc_dob.observer_gain_rad_s below 2000")


def test_faults_warns_and_runs(capsys):
    rc, out, err = run(capsys, "faults", "--controller", "pid", "--set", "pid.lambda_rad_s=700")
    assert rc == 0
    assert len(err) == 1 and err[0].startswith("asmcgen: warning: pid: closed loop"), err


def test_every_drop_builder_goes_through_the_check():
    """codegen.generate refuses in drop_context: the gate of bench, robustness, the C loop,
    simulate --impl c and the tests."""
    from firmware_sim.drops import drop_context

    with pytest.raises(GenerateError, match="asmc_dob: observer pole"):
        drop_context(load_params(None, overrides(ISSUE)), "float64", ["asmc_dob"])


# -- the defaults and any controller -----------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("trim", [0, 1])
def test_default_parameters_pass_for_every_controller_method_and_type(method, trim):
    p = load_params(None, [f"controller.discretisation={method}", f"trim.enabled={trim}"])
    for backend in (None, *BACKENDS.values()):
        assert checks.check(p, None, backend, fixes=False) == [], backend


def test_a_law_from_a_controller_file_is_checked(tmp_path, capsys):
    """pd_dob, loaded with --controller-file: its observer and its closed loop are found from
    its SymPy law, its keys from its tuning rule."""
    try:
        rc, _, err = run(capsys, "generate", "--controller-file", str(PD_DOB),
                         "--set", "pd_dob.observer_gain_rad_s=2500",
                         "--out", str(tmp_path / "drop"))
        assert_refused(rc, err, tmp_path, "pd_dob: observer pole s = -2500 rad/s",
                       "L_obs*Ts = 2.5 >= 2", "lower pd_dob.observer_gain_rad_s below 2000")
        p = load_params(None, ["pd_dob.lambda_rad_s=2000"])
        probs = checks.check(p, ["pd_dob"])
        assert [x.rule for x in probs] == ["closed loop"]
        assert "lower pd_dob.lambda_rad_s below 1000" in probs[0].line()
        for m in METHODS:
            ok = load_params(None, [f"controller.discretisation={m}"])
            assert checks.check(ok, ["pd_dob"], get_backend("fixed"), fixes=False) == []
        blocks = [b.name for b in checks._analysis(system_for(load_params(), "pd_dob")).blocks]
        assert blocks == ["prefilter", "observer"]
    finally:
        controllers.unregister("pd_dob")


def test_block_limits_are_data_for_params_compute(params):
    """The same rules as data: each linear block's continuous poles over the law's
    parameters and the bound on |s|*Ts of its method (for <c>_params_compute() in C)."""
    import sympy as sp

    for method, rule in (("tustin", "warping"), ("euler", "pole")):
        p = load_params(None, [f"controller.discretisation={method}"])
        limits = {b.block: b for b in checks.block_limits(system_for(p, "asmc_dob"))}
        assert set(limits) == {"prefilter", "observer"}
        obs = limits["observer"]
        assert obs.poles == (-sp.Symbol("L_obs", real=True),)
        assert (obs.rule, obs.bound) == (rule, 2.0)
        assert limits["prefilter"].poles == (-sp.Symbol("wn", real=True),)
    assert {r.name for r in checks.RULES} == {"pole", "warping", "closed loop", "nyquist",
                                              "coefficient"}
