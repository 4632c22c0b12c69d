"""The committed derivation of the built-in laws: reading ``derived_laws.json`` (do not edit).

The discrete system of a built-in controller does not depend on any parameter value: only on
its law (the controller's module, ``controllers/common.py``, ``controllers/api.py``...), the
discretisation code (``discrete.py``), the method and the trim switch; the sample time is a
field of the result, not an input of the derivation. The same holds for the symbolic part of
its parameter checks (``checks._analysis``: block matrices and poles, the nominal closed
loop). So, as the PX4 EKF does with its generated code, the derivation runs once, offline
(:mod:`codegen.derivation_artefact`), and its output is committed as package data: for every
built-in controller x method x trim, the coefficients, step and reset of the discrete system
and the checks' expressions, each written as the constructor calls of its nodes
(:func:`tree`) and rebuilt here unevaluated: exactly the stored trees, for a tenth of the
derivation's cost.

The file is keyed by the SHA-256 of the source of every ``codegen`` module imported when it
was derived (the set is computed, see ``derivation_artefact.modules``) and the SymPy version.
On any mismatch, for a controller that is not a built-in one (``--controller-file``), for an
entry that is not stored or does not rebuild, nothing is returned and the caller derives as
before: a stale file costs time, never a wrong answer. ``tests/test_derivation_artefact.py``
fails when the committed file is stale or differs from a fresh derivation; the one command
that regenerates it is :data:`COMMAND`.

Reads ``derived_laws.json`` and, to check its key, the source files of the modules it names.
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import sys
from dataclasses import replace
from pathlib import Path

import sympy as sp

from codegen.discrete import ContinuousLaw, DiscreteSystem

PATH = Path(__file__).with_name("derived_laws.json")
COMMAND = "python -m codegen.derivation_artefact"
FORMAT = 1


def source_file(module: str) -> Path | None:
    """The ``.py`` file of ``module`` (imported or not), or None."""
    mod = sys.modules.get(module)
    origin = getattr(mod, "__file__", None) if mod is not None else None
    if origin is None:
        try:
            spec = importlib.util.find_spec(module)
        except (ImportError, ValueError):
            return None
        origin = spec.origin if spec is not None else None
    return Path(origin) if origin and origin.endswith(".py") else None


def key(modules: list[str]) -> str | None:
    """SHA-256 of the file format, the SymPy version and the source of ``modules`` (by name,
    in order); None if a source cannot be read (no ``.py``: the file is not trusted then)."""
    h = hashlib.sha256(f"format {FORMAT}\nsympy {sp.__version__}\n".encode())
    for m in modules:
        path = source_file(m)
        try:
            data = path.read_bytes() if path is not None else None
        except OSError:
            data = None
        if data is None:
            return None
        h.update(f"{m} {hashlib.sha256(data).hexdigest()}\n".encode())
    return h.hexdigest()


def entry_name(name: str, method: str, trim: bool) -> str:
    return f"{name}/{method}/{'trim' if trim else 'notrim'}"


def tree(expr: sp.Basic) -> str:
    """``expr`` as the constructor calls of its nodes, exactly as its ``args`` are (``srepr``
    is not: it prints a product's coefficient -6 as ``Integer(-1), Integer(6)``); atoms as
    ``srepr`` prints them."""
    if not expr.args:
        return sp.srepr(expr)
    return f"{type(expr).__name__}({', '.join(tree(a) for a in expr.args)})"


# The heads the trees of the built-in laws use, built as stored: every node with
# ``evaluate=False`` passed to its own constructor (not under ``sympy.evaluate(False)``,
# whose calls share SymPy's cache keys with evaluated ones: later, evaluated, calls would get
# the unevaluated nodes back); atoms as they are. Any other name fails the load (-> derive).
_UNEVALUATED = ("Add", "Mul", "Pow", "Abs", "sign", "Min", "Max", "Piecewise", "Equality",
                "Unequality", "StrictGreaterThan", "StrictLessThan", "GreaterThan", "LessThan",
                "Not", "And", "Or")
_ATOMS = ("Symbol", "Integer", "Rational", "Float", "true", "false", "I", "pi")
_NAMESPACE: dict | None = None


def _unevaluated(cls):
    return lambda *args: cls(*args, evaluate=False)


def _namespace() -> dict:
    global _NAMESPACE
    if _NAMESPACE is None:
        from sympy.functions.elementary.piecewise import ExprCondPair
        ns: dict = {"__builtins__": {}, "ExprCondPair": ExprCondPair,
                    "Tuple": lambda *args: sp.Tuple(*args)}
        ns.update({n: getattr(sp, n) for n in _ATOMS})
        ns.update({n: _unevaluated(getattr(sp, n)) for n in _UNEVALUATED})
        _NAMESPACE = ns
    return _NAMESPACE


def expr(text: str) -> sp.Basic:
    """A :func:`tree` text rebuilt (raises on a name it does not know)."""
    return eval(text, _namespace())  # noqa: S307 -- our own package data, names restricted


_FILE: dict | None | bool = False  # False: not read yet; None: absent or stale


def _stored() -> dict | None:
    """The file's entries when its key matches the sources of this process, else None."""
    global _FILE
    if _FILE is False:
        _FILE = None
        try:
            data = json.loads(PATH.read_text(encoding="utf-8"))
            if data.get("format") == FORMAT and data.get("key") == key(list(data["modules"])):
                _FILE = data["systems"]
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            pass
    return _FILE


_SYSTEMS: dict[str, DiscreteSystem] = {}  # rebuilt, per entry (any sample time)
_ENTRIES: dict[int, tuple[DiscreteSystem, dict]] = {}  # id -> (system load() gave, its entry)


def _pairs(pairs) -> tuple[tuple[sp.Basic, sp.Basic], ...]:
    return tuple((expr(a), expr(b)) for a, b in pairs)


def load(name: str, method: str, trim: bool, law: ContinuousLaw,
         sample_time_s: float) -> DiscreteSystem | None:
    """The stored discrete system of built-in controller ``name`` whose assembled law is
    ``law``, or None (not stored, stale file)."""
    systems = _stored()
    key_ = entry_name(name, method, trim)
    entry = None if systems is None else systems.get(key_)
    if entry is None:
        return None
    base = _SYSTEMS.get(key_)
    if base is None or base.continuous is not law:
        try:
            coefficients, step, reset = (_pairs(entry["system"][k])
                                         for k in ("coefficients", "step", "reset"))
        except Exception:  # noqa: BLE001 -- a name not in the namespace, a bad entry: derive
            return None
        base = DiscreteSystem(
            name=law.name, doc=law.doc, method=method, sample_time_s=sample_time_s,
            inputs=law.inputs, states=tuple(s.signal for s in law.states),
            outputs=tuple(sig for sig, _ in law.outputs),
            flags=tuple(sig for sig, _ in law.flags), params=law.params,
            coefficients=coefficients, step=step, reset=reset, continuous=law)
        _SYSTEMS[key_] = base
    system = base if base.sample_time_s == sample_time_s else replace(
        base, sample_time_s=sample_time_s)
    _ENTRIES[id(system)] = (system, entry)
    return system


def analysis(system: DiscreteSystem) -> dict | None:
    """The stored symbolic part of the checks of a system :func:`load` gave (the entry as
    written by ``checks.analysis_entry``), or None."""
    hit = _ENTRIES.get(id(system))
    if hit is None or hit[0] is not system:
        return None
    return hit[1].get("analysis")
