"""What changed between two source drops (``asmcgen diff OLD NEW``), and whether the change
breaks the integration.

Pure: reads the two folders' ``manifest.json`` and ``parameters.toml``, writes nothing, loads
no controller. Four kinds of change, each a :class:`Change`:

- parameters: a key whose value changed, was added or removed (``parameters.toml``);
- formats: the format of a struct field (``Qm.n`` of a fixed-point drop, ``Qm.n int16`` for a
  16-bit coefficient, the float type of a float drop), the declared range of an input, and
  a fixed drop's coefficient bits (``--coefficient-bits``: every product coefficient field);
- API: controllers, functions and types, struct fields (added, removed, reordered, another
  unit or C type), the numeric type, the sample time (the rate the drive calls ``step`` at),
  the status bits, the source files, the schedule table;
- cost: the measured rows (``manifest.json`` ``cost``, the README's cost table).

A change breaks the integration (:attr:`Change.breaking`, exit status 1 of the command) when
code written against OLD may be wrong with NEW without a compile error, or no longer builds:
a changed format of an input or output (the ``<C>_<FIELD>_FRAC_BITS`` the hooks convert
with) or of a parameter (a params struct built for OLD is misread; so does another
coefficient bits); anything removed,
renamed, reordered or retyped; a new input or parameter field (the caller must fill it);
another numeric type or sample time. Additions that existing code need not know about (a
controller, a function, an output or state field, a source or header file, a status bit, a
schedule) are listed and do not break; neither do a state field's format, an input's range, a
parameter value or the cost.

A folder that is not an asmcgen drop is a :class:`DropError` (exit status 2).
"""
from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

GENERATOR_NAME = "asmcgen"
KNOWN_SCHEMAS = (1, 2)  # manifest schemas this module reads (1: no parameters.toml, no cost)
PARAMETERS_FILE = "parameters.toml"

# struct of the manifest -> how the report names it, whether a new field breaks, whether a
# format change breaks
STRUCTS = {
    "inputs": ("input", True, True),
    "outputs": ("output", False, True),
    "params": ("parameter", True, True),
    "state": ("state", False, False),
}
COST_LABELS = {"mean": "instr. mean", "worst": "instr. worst", "cycles_mean": "cycles mean",
               "cycles_worst": "cycles worst", "ws": "flash WS",
               "cycles_worst_ws": "cycles worst at WS", "rom": "ROM (B)", "ram": "RAM (B)",
               "stack": "stack of step (B)", "clock": "clock", "load_0ws": "CPU load 0 WS",
               "load": "CPU load at WS", "chosen": "chosen"}
FILE_LISTS = ("sources", "selftest_sources", "example_sources", "headers")


class DropError(Exception):
    """A folder is not an asmcgen drop this module can read; the message is one line."""


@dataclass(frozen=True)
class Drop:
    """One drop as read from its folder."""

    path: Path
    manifest: Mapping[str, Any]
    parameters: Mapping[str, tuple[Any, str]] | None  # "section.key" -> (value, source)


@dataclass(frozen=True)
class Change:
    kind: str  # "parameters", "formats", "API" or "cost"
    text: str  # what changed, old -> new
    breaking: bool = False


@dataclass
class DropDiff:
    old: Drop
    new: Drop
    changes: list[Change] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # what could not be compared

    @property
    def breaking(self) -> bool:
        return any(c.breaking for c in self.changes)

    @property
    def exit_code(self) -> int:
        return 1 if self.breaking else 0

    def text(self) -> str:
        lines = [_describe("OLD", self.old), _describe("NEW", self.new)]
        for kind in ("parameters", "formats", "API", "cost"):
            items = [c for c in self.changes if c.kind == kind]
            n_break = sum(c.breaking for c in items)
            head = f"{kind}: " + (f"{len(items)} change{'s' * (len(items) != 1)}"
                                  if items else "no change")
            if n_break:
                head += f", {n_break} breaking the integration"
            lines += ["", head]
            lines += [f"  {'BREAKS ' if c.breaking else ''}{c.text}" for c in items]
        if self.notes:
            lines += [""] + [f"note: {n}" for n in self.notes]
        n_break = sum(c.breaking for c in self.changes)
        lines.append("")
        if n_break:
            lines.append(f"result: {n_break} change{'s' * (n_break != 1)} "
                         f"break{'s' * (n_break == 1)} the integration (marked BREAKS): update "
                         "the drive code that uses them (exit 1)")
        elif self.changes:
            lines.append("result: no change breaks the integration (exit 0)")
        else:
            lines.append("result: the drops do not differ in parameters, formats, API or cost "
                         "(exit 0)")
        return "\n".join(lines) + "\n"


def _describe(label: str, d: Drop) -> str:
    m = d.manifest
    return (f"{label} {d.path}: {m['numeric']}, {', '.join(m['controllers'])}; "
            f"{m['generator'].get('name')} {m['generator'].get('version')}, "
            f"inputs sha256 {str(m.get('inputs_sha256', '?'))[:12]}...")


# -- reading --------------------------------------------------------------------------------
def _need(doc: Any, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(doc, dict) or key not in doc or not isinstance(doc[key], kind):
        raise DropError(f"{where}: no valid '{key}'; expected the manifest.json of `asmcgen "
                        "generate` (the drop is damaged or hand-edited)")
    return doc[key]


def _check_manifest(doc: Any, where: str) -> None:
    """Every key the comparison reads is there with the right type."""
    schema = _need(doc, "schema", int, where)
    if schema not in KNOWN_SCHEMAS:
        raise DropError(f"{where}: manifest schema {schema}: expected one of "
                        f"{', '.join(map(str, KNOWN_SCHEMAS))} (made by another asmcgen version)")
    _need(doc, "numeric", str, where)
    _need(doc, "sample_time_s", (int, float), where)
    for key in FILE_LISTS:
        _need(doc, key, list, where)
    _need(doc, "status_bits", dict, where)
    for name, c in _need(doc, "controllers", dict, where).items():
        w = f"{where}: controller '{name}'"
        if not isinstance(c, dict):
            raise DropError(f"{w}: expected an object")
        for struct in STRUCTS:
            for f in _need(c, struct, list, w):
                _need(f, "name", str, f"{w} {struct}")
    if schema >= 2:
        _need(doc, "cost", list, where)


def read_drop(path: Path | str) -> Drop:
    """The drop in ``path``, or :class:`DropError` if the folder is not one."""
    path = Path(path)
    if not path.is_dir():
        raise DropError(f"{path}: {'not a folder' if path.exists() else 'no such folder'}; "
                        "expected a drop folder written by `asmcgen generate`")
    where = path / "manifest.json"
    try:
        doc = json.loads(where.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DropError(f"{path}: not an asmcgen drop (no manifest.json); expected a folder "
                        "written by `asmcgen generate`") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DropError(f"{where}: cannot read it as JSON ({exc}); expected the manifest.json "
                        "of `asmcgen generate`") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("generator"), dict) \
            or doc["generator"].get("name") != GENERATOR_NAME:
        raise DropError(f"{where}: not an asmcgen manifest (generator name is not "
                        f"'{GENERATOR_NAME}'); expected a folder written by `asmcgen generate`")
    _check_manifest(doc, str(where))
    return Drop(path, doc, _read_parameters(path, doc["schema"]))


def _read_parameters(path: Path, schema: int) -> dict[str, tuple[Any, str]] | None:
    where = path / PARAMETERS_FILE
    if not where.exists() and schema < 2:
        return None  # made before the drops carried their parameters
    try:
        raw = tomllib.loads(where.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DropError(f"{path}: no {PARAMETERS_FILE}; expected it in a drop of manifest "
                        f"schema {schema} (the drop is damaged)") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise DropError(f"{where}: cannot read it as TOML ({exc}); expected the parameter file "
                        "`asmcgen generate` writes") from None
    out: dict[str, tuple[Any, str]] = {}
    for section, table in raw.items():
        if not isinstance(table, dict):
            raise DropError(f"{where}: '{section}' is not a table; expected [section] tables")
        for key, entry in table.items():
            if not isinstance(entry, dict) or "value" not in entry:
                raise DropError(f"{where}: key '{section}.{key}': expected "
                                "{value = ..., source = \"...\"}")
            out[f"{section}.{key}"] = (entry["value"], str(entry.get("source", "")))
    return out


# -- comparing ------------------------------------------------------------------------------
def diff_drops(old_path: Path | str, new_path: Path | str) -> DropDiff:
    """Read both folders and compare them (:class:`DropError` if one is not a drop)."""
    old, new = read_drop(old_path), read_drop(new_path)
    d = DropDiff(old, new)
    _parameters(d)
    _drop_level(d)
    _controllers(d)
    _cost(d)
    return d


def _show(value: Any) -> str:
    return json.dumps(value) if isinstance(value, str) else repr(value)


def _parameters(d: DropDiff) -> None:
    a, b = d.old.parameters, d.new.parameters
    if a is None or b is None:
        which = " and ".join(w for w, p in (("OLD", a), ("NEW", b)) if p is None)
        d.notes.append(f"parameters not compared: {which} made before drops carried "
                       f"{PARAMETERS_FILE} (manifest schema 1)")
        return
    for key in list(a) + [k for k in b if k not in a]:
        if key not in b:
            d.changes.append(Change("parameters", f"{key}: {_show(a[key][0])} -> removed"))
        elif key not in a:
            d.changes.append(Change("parameters", f"{key}: added, {_show(b[key][0])} "
                                                  f"({b[key][1]})"))
        elif a[key][0] != b[key][0] or type(a[key][0]) is not type(b[key][0]):
            d.changes.append(Change("parameters", f"{key}: {_show(a[key][0])} -> "
                                                  f"{_show(b[key][0])} ({b[key][1]})"))


def _api(d: DropDiff, text: str, breaking: bool = True) -> None:
    d.changes.append(Change("API", text, breaking))


def _drop_level(d: DropDiff) -> None:
    a, b = d.old.manifest, d.new.manifest
    if a["numeric"] != b["numeric"]:
        _api(d, f"numeric type: {a['numeric']} -> {b['numeric']} (every field's C type)")
    if a["sample_time_s"] != b["sample_time_s"]:
        _api(d, f"sample time: {a['sample_time_s']!r} s -> {b['sample_time_s']!r} s (the rate "
                "the drive must call step at)")
    bits_a, bits_b = a.get("coefficient_bits", 32), b.get("coefficient_bits", 32)
    if a["numeric"] == b["numeric"] == "fixed" and bits_a != bits_b:
        d.changes.append(Change("formats", f"coefficient bits: {bits_a} -> {bits_b} (every "
                                           "product coefficient field: another format and "
                                           "range, int16 at 16)", True))
    for key in FILE_LISTS:
        old, new = a[key], b[key]
        for f in old:
            if f not in new:
                _api(d, f"{key}: {f} removed")
        for f in new:
            if f not in old:
                _api(d, f"{key}: {f} added" + ("" if key == "headers" else
                                               " (add it to the build to use what it holds)"),
                     breaking=False)
    bits_a, bits_b = a["status_bits"], b["status_bits"]
    for name, v in bits_a.items():
        if name not in bits_b:
            _api(d, f"status bit {name} ({v}) removed")
        elif bits_b[name] != v:
            _api(d, f"status bit {name}: {v} -> {bits_b[name]}")
    for name, v in bits_b.items():
        if name not in bits_a:
            _api(d, f"status bit {name} ({v}) added", breaking=False)
    _schedule(d, a.get("schedule"), b.get("schedule"))


def _schedule(d: DropDiff, a: Any, b: Any) -> None:
    if a is None and b is None:
        return
    if b is None:
        _api(d, "schedule table (asmcgen_schedule.[ch]) removed")
        return
    if a is None:
        _api(d, "schedule table (asmcgen_schedule.[ch]) added", breaking=False)
        return
    for key in ("table", "lookup", "ctype"):
        if a.get(key) != b.get(key):
            _api(d, f"schedule {key}: {a.get(key)} -> {b.get(key)}")
    if a.get("frac_bits") != b.get("frac_bits"):
        d.changes.append(Change("formats", f"schedule table {a.get('table')}: "
                                           f"{_fmt_frac(a.get('frac_bits'), a.get('ctype'))} -> "
                                           f"{_fmt_frac(b.get('frac_bits'), b.get('ctype'))}",
                                True))
    if a.get("plies") != b.get("plies"):
        _api(d, f"schedule plies: {a.get('plies')} -> {b.get('plies')} (the table's length)",
             breaking=False)


def _fmt_frac(frac: Any, ctype: Any) -> str:
    return f"Q{31 - frac}.{frac}" if isinstance(frac, int) else str(ctype)


def _field_format(f: Mapping[str, Any], numeric: str) -> str:
    if "format" in f:
        return str(f["format"])
    frac = f.get("frac_bits")  # manifest schema 1: status is the one field not a number
    if isinstance(frac, int):
        return f"Q{31 - frac}.{frac}"
    return "bits" if f.get("name") == "status" else numeric


def _controllers(d: DropDiff) -> None:
    a, b = d.old.manifest["controllers"], d.new.manifest["controllers"]
    for name in a:
        if name not in b:
            _api(d, f"controller {name} removed")
    for name in b:
        if name not in a:
            _api(d, f"controller {name} added", breaking=False)
    for name in a:
        if name in b:
            _controller(d, name, a[name], b[name])


def _controller(d: DropDiff, name: str, a: Mapping[str, Any], b: Mapping[str, Any]) -> None:
    # functions, types, header and source: every string entry but the law's discretisation
    # (a parameter, listed with the parameters)
    names = [k for k in a if isinstance(a[k], str) and k != "discretisation"]
    names += [k for k in b if isinstance(b[k], str) and k != "discretisation" and k not in a]
    for key in names:
        if key not in b or not isinstance(b[key], str):
            _api(d, f"{name}: {key} {a[key]} removed")
        elif key not in a or not isinstance(a[key], str):
            _api(d, f"{name}: {key} {b[key]} added", breaking=False)
        elif a[key] != b[key]:
            _api(d, f"{name}: {key}: {a[key]} -> {b[key]}")
    for struct, (label, new_breaks, format_breaks) in STRUCTS.items():
        _fields(d, name, label, a[struct], b[struct], new_breaks, format_breaks)


def _fields(d: DropDiff, ctrl: str, label: str, a: list, b: list, new_breaks: bool,
            format_breaks: bool) -> None:
    old = {f["name"]: f for f in a}
    new = {f["name"]: f for f in b}
    for n in old:
        if n not in new:
            _api(d, f"{ctrl} {label} {n} removed")
    for n in new:
        if n not in old:
            _api(d, f"{ctrl} {label} {n} added"
                 + (" (the caller must set it)" if new_breaks else ""), breaking=new_breaks)
    common_old = [n for n in old if n in new]
    common_new = [n for n in new if n in old]
    if common_old != common_new:
        _api(d, f"{ctrl} {label} fields reordered: {', '.join(common_old)} -> "
                f"{', '.join(common_new)}")
    num_a, num_b = d.old.manifest["numeric"], d.new.manifest["numeric"]
    for n in common_old:
        fa, fb = old[n], new[n]
        for key in ("unit", "ctype"):
            if fa.get(key) != fb.get(key):
                _api(d, f"{ctrl} {label} {n}: {key} {fa.get(key)!r} -> {fb.get(key)!r}")
        fmt_a, fmt_b = _field_format(fa, num_a), _field_format(fb, num_b)
        if fmt_a != fmt_b:
            text = f"{ctrl} {label} {n}: {fmt_a} -> {fmt_b}"
            if label in ("input", "output") and isinstance(fa.get("frac_bits"), int) \
                    and isinstance(fb.get("frac_bits"), int):
                text += (f" ({ctrl.upper()}_{n.upper()}_FRAC_BITS {fa['frac_bits']} -> "
                         f"{fb['frac_bits']})")
            d.changes.append(Change("formats", text, format_breaks))
        if fa.get("range") != fb.get("range") and "range" in fa and "range" in fb:
            d.changes.append(Change("formats", f"{ctrl} {label} {n}: declared range "
                                               f"{fa['range']} -> {fb['range']} (clamped and "
                                               "flagged INPUT_RANGE outside it)"))


def _cost(d: DropDiff) -> None:
    a, b = d.old.manifest.get("cost"), d.new.manifest.get("cost")
    if a is None or b is None:
        which = " and ".join(w for w, p in (("OLD", a), ("NEW", b)) if p is None)
        d.notes.append(f"cost not compared: {which} made before drops carried it in "
                       "manifest.json (manifest schema 1)")
        return
    if not a and not b:
        d.notes.append("cost not compared: neither drop was generated with --cost")
        return
    if bool(a) != bool(b):
        which = "OLD" if not a else "NEW"
        d.notes.append(f"cost not compared: {which} was generated without --cost")
        return

    def key(r: Mapping[str, Any]) -> str:
        return f"{r.get('core')} {r.get('opt')} {r.get('controller')}"

    rows_a = {key(r): r for r in a if isinstance(r, dict)}
    rows_b = {key(r): r for r in b if isinstance(r, dict)}
    for k in rows_a:
        if k not in rows_b:
            d.changes.append(Change("cost", f"{k}: row removed"))
    for k in rows_b:
        if k not in rows_a:
            d.changes.append(Change("cost", f"{k}: row added"))
    for k, ra in rows_a.items():
        if k in rows_b:
            rb = rows_b[k]
            moved = [f"{label} {ra.get(f, '-')} -> {rb.get(f, '-')}"
                     for f, label in COST_LABELS.items() if ra.get(f) != rb.get(f)]
            if moved:
                d.changes.append(Change("cost", f"{k}: {'; '.join(moved)}"))
