"""The numeric back end interface: what the drop pipeline (``codegen.generate``) and the tools
that drive a drop (``firmware_sim``) ask of a numeric type, so that none of them names one.

A back end owns its C type, literal format, expression printer (or, for an integer back end,
its lowering), template list, vector tolerances, field size, and the hooks that turn the
controllers into render context and golden vectors. Everything a template branches on is in
:meth:`Backend.template_context` (``backend`` in the templates). Back ends hold no state: one
instance per numeric type lives in the registry ``codegen.backends.BACKENDS``.

Importing a back end module is cheap (no SymPy, NumPy or Jinja2): the command line builds its
choices from the registry; the heavy modules are imported by the methods that need them.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

# (template, output file, scope): "drop" renders once, "controller" once per controller.
Template = tuple[str, str, str]


class BackendError(ValueError):
    """A drop cannot be made with this back end (unknown name, a design check that fails);
    the message is for the user."""


class Backend:
    """One numeric type of the generated C."""

    name: str = ""  # the --numeric value, the drop's manifest "numeric"
    ctype: str = ""  # C type of every input, output, parameter and state field
    field_bytes: int = 4  # sizeof(ctype)
    struct_code: str = ""  # Python struct code of one field, little endian ("f", "d", "i")
    integer: bool = False  # fields hold raw integers: value = raw / 2^frac_bits
    has_formats: bool = False  # every field has its own format (README column, frac_bits)
    bit_exact: bool = False  # the self-test compares bit for bit (else within a tolerance)
    c_suffix: str = ""  # suffix of the type's literals and float builtins ("f": 2.0f, fabsf)
    unit_roundoff: float | None = None  # of the arithmetic (None: integer, exact)
    vector_rtol: float | None = None  # per-step tolerance of a golden vector (None: bit exact)
    templates: tuple[Template, ...] = ()
    # template of the drop README's parts that depend on the type: Jinja macros arithmetic(),
    # fpu() and sensors(), imported with the README's context
    readme_arithmetic: str = ""
    # compiler flags the type needs beyond those of every drop (codegen.build_flags):
    # (flag, why, what omitting it costs)
    cflags: tuple[tuple[str, str, str], ...] = ()
    # status bits (codegen.status names) the type's step can never set, with the reason
    status_never: tuple[tuple[str, str], ...] = ()
    # headers of the drop beyond the controllers', status, self-test and example: (file, what)
    support_headers: tuple[tuple[str, str], ...] = ()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"

    # -- numbers and expressions ----------------------------------------------------------
    def literal(self, value: float, frac: int | None = None) -> str:
        """The C literal of ``value`` in this type (``frac``: the field's fractional bits, for
        an integer back end)."""
        raise NotImplementedError

    def printer(self, symbols: Mapping[str, str], prefix: str):
        """A SymPy printer of step expressions in this type, with the symbol -> C access map
        ``symbols`` and the helper prefix ``prefix`` (``<prefix>_abs`` ...)."""
        raise BackendError(f"--numeric {self.name}: expressions are lowered, not printed")

    def constant_problem(self, value: float) -> str | None:
        """Why the constant ``value`` (a parameter or a hoisted coefficient of a step) cannot
        be a field or literal of this type, as words after the value ("overflows float32
        (largest 3.4e+38)"); None when it can."""
        if not math.isfinite(value):
            return "is not finite"
        return None

    # -- the drop pipeline ------------------------------------------------------------------
    def controllers_context(self, params, controllers: Sequence[str], evidence
                            ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        """Render context of every controller and its golden vectors: ``(contexts, {name:
        vectors})``, plain data. ``evidence`` (``codegen.evidence.Evidence``) runs the
        closed loops the vectors (and an integer back end's ranges) need."""
        raise NotImplementedError

    def drop_constants(self) -> dict[str, str]:
        """The drop-wide literals of the templates: zero, one, the deviation of a non-finite
        value (big) and the vector tolerance as text."""
        raise NotImplementedError

    def template_context(self) -> dict[str, Any]:
        """What the shared templates branch on (``backend`` in the templates)."""
        return {"name": self.name, "ctype": self.ctype, "integer": self.integer,
                "has_formats": self.has_formats, "bit_exact": self.bit_exact,
                "c_suffix": self.c_suffix, "readme_arithmetic": self.readme_arithmetic,
                "status_never": {name: why for name, why in self.status_never},
                "support_headers": [{"file": f, "what": w} for f, w in self.support_headers]}

    def tuning_fields(self, params, name: str, evidence, ctx) -> list[dict[str, Any]]:
        """The params fields of one controller for ``<c>_params_compute()``: name and SymPy
        expression in the law's parameters and coefficients (an integer back end adds frac,
        lo_raw and hi_raw); ``ctx``: the controller's render context."""
        import sympy as sp

        return [{"name": p["name"], "expr": sp.Symbol(p["name"], real=True)}
                for p in ctx["params"]]

    def tuning_limits(self) -> dict[str, str]:
        """Literals of the type's range for ``<c>_params_compute()`` (a float type: max and
        min_normal)."""
        return {}

    def program(self, params, name: str, evidence):
        """The integer program of one controller (an integer back end)."""
        raise BackendError(f"--numeric {self.name}: no integer program")

    def vector_cases(self, params, name: str, evidence) -> list[dict[str, list]]:
        """The drop's golden cases of one controller as struct field values (state, inputs)."""
        raise NotImplementedError

    def explain(self, params, name: str, evidence) -> str:
        """The format table of one controller (``asmcgen generate --explain``)."""
        raise BackendError(f"--numeric {self.name}: no formats to explain")
