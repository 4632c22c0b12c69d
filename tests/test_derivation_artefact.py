"""The committed derivation of the built-in laws (codegen/derived_laws.json): up to date,
deterministic, the same trees as a fresh derivation, and ignored when it is stale or the law
is not a built-in one."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import sympy as sp

from codegen import checks, controllers, derivation_artefact, derived_laws
from codegen.controllers import common
from codegen.derive_control import derive_controller, system_for
from codegen.discrete import METHODS, discretise

ROOT = Path(__file__).resolve().parent.parent
PD_DOB = ROOT / "examples" / "controllers" / "pd_dob.py"
CASES = [(n, m, t) for n in controllers.builtin_names() for m in METHODS for t in (False, True)]


def _trees(items) -> list:
    return [[derived_laws.tree(x) for x in i] if isinstance(i, (list, tuple)) else
            derived_laws.tree(i) for i in items]


def _system_trees(s) -> list:
    return [_trees(p) for p in (*s.coefficients, *s.step, *s.reset)]


@pytest.mark.parametrize("seed", ["0", "12345"])
def test_committed_file_is_a_fresh_derivation_for_any_hash_seed(seed):
    """Regenerated in a fresh process, byte for byte the committed file, whatever the hash
    seed (this is the test that fails when a law, discrete.py, checks.py... changed)."""
    p = subprocess.run([sys.executable, "-m", "codegen.derivation_artefact", "--check"],
                       cwd=ROOT, capture_output=True, text=True,
                       env={**os.environ, "PYTHONHASHSEED": seed, "PYTHONPATH": str(ROOT)})
    assert p.returncode == 0, (p.stdout + p.stderr).strip() + \
        f" (from the checkout root: {derived_laws.COMMAND})"


def test_the_file_is_read_and_its_key_matches_this_checkout():
    assert derived_laws._stored() is not None, f"stale or unreadable: run {derived_laws.COMMAND}"
    data = json.loads(derived_laws.PATH.read_text())
    assert data["key"] == derived_laws.key(data["modules"])
    assert "DO NOT EDIT" in data["banner"]
    # the key covers every source the derivation reads, among them:
    assert {"codegen.discrete", "codegen.checks", "codegen.controllers.common",
            "codegen.controllers.pid", "codegen.controllers.asmc_dob",
            "codegen.derived_laws", "codegen.derivation_artefact"} <= set(data["modules"])


@pytest.mark.parametrize("name,method,trim", CASES)
def test_loaded_system_and_analysis_are_the_derived_ones(name, method, trim):
    law = controllers.assembled(controllers.get(name), trim)
    loaded = derived_laws.load(name, method, trim, law, 1e-3)
    assert loaded is not None
    fresh = discretise(law, method, 1e-3, common.Ts)
    assert loaded == fresh
    assert _system_trees(loaded) == _system_trees(fresh)  # node for node, as args are
    assert [sp.sstr(e) for _, e in loaded.step] == [sp.sstr(e) for _, e in fresh.step]
    stored = checks._from_entry(derived_laws.analysis(loaded))
    analysed = checks._analysed(fresh)
    for field in ("args", "blocks", "loop", "constants", "params"):
        assert getattr(stored, field) == getattr(analysed, field), field
    assert _trees(stored.exprs) == _trees(analysed.exprs)
    values = {a: 0.37 + 0.011 * i for i, a in enumerate(stored.args)}
    got = stored.fn(*[values[a] for a in stored.args])
    want = analysed.fn(*[values[a] for a in analysed.args])
    assert [repr(x) for x in got] == [repr(x) for x in want]


def test_the_drop_path_uses_the_file(params):
    s = system_for(params, "asmc_dob")
    assert derived_laws.analysis(s) is not None
    assert s.sample_time_s == params["controller.sample_time_s"]


def test_other_sample_time_same_trees_own_field():
    a = derive_controller("pid", "tustin", 1e-3, True)
    b = derive_controller("pid", "tustin", 2.5e-4, True)
    assert (a.sample_time_s, b.sample_time_s) == (1e-3, 2.5e-4)
    assert a.step == b.step and derived_laws.analysis(b) is not None


@pytest.fixture
def reread(monkeypatch, tmp_path):
    """derived_laws reading a copy of the file that the test may spoil."""
    copy = tmp_path / "derived_laws.json"
    copy.write_text(derived_laws.PATH.read_text())
    monkeypatch.setattr(derived_laws, "PATH", copy)
    monkeypatch.setattr(derived_laws, "_FILE", False)
    monkeypatch.setattr(derived_laws, "_SYSTEMS", {})
    return copy


def _law(name="smc", trim=True):
    return controllers.assembled(controllers.get(name), trim)


def test_a_stale_key_is_ignored(reread):
    data = json.loads(reread.read_text())
    data["key"] = "0" * 64
    reread.write_text(json.dumps(data))
    assert derived_laws.load("smc", "tustin", True, _law(), 1e-3) is None


def test_a_changed_source_makes_the_file_stale(reread, monkeypatch):
    """Any module the key names, changed (here: its hash), and the file is not used."""
    real = derived_laws.source_file
    spoiled = reread.parent / "discrete.py"
    spoiled.write_bytes(real("codegen.discrete").read_bytes() + b"\n# changed\n")
    monkeypatch.setattr(derived_laws, "source_file",
                        lambda m: spoiled if m == "codegen.discrete" else real(m))
    assert derived_laws.load("smc", "tustin", True, _law(), 1e-3) is None


def test_another_sympy_version_makes_the_file_stale(reread, monkeypatch):
    monkeypatch.setattr(sp, "__version__", sp.__version__ + ".post1")
    assert derived_laws.load("smc", "tustin", True, _law(), 1e-3) is None


def test_a_tree_with_an_unknown_name_is_not_loaded(reread):
    data = json.loads(reread.read_text())
    entry = data["systems"][derived_laws.entry_name("smc", "tustin", True)]["system"]
    entry["step"][0][1] = "__import__('os').getcwd()"
    reread.write_text(json.dumps(data))
    assert derived_laws.load("smc", "tustin", True, _law(), 1e-3) is None
    other = derived_laws.load("pid", "tustin", True, _law("pid"), 1e-3)
    assert other is not None  # the others are still used


def test_a_controller_file_is_derived_not_loaded(params):
    controllers.load_file(PD_DOB)
    try:
        c = controllers.get("pd_dob")
        assert not controllers.is_builtin(c)
        s = derive_controller("pd_dob", "tustin", 1e-3, True)
        assert derived_laws.analysis(s) is None
        assert checks._analysis(s).blocks  # analysed as before
    finally:
        controllers.unregister("pd_dob")


def test_main_says_the_command_when_stale(reread, capsys):
    reread.write_text("{}")
    assert derivation_artefact.main(["--check"]) == 1
    out = capsys.readouterr().out
    assert derived_laws.COMMAND in out and "stale" in out
