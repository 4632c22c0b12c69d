"""What the generator needs from closed-loop runs and cannot make itself: it has no plant.

Two products of a drop rest on runs of the controller in the loop with the simulated axis:

- the golden vectors: samples (inputs, state) of the reference controller in the
  ``paper-step`` loop, each stepped once by the reference (float drops) or, rounded to the
  program's formats, by the bit-exact model of the integer program (fixed drops);
- the fixed-point envelope: the range of every state and named intermediate over simulated
  scenarios, which the tests hold the range analysis against, and which the analysis takes
  only for a state the law's structure does not bound (a law from outside the package).

The simulation lives in ``firmware_sim``, which uses codegen's outputs; codegen imports
nothing from it. Whoever asks for a drop hands the generator an :class:`Evidence` (dependency
inversion); ``firmware_sim.evidence.ClosedLoopEvidence`` is the one the tool uses.
"""
from __future__ import annotations

from typing import Any, Mapping, Protocol, Sequence

Sample = tuple[Mapping[str, float], Mapping[str, float]]  # (inputs, state before the step)


class Evidence(Protocol):
    def loop_samples(self, params: Any, scenario: str, name: str) -> Sequence[Sample]:
        """(inputs, state before the step) of every step of the reference controller ``name``
        in the loop on ``scenario``; the first state is the one reset left."""

    def reference(self, params: Any, name: str) -> Any:
        """A reference controller: ``set_state(mapping)``, ``step(**inputs)`` returning an
        object with the outputs as attributes and ``status``, ``get_state()``."""

    def fixed_loop_samples(self, params: Any, name: str, program: Any) -> Sequence[Sample]:
        """(raw inputs, raw state before the step) of the ``paper-step`` loop, in the formats
        of ``program``."""

    def fixed_model(self, program: Any) -> Any:
        """The bit-exact model of ``program``: ``state``, ``ready``, ``step_raw(inputs)``."""

    def force_per_rad(self, params: Any) -> float:
        """The nominal contact force per radian, K_c b/(2 pi), computed by hand."""
