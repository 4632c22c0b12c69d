"""The fixed-point back end: ranges, Q formats, integer program, error bounds, and the drop.

Every signal is an ``int32_t`` with its own binary point: value = raw / 2^frac. The package

1. finds the range of every state from the law's structure (``ranges``; the same at any
   sample rate): the clamp where the law has one; for a linear block (prefilter, observer)
   the exact bounded-input bound of its impulse response, driven by the input ranges; for an
   integrator (integral of e, PID integral term) its integration band, the test |g| > c
   of its freeze condition (|s| > s_band, the torque saturation) that bounds it while it
   integrates; the simulated envelope only for a state none of these bounds (``design``);
2. lowers every assignment of the step to integer operations over nodes whose ranges come
   from interval arithmetic (``lower``, ``intervals``); each node gets the most fractional bits
   that hold its range times (1 + margin) in an int32 (``qformat``), and an intermediate sum no
   more than hold every raw value its operands can produce for any state bit pattern
   (``Node.rlo``/``rhi``, ``ir``), so that it never saturates; a state gets its delta's format
   when that is coarser, and a register of an input's last value the input's format;
3. bounds the worst-case error of every node against exact arithmetic (quantised inputs,
   states and parameters, and every rounding), valid while no switching quantity (sgn argument,
   comparison) is within its own error bound of the threshold (``report`` prints the table).

``context`` turns the program into C statements for the templates; ``design`` builds it from
a parameter file. The operations and their semantics are listed in ``ir``. This module holds
:class:`FixedBackend`, which the drop pipeline calls.
"""
from __future__ import annotations

from typing import Any, Sequence

from codegen.backends.base import Backend, BackendError

TEMPLATES = (
    ("status.h.j2", "asmcgen_status.h", "drop"),
    ("fixed.h.j2", "asmcgen_fixed.h", "drop"),
    ("fixed_controller.h.j2", "{name}.h", "controller"),
    ("fixed_controller.c.j2", "{name}.c", "controller"),
    ("params.h.j2", "{name}_params.h", "controller"),
    ("params.c.j2", "{name}_params.c", "controller"),
    ("fixed_vectors.h.j2", "{name}_vectors.h", "controller"),
    ("selftest.h.j2", "asmcgen_selftest.h", "drop"),
    ("fixed_selftest.c.j2", "asmcgen_selftest.c", "drop"),
    ("example_integration.h.j2", "example_integration.h", "drop"),
    ("example_integration.c.j2", "example_integration.c", "drop"),
    ("asmcgen.mk.j2", "asmcgen.mk", "drop"),
    ("README.md.j2", "README.md", "drop"),
    ("CMakeLists.txt.j2", "CMakeLists.txt", "drop"),
)


class FixedBackend(Backend):
    """int32 fields with per-signal Q formats; the vectors are bit exact against the Python
    model of the integer program (``firmware_sim.fixed_model``)."""

    name = "fixed"
    ctype = "int32_t"
    field_bytes = 4
    struct_code = "i"
    integer = True
    has_formats = True
    bit_exact = True
    templates = TEMPLATES
    readme_arithmetic = "fixed_arithmetic.md.j2"
    status_never = (
        ("input_fault", "an int32 input is always a number: there is no NaN or infinity to "
                        "reject"),
        ("numeric_fault", "the integer arithmetic saturates: no result can be non-finite"),
    )
    support_headers = (
        ("asmcgen_fixed.h", "saturating integer helpers of the controllers and the sensor "
                            "helpers (no floating point)"),
    )

    def constant_problem(self, value: float) -> str | None:
        """A constant must fit an int32 with at least 0 fractional bits and, when not zero,
        must not round to zero with the most fractional bits a constant gets."""
        from codegen.backends.fixed.qformat import INT32_MAX, MAX_FRAC, format_name

        problem = super().constant_problem(value)
        if problem is None and abs(value) > INT32_MAX:
            problem = f"does not fit an int32 with 0 fractional bits (largest {INT32_MAX})"
        if problem is None and value != 0.0 and abs(value) < 2.0 ** -(MAX_FRAC + 1):
            problem = f"rounds to zero in {format_name(MAX_FRAC)}, the finest constant format"
        return problem

    def literal(self, value: float, frac: int | None = None) -> str:
        from codegen.backends.fixed.qformat import quantise

        if frac is None:
            raise ValueError(f"fixed-point literal of {value!r}: expected the field's frac")
        return str(quantise(value, frac))

    def program(self, params, name: str, evidence):
        """The integer program of one controller (cached per parameter hash); a format the
        design cannot find is a BackendError naming the controller."""
        from codegen.backends.fixed.design import fixed_program

        return _design(name, fixed_program, params, name, evidence)

    def controllers_context(self, params, controllers: Sequence[str], evidence
                            ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        from codegen.backends.fixed.context import fixed_controller_context
        from codegen.backends.fixed.design import meaningful_increments
        from codegen.backends.fixed.program import check_increments
        from codegen.backends.fixed.sensors import sensor_helpers
        from codegen.derive_control import system_for
        from codegen.vectors import fixed_golden_cases, fixed_guard_cases

        ctrl_ctx, vectors = [], {}
        for name in controllers:
            system = system_for(params, name)
            prog = self.program(params, name, evidence)
            try:
                check_increments(prog, meaningful_increments(params, name))
            except ValueError as exc:
                raise BackendError(str(exc)) from None
            ctx = fixed_controller_context(prog, system.doc, system.method, system.sample_time_s,
                                           system.continuous.gates)
            try:
                ctx["sensors"] = [h.context() for h in sensor_helpers(params, ctx["inputs"])]
            except ValueError as exc:
                raise BackendError(str(exc)) from None
            cases = fixed_golden_cases(params, name, prog, evidence)
            outs = [o["name"] for o in ctx["outputs"]]
            sts = [s["name"] for s in ctx["states"]]
            ins = [i["name"] for i in ctx["inputs"]]

            def rows(cases):
                return [{"inputs": [c["inputs"][k] for k in ins],
                         "state": [c["state"][k] for k in sts],
                         "outputs": [c["outputs"][k] for k in outs], "status": c["status"],
                         "next": [c["next"][k] for k in sts], "label": c.get("label", "")}
                        for c in cases]

            vectors[name] = {
                "rows": rows(cases),
                "guard_rows": rows(fixed_guard_cases(params, name, prog, evidence)),
                "n_loop": sum(c["source"] == "closed-loop" for c in cases),
                "n_random": sum(c["source"] == "random" for c in cases),
            }
            ctrl_ctx.append(ctx)
        return ctrl_ctx, vectors

    def tuning_fields(self, params, name: str, evidence, ctx) -> list[dict[str, Any]]:
        """Every params field with its expression, format and the raw range its format was
        designed for (the box of commissioning ranges)."""
        prog = self.program(params, name, evidence)
        return [{"name": p["name"], "expr": prog.param_exprs[p["name"]], "frac": p["frac"],
                 "lo_raw": p["lo_raw"], "hi_raw": p["hi_raw"]} for p in prog.params]

    def drop_constants(self) -> dict[str, str]:
        return {"zero": "0", "one": "1", "big": "0", "vector_rtol": "0 (bit for bit)"}

    def vector_cases(self, params, name: str, evidence) -> list[dict[str, list]]:
        from codegen.vectors import fixed_golden_cases

        prog = self.program(params, name, evidence)
        return [{"state": [c["state"][s["name"]] for s in prog.states],
                 "inputs": [c["inputs"][i["name"]] for i in prog.inputs]}
                for c in fixed_golden_cases(params, name, prog, evidence)]

    def explain(self, params, name: str, evidence) -> str:
        from codegen.backends.fixed.design import explain

        return _design(name, explain, params, name, evidence)


def _design(name: str, fn, *args):
    """``fn(*args)`` with a ValueError of the format design (a range that does not settle, a
    value no int32 format holds, an increment below the resolution) as a BackendError: one
    line naming the controller."""
    try:
        return fn(*args)
    except BackendError:
        raise
    except ValueError as exc:
        text = str(exc)
        text = text if text.startswith(f"{name}:") else f"{name}: {text}"
        raise BackendError(f"{text} (fixed-point design)") from None
