"""The controller registry: every command, the simulation, the vectors, the bench, robustness
and faults iterate it; nothing else lists controllers.

Built-ins are the modules of this package (every module but ``api`` and ``common``), each with
a ``CONTROLLER``. A law from outside the package is loaded with :func:`load_file` (the
``--controller-file`` option) and checked before anything uses it: a problem is a
:class:`ControllerError` whose message names the file and the problem.
"""
from __future__ import annotations

import importlib
import importlib.util
import keyword
import pkgutil
import sys
from pathlib import Path
from typing import Iterable

import sympy as sp

from codegen.controllers import common
from codegen.controllers.api import Controller, LawParts
from codegen.discrete import ContinuousLaw
from codegen.schema import Spec

_NOT_LAWS = {"api", "common"}
_REGISTRY: dict[str, Controller] = {}
_BUILTIN: set[str] = set()
_ASSEMBLED: dict[tuple[str, bool], tuple[Controller, ContinuousLaw]] = {}


class ControllerError(Exception):
    """A controller module cannot be used; the message is meant for the user."""


def names() -> tuple[str, ...]:
    """Every registered controller, in table order (built-ins first)."""
    ranked = sorted(enumerate(_REGISTRY.values()), key=lambda ic: (ic[1].order, ic[0]))
    return tuple(c.name for _, c in ranked)


def builtin_names() -> tuple[str, ...]:
    return tuple(n for n in names() if n in _BUILTIN)


def is_builtin(c: Controller) -> bool:
    """``c`` is the registered built-in controller of its name (not a --controller-file)."""
    return c.name in _BUILTIN and _REGISTRY.get(c.name) is c


def get(name: str) -> Controller:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ControllerError(f"controller '{name}': expected one of {', '.join(names())} (or "
                              "load a law with --controller-file)") from None


def all_controllers() -> tuple[Controller, ...]:
    return tuple(_REGISTRY[n] for n in names())


def label(name: str) -> str:
    return get(name).label or name


def _identifier(name: object) -> bool:
    return isinstance(name, str) and name.isidentifier() and name.isascii() \
        and not keyword.iskeyword(name)


def _symbols_of(law: ContinuousLaw):
    """(where, expression) of every expression of a law."""
    for n, e in law.intermediates:
        yield f"intermediate '{n}'", e
    for sig, e in law.outputs:
        yield f"output '{sig.name[2:]}'", e
    for sig, e in law.flags:
        yield f"flag '{sig.name}'", e
    for s in law.states:
        yield f"state '{s.signal.name}' (derivative)", s.derivative
        yield f"state '{s.signal.name}' (reset)", s.reset
        yield f"state '{s.signal.name}' (freeze)", s.freeze
        if s.clamp is not None:
            yield f"state '{s.signal.name}' (clamp)", sp.Tuple(*s.clamp)
        if s.discrete is not None:
            yield f"state '{s.signal.name}' (update)", s.discrete


def assembled(c: Controller, trim: bool) -> ContinuousLaw:
    """The law of ``c`` with the shared part, the load-cell trim off or on: the one
    :func:`check_law` built and checked when ``c`` was registered (laws are pure), else
    built now."""
    hit = _ASSEMBLED.get((c.name, bool(trim)))
    if hit is not None and hit[0] is c:
        return hit[1]
    return common.assemble(c.name, c.doc, c.law(), bool(trim))


def check_law(c: Controller, where: str) -> None:
    """The law of ``c`` is complete and well formed, with the load-cell trim off and on
    (kept for :func:`assembled`)."""
    try:
        parts = c.law()
    except Exception as exc:  # noqa: BLE001 -- the user's code: report, don't crash
        raise ControllerError(f"{where}: law() of '{c.name}' failed: "
                              f"{type(exc).__name__}: {exc}") from None
    if not isinstance(parts, LawParts):
        raise ControllerError(f"{where}: law() of '{c.name}' returned {type(parts).__name__}: "
                              "expected LawParts(u_raw=..., ...)")
    own = {"state": [s.signal.name for s in parts.states],
           "intermediate": [n for n, _ in parts.intermediates],
           "output": [sig.name for sig, _ in parts.outputs],
           "parameter": [p.name for p in parts.params]}
    reserved = {"state": common.COMMON_STATES, "intermediate": common.COMMON_INTERMEDIATES,
                "output": common.COMMON_OUTPUTS, "parameter": tuple(common.COMMON_PARAMS)}
    seen: dict[str, str] = {s.name: "input" for s in common.INPUTS}
    for kind, names_ in own.items():
        for n in names_:
            if not _identifier(n):
                raise ControllerError(f"{where}: {kind} name {n!r} of '{c.name}': expected a C "
                                      "identifier (letters, digits, _), not a keyword")
            if n in reserved[kind] or (n in seen and not (kind == "output" and
                                                          seen[n] in ("state", "intermediate"))):
                other = seen.get(n, f"shared {kind}")
                raise ControllerError(f"{where}: {kind} '{n}' of '{c.name}' clashes with the "
                                      f"{other} '{n}'")
            seen.setdefault(n, kind)
    for p in parts.uses:
        if p not in common.COMMON_PARAMS:
            raise ControllerError(f"{where}: uses '{p}' of '{c.name}': expected shared "
                                  f"parameters from {', '.join(common.COMMON_PARAMS)}")
    for trim in (False, True):
        law = common.assemble(c.name, c.doc, parts, trim)
        _check_symbols(law, where, c.name)
        _check_loops(law, where, c.name)
        _ASSEMBLED[(c.name, trim)] = (c, law)


def _check_symbols(law: ContinuousLaw, where: str, name: str) -> None:
    known = ({s.name for s in law.inputs} | {p.name for p in law.params}
             | {n for n, _ in law.intermediates} | {s.signal.name for s in law.states})
    outputs = {sig.name for sig, _ in law.outputs} | {sig.name for sig, _ in law.flags}
    for what, expr in _symbols_of(law):
        for s in sorted(getattr(expr, "free_symbols", set()), key=lambda s: s.name):
            if s.name in known or s.name in outputs:
                continue
            raise ControllerError(
                f"{where}: {what} of '{name}' uses '{s.name}', which is neither an input, a "
                "state, an intermediate nor a declared parameter (declare it in "
                "LawParts.params, or list a shared one in LawParts.uses)")


def _check_loops(law: ContinuousLaw, where: str, name: str) -> None:
    """Outputs come from the present state and inputs: an intermediate or output that reads
    an output of the same step (other than the fault flags, computed first) is an algebraic
    loop, and so is a cycle among intermediates."""
    early = {"y_encoder_fault", "y_load_cell_fault"}
    late = ({sig.name for sig, _ in law.outputs} | {sig.name for sig, _ in law.flags}) - early
    inter = dict(law.intermediates)
    for what, expr in [(f"intermediate '{n}'", e) for n, e in law.intermediates] + \
            [(f"output '{sig.name[2:]}'", e) for sig, e in law.outputs]:
        bad = sorted(s.name for s in expr.free_symbols if s.name in late)
        if bad:
            raise ControllerError(
                f"{where}: algebraic loop in '{name}': {what} reads '{bad[0]}', an output of "
                "the same step (outputs come from the present state and inputs; only state "
                "updates may read them)")
    graph = {n: {s.name for s in e.free_symbols if s.name in inter} for n, e in inter.items()}
    state: dict[str, int] = {}

    def visit(n: str, path: list[str]) -> None:
        if state.get(n) == 2:
            return
        if state.get(n) == 1:
            cycle = path[path.index(n):]
            raise ControllerError(f"{where}: algebraic loop in '{name}': "
                                  + " -> ".join(cycle))
        state[n] = 1
        for m in sorted(graph[n]):
            visit(m, path + [m])
        state[n] = 2

    for n in graph:
        visit(n, [n])


def _check_section(c: Controller, where: str) -> None:
    if not isinstance(c.section, dict) or not all(
            _identifier(k) and isinstance(v, Spec) for k, v in c.section.items()):
        raise ControllerError(f"{where}: section of '{c.name}': expected a dict of "
                              "{key: Spec} (codegen.controllers.api.positive(...), ...)")
    for k, entry in c.defaults.items():
        if k not in c.section:
            raise ControllerError(f"{where}: default '{k}' of '{c.name}' is not a key of its "
                                  "section")
        if not (isinstance(entry, tuple) and len(entry) == 2 and isinstance(entry[1], str)):
            raise ControllerError(f"{where}: default '{k}' of '{c.name}': expected "
                                  "(value, \"source: reason\")")


def register(c: Controller, where: str, builtin: bool = False) -> Controller:
    if not isinstance(c, Controller):
        raise ControllerError(f"{where}: CONTROLLER is {type(c).__name__}: expected an "
                              "instance of a codegen.controllers.api.Controller subclass")
    if not _identifier(c.name):
        raise ControllerError(f"{where}: controller name {c.name!r}: expected a C identifier "
                              "(letters, digits, _), not a keyword")
    if c.name in _REGISTRY:
        prev = _REGISTRY[c.name]
        if prev.origin == where:
            return prev  # the same file loaded twice
        what = "built-in controller" if c.name in _BUILTIN else f"controller of {prev.origin}"
        raise ControllerError(f"{where}: controller name '{c.name}' clashes with the {what} "
                              f"'{c.name}'")
    _check_section(c, where)
    check_law(c, where)
    c.origin = where
    _REGISTRY[c.name] = c
    if builtin:
        _BUILTIN.add(c.name)
    return c


def load_file(path: str | Path) -> Controller:
    """Load, check and register the controller module at ``path``."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise ControllerError(f"{where}: controller file not found")
    mod_name = f"asmcgen_user_controller_{path.stem}_{abs(hash(str(path.resolve()))):x}"
    if mod_name in sys.modules:  # the same file again: the registered controller
        mod = sys.modules[mod_name]
    else:
        try:
            source = path.read_text(encoding="utf-8")
            code = compile(source, where, "exec")
        except SyntaxError as exc:
            raise ControllerError(f"{where}: line {exc.lineno}: syntax error: {exc.msg}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ControllerError(f"{where}: cannot read: {exc}") from None
        spec = importlib.util.spec_from_loader(mod_name, loader=None, origin=where)
        mod = importlib.util.module_from_spec(spec)
        mod.__file__ = where
        try:
            exec(code, mod.__dict__)  # noqa: S102 -- the user's own controller module
        except Exception as exc:  # noqa: BLE001
            raise ControllerError(f"{where}: importing it failed: {type(exc).__name__}: "
                                  f"{exc}") from None
        sys.modules[mod_name] = mod
    if not hasattr(mod, "CONTROLLER"):
        raise ControllerError(f"{where}: no law: expected a module-level CONTROLLER = "
                              "<instance of a codegen.controllers.api.Controller subclass>")
    return register(mod.CONTROLLER, where)


def load_files(paths: Iterable[str | Path]) -> tuple[str, ...]:
    """Load every file; the names of their controllers, in order."""
    return tuple(load_file(p).name for p in paths)


def unregister(name: str) -> None:
    """Remove a controller loaded from a file (tests)."""
    if name in _BUILTIN:
        raise ValueError(f"'{name}' is a built-in controller")
    _REGISTRY.pop(name, None)


def _load_builtins() -> None:
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name in _NOT_LAWS:
            continue
        mod = importlib.import_module(f"{__name__}.{info.name}")
        register(mod.CONTROLLER, f"{__name__}.{info.name}", builtin=True)


_load_builtins()
