"""Drops for the verification side: the generator's entry points with the closed-loop
evidence of this package bound (``firmware_sim.evidence.EVIDENCE``).

``codegen.generate`` needs the golden vectors' and the fixed-point envelope's closed loops
from outside (it has no plant); everything in firmware_sim, the command line and the tests
asks for drops through here.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

from codegen import generate as _generate
from codegen.backends import get_backend
from codegen.params import Params
from firmware_sim.evidence import EVIDENCE


def drop_context(params: Params, numeric: str = "float32",
                 controllers: Sequence[str] | None = None, schedule: bool = False,
                 cost: Sequence[Mapping[str, str]] | None = None,
                 cost_file: str | None = None, params_binding: str = "runtime") -> dict[str, Any]:
    return _generate.drop_context(params, numeric, controllers, schedule, cost,
                                  evidence=EVIDENCE, cost_file=cost_file,
                                  params_binding=params_binding)


def generate(params: Params, numeric: str = "float32", controllers: Sequence[str] | None = None,
             out: Path | str = "generated/float32", schedule: bool = False,
             cost: Sequence[Mapping[str, str]] | None = None,
             cost_file: str | None = None, params_binding: str = "runtime") -> dict[str, str]:
    return _generate.generate(params, numeric, controllers, out, schedule, cost,
                              evidence=EVIDENCE, cost_file=cost_file,
                              params_binding=params_binding)


def program(params: Params, name: str, numeric: str):
    """The integer program of one controller in an integer back end."""
    return get_backend(numeric).program(params, name, EVIDENCE)


def vector_cases(params: Params, name: str, numeric: str) -> list[dict[str, list]]:
    """The golden cases of one controller as struct field values (state, inputs)."""
    return get_backend(numeric).vector_cases(params, name, EVIDENCE)


def explain(params: Params, name: str, numeric: str) -> str:
    return get_backend(numeric).explain(params, name, EVIDENCE)
