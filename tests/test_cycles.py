"""The cycle model (firmware_sim/cycles.py) on short instruction sequences whose cycle counts the
ARM Technical Reference Manuals give: assembled with arm-none-eabi-as, linked like the drops,
run on Unicorn through the emulator's own hook, each sequence timed from its first instruction
to its end label. Where the manual gives a range (P, long multiplies, divides) the test holds
the model's stated choice and its bounds."""
import subprocess
from pathlib import Path

import pytest

from firmware_sim import cycles
from firmware_sim.pil import LINKER_SCRIPT, RAM, TARGETS, CrossBuild, Emulator, toolchain

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.skipif(toolchain() is None,
                                reason="arm-none-eabi-gcc not installed (CI installs it)")
DATA = RAM + 0x8000  # scratch words the sequences load from and store to

# Each sequence is a function SEQ; the timing runs from SEQ up to SEQ_end.
COMMON = {
    # TRM 3.3.2 (M3 and M4 alike), "normally three / four cycles total"
    "ls_ldr_ldr": "ldr r0, [r1]\n ldr r1, [r2]",
    "ls_ldr_str_imm": "ldr r0, [r1, r2]\n str r0, [r3, #20]",
    "ls_ldr_str_reg": "ldr r0, [r1, r2]\n str r1, [r3, r2]",
    "ls_ldr3": "ldr r0, [r1, r0]\n ldr r1, [r2]\n ldr r2, [r3, #4]",
    "ls_dependent": "ldr r0, [r1]\n ldr r2, [r0]",  # the second addresses with the first's result
    "agu_stall": "adds r1, #4\n ldr r0, [r1]",
    "str_imm": "str r0, [r1, #4]",
    "str_reg": "str r0, [r1, r2]",
    "str_then_ldr": "str r0, [r1]\n ldr r2, [r1, #4]",
    "ldrd": "ldrd r0, r3, [r1]",
    "adds_loop": "movs r0, #4\n1: subs r0, #1\n bne 1b",
    "branch_cond": "cmp r0, #0\n bne 1f\n nop\n1: nop",
    "branch_wide_target": "b 2f\n nop\n .balign 4\n nop\n2: add.w r0, r0, #1",
    "pop_pc": "adr r5, 1f\n adds r5, #1\n push {r4, r5}\n pop {r4, pc}\n .balign 4\n1: nop",
    "ldr_pc": "adr r0, 1f\n adds r0, #1\n str r0, [r1]\n ldr pc, [r1]\n .balign 4\n1: nop",
    "tbb": "movs r0, #0\n nop\n tbb [pc, r0]\n.Ltab: .byte 1, 0\n nop",
    "bx": "adr r0, 1f\n adds r0, #1\n bx r0\n .balign 4\n1: nop",
    "bl": "bl 1f\n .balign 4\n1: nop",
    "ite": "cmp r0, #1\n ite eq\n moveq r1, #5\n movne r1, #6",
    "itt_load": "cmp r0, #1\n itt eq\n ldreq r2, [r1]\n addeq r2, #1",
    "mul": "muls r0, r1, r0",
    "mla": "mla r0, r1, r2, r3",
    "umull": "umull r0, r1, r2, r3",
    "smull": "smull r0, r1, r2, r3",
    "umlal": "umlal r0, r1, r2, r3",
    "smlal": "smlal r0, r1, r2, r3",
    "sdiv": "sdiv r0, r1, r2",
    "udiv": "udiv r0, r1, r2",
    "flash": "ldr r0, 1f\n b 2f\n .balign 4\n1: .word 0x12345678\n2: nop",
    # a conditional load from flash in an IT block, then an instruction after the block
    "it_flash": "adr r1, 1f\n cmp r0, #1\n itt eq\n ldreq r2, [r1]\n addeq r2, #1\n"
                " adds r3, r2, #0\n b 2f\n .balign 4\n1: .word 41\n2: nop",
}
M0P = {
    "adds_loop": COMMON["adds_loop"],
    "branch_cond": COMMON["branch_cond"],
    "ldr_ldr": "ldr r0, [r1]\n ldr r1, [r2]",
    "str_str": "str r0, [r1]\n str r0, [r1, #4]",
    "mul": COMMON["mul"],
    "push_pop": "adr r5, 1f\n adds r5, #1\n push {r4, r5}\n pop {r4, pc}\n .balign 4\n1: nop",
    "bl": "bl 1f\n .balign 4\n1: nop",
    "bx": "adr r0, 1f\n adds r0, #1\n bx r0\n .balign 4\n1: nop",
    "ldm_stm": "stm r1!, {r0, r2, r3}\n subs r1, #12\n ldm r1!, {r0, r2, r3}",
    "flash": COMMON["flash"],
}
FPU = {
    "vdiv": "vdiv.f32 s0, s1, s2",
    "vsqrt": "vsqrt.f32 s0, s1",
    "vadd_vmul": "vadd.f32 s0, s1, s2\n vmul.f32 s3, s0, s1",
    "vmla": "vmla.f32 s0, s1, s2",
    "vldr": "vldr s0, [r1]",
    "vldr_d": "vldr d0, [r1]",
    "vstr": "vstr s0, [r1, #4]",
    "vldr_vldr": "vldr s0, [r1]\n vldr s1, [r1, #4]\n vstr s1, [r1, #8]",
    "ldr_vldr": "ldr r0, [r1]\n vldr s0, [r0]",
    "vmov_core": "vmov r0, s0\n vmov s1, r0",
    "vmov_core2": "vmov r0, r1, d0",
    "vmov_fp": "vmov.f32 s0, s1\n vmov.f32 s2, #1.0",
    "vpush_vpop": "vpush {s16-s19}\n vpop {d8-d9}",
}


def _source(seqs, cpu_directives):
    out = [".syntax unified", ".thumb", *cpu_directives, ".text"]
    for name, body in seqs.items():
        out += [".balign 4", f".global {name}", f".type {name}, %function", ".thumb_func",
                f"{name}:", f" {body}", f".global {name}_end", f".type {name}_end, %function",
                ".thumb_func", f"{name}_end:", " bx lr", ".ltorg"]
    return "\n".join(out) + "\n"


def _build(tmp, target, seqs, directives):
    gcc = toolchain()
    t = TARGETS[target]
    src = tmp / "seq.s"
    src.write_text(_source(seqs, directives))
    obj, elf, script = tmp / "seq.o", tmp / "seq.elf", tmp / "link.ld"
    script.write_text(LINKER_SCRIPT)
    subprocess.run([gcc, *t.cflags, "-c", str(src), "-o", str(obj)], check=True,
                   capture_output=True, text=True)
    subprocess.run([gcc, *t.cflags, "-nostdlib", "-nostartfiles", "-T", str(script), str(obj),
                    "-o", str(elf)], check=True, capture_output=True, text=True)
    return Emulator(CrossBuild(t, "-", elf, {src.name: obj}, {}, {}))


@pytest.fixture(scope="module")
def emus(tmp_path_factory):
    out = {}
    for target, seqs, directives in (
            ("cortex-m0plus", M0P, []),
            ("cortex-m3", COMMON, []),
            ("cortex-m4f", {**COMMON, **FPU}, [])):
        out[target] = _build(tmp_path_factory.mktemp(target), target, seqs, directives)
    return out


def run(emu, name, *args):
    """(cycles at 0 wait states, the CycleCount, instructions hooked) of sequence ``name``."""
    _, n, _ = emu.call(name, *args, count=True, until=emu.address(f"{name}_end") & ~1)
    return emu.cycles.at(0), emu.cycles, n


V7M = ("cortex-m3", "cortex-m4f")


# -- Cortex-M3 and M4: Table 3-1 and 3.3.2 Load/store timings -----------------------------
@pytest.mark.parametrize("core", V7M)
def test_load_store_pipelining_examples_of_the_trm(emus, core):
    """'LDR R0,[R1]; LDR R1,[R2] - normally three cycles total', and the others of 3.3.2."""
    e = emus[core]
    assert run(e, "ls_ldr_ldr", 0, DATA, DATA + 4)[0] == 3
    assert run(e, "ls_ldr_str_imm", 0, DATA, 0, DATA + 8)[0] == 3
    assert run(e, "ls_ldr_str_reg", 0, DATA, 4, DATA + 8)[0] == 3
    assert run(e, "ls_ldr3", 0, DATA, DATA + 4, DATA + 8)[0] == 4


@pytest.mark.parametrize("core", V7M)
def test_loads_and_stores_that_do_not_pipeline(emus, core):
    e = emus[core]
    e.write(DATA, (DATA + 16).to_bytes(4, "little"))
    assert run(e, "ls_dependent", 0, DATA)[0] == 4  # the address is the first load's result
    assert run(e, "agu_stall", 0, DATA)[0] == 1 + 2 + 1  # address from the ADDS just before
    assert run(e, "str_imm", 0, DATA)[0] == 1  # "STR Rx,[Ry,#imm] is always one cycle"
    assert run(e, "str_reg", 0, DATA, 4)[0] == 2
    assert run(e, "str_then_ldr", 0, DATA)[0] == 1 + 2  # nothing pipelined after a store
    assert run(e, "ldrd", 0, DATA)[0] == 3  # 1 + N


@pytest.mark.parametrize("core", V7M)
def test_branches_pay_the_pipeline_refill(emus, core):
    e = emus[core]
    total, c, n = run(e, "adds_loop")
    assert (total, n) == (1 + 4 * 1 + 3 * (1 + 1) + 1, 9)  # MOVS, 4 SUBS, BNE taken 3x (P = 1)
    _, untaken, _ = run(e, "branch_cond", 0)  # r0 = 0: BNE falls through
    _, taken, _ = run(e, "branch_cond", 1)
    assert untaken.by_class["branch"] == 1 and taken.by_class["branch"] == 2
    # a 32-bit target at a halfword address needs a second fetch: P = 2
    assert run(e, "branch_wide_target")[1].by_class["branch"] == 3
    assert run(e, "bl")[1].by_class["bl"] == 2  # 1 + P
    assert run(e, "bx")[1].by_class["branch_reg"] == 3  # 1 + P, P = 2 for a register target


@pytest.mark.parametrize("core", V7M)
def test_loads_to_pc(emus, core):
    """LDR PC: 'two cycles for the load, and three cycles for the pipeline reload' (5); POP
    with PC 1 + N + P; TBB: 'two for the load, one for the add, three for the reload' (6)."""
    e = emus[core]
    assert run(e, "ldr_pc", 0, DATA)[1].by_class["load_pc"] == 5
    assert run(e, "pop_pc")[1].by_class["load_pc"] == 1 + 2 + 3
    assert run(e, "tbb")[1].by_class["tbb"] == 6


@pytest.mark.parametrize("core", V7M)
def test_skipped_it_slots_take_a_cycle(emus, core):
    """Unicorn does not hook an IT slot whose condition fails; the model charges it 1."""
    e = emus[core]
    for r0 in (1, 0):
        total, c, n = run(e, "ite", r0)
        assert (total, c.skipped, n) == (4, 1, 3), r0  # CMP, IT, the slot run, the slot skipped
        assert e.uc.reg_read(e.A.UC_ARM_REG_R1) == (5 if r0 == 1 else 6)
    e.write(DATA, (7).to_bytes(4, "little"))
    assert run(e, "itt_load", 1, DATA)[0] == 1 + 1 + 2 + 1
    total, c, n = run(e, "itt_load", 0, DATA)
    assert (total, c.skipped, n) == (1 + 1 + 1 + 1, 2, 2)  # a skipped LDR costs 1, not 2


def test_m3_multiply_timing(emus):
    e = emus["cortex-m3"]
    assert run(e, "mul", 3, 5)[0] == 1
    assert run(e, "mla", 0, 3, 5, 7)[0] == 2
    small, big = (0, 0, 3, 5), (0, 0, 0x12345678, 0x9ABCDEF0)
    assert run(e, "umull", *small)[0] == 3  # the TRM's 3-5: early termination below 64K
    assert run(e, "umull", 0, 0, 3, 0x9ABCDEF0)[0] == 4
    assert run(e, "umull", *big)[0] == 5
    assert run(e, "smull", 0, 0, -3, -65535)[0] == 3  # |value| < 2^16
    assert run(e, "smull", 0, 0, -65536, 0x7FFFFFFF)[0] == 5
    assert run(e, "umlal", *small)[0] == 4  # the TRM's 4-7
    assert run(e, "smlal", *big)[0] == 7  # signed MLAL one cycle longer


def test_m4_multiplies_are_single_cycle(emus):
    e = emus["cortex-m4f"]
    for seq in ("mul", "mla", "umull", "smull", "umlal", "smlal"):
        assert run(e, seq, 0, 0x12345678, 0x9ABCDEF0, 7)[0] == 1, seq


@pytest.mark.parametrize("core", V7M)
def test_divide_2_to_12_cycles_by_the_quotient_length(emus, core):
    e = emus[core]
    assert run(e, "sdiv", 0, 5, 7)[0] == 2  # quotient 0: the TRM's lower bound
    assert run(e, "sdiv", 0, 5, 0)[0] == 2  # division by zero (result 0)
    assert run(e, "sdiv", 0, 100, 7)[0] == 2 + 2  # bit lengths 7 and 3: q = 5, ceil(50 / 32)
    assert run(e, "sdiv", 0, 0x7FFFFFFF, 1)[0] == 12  # 31 quotient bits: the upper bound
    assert run(e, "sdiv", 0, -0x7FFFFFFF, -1)[0] == 12
    assert run(e, "udiv", 0, 0xFFFFFFFF, 1)[0] == 12
    assert e.uc.reg_read(e.A.UC_ARM_REG_R0) == 0xFFFFFFFF


def test_m4f_fpu_timings(emus):
    """Table 7-1: VDIV and VSQRT 14, VADD/VMUL 1, VMLA 3, VLDR/VSTR 2 (double 3), VMOV of one
    core register 1, of two 2, VPUSH/VPOP 1 + N (doubles 1 + 2N); single VLDR/VSTR pipeline
    behind a load like LDR/STR."""
    e = emus["cortex-m4f"]
    e.write(DATA, (DATA + 16).to_bytes(4, "little"))
    expect = {"vdiv": 14, "vsqrt": 14, "vadd_vmul": 2, "vmla": 3, "vldr": 2, "vldr_d": 3,
              "vstr": 2, "vldr_vldr": 2 + 1 + 1, "ldr_vldr": 2 + 2, "vmov_core": 2,
              "vmov_core2": 2, "vmov_fp": 2, "vpush_vpop": (1 + 4) + (1 + 4)}
    for seq, want in expect.items():
        assert run(e, seq, 0, DATA)[0] == want, seq


def test_m0plus_timings(emus):
    """Cortex-M0+ Table 3-1: no load/store pipelining, a taken branch 2, BL 3, POP with PC
    3 + N, MULS 1 (the fast multiplier)."""
    e = emus["cortex-m0plus"]
    total, _, n = run(e, "adds_loop")
    assert (total, n) == (1 + 4 + 3 * 2 + 1, 9)
    assert run(e, "branch_cond", 0)[1].by_class["branch"] == 1
    assert run(e, "branch_cond", 1)[1].by_class["branch"] == 2
    assert run(e, "ldr_ldr", 0, DATA, DATA + 4)[0] == 4
    assert run(e, "str_str", 0, DATA)[0] == 4
    assert run(e, "mul", 3, 5)[0] == 1
    c = run(e, "push_pop")[1]
    assert c.by_class["multiple"] == 1 + 2 and c.by_class["load_pc"] == 3 + 1
    assert run(e, "bl")[1].by_class["bl"] == 3
    assert run(e, "bx")[1].by_class["branch_reg"] == 2
    assert run(e, "ldm_stm", 0, DATA)[1].by_class["multiple"] == 2 * (1 + 3)


@pytest.mark.parametrize("core", cycles.CORES)
def test_flash_wait_states(emus, core):
    """A literal load from flash and a taken branch to flash each pay the wait states once."""
    e = emus[core]
    _, c, _ = run(e, "flash")
    assert (c.flash_reads, c.flash_fetches) == (1, 1)
    assert c.at(5) - c.at(0) == 2 * 5
    assert e.uc.reg_read(e.A.UC_ARM_REG_R0) == 0x12345678


@pytest.mark.parametrize("core", V7M)
def test_flash_read_in_an_it_block(emus, core):
    """A load from flash inside an IT block is counted once when its slot executes, not when
    it is skipped, and the code after the block runs (the loads are counted from their
    decode: a Unicorn memory hook loses the IT state in some such blocks, unicorn#2309)."""
    e = emus[core]
    _, c, _ = run(e, "it_flash", 1)
    assert e.uc.reg_read(e.A.UC_ARM_REG_R3) == 42
    assert (c.flash_reads, c.flash_fetches) == (1, 1)
    _, c, _ = run(e, "it_flash", 0)  # the slots skipped: nothing read
    assert c.flash_reads == 0


def test_unknown_instruction_is_refused():
    """An instruction the table has no timing for stops the count instead of guessing, and a
    core is charged only the classes its column has."""
    d = cycles.Decoder()
    with pytest.raises(ValueError, match="no timing for 'svc"):
        d.decode(bytes.fromhex("00df"), 0x100)  # svc #0
    m0p = cycles.CycleCounter("cortex-m0plus", (0, 0x1000), d)
    m3 = cycles.CycleCounter("cortex-m3", (0, 0x1000), d)
    assert {"mull", "div", "it", "vfp"}.isdisjoint(m0p.available)
    assert "vfp" not in m3.available and "dsp" not in m3.available and "mull" in m3.available


def test_the_documented_table_is_the_model():
    """docs/cycle-model.md carries the model's table (``cycles.table_markdown``) verbatim."""
    assert cycles.table_markdown() in (ROOT / "docs" / "cycle-model.md").read_text()
    assert set(cycles.CORES) == set(TARGETS)
