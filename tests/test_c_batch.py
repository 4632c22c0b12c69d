"""The batch C loop (firmware_sim/c_batch.py) against the scalar C loop (CLoop.run): built
with the scalar libm it is the scalar loop bit for bit (the struct-of-arrays arithmetic is the
same); with the vector math library (libmvec) within 1e-6 N and with the same status bits,
on random plants, seeds and every study scenario (surface terms, stiffness change, Karnopp
friction, another sample time, delay and torque quantum)."""
import numpy as np
import pytest

from codegen import controllers
from codegen.params import load_params
from firmware_sim.c_batch import WIDTH, BatchLoop, batch_rhs
from firmware_sim.study import tuning
from firmware_sim.study.runner import loop_for
from firmware_sim.study.suite import SCENARIOS, build, nominal_params

CONTROLLERS = controllers.names()
TOL_N = 1e-6


@pytest.fixture(scope="module")
def base():
    return load_params()


def runs_for(base, trim: int, rng) -> list[dict]:
    """Random plants and seeds on paper-step, then each study scenario of this trim with a
    random seed (its own true plant, disturbances and controller parameters); more runs than
    one block holds and not a multiple of it."""
    out = []
    for _ in range(WIDTH + 5):
        out.append({"scenario": "paper-step", "seed": int(rng.integers(0, 10_000)),
                    "noise_scale": float(rng.uniform(0.5, 2.0)),
                    "delay_samples": int(rng.integers(0, 4)),
                    "encoder_scale": float(rng.uniform(0.5, 4.0)),
                    **{k: float(rng.uniform(0.6, 1.5))
                       for k in ("inertia", "damping", "stiffness", "friction")}})
    for sc in SCENARIOS:
        if sc.trim != trim:
            continue
        nominal = nominal_params(sc, base)
        seed = int(rng.integers(0, 10_000))
        ctrl = tuning.cell_params(nominal, float(rng.choice([10.0, 40.0])),
                                  float(rng.uniform(0.5, 3.0)))
        out.append({"scenario": build(sc, nominal, seed), "seed": seed,
                    "controller_params": ctrl})
    return out


def compare(base, vector: bool):
    """Per trim and controller: (largest |F_batch - F_scalar|, largest torque difference,
    status bits equal)."""
    rng = np.random.default_rng(2026)
    out = {}
    for trim in (0, 1):
        loop = loop_for(base, trim)
        batch = BatchLoop(loop, vector=vector)
        runs = runs_for(base, trim, rng)
        for c in CONTROLLERS:
            got = batch.run(c, runs, substeps=10)
            df = du = 0.0
            same = True
            for kw, b in zip(runs, got):
                s = loop.run(controller=c, substeps=10, **kw)
                assert len(s["force"]) == len(b["force"])
                df = max(df, float(np.max(np.abs(s["force"] - b["force"]))))
                du = max(du, float(np.max(np.abs(s["torque"] - b["torque"]))))
                same &= bool(np.array_equal(s["status"], b["status"]))
            out[(trim, c)] = (df, du, same, batch.simd)
    return out


def test_scalar_libm_batch_is_the_scalar_loop_bit_for_bit(base):
    for key, (df, du, same, simd) in compare(base, vector=False).items():
        assert not simd
        assert df == 0.0 and du == 0.0 and same, key


def test_vector_batch_within_tolerance_of_the_scalar_loop(base):
    """The vector mode (libmvec) on these runs: within 1e-6 N, the same status bits. Not a
    bound for every run (c_batch's note: a last-bit difference can grow in the closed loop
    with the trim); what robustness and the study run is the exact mode above."""
    res = compare(base, vector=True)
    if not any(simd for *_, simd in res.values()):
        pytest.skip("no vector math library here (libmvec): the scalar-libm test covers it")
    for key, (df, du, same, _) in res.items():
        assert df <= TOL_N and same, (key, df)


def test_robustness_and_the_study_run_the_exact_batch_loop(base, monkeypatch):
    """Both sweeps take their batch loop from batch_for without vector math: their JSON is
    the scalar loop's bit for bit."""
    import firmware_sim.c_batch as cb
    from firmware_sim import robustness as rb
    from firmware_sim.robustness import run as rb_run
    from firmware_sim.study import runner

    modes = []
    real = cb.batch_for

    def spy(loop, vector=False):
        modes.append(vector)
        return real(loop, vector)

    monkeypatch.setattr(rb_run, "batch_for", spy)
    monkeypatch.setattr(runner, "batch_for", spy)
    rb.run_robustness(base, 0, plants=[{}], controllers=["pid"], progress=False,
                      loop=loop_for(base, 1))
    sc = SCENARIOS[0]
    job = runner.Job(0, base, (sc,), 20.0, "pid", "pid", False, (0,))
    runner.run_job(job)
    assert modes and not any(modes)


def test_variants_drop_the_friction_law_no_lane_uses():
    """One switch (the friction law); a block of smooth-friction lanes computes tanh and no
    exp, a Karnopp block exp and no tanh, a mixed block both; sin (ripple) always; the lane
    loops call nothing else (Max, Min, sign are selects)."""
    rhs = batch_rhs()
    assert rhs["switches"] == ["p->karnopp < 0.5"]
    funcs = {v["index"]: sorted(s["func"] for s in v["stages"] if "call" in s)
             for v in rhs["variants"]}
    assert funcs == {0: ["sin", "tanh"], 1: ["exp", "sin"], 2: ["exp", "sin", "tanh"]}
    for v in rhs["variants"]:
        code = " ".join(e for s in v["stages"] if "defs" in s for _, e in s["defs"])
        for name in ("tanh(", "exp(", "sin(", "fmax(", "fmin(", "pp->"):
            assert name not in code, (v["index"], name)


def test_blocks_of_one_friction_law_are_the_scalar_loop(base):
    """Blocks whose lanes all take one friction law (the variants 0 and 1) and a mixed one,
    bit for bit with the scalar libm; a last block of one lane."""
    loop = loop_for(base, 0)
    batch = BatchLoop(loop, vector=False)
    karnopp = [sc for sc in SCENARIOS if sc.name == "guide-friction"][0]
    nominal = nominal_params(karnopp, base)
    runs = [{"scenario": build(karnopp, nominal, s), "seed": s} for s in range(WIDTH)]
    runs += [{"scenario": "paper-step", "seed": s} for s in range(WIDTH + 1)]
    runs.insert(WIDTH + 3, runs[0])  # the second block mixed
    for kw, b in zip(runs, batch.run("smc", runs)):
        s = loop.run(controller="smc", **kw)
        assert np.array_equal(s["force"], b["force"]) and np.array_equal(s["torque"], b["torque"])


def test_bad_runs_are_refused(base):
    loop = loop_for(base, 0)
    batch = BatchLoop(loop, vector=False)
    with pytest.raises(ValueError, match="delay_samples"):
        batch.run("pid", [{"scenario": "paper-step"}, {"scenario": "paper-step",
                                                        "delay_samples": 65}])
    with pytest.raises(ValueError, match="encoder_scale"):
        batch.run("pid", [{"scenario": "paper-step", "encoder_scale": -1.0}])
    assert batch.run("pid", []) == []


def test_without_vector_math_a_clear_note_and_the_scalar_libm(monkeypatch, capsys):
    import firmware_sim.c_batch as cb

    monkeypatch.setattr(cb, "_links", lambda flags, libs: False)
    monkeypatch.setattr(cb, "_NOTED", set())
    flags, libs, simd = cb.batch_build_options()
    assert not simd and libs == ("m",) and "mvec" not in libs
    err = capsys.readouterr().err
    assert "libmvec" in err and "scalar libm" in err
