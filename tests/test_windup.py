"""No windup plateau and an adaptive gain that recovers (issue 12, part 5), in the reference, the
float C and the fixed-point model alike; the paper's law (35) stays available (leakage 0)."""
import numpy as np
import pytest

from codegen import controllers
from codegen.params import load_params
from firmware_sim import drops
from firmware_sim.cbuild import c_controllers
from firmware_sim.closed_loop import simulate
from firmware_sim.fixed_model import FixedModel

RAW_STEP = "controller.prefilter_bandwidth_rad_s=1000"  # a raw 300 N set-point jump
PAPER_LAW = ["trim.enabled=0", "asmc_dob.gain_leakage_per_s=0",
             "asmc_dob.integral_band_rad_s=1e6", "smc.integral_band_rad_s=1e6"]
# (22) and (35) as printed: no trim, no band, no leakage
# The case, the paper's law without the load-cell trim, and the default drop's, with it
# (the trim integrates the force error less the angle loop's tracking error, so the approach
# does not wind it up; see docs/controllers.md).
LAWS = {"without the trim": ["trim.enabled=0"], "with the trim": ["trim.enabled=1"]}


def _ss_max_error(tr) -> float:
    """The paper's "control error": the largest |F* - F| in the steady window."""
    w = tr.t >= tr.settle_start_s
    return float(np.max(np.abs(tr.force_step_n - tr.force[w])))


def _impls(params, name):
    yield "reference", None
    yield "float32 C", c_controllers(params, "float32", (name,))
    yield "fixed", lambda n, p: FixedModel(drops.program(p, n, "fixed"))


@pytest.mark.parametrize("law", sorted(LAWS))
@pytest.mark.parametrize("name", controllers.names())
def test_raw_step_ends_without_a_plateau(name, law):
    prefiltered = _ss_max_error(simulate(load_params(overrides=LAWS[law]), "paper-step", name))
    raw = load_params(overrides=[RAW_STEP, *LAWS[law]])
    for impl, make in _impls(raw, name):
        err = _ss_max_error(simulate(raw, "paper-step", name, make=make))
        assert err < 0.2, (impl, err)
        assert err < 2.0 * prefiltered, (impl, err, prefiltered)


@pytest.mark.parametrize("name", ["smc", "asmc_dob"])
def test_the_paper_law_has_the_plateau(name):
    """Without the band (and the leakage) the integral winds up during the approach and the
    reaching phase holds an offset of about (k - |T_d|) / (A lambda^2): the fix is what
    removes it."""
    err = _ss_max_error(simulate(load_params(overrides=[RAW_STEP, *PAPER_LAW]), "paper-step", name))
    assert err > 0.5


def _set_point_changes(tr) -> list[int]:
    """First sample of every set-point change of a layup (a ramp counts once)."""
    idx = np.where(np.abs(np.diff(tr.force_ref)) > 1e-9)[0] + 1
    events: list[int] = []
    for i in idx:
        if not events or i - events[-1] > 5:
            events.append(int(i))
    return events


RECOVERY_S = 0.4  # stated in codegen/default_params.toml (asmc_dob.gain_leakage_per_s)


@pytest.mark.parametrize("impl", ["reference", "float32 C", "fixed"])
def test_adaptive_gain_recovers_after_each_ply_change(impl):
    params = load_params(overrides=["trim.enabled=1"])
    make = dict(_impls(params, "asmc_dob"))[impl]
    tr = simulate(params, "layup", "asmc_dob", make=make)
    ts = tr.t[1] - tr.t[0]
    ply = int(round(params["layup_run.ply_duration_s"] / ts))
    events = _set_point_changes(tr)[1:]  # the first is the start from rest
    assert len(events) == params["layup.plies"] - 1
    for i0 in events:
        before = tr.k[i0 - 1]
        window = tr.k[i0:i0 + ply]
        assert window.max() > before + 0.2  # the ply change did drive k up
        above = np.where(window > before + 0.05)[0]
        assert (above[-1] + 1) * ts < RECOVERY_S, (tr.t[i0], before, (above[-1] + 1) * ts)


def test_layup_chattering_below_smc_and_the_paper_law_stays_up():
    params = load_params(overrides=["trim.enabled=1"])

    def tv(tr):
        return float(np.sum(np.abs(np.diff(tr.torque))) / (tr.t[-1] - tr.t[0]))

    asmc, smc = (simulate(params, "layup", n) for n in ("asmc_dob", "smc"))
    assert tv(asmc) < 0.6 * tv(smc)
    paper = simulate(load_params(overrides=["trim.enabled=1", "asmc_dob.gain_leakage_per_s=0"]),
                     "layup", "asmc_dob")
    k_max = params["asmc_dob.gain_max_nm"]
    assert paper.k[-1] > 0.9 * k_max  # law (35): k does not come back down
    assert tv(paper) > tv(smc)  # and chatters more than SMC
