"""The batch C loop (firmware_sim/c_batch.py) against the scalar C loop (CLoop.run): its
vectorised lanes are the scalar loop bit for bit (the same arithmetic, the same elementary
functions, templates/c_loop/elem.c.j2), forces, torques and status bits, on random plants,
seeds and every study scenario (surface terms, stiffness change, Karnopp friction, another
sample time, delay and torque quantum)."""
import numpy as np
import pytest

from codegen import controllers
from codegen.params import load_params
from firmware_sim.c_batch import WIDTH, BatchLoop, batch_rhs
from firmware_sim.study import tuning
from firmware_sim.study.runner import loop_for
from firmware_sim.study.suite import SCENARIOS, build, nominal_params

CONTROLLERS = controllers.names()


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


def compare(base):
    """Per trim and controller: (largest |F_batch - F_scalar|, largest torque difference,
    status bits equal)."""
    rng = np.random.default_rng(2026)
    out = {}
    for trim in (0, 1):
        loop = loop_for(base, trim)
        batch = BatchLoop(loop)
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
            out[(trim, c)] = (df, du, same)
    return out


def test_batch_is_the_scalar_loop_bit_for_bit(base):
    for key, (df, du, same) in compare(base).items():
        assert df == 0.0 and du == 0.0 and same, key


def test_the_batch_lanes_are_vectorised(base, tmp_path):
    """The point of the batch loop: GCC vectorises every lane loop (``#pragma omp simd``), the
    elementary functions' included (a call left in one would keep it scalar), with flags that
    change no value."""
    import shutil
    import subprocess

    from firmware_sim.c_batch import BATCH_TEMPLATES, batch_cflags, batch_context
    from firmware_sim.c_loop import loop_sources_of
    from firmware_sim.cbuild import cached_drop

    flags = batch_cflags()
    assert "-ffp-contract=off" in flags and not any("fast-math" in f for f in flags)
    if shutil.which("gcc") is None:
        pytest.skip("no gcc")
    loop = loop_for(base, 0)
    src, cdef = loop_sources_of(BATCH_TEMPLATES, batch_context(
        loop.numeric, list(loop.param_fields), loop.param_fields))
    (tmp_path / "batch.c").write_text(src)
    (tmp_path / "batch.h").write_text(cdef)
    drop = cached_drop(loop.params, loop.numeric, list(loop.param_fields))
    r = subprocess.run(["gcc", *flags, "-fopt-info-vec-optimized", "-c", "batch.c", "-I", str(drop),
                        "-o", "batch.o"], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    done = {int(m.split(":")[1]) for m in r.stderr.splitlines() if "loop vectorized" in m}
    # GCC names a line of the loop (its header or body): each pragma's loop is the code up to
    # the next pragma or the end of the function
    lines = src.splitlines()
    pragmas = [i + 1 for i, ln in enumerate(lines) if ln.strip() == "#pragma omp simd"]
    ends = pragmas[1:] + [len(lines) + 1]
    ends = [min(e, next((i + 1 for i in range(p, len(lines)) if lines[i].startswith("}")),
                        e)) for p, e in zip(pragmas, ends)]
    assert len(pragmas) > 20
    assert [p for p, e in zip(pragmas, ends) if not any(p < n < e for n in done)] == []


def test_robustness_and_the_study_run_the_batch_loop(base, monkeypatch):
    """Both sweeps take their batch loop from batch_for: their JSON is the scalar loop's bit
    for bit."""
    import firmware_sim.c_batch as cb
    from firmware_sim import robustness as rb
    from firmware_sim.robustness import run as rb_run
    from firmware_sim.study import runner

    used = []
    real = cb.batch_for

    def spy(loop):
        used.append(loop)
        return real(loop)

    monkeypatch.setattr(rb_run, "batch_for", spy)
    monkeypatch.setattr(runner, "batch_for", spy)
    rb.run_robustness(base, 0, plants=[{}], controllers=["pid"], progress=False,
                      loop=loop_for(base, 1))
    sc = SCENARIOS[0]
    job = runner.Job(0, base, (sc,), 20.0, "pid", "pid", False, (0,))
    runner.run_job(job)
    assert len(used) >= 2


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
        # sin (ripple) goes through the vectorised core and libm's beyond its range
        assert all(s["fixup"] == (s.get("func") in ("sin", "cos")) for s in v["stages"])


def test_blocks_of_one_friction_law_are_the_scalar_loop(base):
    """Blocks whose lanes all take one friction law (the variants 0 and 1) and a mixed one,
    bit for bit; a last block of one lane."""
    loop = loop_for(base, 0)
    batch = BatchLoop(loop)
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
    batch = BatchLoop(loop)
    with pytest.raises(ValueError, match="delay_samples"):
        batch.run("pid", [{"scenario": "paper-step"}, {"scenario": "paper-step",
                                                        "delay_samples": 65}])
    with pytest.raises(ValueError, match="encoder_scale"):
        batch.run("pid", [{"scenario": "paper-step", "encoder_scale": -1.0}])
    assert batch.run("pid", []) == []


def test_the_sample_level_lane_loops_are_the_scalar_loop(base):
    """The per-sample lane loops (contact force, encoder and speed estimate, the drive's
    command): a block mixing a torque quantum, a current loop without lag (the torque follows
    the command at once), a surface term, a 0.3 N noise and another encoder scale, with a
    last block of padding lanes; forces, torques and status bits bit for bit."""
    from dataclasses import replace

    from firmware_sim.scenarios import build_scenario

    loop = loop_for(base, 1)
    batch = BatchLoop(loop)
    sc = build_scenario("paper-step", loop.params)
    lagless = replace(sc, plant=replace(sc.plant, current_loop_tau_s=0.0))
    quantised = replace(sc, torque_quantum_nm=16.0 / 4096)
    both = replace(lagless, torque_quantum_nm=16.0 / 4096, command_delay_samples=2)
    wavy = replace(sc, disturbances=replace(sc.disturbances, waviness_amplitude_m=2e-6,
                                            feed_speed_m_s=0.2))
    kinds = [sc, lagless, quantised, both, wavy]
    runs = [{"scenario": kinds[i % len(kinds)], "seed": i, "encoder_scale": 1.0 + 0.5 * (i % 3),
             "noise_scale": 1.0 + (i % 2)} for i in range(WIDTH + 3)]
    for c in ("pid", "asmc_dob"):
        for kw, b in zip(runs, batch.run(c, runs)):
            s = loop.run(controller=c, **kw)
            assert np.array_equal(s["force"], b["force"]), (c, kw)
            assert np.array_equal(s["torque"], b["torque"]), (c, kw)
            assert np.array_equal(s["status"], b["status"]), (c, kw)
