"""Parameter file: the default loads, every value has a unit and a source, bad input is refused
with one clear message (file, key, value, expectation), exit status 2 and no traceback."""
import math
import re
import subprocess
import sys
import tomllib

import pytest
from hypothesis import given, settings, strategies as st

from asmcgen.cli import main
from codegen.params import ConfigError, schema, default_params_path, load_params

UNIT_SUFFIX = re.compile(
    r"_(kg_m2|nm_s_per_rad|ohm|mwb|mm|kg_m3|kg|n_s_per_m|m_s2|m_s|deg|n_per_m|nm|s|n|rad_s|"
    r"nm_per_rad|nm_per_rad_s|um|pct|rad|n_per_lsb|lsb)$")
UNITLESS = {"pole_pairs", "pole_arc_coefficient", "turns", "coefficient", "k_prime",
            "coefficient_bits",
            "ripple_periods_per_rev", "encoder_counts_per_rev", "noise_seed", "discretisation",
            "adapt_rate", "ripple_scale", "inertia_scale", "damping_scale", "stiffness_scale",
            "friction_scale", "plies", "modulus_ratio", "enabled", "thickness_scale",
            "stiffness_change_per_ply", "model", "static_coefficient", "torque_constant_error",
            "command_delay_samples", "stiffness_change"}


def test_default_loads_and_covers_schema(params):
    assert set(params.values) == set(schema())
    for section, specs in schema().items():
        if section == "tuning":  # commissioning ranges are optional: those declared
            assert set(params.values[section]) <= set(specs) and params.values[section]
            continue
        assert set(params.values[section]) == set(specs)


def test_every_value_has_unit_and_source():
    raw = tomllib.loads(default_params_path().read_text())
    for section, table in raw.items():
        for key, entry in table.items():
            key = key.split(".")[-1]  # [tuning]: "<section>.<key>"
            assert key in UNITLESS or UNIT_SUFFIX.search(key), f"{section}.{key}: no unit in name"
            src = entry["source"]
            assert src.startswith(("Table 1", "assumed:", "paper")), f"{section}.{key}: {src}"


def test_table1_values(params):
    assert params["motor.rotor_inertia_kg_m2"] == 0.03
    assert params["motor.damping_nm_s_per_rad"] == 0.12
    assert params["screw.damping_nm_s_per_rad"] == 0.11
    assert params["slide.mass_kg"] == 5.0
    assert params["screw.lead_mm"] == 8.0
    assert params["screw.diameter_mm"] == 16.0
    assert params["friction.coefficient"] == 0.15
    assert params["friction.slope_deg"] == 45.0
    assert params["reference.force_step_n"] == 300.0


def test_override_and_hash(params):
    p2 = load_params(None, ["contact.stiffness_n_per_m=3e5", "controller.discretisation=euler"])
    assert p2["contact.stiffness_n_per_m"] == 3e5
    assert p2["controller.discretisation"] == "euler"
    assert p2.sha256() != params.sha256()
    assert load_params().sha256() == params.sha256()


def _write_variant(tmp_path, old, new):
    text = default_params_path().read_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    return path


BAD_FILES = [
    # (old text, new text, words the message must contain)
    ("rotor_inertia_kg_m2      = {value = 0.03,", "rotor_inertia_kg_m2      = {value = -0.03,",
     ["motor.rotor_inertia_kg_m2", "-0.03", "> 0"]),
    ("stiffness_n_per_m        = {value = 2.0e5,", "stiffness_n_per_m        = {value = nan,",
     ["contact.stiffness_n_per_m", "nan", "finite"]),
    ("mass_kg                  = {value = 5.0,   source = \"Table 1 (m; printed as g in (15), (19))\"}\n",
     "", ["missing key", "slide.mass_kg"]),
    ("[slide]\n", "[slide]\nmas_kg = {value = 5.0, source = \"typo\"}\n",
     ["unknown key", "slide.mas_kg"]),
    ("turns                    = {value = 40,", "turns                    = {value = \"forty\",",
     ["motor.turns", "'forty'", "integer"]),
    ("lead_mm                  = {value = 8.0,", "lead_mm                  = {value = \"8\",",
     ["screw.lead_mm", "'8'", "number"]),
    ("k_prime                  = {value = 1.0,   source", "k_prime                  = {value = 1.0,   sauce",
     ["friction.k_prime", "inline table"]),
    ("[motor]", "[motor\n", ["not valid TOML"]),
    ("gain_initial_nm          = {value = 0.05,", "gain_initial_nm          = {value = 5.0,",
     ["asmc_dob.gain_initial_nm", "gain_max_nm"]),
    ("discretisation           = {value = \"tustin\",", "discretisation           = {value = \"zoh\",",
     ["controller.discretisation", "'zoh'", "'euler'"]),
    ("noise_seed               = {value = 1,", "noise_seed               = {value = true,",
     ["sensors.noise_seed", "True", "integer"]),
]


@pytest.mark.parametrize("old,new,words", BAD_FILES, ids=[b[2][0] for b in BAD_FILES])
def test_bad_file_clear_error(tmp_path, capsys, old, new, words):
    path = _write_variant(tmp_path, old, new)
    with pytest.raises(ConfigError) as exc:
        load_params(path)
    msg = str(exc.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, msg
    # the same through the command: one line, exit 2, nothing written
    out_dir = tmp_path / "out"
    rc = main(["simulate", "--config", str(path), "--out", str(out_dir)])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("asmcgen: error: ") and err.count("\n") == 1
    assert "Traceback" not in err
    assert not out_dir.exists()


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_params(tmp_path / "nope.toml")


@pytest.mark.parametrize("item,words", [
    ("motor.rotor_inertia_kg_m2=-1", ["motor.rotor_inertia_kg_m2", "> 0"]),
    ("motor=1", ["section.key"]),
    ("nope.x=1", ["unknown section 'nope'"]),
    ("motor.nope=1", ["unknown key 'motor.nope'"]),
    ("motor.turns", ["section.key=value"]),
    ("contact.stiffness_n_per_m=inf", ["finite"]),
])
def test_bad_override(item, words):
    with pytest.raises(ConfigError) as exc:
        load_params(None, [item])
    for w in words:
        assert w in str(exc.value)


def test_command_line_error_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "asmcgen", "simulate", "--out", str(tmp_path),
                           "--set", "slide.mass_kg=nan"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "slide.mass_kg" in proc.stderr and "finite" in proc.stderr


@settings(max_examples=200, deadline=None)
@given(section=st.sampled_from(sorted(schema())), data=st.data())
def test_override_accepts_exactly_the_schema(section, data):
    """Any value either validates into the schema's range or is refused with its key named."""
    key = data.draw(st.sampled_from(sorted(schema()[section])))
    spec = schema()[section][key]
    value = data.draw(st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                                st.integers(-10**12, 10**12), st.sampled_from(["euler", "x"])))
    text = repr(value) if not isinstance(value, float) or math.isfinite(value) else str(value)
    if isinstance(value, str):
        text = value
    try:
        p = load_params(None, [f"{section}.{key}={text}"])
    except ConfigError as exc:
        assert f"{section}.{key}" in str(exc) or "gain_" in str(exc) or "duration_s" in str(exc)
        return
    v = p[f"{section}.{key}"]
    if spec.kind == "choice":
        assert v in spec.choices
    else:
        assert math.isfinite(v)
        assert spec.lo is None or v >= spec.lo
        assert spec.hi is None or v <= spec.hi
