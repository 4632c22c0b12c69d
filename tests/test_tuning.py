"""Retuning at commissioning (issue 11, part 2): the [tuning] section, no parameter-derived
literal in a step, formats that hold over the box of commissioning ranges, and
``<c>_params_compute()`` in C: its output against the generator's, its refusals, the step it
feeds against the Python model (bit for bit for fixed point, within the back end's tolerance
for float) on random parameter sets of the box, and a symmetric torque clamp at every limit."""
import math
import re

import numpy as np
import pytest
import sympy as sp

from asmcgen.cli import main
from codegen import controllers
from codegen.backends import get_backend
from codegen.backends.fixed.qformat import quantise
from codegen.derive_control import system_for
from codegen.generate import render_drop, write_drop
from codegen.params import ConfigError, load_params, tuning_ranges
from codegen.params_toml import params_toml
from codegen.tuning import box
from codegen.vectors import SWITCH_MARGIN_ULPS, AmbiguityCheck, fixed_random_case, random_case
from codegen.derive_control import param_values
from firmware_sim.cbuild import CController, build
from firmware_sim.drops import drop_context
from firmware_sim.evidence import EVIDENCE
from firmware_sim.fixed_model import FixedModel
from firmware_sim.physics import axis_constants
from firmware_sim.references import make_controller

CONTROLLERS = controllers.names()
N_SETS = 20
PER_STEP_RTOL = {"float64": 1e-12, "float32": 2e-5}  # as tests/test_generated_c.py
FILL = b"\x5a"  # what _compute fills the struct with, so that an untouched one shows
OUT_FIELDS = ("torque", "theta_d", "error", "s", "k", "td_hat")


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """{numeric: cffi module} of the default drops, without a cost table (the step is what
    is tested, not the README)."""
    params = load_params()
    base = tmp_path_factory.mktemp("tuning")
    cache = tmp_path_factory.mktemp("tuning_cffi")
    made = {}

    def get(numeric):
        if numeric not in made:
            write_drop(render_drop(drop_context(params, numeric)), base / numeric)
            made[numeric] = build(base / numeric, cache=cache)
        return made[numeric]

    return get


def _tuning_sets(params, name, n=N_SETS, seed=7):
    """Seeded random points of the box of controller ``name`` (field -> value): the
    nominal values and the ends of each range first, then uniform ones."""
    b = box(params, name, system_for(params, name))
    rng = np.random.default_rng(seed)
    sets = [{t.field: t.nominal for t in b.tunables}]
    sets += [{t.field: (t.lo if i % 2 else t.hi) for i, t in enumerate(b.tunables)},
             {t.field: (t.hi if i % 2 else t.lo) for i, t in enumerate(b.tunables)}]
    while len(sets) < n:
        sets.append({t.field: float(rng.uniform(t.lo, t.hi)) for t in b.tunables})
    return b, sets


def _compute(mod, name, values):
    """params_compute() of ``values`` into a fresh struct filled with 0x5a: (code, struct)."""
    ffi, lib = mod.ffi, mod.lib
    t = ffi.new(f"{name}_tuning_t *", getattr(lib, f"{name}_tuning_default"))
    for k, v in values.items():
        setattr(t, k, v)
    out = ffi.new(f"{name}_params_t *")
    ffi.buffer(out)[:] = FILL * ffi.sizeof(f"{name}_params_t")
    return getattr(lib, f"{name}_params_compute")(t, out), out


def _untouched(mod, name, out) -> bool:
    """Whether ``out`` (from :func:`_compute`) still holds only its 0x5a fill."""
    return bytes(mod.ffi.buffer(out)) == FILL * mod.ffi.sizeof(f"{name}_params_t")


def _params_at(params, b, values):
    """The parameter file with the tuned keys at ``values``."""
    return params.replace({t.key: values[t.field] for t in b.tunables})


# -- the [tuning] section ------------------------------------------------------------------
def test_tuning_section_overrides_and_round_trip(tmp_path):
    p = load_params(overrides=["tuning.asmc_dob.observer_gain_rad_s=[50,3000]"])
    assert tuning_ranges(p)["asmc_dob.observer_gain_rad_s"] == (50.0, 3000.0)
    text = params_toml(p)
    assert '"asmc_dob.observer_gain_rad_s" = {value = [50.0, 3000.0], ' in text
    f = tmp_path / "p.toml"
    f.write_text(text)
    back = load_params(f)
    assert back.sha256() == p.sha256() and params_toml(back) == text


@pytest.mark.parametrize("override, words, at_load", [
    ("tuning.asmc_dob.observer_gain_rad_s=[200,3000]", ("tuning.asmc_dob.observer_gain_rad_s",
                                                        "[200, 3000]", "nominal", "100"), False),
    ("tuning.asmc_dob.observer_gain_rad_s=[3000,200]", ("lo <= hi",), True),
    ("tuning.asmc_dob.observer_gain_rad_s=5", ("expected [lo, hi]",), True),
    ("tuning.asmc_dob.observer_gain_rad_s=[-1,200]", ("> 0",), True),
    ("tuning.asmc_dob.nothing=[1,2]", ("unknown key 'tuning.asmc_dob.nothing'",), True),
    ("asmc_dob.observer_gain_rad_s=1500", ("tuning.asmc_dob.observer_gain_rad_s",
                                           "[50, 1000]", "1500"), False),
])
def test_bad_tuning_is_one_line_exit_2(tmp_path, capsys, override, words, at_load):
    """A malformed range is refused on loading; a nominal value outside its range where a
    drop is made (after the checks of codegen.checks, whose fixes say more)."""
    if at_load:
        with pytest.raises(ConfigError) as exc:
            load_params(overrides=[override])
        for w in words:
            assert w in str(exc.value)
    else:
        load_params(overrides=[override])  # simulate has no use for the ranges
    assert main(["generate", "--controller", "asmc_dob", "--set", override,
                 "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and not (tmp_path / "d").exists()
    for w in words:
        assert w in err


# -- no constant derived from a parameter outside the params struct ------------------------
def _step_code(text: str, name: str) -> str:
    """The step and reset of a generated controller source (after the params default)."""
    return text[text.index(f"void {name}_init("):]


@pytest.mark.parametrize("numeric", ["fixed", "float32"])
def test_step_code_does_not_depend_on_parameter_values(tmp_path, numeric):
    """Every parameter a commissioning engineer retunes, moved inside its range (and the
    non-tuned law parameters: sample-time independent ones), gives the same step and reset
    code: every value derived from a parameter is a params field."""
    a = load_params()
    moved = {"drive.torque_limit_nm": 6.0, "trim.gain_rad_s": 12.5, "pid.lambda_rad_s": 33.0,
             "pid_ff.lambda_rad_s": 45.0, "smc.lambda_rad_s": 35.0,
             "smc.switching_gain_nm": 0.7, "smc.integral_band_rad_s": 0.8,
             "asmc_dob.lambda_rad_s": 50.0, "asmc_dob.observer_gain_rad_s": 300.0,
             "asmc_dob.adapt_rate": 3.0, "asmc_dob.adapt_eps_rad_s": 0.07,
             "asmc_dob.adapt_eta_nm": 0.02, "asmc_dob.gain_max_nm": 1.5,
             "asmc_dob.gain_leakage_per_s": 30.0, "asmc_dob.integral_band_rad_s": 0.6}
    b = load_params(overrides=[f"{k}={v}" for k, v in moved.items()])
    fa = render_drop(drop_context(a, numeric))
    fb = render_drop(drop_context(b, numeric))
    for name in CONTROLLERS:
        assert _step_code(fa[f"{name}.c"], name) == _step_code(fb[f"{name}.c"], name), name
        compute = [f[f"{name}_params.c"].split("static bool", 1)[1] for f in (fa, fb)]
        assert compute[0] == compute[1], name  # the same ranges, formats and expressions


def test_fixed_step_has_no_parameter_literal(params):
    """The only literals of the fixed steps are structural (0, one count of dev_count): the
    unnamed constants of every program are the same for two parameter sets."""
    other = params.replace({"drive.torque_limit_nm": 5.0, "trim.gain_rad_s": 20.0,
                            "asmc_dob.observer_gain_rad_s": 400.0, "asmc_dob.adapt_eta_nm": 0.02,
                            "asmc_dob.adapt_eps_rad_s": 0.1, "asmc_dob.gain_leakage_per_s": 5.0})
    be = get_backend("fixed")
    for name in CONTROLLERS:
        lits = []
        for p in (params, other):
            prog = be.program(p, name, EVIDENCE)
            lits.append(sorted((n.frac, n.raw) for n in (*prog.step, *prog.reset)
                               if n.op == "param" and not n.id.startswith("p->")))
        assert lits[0] == lits[1], name
        assert all(abs(raw) <= 1 << frac for frac, raw in lits[0]), lits[0]  # 0 or 1


# -- the formats over the box ----------------------------------------------------------------
def test_fixed_fields_hold_their_range_over_the_box(params):
    """Every params field's raw range is its expression's range over the box, quantised in
    its format, inside an int32; the nominal raw inside it."""
    be = get_backend("fixed")
    for name in CONTROLLERS:
        prog = be.program(params, name, EVIDENCE)
        b = box(params, name, system_for(params, name))
        for p in prog.params:
            span = b.span(prog.param_exprs[p["name"]])
            assert p["lo_raw"] <= quantise(span.lo, p["frac"]) <= p["raw"] \
                <= quantise(span.hi, p["frac"]) <= p["hi_raw"], (name, p["name"])
            assert -2**31 <= p["lo_raw"] and p["hi_raw"] < 2**31


# -- params_compute() -------------------------------------------------------------------------
@pytest.mark.parametrize("numeric", ["fixed", "float32", "float64"])
@pytest.mark.parametrize("name", CONTROLLERS)
def test_params_compute_of_the_nominal_values_is_the_generated_struct(tuned, numeric, name):
    mod = tuned(numeric)
    code, out = _compute(mod, name, {})
    assert code == 0
    default = getattr(mod.lib, f"{name}_params_default")
    ffi = mod.ffi
    if numeric == "fixed":
        assert bytes(ffi.buffer(out)) == bytes(ffi.buffer(ffi.new(f"{name}_params_t *", default)))
        return
    rel = {"float32": 2.0**-23, "float64": 4 * 2.0**-52}[numeric]
    for f in mod.manifest["controllers"][name]["params"]:
        got, want = getattr(out, f["name"]), getattr(default, f["name"])
        assert got == pytest.approx(want, rel=rel, abs=0.0), f["name"]


@pytest.mark.parametrize("numeric", ["fixed", "float32"])
@pytest.mark.parametrize("name", CONTROLLERS)
def test_params_compute_refuses_and_leaves_the_struct_untouched(tuned, numeric, name):
    mod = tuned(numeric)
    codes = mod.manifest["controllers"][name]["tuning"]["codes"]
    fields = mod.manifest["controllers"][name]["tuning"]["fields"]
    assert fields, name
    for f in fields:
        lo, hi = f["range"]
        for v, why in ((math.nan, "not_finite"), (math.inf, "not_finite"),
                       (-math.inf, "not_finite"), (math.nextafter(lo, -math.inf), "out_of_range"),
                       (math.nextafter(hi, math.inf), "out_of_range")):
            code, out = _compute(mod, name, {f["name"]: v})
            assert code == codes[why], (f["name"], v)
            assert _untouched(mod, name, out)
        for v in (lo, hi):
            assert _compute(mod, name, {f["name"]: v})[0] == codes["ok"], (f["name"], v)
    fn = getattr(mod.lib, f"{name}_params_compute")
    assert fn(mod.ffi.NULL, mod.ffi.new(f"{name}_params_t *")) == codes["null"]


def test_params_compute_refuses_an_unstable_observer(tmp_path):
    """A [tuning] range beyond the Tustin limit: the generator accepts the nominal, C
    refuses L*Ts >= 2 with UNSTABLE and leaves the struct untouched."""
    params = load_params(overrides=["tuning.asmc_dob.observer_gain_rad_s=[50,3000]"])
    write_drop(render_drop(drop_context(params, "float32", ["asmc_dob"])), tmp_path / "d")
    mod = build(tmp_path / "d", cache=tmp_path / "c")
    codes = mod.manifest["controllers"]["asmc_dob"]["tuning"]["codes"]
    assert _compute(mod, "asmc_dob", {"observer_gain_rad_s": 1999.0})[0] == codes["ok"]
    for v in (2000.0, 2500.0, 3000.0):
        code, out = _compute(mod, "asmc_dob", {"observer_gain_rad_s": v})
        assert code == codes["unstable"]
        assert _untouched(mod, "asmc_dob", out)


def test_params_compute_refuses_a_value_outside_its_format(params, tmp_path):
    """The FORMAT check, the backstop behind the formats' design over the box (which the
    ranges alone never reach): the drop's context with one field's raw window cut just below
    its nominal value (the templates see plain data). params_compute() refuses the nominal
    tuning with FORMAT and leaves the struct untouched; a tuning whose field is inside the cut
    window (lambda at the low end of its range) is still computed."""
    ctx = drop_context(params, "fixed", ["asmc_dob"])
    (c,) = ctx["controllers"]
    lam = params["asmc_dob.lambda_rad_s"]
    (c1,) = [f for f in c["tuning"]["fields"] if f["name"] == "c1"]  # lambda^2
    nominal_raw = quantise(lam ** 2, c1["frac"])
    assert c1["lo_raw"] < nominal_raw <= c1["hi_raw"]
    c1["hi_raw"] = nominal_raw - 1
    write_drop(render_drop(ctx), tmp_path / "d")
    mod = build(tmp_path / "d", cache=tmp_path / "c")
    codes = mod.manifest["controllers"]["asmc_dob"]["tuning"]["codes"]
    code, out = _compute(mod, "asmc_dob", {})
    assert code == codes["format"]
    assert _untouched(mod, "asmc_dob", out)
    (lo, _hi), = [f["range"] for f in mod.manifest["controllers"]["asmc_dob"]["tuning"]["fields"]
                 if f["name"] == "lambda_rad_s"]
    code, out = _compute(mod, "asmc_dob", {"lambda_rad_s": lo})
    assert code == codes["ok"] and out.c1 == quantise(lo ** 2, c1["frac"])


@pytest.mark.parametrize("name", CONTROLLERS)
def test_fixed_step_on_random_tunings_equals_the_model_bit_for_bit(params, tuned, name):
    """20 parameter sets across the box: params_compute() gives the generator's quantised
    fields at that point, and the C step with them equals the Python model of the same
    program (whose raw-range checks assert that no intermediate leaves the range its
    format was designed for) on random raw steps."""
    mod = tuned("fixed")
    prog = get_backend("fixed").program(params, name, EVIDENCE)
    b, sets = _tuning_sets(params, name)
    rng = np.random.default_rng(3)
    for values in sets:
        code, out = _compute(mod, name, values)
        assert code == 0, values
        raws = {p["name"]: getattr(out, p["name"]) for p in prog.params}
        subs = {t.symbol: values[t.field] for t in b.tunables}
        for p in prog.params:  # the generator's expressions, quantised its way
            want = float(b.resolve(prog.param_exprs[p["name"]]).xreplace(subs))
            assert abs(raws[p["name"]] - want * 2.0 ** p["frac"]) <= 0.5 + 1e-6 * abs(
                raws[p["name"]]), (p["name"], values)
        c = CController(mod, name)
        c.params[0] = out[0]
        model = FixedModel(prog)
        model.params = dict(raws)
        for _ in range(300):
            inputs, state = fixed_random_case(rng, prog)
            model.state, model.ready = dict(state), True
            c.set_raw_state(state)
            assert model.step_raw(inputs) == c.step_raw(inputs), (values, inputs, state)
            assert model.state == c.raw_state()


@pytest.mark.parametrize("name", CONTROLLERS)
def test_float_step_on_random_tunings_within_tolerance(params, tuned, name):
    """20 parameter sets across the box: the C step (float32 and float64 drops) with
    params_compute()'s struct against the float64 reference at those parameters, one step
    from random states, within the per-step tolerance of the back end, relative to the
    largest magnitude of each signal (of the torque: of the torque before its clamp, whose
    rounding it carries; at a low torque limit the clamp is far below the terms it is
    computed from)."""
    b, sets = _tuning_sets(params, name)
    rng = np.random.default_rng(5)
    kpr = axis_constants(params).force_per_rad_n
    limit = SWITCH_MARGIN_ULPS * get_backend("float32").unit_roundoff
    for values in sets:
        p = _params_at(params, b, values)
        ref = make_controller(name, p)
        unclamped = make_controller(name, p.replace({"drive.torque_limit_nm": 1e4}))
        system = system_for(p, name)
        check = AmbiguityCheck(system, param_values(name, p))
        cs = {}
        for numeric in ("float32", "float64"):
            code, out = _compute(tuned(numeric), name, values)
            assert code == 0
            cs[numeric] = CController(tuned(numeric), name)
            cs[numeric].params[0] = out[0]
        got = {n: [] for n in cs}
        want, u_raw = [], []
        while len(want) < 200:
            inputs, full = random_case(rng, kpr)
            state = {k.name: full[k.name] for k in system.states}
            if check.margin(inputs, state) < limit:
                continue
            ref.set_state(state)
            unclamped.set_state(state)
            orf = ref.step(**inputs)
            u_raw.append(abs(unclamped.step(**inputs).torque))
            want.append([getattr(orf, f) for f in OUT_FIELDS] + list(ref.get_state().values()))
            for n, c in cs.items():
                c.set_state(state)
                oc = c.step(**inputs)
                assert oc.status == orf.status, (n, values)
                got[n].append([getattr(oc, f) for f in OUT_FIELDS] + list(c.get_state().values()))
        want = np.array(want)
        scale = np.max(np.abs(want), axis=0)
        scale[0] = max(scale[0], max(u_raw))  # torque: the unclamped torque's magnitude
        for n in cs:
            g = np.array(got[n])
            cols = ~np.isnan(want[0]) & ~np.isnan(g[0])
            dev = np.max(np.abs(g[:, cols] - want[:, cols]) / np.maximum(scale[cols], 1e-300),
                         axis=0)
            assert np.all(dev <= PER_STEP_RTOL[n]), (n, values, dev)


@pytest.mark.parametrize("numeric", ["fixed", "float32"])
@pytest.mark.parametrize("name", CONTROLLERS)
def test_symmetric_torque_clamp_at_every_limit(params, tuned, numeric, name):
    """torque_limit at the low end, the nominal value and the high end of its range: the
    torque spans exactly -limit .. +limit (pushing against the laminate, then retracting)."""
    mod = tuned(numeric)
    lo, hi = tuning_ranges(params)["drive.torque_limit_nm"]
    frac = next(f["frac_bits"] for f in mod.manifest["controllers"][name]["outputs"]
                if f["name"] == "torque")
    for limit in (lo, params["drive.torque_limit_nm"], hi):
        code, out = _compute(mod, name, {"drive_torque_limit_nm": limit})
        assert code == 0
        c = CController(mod, name)
        c.params[0] = out[0]
        # the limit's field at the torque's format (a law that also compares with the limit
        # at another format, PID's integrator clamp, has one field per format)
        field = "torque_limit" if hasattr(out, "torque_limit") else f"torque_limit_q{frac}"
        raw_limit = getattr(out, field) if numeric == "fixed" else None
        torques = []
        c.reset(-0.5, 0.0, 700.0, 0.0)  # free air, full set-point: push
        torques += [c.step(-0.5, 0.0, 700.0, 0.0).torque for _ in range(400)]
        c.reset(3.0, 0.0, 0.0, 1000.0)  # deep in, no set-point: retract
        torques += [c.step(3.0, 0.0, 0.0, 1000.0).torque for _ in range(400)]
        want = limit if numeric != "fixed" else raw_limit / 2.0**frac
        if numeric == "fixed":
            assert abs(raw_limit - limit * 2.0**frac) <= 0.5
        else:
            want = float(np.float32(limit))
        assert max(torques) == want and min(torques) == -want, (limit, max(torques),
                                                                 min(torques))
