"""Traceable regeneration (issue 11, part 4): every drop carries its resolved parameters
(``parameters.toml``) and the exact command that regenerates it byte for byte; the manifest
gives every input's range and every field's format; ``asmcgen diff OLD NEW`` says what changed
and exits 1 when the change breaks the integration, 0 otherwise, 2 on a folder that is not a
drop."""
import json
import math
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from asmcgen.cli import main
from codegen import controllers
from codegen.backends.inputs import input_ranges
from codegen.params import ConfigError, load_params, schema
from codegen.params_toml import params_toml, toml_string

ROOT = Path(__file__).resolve().parent.parent
PD_DOB_REL = "examples/controllers/pd_dob.py"
COMMITTED = ("float32", "fixed")


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def _regenerate(drop: Path, out: Path) -> int:
    """Run the drop's own command (manifest and README), its parameters.toml given by path."""
    words = shlex.split(_manifest(drop)["regenerate"]["command"])
    assert words[:2] == ["asmcgen", "generate"]
    args = words[1:]
    i = args.index("--config")
    assert args[i + 1] == "parameters.toml"
    args[i + 1] = str(drop / "parameters.toml")
    return main(args + ["--out", str(out)])


# -- the resolved parameter file --------------------------------------------------------------
def test_parameter_file_reads_back_to_the_same_values_sources_and_hash(tmp_path):
    """Every float moved by one ulp (repr must carry the last bit), overrides of every kind."""
    base = load_params(overrides=["drive.torque_limit_nm=6.5", "controller.discretisation=euler",
                                  "sensors.noise_seed=7"])
    nudged = {}
    for section, specs in schema().items():
        for key, spec in specs.items():
            if spec.kind != "float":  # [tuning] ranges: optional keys, lists
                continue
            v = base.values[section][key]
            if v != 0.0:
                nudged[f"{section}.{key}"] = math.nextafter(v, 0.0)
    p = base.replace(nudged)
    assert p.sha256() != base.sha256()
    text = params_toml(p, ("a header line",))
    f = tmp_path / "parameters.toml"
    f.write_text(text)
    back = load_params(f)
    assert back.values == p.values
    assert {s: dict(v) for s, v in back.sources.items()} == \
        {s: dict(v) for s, v in p.sources.items()}
    assert back.sha256() == p.sha256()
    assert params_toml(back, ("a header line",)) == text
    assert back.sources["drive"]["torque_limit_nm"] == "derived"  # replace() said so
    b2 = tmp_path / "base.toml"
    b2.write_text(params_toml(base))
    assert load_params(b2).sources["controller"]["discretisation"] == \
        "--set controller.discretisation=euler"
    # schema order: sections and keys as codegen.params.schema lists them
    sections = re.findall(r"^\[(\w+)\]$", text, re.M)
    assert sections == list(schema())


@pytest.mark.parametrize("text", ['say "hi"', "back\\slash", "tab\tnew\nline\r", "del\x7f",
                                  "nul\x00", "Table 1 (\u03c6, \u00b5)", "emoji \U0001F600", ""])
def test_toml_string_reads_back(text):
    assert tomllib.loads(f"v = {toml_string(text)}")["v"] == text


def test_committed_drops_carry_their_parameters_and_command(params):
    for numeric in COMMITTED:
        d = ROOT / "generated" / numeric
        man = _manifest(d)
        p = load_params(d / "parameters.toml")
        assert p.values == params.values
        assert man["parameters"] == {"file": "parameters.toml", "sha256": params.sha256()}
        cmd = man["regenerate"]["command"]
        assert cmd == (f"asmcgen generate --numeric {numeric} --controller all "
                       "--cost generated/COST.md --config parameters.toml")
        readme = (d / "README.md").read_text()
        assert f"\n    {cmd}\n" in readme
        for name in man["sources"]:
            assert f"Regenerate with: {cmd}\n" in (d / name).read_text(), name
        assert f"# Regenerate the drop with: {cmd}\n" in (d / "parameters.toml").read_text()


@pytest.mark.parametrize("numeric", COMMITTED)
def test_committed_drop_regenerates_byte_for_byte(numeric, tmp_path, monkeypatch):
    """The README's command, with the drop's parameters.toml, run where the drop was made."""
    monkeypatch.chdir(ROOT)  # the cost table's path is as given: generated/COST.md
    committed = ROOT / "generated" / numeric
    assert _regenerate(committed, tmp_path / "again") == 0
    assert _files(tmp_path / "again") == _files(committed)


def test_overrides_are_recorded_and_the_command_reproduces_the_drop(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    sets = ["drive.torque_limit_nm=6.5", "controller.discretisation=euler",
            "layup.plies=12"]
    args = ["generate", "--numeric", "float32", "--controller", "asmc_dob", "--schedule",
            "--out", str(a)]
    assert main(args + [w for s in sets for w in ("--set", s)]) == 0
    doc = tomllib.loads((a / "parameters.toml").read_text())
    assert doc["drive"]["torque_limit_nm"] == {"value": 6.5,
                                               "source": "--set drive.torque_limit_nm=6.5"}
    assert doc["controller"]["discretisation"]["value"] == "euler"
    assert doc["layup"]["plies"] == {"value": 12, "source": "--set layup.plies=12"}
    assert load_params(a / "parameters.toml").values == load_params(overrides=sets).values
    cmd = _manifest(a)["regenerate"]["command"]
    assert cmd == ("asmcgen generate --numeric float32 --controller asmc_dob --schedule "
                   "--config parameters.toml")
    assert f"\n    {cmd}\n" in (a / "README.md").read_text()
    assert _regenerate(a, b) == 0
    assert _files(b) == _files(a)
    assert "asmcgen_schedule.c" in _files(b)


@pytest.fixture
def in_root(monkeypatch):
    monkeypatch.chdir(ROOT)
    yield
    controllers.unregister("pd_dob")


def test_controller_file_is_in_the_parameters_and_the_command(tmp_path, in_root):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["generate", "--controller-file", PD_DOB_REL, "--numeric", "float32",
                 "--out", str(a)]) == 0
    man = _manifest(a)
    assert man["regenerate"]["controller_files"] == [PD_DOB_REL]
    assert man["regenerate"]["command"] == (
        f"asmcgen generate --numeric float32 --controller pd_dob --controller-file "
        f"{PD_DOB_REL} --config parameters.toml")
    doc = tomllib.loads((a / "parameters.toml").read_text())
    assert set(doc["pd_dob"]) == set(controllers.get("pd_dob").section)
    assert _regenerate(a, b) == 0
    assert _files(b) == _files(a)
    controllers.unregister("pd_dob")
    with pytest.raises(ConfigError, match=r"unknown section 'pd_dob'.*--controller-file"):
        load_params(a / "parameters.toml")


# -- the manifest ---------------------------------------------------------------------------
@pytest.mark.parametrize("numeric", ("float32", "float64", "fixed"))
def test_manifest_lists_every_input_range_and_every_field_format(drops, params, numeric):
    d = drops[numeric]
    man = _manifest(d)
    assert man["schema"] == 2
    ranges = input_ranges(params)
    for name, c in man["controllers"].items():
        assert {f["name"]: f["range"] for f in c["inputs"]} == \
            {k: [iv.lo, iv.hi] for k, iv in ranges.items()}
        header = (d / c["header"]).read_text()
        for struct in ("inputs", "outputs", "state", "params"):
            for f in c[struct]:
                if f["name"] == "status":
                    assert f["format"] == "bits" and f["ctype"] == "uint32_t"
                elif f["frac_bits"] is None:
                    assert f["format"] == numeric, (name, f)
                else:
                    n = f["frac_bits"]
                    assert f["format"] == f"Q{31 - n}.{n}", (name, f)
                    if struct in ("inputs", "outputs"):  # the macro the hooks convert with
                        macro = f"#define {name.upper()}_{f['name'].upper()}_FRAC_BITS {n}\n"
                        assert macro in header, macro
        if man["numeric"] == "fixed":
            assert all(f["frac_bits"] is not None for f in c["inputs"] + c["outputs"][:-1])
    readme = (d / "README.md").read_text()
    assert man["cost"] or numeric == "float64"  # COST.md measures float32 and fixed
    for r in man["cost"]:
        assert (f"| {r['core']} | {r['opt']} | {r['controller']} | {r['mean']} | {r['worst']} "
                f"| {r['cycles_mean']} | {r['cycles_worst']} | {r['ws']} | {r['cycles_worst_ws']} "
                f"| {r['rom']} | {r['ram']} | {r['stack']} | {r['clock']} | {r['load_0ws']} "
                f"| {r['load']} | {r['chosen']} |" in readme)


# -- asmcgen diff ---------------------------------------------------------------------------
def _diff(old, new, capsys):
    code = main(["diff", str(old), str(new)])
    out, err = capsys.readouterr()
    return code, out, err


def test_diff_of_a_drop_and_its_regeneration_is_empty(drops, capsys):
    code, out, err = _diff(ROOT / "generated" / "fixed", drops["fixed"], capsys)
    assert code == 0 and err == ""
    assert "result: the drops do not differ" in out
    for kind in ("parameters", "formats", "API", "cost"):
        assert f"\n{kind}: no change\n" in out


def test_diff_torque_limit_changes_a_format_and_breaks(tmp_path, capsys):
    """The review's case: another torque limit moves ASMC_DOB_TORQUE_FRAC_BITS; hooks that
    hard-code the shift would be off by 2x, so diff names the signal, both formats, exit 1."""
    base = tmp_path / "base"
    assert main(["generate", "--numeric", "fixed", "--controller", "asmc_dob",
                 "--out", str(base)]) == 0
    old = next(f for f in _manifest(base)["controllers"]["asmc_dob"]["outputs"]
               if f["name"] == "torque")
    for limit in (1000.0, 3000.0, 10000.0):
        new_drop = tmp_path / f"limit{limit:g}"
        assert main(["generate", "--numeric", "fixed", "--controller", "asmc_dob", "--set",
                     f"drive.torque_limit_nm={limit:g}", "--set",  # and its [tuning] range
                     f"tuning.drive.torque_limit_nm=[2,{limit:g}]", "--out", str(new_drop)]) == 0
        new = next(f for f in _manifest(new_drop)["controllers"]["asmc_dob"]["outputs"]
                   if f["name"] == "torque")
        if new["frac_bits"] != old["frac_bits"]:
            break
    else:
        pytest.fail("no torque limit up to 1e4 N*m moves the torque format")
    capsys.readouterr()
    code, out, err = _diff(base, new_drop, capsys)
    assert code == 1 and err == ""
    assert (f"BREAKS asmc_dob output torque: {old['format']} -> {new['format']} "
            f"(ASMC_DOB_TORQUE_FRAC_BITS {old['frac_bits']} -> {new['frac_bits']})") in out
    assert f"drive.torque_limit_nm: 8.0 -> {limit!r} (--set drive.torque_limit_nm={limit:g})" \
        in out
    assert "\nAPI: no change\n" in out
    assert "the integration (marked BREAKS)" in out.splitlines()[-1]


def test_diff_parameter_change_without_format_or_api_change_is_0(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["generate", "--controller", "asmc_dob", "--out", str(a)]) == 0
    assert main(["generate", "--controller", "asmc_dob", "--set", "asmc_dob.adapt_rate=3",
                 "--out", str(b)]) == 0
    capsys.readouterr()
    code, out, err = _diff(a, b, capsys)
    assert code == 0 and err == ""
    assert "asmc_dob.adapt_rate: 2.0 -> 3.0 (--set asmc_dob.adapt_rate=3)" in out
    assert "parameters: 1 change\n" in out
    assert "\nformats: no change\n" in out and "\nAPI: no change\n" in out
    assert "note: cost not compared: neither drop was generated with --cost" in out
    assert "BREAKS" not in out


def test_diff_removed_controller_and_numeric_type_break(drops, tmp_path, capsys):
    one = tmp_path / "pid"
    assert main(["generate", "--controller", "pid", "--out", str(one)]) == 0
    capsys.readouterr()
    code, out, _ = _diff(drops["float32"], one, capsys)
    assert code == 1
    for c in ("pid_ff", "smc", "asmc_dob"):
        assert f"BREAKS controller {c} removed" in out
        assert f"BREAKS sources: {c}.c removed" in out
    code, out, _ = _diff(one, drops["float32"], capsys)  # controllers added: nothing breaks
    assert code == 0 and "controller smc added" in out and "BREAKS" not in out
    code, out, _ = _diff(drops["float32"], drops["float64"], capsys)
    assert code == 1 and "BREAKS numeric type: float32 -> float64" in out
    assert "BREAKS asmc_dob input theta: float32 -> float64" in out


def _edited(drop: Path, tmp_path: Path, edit) -> Path:
    """A copy of a drop with its manifest edited (what another generator version could make)."""
    out = tmp_path / f"edited{len(list(tmp_path.iterdir()))}"
    shutil.copytree(drop, out)
    man = _manifest(out)
    edit(man)
    (out / "manifest.json").write_text(json.dumps(man, indent=2) + "\n")
    return out


def _add_field(struct, name):
    def edit(m):
        m["controllers"]["smc"][struct].append(dict(m["controllers"]["smc"][struct][0],
                                                    name=name))
    return edit


def _swap_inputs(m):
    f = m["controllers"]["smc"]["inputs"]
    f[0], f[1] = f[1], f[0]


@pytest.mark.parametrize("edit,code,line", [
    (_add_field("outputs", "new_out"), 0, "smc output new_out added"),
    (_add_field("state", "new_state"), 0, "smc state new_state added"),
    (_add_field("inputs", "new_in"), 1, "BREAKS smc input new_in added (the caller must set it)"),
    (_swap_inputs, 1, "BREAKS smc input fields reordered: theta, omega, force_ref, force -> "
                      "omega, theta, force_ref, force"),
    (lambda m: m["controllers"]["smc"].update(step="smc_update"), 1,
     "BREAKS smc: step: smc_step -> smc_update"),
    (lambda m: m["controllers"]["smc"].update(params_compute="smc_params_compute"), 0,
     "smc: params_compute smc_params_compute added"),
    (lambda m: m["controllers"]["smc"]["outputs"][0].update(unit="N"), 1,
     "BREAKS smc output torque: unit 'N*m' -> 'N'"),
    (lambda m: m["status_bits"].update(some_new_bit=1 << 20), 0,
     "status bit some_new_bit (1048576) added"),
    (lambda m: m["status_bits"].update(saturated=256), 1, "BREAKS status bit saturated: 1 -> 256"),
    (lambda m: m.update(sample_time_s=0.0005), 1, "BREAKS sample time: 0.001 s -> 0.0005 s (the rate the drive must call step at)"),
    (lambda m: m["sources"].append("asmcgen_tune.c"), 0,
     "sources: asmcgen_tune.c added (add it to the build to use what it holds)"),
    (lambda m: m["sources"].remove("smc.c"), 1, "BREAKS sources: smc.c removed"),
    (lambda m: m["controllers"]["smc"]["inputs"][0].update(range=[-1.0, 3.0]), 0,
     "smc input theta: declared range [-0.5, 3.0] -> [-1.0, 3.0] (clamped and flagged "
     "INPUT_RANGE outside it)"),
])
def test_diff_api_rules(drops, tmp_path, capsys, edit, code, line):
    new = _edited(drops["float32"], tmp_path, edit)
    got, out, err = _diff(drops["float32"], new, capsys)
    assert (got, err) == (code, "")
    assert f"\n  {line}\n" in out, out
    assert ("BREAKS" in out) == bool(code)


def test_diff_state_format_is_listed_parameter_format_breaks(drops, tmp_path, capsys):
    def state(m):
        f = m["controllers"]["asmc_dob"]["state"][0]
        f.update(frac_bits=f["frac_bits"] - 1, format=f"Q{32 - f['frac_bits']}.{f['frac_bits'] - 1}")

    def param(m):
        f = m["controllers"]["asmc_dob"]["params"][0]
        f.update(frac_bits=f["frac_bits"] - 1, format=f"Q{32 - f['frac_bits']}.{f['frac_bits'] - 1}")

    code, out, _ = _diff(drops["fixed"], _edited(drops["fixed"], tmp_path, state), capsys)
    assert code == 0 and "asmc_dob state" in out and "BREAKS" not in out
    code, out, _ = _diff(drops["fixed"], _edited(drops["fixed"], tmp_path, param), capsys)
    assert code == 1 and "BREAKS asmc_dob parameter" in out


def test_diff_cost_change_is_listed_and_does_not_break(drops, tmp_path, capsys):
    def slower(m):
        m["cost"][0]["worst"] = str(int(m["cost"][0]["worst"]) + 100)

    old = _manifest(drops["fixed"])["cost"][0]
    code, out, err = _diff(drops["fixed"], _edited(drops["fixed"], tmp_path, slower), capsys)
    assert code == 0 and err == ""
    assert (f"  {old['core']} {old['opt']} {old['controller']}: instr. worst {old['worst']} -> "
            f"{int(old['worst']) + 100}\n") in out
    assert "cost: 1 change\n" in out


def _not_json(d: Path):
    (d / "manifest.json").write_text("{not json")


def _foreign(d: Path):
    (d / "manifest.json").write_text(json.dumps({"generator": {"name": "other"}}))


def _schema(n):
    def edit(d: Path):
        m = _manifest(d)
        m["schema"] = n
        (d / "manifest.json").write_text(json.dumps(m))
    return edit


def _no_parameters(d: Path):
    (d / "parameters.toml").unlink()


def _bad_parameters(d: Path):
    (d / "parameters.toml").write_text("[motor\n")


def _damaged(d: Path):
    m = _manifest(d)
    m["controllers"] = ["pid"]
    (d / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize("make,words", [
    (None, "no such folder"),
    ("file", "not a folder"),
    ("empty", "no manifest.json"),
    (_not_json, "cannot read it as JSON"),
    (_foreign, "not an asmcgen manifest"),
    (_schema(99), "manifest schema 99: expected one of 1, 2"),
    (_no_parameters, "no parameters.toml"),
    (_bad_parameters, "cannot read it as TOML"),
    (_damaged, "no valid 'controllers'"),
])
def test_diff_on_a_folder_that_is_not_a_drop_is_2(drops, tmp_path, capsys, make, words):
    bad = tmp_path / "bad"
    if make == "file":
        bad.write_text("x")
    elif make == "empty":
        bad.mkdir()
    elif make is not None:
        shutil.copytree(drops["float32"], bad)
        make(bad)
    for args in ((drops["float32"], bad), (bad, drops["float32"])):
        code, out, err = _diff(*args, capsys)
        assert code == 2 and out == ""
        assert err.startswith(f"asmcgen: error: {bad}") and err.count("\n") == 1, err
        assert words in err and "expected" in err


def test_diff_of_an_old_drop_compares_what_it_has(drops, tmp_path, capsys):
    """A drop of manifest schema 1 (before parameters.toml): formats and API are compared."""
    def schema1(m):
        m["schema"] = 1
        for key in ("parameters", "regenerate", "cost"):
            del m[key]
        for c in m["controllers"].values():
            for struct in ("inputs", "outputs", "state", "params"):
                for f in c[struct]:
                    f.pop("format")
                    f.pop("range", None)

    old = _edited(drops["fixed"], tmp_path, schema1)
    (old / "parameters.toml").unlink()
    code, out, err = _diff(old, drops["fixed"], capsys)
    assert code == 0 and err == "", out
    assert "note: parameters not compared: OLD made before drops carried parameters.toml" in out
    assert "\nformats: no change\n" in out and "\nAPI: no change\n" in out


def test_diff_command_line_one_line_no_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "asmcgen", "diff", str(tmp_path),
                        str(ROOT / "generated" / "fixed")], capture_output=True, text=True,
                       cwd=ROOT)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr == (f"asmcgen: error: {tmp_path}: not an asmcgen drop (no manifest.json); "
                        "expected a folder written by `asmcgen generate`\n")
    p = subprocess.run([sys.executable, "-m", "asmcgen", "diff", "generated/float32",
                        "generated/float32"], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0 and "result: the drops do not differ" in p.stdout
