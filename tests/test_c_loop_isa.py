"""The C loops' results do not depend on the host's vector width: the scalar and the batch C
loop built with the host's ISA flags (c_loop.host_isa_flags: AVX-512 where the CPU has it,
else AVX2 and FMA) against the same loops built for another vector width (AVX2 on an AVX-512
host, 128-bit vectors on an AVX2 host), bit for bit, forces, torques and status bits. So the
robustness and study figures of a machine with AVX-512 are those of one without."""
import numpy as np
import pytest

from codegen import controllers
from codegen.params import load_params
from firmware_sim import c_batch, c_loop
from firmware_sim.c_batch import BatchLoop
from firmware_sim.c_loop import AVX2, AVX512, CLoop, host_isa_flags
from firmware_sim.cbuild import HOST_CFLAGS
from firmware_sim.scenarios import SCENARIOS


def _other_width() -> tuple[str, ...]:
    host = host_isa_flags()
    if not host:
        pytest.skip("not an x86-64 CPU with AVX2 and FMA: the C loops are built without "
                    "vector ISA flags, there is no other width to compare")
    return AVX2 if host == AVX512 else (*AVX2, "-mprefer-vector-width=128")


def _runs() -> list[dict]:
    """Every scenario, with perturbed plants, seeds, noise, delay and encoder scale."""
    rng = np.random.default_rng(13)
    return [{"scenario": sc, "seed": int(rng.integers(0, 10_000)),
             "noise_scale": float(rng.uniform(0.5, 2.0)),
             "delay_samples": int(rng.integers(0, 4)),
             "encoder_scale": float(rng.uniform(0.5, 4.0)),
             **{k: float(rng.uniform(0.6, 1.5))
                for k in ("inertia", "damping", "stiffness", "friction")}}
            for sc in SCENARIOS for _ in range(2)]


@pytest.mark.parametrize("numeric", ["float64", "float32"])
def test_the_loops_are_the_same_at_another_vector_width(numeric, monkeypatch):
    other = _other_width()
    params = load_params()
    host = CLoop(params, numeric)
    host_batch = BatchLoop(host)
    flags = lambda: (*HOST_CFLAGS, *other)  # noqa: E731
    monkeypatch.setattr(c_loop, "loop_cflags", flags)
    monkeypatch.setattr(c_batch, "loop_cflags", flags)
    alt = CLoop(params, numeric)
    alt_batch = BatchLoop(alt)
    assert alt_batch.cflags != host_batch.cflags and alt.mod is not host.mod
    runs = _runs()
    compared = 0
    for c in controllers.names():
        for got, want in ((alt_batch.run(c, runs), host_batch.run(c, runs)),
                          ([alt.run(controller=c, **r) for r in runs],
                           [host.run(controller=c, **r) for r in runs])):
            for r, g, w in zip(runs, got, want):
                for k in ("force", "torque", "status"):
                    assert np.array_equal(g[k], w[k], equal_nan=True), (c, r, k)
                    compared += 1
    assert compared == 2 * 3 * len(runs) * len(controllers.names())
