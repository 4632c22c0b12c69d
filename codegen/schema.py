"""What one parameter key accepts: :class:`Spec`, and the helpers that build the usual ones.

Pure and dependency-free: the parameter file (``codegen.params``) and every controller module
(``codegen.controllers``) describe their keys with it.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Spec:
    """What one key accepts. ``kind`` is 'float', 'int', 'choice' or 'range' (a [tuning]
    entry: [lo, hi] of the key it names)."""

    kind: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False  # True: value must be > lo (not >=)
    choices: tuple[str, ...] = ()

    def describe(self) -> str:
        if self.kind == "choice":
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind == "range":
            return "[lo, hi] with lo <= hi, holding the nominal value"
        what = "a finite number" if self.kind == "float" else "an integer"
        lo = "" if self.lo is None else (f"> {self.lo:g}" if self.lo_open else f">= {self.lo:g}")
        hi = "" if self.hi is None else f"<= {self.hi:g}"
        rng = " and ".join(x for x in (lo, hi) if x)
        return f"{what} {rng}".strip()


def positive(hi: float | None = None) -> Spec:
    """A finite number > 0 (and <= hi)."""
    return Spec("float", 0.0, hi, lo_open=True)


def nonneg(hi: float | None = None) -> Spec:
    """A finite number >= 0 (and <= hi)."""
    return Spec("float", 0.0, hi)


def number(lo: float, hi: float) -> Spec:
    """A finite number in [lo, hi]."""
    return Spec("float", lo, hi)


def integer(lo: int, hi: int) -> Spec:
    """An integer in [lo, hi]."""
    return Spec("int", lo, hi)


def choice(*choices: str) -> Spec:
    """One of the given strings."""
    return Spec("choice", choices=tuple(choices))
