"""The floating-point back ends, float32 and float64: IEEE-754 arithmetic in the drop's C type.

Each controller's step is printed from the SymPy discrete system (``codegen.c_context`` with
the printer of ``codegen.c_printer``); the golden vectors are cases of the Python reference,
compared within a per-step tolerance relative to each signal's largest magnitude, and a case
within rounding distance of a switching threshold is left out for the type concerned
(``codegen.vectors``). What differs between the two types is here: C type, literal format,
SymPy type, unit roundoff, tolerance and bit-pattern width.

Every test for NaN, infinity or range is on the IEEE-754 bit pattern (integer operations on
the representation, read through a union), never a comparison of the value: a compiler told
that no value is NaN or infinite (``-ffinite-math-only``, ``-ffast-math``) may delete a
comparison-based test, not one on the bits. The guard vectors (``codegen.vectors``) carry their
values as bit patterns too, since NaN and the infinities have no C99 literal without
``<math.h>``.
"""
from __future__ import annotations

import math
import struct
from typing import Any, Mapping, Sequence

from codegen.backends.base import Backend, BackendError

TEMPLATES = (
    ("status.h.j2", "asmcgen_status.h", "drop"),
    ("controller.h.j2", "{name}.h", "controller"),
    ("controller.c.j2", "{name}.c", "controller"),
    ("params.h.j2", "{name}_params.h", "controller"),
    ("params.c.j2", "{name}_params.c", "controller"),
    ("vectors.h.j2", "{name}_vectors.h", "controller"),
    ("selftest.h.j2", "asmcgen_selftest.h", "drop"),
    ("selftest.c.j2", "asmcgen_selftest.c", "drop"),
    ("example_integration.h.j2", "example_integration.h", "drop"),
    ("example_integration.c.j2", "example_integration.c", "drop"),
    ("asmcgen.mk.j2", "asmcgen.mk", "drop"),
    ("README.md.j2", "README.md", "drop"),
    ("CMakeLists.txt.j2", "CMakeLists.txt", "drop"),
)


# GCC's default outside the strict ISO modes (-std=gnu*, the default) is -ffp-contract=fast.
FP_CONTRACT_OFF = (
    "-ffp-contract=off",
    "every multiply and add rounded on its own, as the source writes it: the arithmetic the "
    "drop is verified with (golden vectors, the host build, and for float32 the Cortex-M4F "
    "in the loop, bit for bit); GCC's default outside -std=c99 (with -std=gnu*, its default) "
    "fuses a*b + c into one FMA (vfma on the M4F), one rounding instead of two",
    "the results differ from the verified build by rounding (float32 on the M4F at -O2: in "
    "up to two thirds of the golden cases, by less than 5 % of the self-test tolerance, so "
    "the self-test still passes), and the build is no longer the verified one bit for bit; "
    "in exchange the step is a few percent shorter at -O2 (none at -Os)",
)


_LITERALS: dict[tuple[str, float], str] = {}  # (type, value; +-inf for +-0.0) -> literal

class FloatBackend(Backend):
    """What the float types share; a subclass gives the type and its literal digits."""

    templates = TEMPLATES
    cflags = (FP_CONTRACT_OFF,)
    sympy_type: str = ""  # name of the type in sympy.codegen.ast
    max_value: float = 0.0  # largest finite value of the type
    min_normal: float = 0.0  # smallest positive normal value (below: subnormal, or zero
    # where the FPU flushes to zero: -ffast-math, the FZ bit)

    def constant_problem(self, value: float) -> str | None:
        """A constant must be finite, at most the type's largest value, and, when not zero,
        at least its smallest normal value."""
        problem = super().constant_problem(value)
        if problem is None and abs(value) > self.max_value:
            problem = f"overflows {self.name} (largest {self.max_value:.3g})"
        if problem is None and value != 0.0 and abs(value) < self.min_normal:
            problem = (f"underflows {self.name} (below its smallest normal {self.min_normal:.3g}; "
                       "zero where the FPU flushes subnormals)")
        return problem

    def _digits(self, v: float) -> str:
        """The shortest decimal text that reads back as ``v`` in this type (no suffix)."""
        raise NotImplementedError

    def literal(self, value: float, frac: int | None = None) -> str:
        """The shortest literal that reads back as exactly this value in the target type."""
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"value {v!r} cannot be written as a C literal: expected a finite number")
        # the vectors repeat values: each is formatted once (-0.0 and 0.0 apart)
        key = (self.name, v if v != 0.0 else math.copysign(1.0, v) * math.inf)
        text = _LITERALS.get(key)
        if text is None:
            text = self._digits(v)
            if text.endswith("."):
                text += "0"
            if not any(c in text for c in ".eEn"):
                text += ".0"
            text = _LITERALS[key] = text + self.c_suffix
        return text

    def printer(self, symbols: Mapping[str, str], prefix: str):
        from codegen.c_printer import ControllerPrinter

        return ControllerPrinter(self, symbols, prefix)

    def fast_range_test(self, name: str, lo: float, hi: float) -> str:
        """A C condition on the bit pattern ``u_<name>`` of the input ``g.<name>`` that holds
        only for a finite value in [lo, hi] (``range_bits``)."""
        return range_bits(lo, hi, f"u_{name}", self.bits_width)

    # -- bit patterns (the guard vectors, the finiteness test) ----------------------------
    def to_type(self, value: float) -> float:
        """``value`` rounded to this type (NaN and infinities kept), as a Python float."""
        raise NotImplementedError

    def bits(self, value: float) -> int:
        """The IEEE-754 bit pattern of ``value`` in this type (rounded to it first)."""
        w = "I" if self.bits_width == 32 else "Q"
        return struct.unpack(f"<{w}", struct.pack(f"<{self.struct_code}", value))[0]

    def bits_literal(self, value: float) -> str:
        """The C literal of the bit pattern of ``value`` (a ``bits_ctype`` constant)."""
        return _hex(self.bits(value), self.bits_width)

    def controllers_context(self, params, controllers: Sequence[str], evidence
                            ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        from codegen.backends.inputs import input_ranges
        from codegen.c_context import controller_context
        from codegen.derive_control import param_values, system_for
        from codegen.vectors import INPUT_ORDER, golden_cases, guard_cases, vector_table

        ctrl_ctx, vectors = [], {}
        for name in controllers:
            system = system_for(params, name)
            values = param_values(name, params)
            ctx = controller_context(system, values, self, input_ranges(params))
            cases, skipped = golden_cases(params, name, self.unit_roundoff, evidence,
                                          to_type=self.to_type)
            table = vector_table([o["local"][2:] for o in ctx["outputs"]],
                                 [s["name"] for s in ctx["states"]], cases, self.vector_rtol)

            def lit(xs):
                try:
                    return [self.literal(x) for x in xs]
                except ValueError as exc:  # a golden case the type cannot hold
                    raise BackendError(f"{name}: golden vector: {exc}") from None

            def bits(xs):
                return [self.bits_literal(x) for x in xs]

            guards = guard_cases(params, name, self.unit_roundoff, self.to_type, self.max_value,
                                 evidence)
            gtable = vector_table([o["local"][2:] for o in ctx["outputs"]],
                                  [s["name"] for s in ctx["states"]], guards, self.vector_rtol,
                                  floor=table)

            vectors[name] = {
                "rows": [{"inputs": lit(r["inputs"]), "state": lit(r["state"]),
                          "outputs": lit(r["outputs"]), "status": r["status"], "next": lit(r["next"])}
                         for r in table["rows"]],
                "guard_rows": [{"label": g.label, "inputs": bits(g.inputs[k] for k in INPUT_ORDER),
                                "state": bits(g.state[st["name"]] for st in ctx["states"]),
                                "outputs": bits(g.outputs[o["local"][2:]] for o in ctx["outputs"]),
                                "status": g.status,
                                "next": bits(g.next_state[st["name"]] for st in ctx["states"])}
                               for g in guards],
                "output_tol": lit(table["output_tol"]), "state_tol": lit(table["state_tol"]),
                "guard_output_tol": lit(gtable["output_tol"]),
                "guard_state_tol": lit(gtable["state_tol"]),
                "rtol_text": f"{table['rtol']:g}", "skipped": skipped,
                "n_loop": sum(c.source == "closed-loop" for c in cases),
                "n_random": sum(c.source == "random" for c in cases),
            }
            ctrl_ctx.append(ctx)
        return ctrl_ctx, vectors

    def tuning_limits(self) -> dict[str, str]:
        return {"max": repr(self.max_value), "min_normal": repr(self.min_normal)}

    def drop_constants(self) -> dict[str, str]:
        return {"zero": self.literal(0.0), "one": self.literal(1.0), "big": self.literal(1e30),
                "vector_rtol": f"{self.vector_rtol:g}"}

    def template_context(self) -> dict[str, Any]:
        w = self.bits_width
        exp_field = ((1 << (w - 1)) - 1) ^ ((1 << self.mantissa_bits) - 1)
        # the finiteness test reads the word with the sign and exponent (the high 32 bits)
        return {**super().template_context(), "bits_ctype": self.bits_ctype,
                "exp_hi": _hex(exp_field >> (w - 32), 32)}

    def vector_cases(self, params, name: str, evidence) -> list[dict[str, list]]:
        from codegen.vectors import golden_cases

        cases, _ = golden_cases(params, name, self.unit_roundoff, evidence, to_type=self.to_type)
        return [{"state": list(c.state.values()),
                 "inputs": [c.inputs[k] for k in ("theta", "omega", "force_ref", "force")]}
                for c in cases]


class Float32Backend(FloatBackend):
    """float: literals with f, no double anywhere."""

    name = "float32"
    ctype = "float"
    sympy_type = "float32"
    max_value = 3.4028234663852886e+38  # FLT_MAX
    min_normal = 1.1754943508222875e-38  # FLT_MIN
    field_bytes = 4
    struct_code = "f"
    c_suffix = "f"
    bits_width, bits_ctype, mantissa_bits = 32, "uint32_t", 23
    unit_roundoff = 2.0**-24
    # Per-step tolerance of a replayed case, relative to the largest magnitude of the signal
    # over all cases of the drop (see README): float32 rounding.
    vector_rtol = 2e-5
    readme_arithmetic = "float32_arithmetic.md.j2"
    # the type's limits and special values, for the fuzz driver (templates/fuzz/)
    c_limits = {"ctype": "float", "bits": "uint32_t", "max": "FLT_MAX", "min_normal": "FLT_MIN",
                "true_min": "0x1p-149f", "denorm": "1e-40f", "eps": "FLT_EPSILON",
                "extra_special": []}

    def _digits(self, v: float) -> str:
        import numpy as np

        f = np.float32(v)
        if not np.isfinite(f):
            raise ValueError(f"value {v!r} overflows float32")
        if abs(f) >= 1e-4 and abs(f) < 1e7 or f == 0:
            return np.format_float_positional(f, unique=True, trim="0")
        return np.format_float_scientific(f, unique=True, trim="0")

    def to_type(self, value: float) -> float:
        v = float(value)
        if v == v:  # the C cast (float)v, as numpy's float32(v) does, without its error state
            try:
                return _F32.unpack(_F32.pack(v))[0]
            except OverflowError:  # beyond FLT_MAX: rounds to an infinity
                pass
        import numpy as np

        with np.errstate(over="ignore"):
            return float(np.float32(value))


class Float64Backend(FloatBackend):
    """double: Python's float repr is the shortest round-trip literal."""

    cflags = ((FP_CONTRACT_OFF[0], FP_CONTRACT_OFF[1],
               "on a core with a double-precision FMA (Cortex-M7 with fpv5-d16) the results "
               "differ from the verified build by rounding, and the build is no longer the "
               "verified one bit for bit (not measured for float64: the cost table has no "
               "float64 core)"),)

    name = "float64"
    ctype = "double"
    sympy_type = "float64"
    max_value = 1.7976931348623157e+308  # DBL_MAX
    min_normal = 2.2250738585072014e-308  # DBL_MIN
    field_bytes = 8
    struct_code = "d"
    bits_width, bits_ctype, mantissa_bits = 64, "uint64_t", 52
    unit_roundoff = 2.0**-53
    vector_rtol = 1e-12  # float64 rounding
    readme_arithmetic = "float64_arithmetic.md.j2"
    c_limits = {"ctype": "double", "bits": "uint64_t", "max": "DBL_MAX", "min_normal": "DBL_MIN",
                "true_min": "0x1p-1074", "denorm": "5e-324", "eps": "DBL_EPSILON",
                "extra_special": ["1e300", "-1e300", "(double)FLT_MAX", "-(double)FLT_MAX",
                                  "1e-40", "1e-310"]}

    def _digits(self, v: float) -> str:
        return repr(v)

    def to_type(self, value: float) -> float:
        return float(value)


_F32 = struct.Struct("<f")


def _hex(value: int, width: int) -> str:
    """An unsigned C constant of ``width`` bits in hex (``ull`` for 64: C99 unsigned long long)."""
    return f"{value:#0{width // 4 + 2}x}" + ("u" if width == 32 else "ull")


def range_bits(lo: float, hi: float, u: str, width: int = 32) -> str:
    """A test on the IEEE-754 bit pattern u (binary32 or, ``width`` 64, binary64) of an input
    that is true only for a value inside [lo, hi] (false for NaN, infinities and anything
    outside; it may be false for a few values inside, -0.0 for instance, which then take the
    exact slow path). Unsigned order of the patterns is the order of the values among
    non-negative floats, and of the magnitudes among negative ones."""
    code, ucode = ("<f", "<I") if width == 32 else ("<d", "<Q")
    sign = 1 << (width - 1)

    def b(x: float) -> str:
        return _hex(struct.unpack(ucode, struct.pack(code, x))[0], width)

    parts = []
    if hi >= 0.0:  # the non-negative part [max(lo, 0), hi]
        pos = f"({u} <= {b(hi)})"
        if lo > 0.0:
            pos = f"(({u} >= {b(lo)}) && {pos})"
        parts.append(pos)
    if lo < 0.0:  # the negative part [lo, min(hi, 0)): magnitude below |lo| (and above |hi|)
        if hi >= 0.0 and -lo == hi:
            return f"(({u} & {_hex(sign - 1, width)}) <= {b(hi)})"
        neg = f"(({u} ^ {_hex(sign, width)}) <= {b(-lo)})"
        if hi < 0.0:
            neg = f"(({u} ^ {_hex(sign, width)}) >= {b(-hi)}) && {neg}"
        parts.append(neg)
    return "(" + " || ".join(parts) + ")"
