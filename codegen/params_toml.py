"""The resolved parameter file: :class:`~codegen.params.Params` written back as TOML.

Every section of :func:`codegen.params.schema` in schema order (the core sections, then one per
registered controller, those of ``--controller-file`` included), every key as
``{value = ..., source = "..."}`` with the source it was loaded with (an override's source is
``--set section.key=value``). Floats are written with ``repr``, which reads back to the same
double, so :func:`codegen.params.load_params` of the text gives the same values and the same
:meth:`Params.sha256` as the parameters it was written from (``tests/test_traceability.py``).

Pure: returns text, writes nothing.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

from codegen.params import Params, schema


def toml_string(text: str) -> str:
    """A TOML basic string that reads back as ``text`` (quote, backslash and control
    characters escaped; everything else literal)."""
    out = []
    for ch in text:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def toml_key(key: str) -> str:
    """A bare key, or a quoted one where it holds anything else (the dotted keys of
    [tuning])."""
    bare = key and all(ch.isalnum() or ch in "_-" for ch in key) and key.isascii()
    return key if bare else toml_string(key)


def toml_value(value: Any) -> str:
    """The TOML literal of one parameter value (an int, a finite float, a string, or a list
    of them: a [tuning] range)."""
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, bool):
        raise TypeError(f"parameter value {value!r}: expected an int, a float or a string")
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"parameter value {value!r}: not finite")
        return repr(value)
    if isinstance(value, str):
        return toml_string(value)
    raise TypeError(f"parameter value {value!r}: expected an int, a float or a string")


def params_toml(params: Params, header: Sequence[str] = ()) -> str:
    """The full parameter file of ``params``; ``header`` lines become ``#`` comments on top."""
    lines = [f"# {h}".rstrip() for h in header]
    for section, specs in schema().items():
        if lines:
            lines.append("")
        lines.append(f"[{section}]")
        keys = [toml_key(k) for k in specs if k in params.values[section]]  # [tuning]: those
        width = max((len(k) for k in keys), default=0)  # present
        for key, text in zip((k for k in specs if k in params.values[section]), keys):
            value = params.values[section][key]
            source = params.sources[section][key]
            lines.append(f"{text:<{width}} = {{value = {toml_value(value)}, "
                         f"source = {toml_string(source)}}}")
    return "\n".join(lines) + "\n"
