"""The package works installed: the wheel built from the checkout, installed into a fresh
venv, runs ``asmcgen generate`` (float32 and fixed) and ``asmcgen simulate`` from a folder
outside the checkout; ``asmcgen bench`` without the arm toolchain, unicorn, pyelftools or
capstone says in one line what to install and exits 2.

The wheel is built once per session, offline (``--no-build-isolation`` with the installed
setuptools), from a copy of the working tree, so that neither ``build/`` nor ``*.egg-info``
lands in the checkout and no stale ``build/lib`` leaks into the wheel. The venv sees the
system's packages (``--system-site-packages``: numpy, sympy, jinja2... nothing is downloaded);
its own site-packages comes first, and every test checks that what runs is the wheel, not an
editable install of some checkout that the system may also have.
"""
from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

import codegen
from codegen.templates_dir import templates_dir

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("asmcgen", "codegen", "firmware_sim")
# Copied into the build tree only if git cannot say which files belong to the checkout.
IGNORE = shutil.ignore_patterns(".git", "build", "dist", "*.egg-info", "__pycache__", "results",
                                ".pytest_cache", ".hypothesis", "*.so", "*.o")


def _copy_tree(dst: Path) -> None:
    """The working tree as it is (tracked and untracked files, .gitignore'd ones left out),
    symlinks kept as symlinks (codegen/templates is one)."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z", "--cached", "--others",
                              "--exclude-standard"], check=True, capture_output=True).stdout
    except (OSError, subprocess.CalledProcessError):
        shutil.copytree(ROOT, dst, symlinks=True, ignore=IGNORE)
        return
    for rel in sorted(set(out.decode().split("\0")) - {""}):
        src = ROOT / rel
        if not os.path.lexists(src):  # deleted in the working tree, not yet in git
            continue
        target = dst / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            os.symlink(os.readlink(src), target)
        else:
            shutil.copy2(src, target)


def _clean_env(**extra: str) -> dict[str, str]:
    """The environment of a user's shell: no PYTHONPATH or venv of ours leaking in."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "VIRTUAL_ENV",
                        "PYTHONSAFEPATH", "PYTHONUSERBASE")}
    env.update(extra)
    return env


def _venv(path: Path) -> Path:
    """A venv over the system's packages; its python. Skips if venv or pip are unusable."""
    py = path / "bin" / "python"
    # Without pip of its own (fast): the system's pip, seen through the system site-packages,
    # installs into the venv. With ensurepip if that pip is not there.
    for args in (["--without-pip"], []):
        shutil.rmtree(path, ignore_errors=True)
        made = subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", *args,
                               str(path)], capture_output=True, text=True, env=_clean_env())
        if made.returncode == 0 and subprocess.run(
                [str(py), "-m", "pip", "--version"], capture_output=True,
                env=_clean_env()).returncode == 0:
            return py
    pytest.skip(f"cannot make a venv with pip here: {made.stderr.strip()[-300:]}")


def _pip_install(py: Path, *args: str) -> None:
    # --ignore-installed: never touch (or be satisfied by) the system's asmcgen
    p = subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index",
                        "--ignore-installed", "--no-build-isolation", "-q", *args],
                       capture_output=True, text=True, env=_clean_env())
    assert p.returncode == 0, p.stdout + p.stderr


def _where(py: Path, cwd: Path) -> dict[str, Path]:
    """Where the venv's python finds the packages and the templates."""
    code = ("import asmcgen, codegen, firmware_sim\n"
            "from codegen.templates_dir import templates_dir\n"
            "for m in (asmcgen, codegen, firmware_sim): print(m.__name__, m.__file__)\n"
            "print('templates', templates_dir())\n")
    out = _venv_python(py, code, cwd)
    return {k: Path(v) for k, v in (line.split(" ", 1) for line in out.splitlines())}


def _venv_python(py: Path, code: str, cwd: Path) -> str:
    """The standard output of ``code`` run by the venv's python in ``cwd`` (it must succeed)."""
    p = subprocess.run([str(py), "-c", code], cwd=cwd, capture_output=True, text=True,
                       env=_clean_env())
    assert p.returncode == 0, p.stderr
    return p.stdout


@pytest.fixture(scope="session")
def build(tmp_path_factory):
    """The wheel, built from a copy of the checkout: (source copy, wheel)."""
    base = tmp_path_factory.mktemp("package")
    src = base / "src"
    _copy_tree(src)
    wheels = base / "wheels"
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "--no-index", "-q", "-w", str(wheels), str(src)],
                       capture_output=True, text=True, env=_clean_env())
    assert p.returncode == 0, ("pip wheel failed (the test extra brings setuptools>=70.1: "
                               f"pip install -e '.[test]'):\n{p.stdout}{p.stderr}")
    (wheel,) = wheels.glob("asmcgen-*.whl")
    return src, wheel


@pytest.fixture(scope="session")
def venv(build, tmp_path_factory):
    """The venv's python, the wheel installed in it."""
    py = _venv(tmp_path_factory.mktemp("venv") / "v")
    _pip_install(py, str(build[1]))
    return py


@pytest.fixture(scope="session")
def outside(tmp_path_factory):
    d = tmp_path_factory.mktemp("user")
    assert ROOT not in d.resolve().parents
    return d


@pytest.fixture(scope="session")
def runs(venv, outside, tmp_path_factory):
    """The user's commands with the installed wheel, from a folder outside the checkout, and
    the same generate commands in the checkout (its code, nothing installed) for reference;
    two at a time."""
    asmcgen = str(venv.parent / "asmcgen")
    ref = tmp_path_factory.mktemp("reference")
    jobs = {
        "float32": ([asmcgen, "generate", "--out", "d32"], outside, _clean_env()),
        "fixed": ([asmcgen, "generate", "--numeric", "fixed", "--out", "dfx"], outside,
                  _clean_env()),
        "simulate": ([asmcgen, "simulate", "--controller", "pid", "--out", "res"], outside,
                     _clean_env(MPLBACKEND="Agg")),
        "ref-float32": ([sys.executable, "-m", "asmcgen", "generate", "--out", "d32"], ref,
                        _clean_env(PYTHONPATH=str(ROOT))),
        "ref-fixed": ([sys.executable, "-m", "asmcgen", "generate", "--numeric", "fixed",
                       "--out", "dfx"], ref, _clean_env(PYTHONPATH=str(ROOT))),
    }

    def run(job):
        cmd, cwd, env = job
        return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)

    with ThreadPoolExecutor(max_workers=2) as pool:
        done = dict(zip(jobs, pool.map(run, jobs.values())))
    for name in ("ref-float32", "ref-fixed"):
        assert done[name].returncode == 0, done[name].stderr
    done["reference"] = ref
    return done


# -- the wheel ------------------------------------------------------------------------------
def test_wheel_ships_every_package_and_the_template_tree(build):
    src, wheel = build
    names = set(zipfile.ZipFile(wheel).namelist())
    modules = {p.relative_to(src).as_posix() for pkg in PACKAGES
               for p in (src / pkg).rglob("*.py") if "templates" not in p.parts}
    assert modules and modules <= names, sorted(modules - names)
    assert "codegen/default_params.toml" in names
    assert "codegen/derived_laws.json" in names  # the committed derivation (package-data)
    # the whole tree under templates/, subfolders included, as codegen/templates/...
    tpl = {f"codegen/templates/{p.relative_to(src / 'templates').as_posix()}"
           for p in (src / "templates").rglob("*") if p.is_file()}
    assert tpl and tpl <= names, (f"not in the wheel: {sorted(tpl - names)} (package-data of "
                                  "codegen.templates in pyproject.toml ships **/*.j2)")
    assert not [n for n in names if n.startswith("templates/")]  # no top-level 'templates'


def test_venv_runs_the_wheel_not_an_editable_checkout(venv, outside):
    where = _where(venv, outside)
    site = venv.parent.parent.resolve()
    for name in (*PACKAGES, "templates"):
        assert site in where[name].resolve().parents, (name, where[name])
    assert (where["templates"] / "controller.c.j2").is_file()


def test_installed_package_uses_the_committed_derivation(venv, outside):
    """The wheel's derived_laws.json is read, and its key matches the installed sources (a
    stale one would be ignored: correct, but the derivation's cost back)."""
    code = ("from codegen import derived_laws\n"
            "from codegen.derive_control import derive_controller\n"
            "s = derive_controller('smc', 'tustin', 1e-3, True)\n"
            "print(derived_laws.PATH, derived_laws._stored() is not None, "
            "derived_laws.analysis(s) is not None)\n")
    out = _venv_python(venv, code, outside)
    path, stored, analysis = out.split()
    assert venv.parent.parent.resolve() in Path(path).resolve().parents, path
    assert (stored, analysis) == ("True", "True"), out


# -- the user's commands, installed ---------------------------------------------------------
@pytest.mark.parametrize("numeric,out", [("float32", "d32"), ("fixed", "dfx")])
def test_installed_generate_makes_the_checkouts_drop(runs, outside, numeric, out):
    p = runs[numeric]
    assert p.returncode == 0, p.stderr
    new, ref = outside / out, runs["reference"] / out
    names = sorted(f.name for f in ref.iterdir())
    assert "manifest.json" in names and "README.md" in names
    assert sorted(f.name for f in new.iterdir()) == names
    for name in names:
        assert (new / name).read_bytes() == (ref / name).read_bytes(), name


def test_installed_simulate(runs, outside):
    p = runs["simulate"]
    assert p.returncode == 0, p.stderr
    res = outside / "res"
    for name in ("paper-step.json", "paper-step_report.txt", "paper-step_pid.png"):
        assert (res / name).stat().st_size > 0, name


def test_installed_bench_without_arm_toolchain(venv, outside):
    gcc = "arm-none-eabi-gcc"
    path = os.pathsep.join(d for d in os.environ.get("PATH", "").split(os.pathsep)
                           if d and not os.path.exists(os.path.join(d, gcc)))
    p = subprocess.run([str(venv.parent / "asmcgen"), "bench"], cwd=outside,
                       capture_output=True, text=True, env=_clean_env(PATH=path))
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("asmcgen: error: "), p.stderr
    assert "apt-get install gcc-arm-none-eabi" in lines[0]
    assert not (outside / "results").exists()


# -- editable install and plain checkout ----------------------------------------------------
def test_editable_install_finds_the_checkouts_templates(build, tmp_path_factory, outside):
    src = build[0]
    py = _venv(tmp_path_factory.mktemp("venv-editable") / "v")
    _pip_install(py, "-e", str(src))
    where = _where(py, outside)
    assert where["codegen"].resolve() == (src / "codegen" / "__init__.py").resolve()
    assert where["templates"].resolve() == (src / "templates").resolve()


def test_checkout_finds_its_own_templates():
    """Whichever checkout's codegen is imported, its templates: the folder beside it."""
    here = templates_dir()
    assert here == Path(codegen.__file__).parent / "templates"
    assert here.resolve() == (Path(codegen.__file__).parent.parent / "templates").resolve()
    assert (here / "controller.c.j2").is_file()


# -- bench's check of the target tools (in process) -----------------------------------------
@pytest.fixture
def no_target_tools(monkeypatch):
    """No arm toolchain, no unicorn, no pyelftools, no capstone."""
    import firmware_sim.pil

    real = importlib.util.find_spec
    monkeypatch.setattr(firmware_sim.pil, "toolchain", lambda: None)
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name in ("unicorn", "elftools", "capstone")
                        else real(name, *a))


@pytest.mark.parametrize("args", [["bench"], ["bench", "--targets-only"]])
def test_bench_says_what_to_install(no_target_tools, monkeypatch, capsys, args):
    from asmcgen import cli

    monkeypatch.setattr(cli, "_bench", lambda a: pytest.fail("bench ran without its tools"))
    assert cli.main(args) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("asmcgen: error: ")
    assert "apt-get install gcc-arm-none-eabi" in err[0]
    assert "pip install unicorn pyelftools capstone" in err[0]


def test_bench_host_only_needs_no_target_tools(no_target_tools, monkeypatch):
    from asmcgen import cli

    called = []
    monkeypatch.setattr(cli, "_bench", lambda a: called.append(a.host_only) or 0)
    assert cli.main(["bench", "--host-only"]) == 0
    assert called == [True]
