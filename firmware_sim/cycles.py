"""Cycle model of Cortex-M0+, M3 and M4F: what each instruction an emulated step executes costs.

Unicorn executes the instructions but keeps no time. ``CycleCounter`` is called from the
emulator's code hook with every instruction it executes (before it executes), decodes it with
Capstone (once per address) and charges it the cycles of the ARM Technical Reference Manuals,
with the rules the manuals give for what the neighbours, the operands and the branch outcome
change. ``TABLE`` is the timing table per core with the manual's section for each row (it is
what docs/cycle-model.md shows, ``table_markdown``); the code below computes exactly that
table and the rules listed in ``RULES``. Where the manual gives a range, the model's choice is
stated in the row.

Wait states: the counter counts the cycles at zero wait states (``base``) and, apart, the
accesses to flash that pay the flash wait states in the model: the fetch of the target of a
taken branch that lands in flash, and every 32-bit word a load reads from flash (literal
pools, the default parameters in .rodata). Cycles at W wait states are base + W * those. The
simplification: sequential instruction fetches are taken to be hidden by the flash line width
and the prefetch buffer, and no flash cache (ART, a cache controller) is modelled; the figure
at the target's wait states is therefore the upper end, the one at zero wait states the lower
(everything hitting a cache, or the code running from RAM).

Not modelled: result latencies of the FPU (a VMLA result used by the next instruction), bus
contention of literal loads with the fetch unit ("might add a cycle"), IT folding onto a
preceding 16-bit instruction (the IT instruction is charged its 1 cycle), the write buffer
filling up, unaligned accesses (the drops make none).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

# -- the manuals ----------------------------------------------------------------------------
REFERENCES = {
    "M0+ 3.3": "Cortex-M0+ TRM (ARM DDI 0484C) 3.3 Instruction set summary, Table 3-1",
    "M3 3.3.1": "Cortex-M3 TRM (ARM DDI 0337I) 3.3.1 Cortex-M3 instructions, Table 3-1",
    "M3 3.3.2": "Cortex-M3 TRM (ARM DDI 0337I) 3.3.2 Load/store timings",
    "M3 r1p1": "Cortex-M3 TRM r1p1 (ARM DDI 0337E) instruction timing notes: MULL 3-5, MLAL "
               "4-7 cycles, early termination when the inputs are below 64K in magnitude, "
               "signed MLAL one cycle longer than unsigned",
    "M4 3.3.1": "Cortex-M4 TRM (ARM DDI 0439B) 3.3.1 Cortex-M4 instructions, Table 3-1",
    "M4 3.3.2": "Cortex-M4 TRM (ARM DDI 0439B) 3.3.2 Load/store timings",
    "M4 7.2.3": "Cortex-M4 TRM (ARM DDI 0439B) 7.2.3 FPU instruction set, Table 7-1",
    "v7-M A7.3.2": "ARMv7-M Architecture Reference Manual (ARM DDI 0403E) A7.3.2: an "
                   "instruction whose condition fails executes as a NOP",
}
M0P_TRM, M3_TRM, M3_LS, M3_MULL = "M0+ 3.3", "M3 3.3.1", "M3 3.3.2", "M3 r1p1"
M4_TRM, M4_LS, M4_FPU, ARMV7M_ARM = "M4 3.3.1", "M4 3.3.2", "M4 7.2.3", "v7-M A7.3.2"

CORES = ("cortex-m0plus", "cortex-m3", "cortex-m4f")

# Cortex-M0+ multiplier: the TRM gives MULS 1 or 32 cycles, the implementer's choice of the fast
# or the small multiplier. The parts this bench stands for (SAMD21, STM32L0/G0, RP2040, nRF52's
# M0+ peers) have the fast one: 1 cycle.
M0P_MULS_CYCLES = 1


@dataclass(frozen=True)
class Row:
    """One row of the timing table: an instruction class, its cycles per core, the source."""
    cls: str
    instructions: str
    cycles: Mapping[str, str]  # core -> cycles as the model charges them ("-": not on the core)
    source: Mapping[str, str]  # core -> manual section


def _all(text: str) -> dict[str, str]:
    return {c: text for c in CORES}


def _src(m0p: str | None, m3: str | None, m4: str | None) -> dict[str, str]:
    return {k: v for k, v in zip(CORES, (m0p, m3, m4)) if v}


TABLE: tuple[Row, ...] = (
    Row("alu", "data processing: MOV(S/W/T), MVN, ADD(S/W), ADC, ADR, SUB, SBC, RSB, NEG, CMP, "
        "CMN, AND, ORR, ORN, EOR, BIC, TST, TEQ, shifts and rotates, CLZ, SSAT/USAT, "
        "SXT*/UXT*, BFI/BFC/UBFX/SBFX, REV*/RBIT, NOP", _all("1"),
        _src(M0P_TRM, M3_TRM, M4_TRM)),
    Row("mul", "MUL(S)", {"cortex-m0plus": f"{M0P_MULS_CYCLES} (fast multiplier; 32 with the small "
                          "one)", "cortex-m3": "1", "cortex-m4f": "1"},
        _src(M0P_TRM, M3_TRM, M4_TRM)),
    Row("mla", "MLA, MLS", {"cortex-m0plus": "-", "cortex-m3": "2", "cortex-m4f": "1"},
        _src(None, M3_TRM, M4_TRM)),
    Row("mull", "UMULL, SMULL", {"cortex-m0plus": "-", "cortex-m3": "3 + one per source operand "
                                 "of magnitude >= 2^16 (3-5)", "cortex-m4f": "1"},
        _src(None, M3_MULL, M4_TRM)),
    Row("mlal", "UMLAL, SMLAL", {"cortex-m0plus": "-", "cortex-m3": "as MULL + 1 (UMLAL, 4-6) or "
                                 "+ 2 (SMLAL, 5-7)", "cortex-m4f": "1"},
        _src(None, M3_MULL, M4_TRM)),
    Row("dsp", "M4 DSP multiplies and SIMD: SMULxy, SMLAxy, SMULWx, SMLAWx, SMMUL, SMMLA, SMLAD, "
        "SMUAD, SMLALxy, QADD/QSUB, SADD16..., UMAAL", {"cortex-m0plus": "-", "cortex-m3": "-",
                                                       "cortex-m4f": "1"},
        _src(None, None, M4_TRM)),
    Row("div", "SDIV, UDIV", {"cortex-m0plus": "-", "cortex-m3": "2 + ceil(10 q / 32) (2-12); "
                              "q = bit length of the dividend - bit length of the divisor + 1 "
                              "(magnitudes), 0 when the dividend is smaller or the divisor 0",
                              "cortex-m4f": "2 + ceil(10 q / 32) (2-12)"},
        _src(None, M3_TRM, M4_TRM)),
    Row("load", "LDR, LDRB, LDRH, LDRSB, LDRSH (one register, any addressing mode)",
        {"cortex-m0plus": "2", "cortex-m3": "2; 1 right after a single load whose result it does "
         "not address with", "cortex-m4f": "2; 1 right after a single load whose result it does "
         "not address with"}, _src(M0P_TRM, M3_LS, M4_LS)),
    Row("store", "STR, STRB, STRH (one register)",
        {"cortex-m0plus": "2", "cortex-m3": "1 with an immediate offset; 2 with a register offset, "
         "1 right after a single load", "cortex-m4f": "1 with an immediate offset; 2 with a "
         "register offset, 1 right after a single load"}, _src(M0P_TRM, M3_LS, M4_LS)),
    Row("agu", "any load or store whose address register the instruction just before (data "
        "processing) wrote", {"cortex-m0plus": "+0", "cortex-m3": "+1", "cortex-m4f": "+1"},
        _src(None, M3_LS, M4_LS)),
    Row("ldrd", "LDRD, STRD", {"cortex-m0plus": "-", "cortex-m3": "3 (1 + N, N = 2), never "
                               "pipelined", "cortex-m4f": "3 (1 + N, N = 2), never pipelined"},
        _src(None, M3_LS, M4_LS)),
    Row("multiple", "LDM, STM, PUSH, POP (N registers)", _all("1 + N"),
        _src(M0P_TRM, M3_TRM, M4_TRM)),
    Row("load_pc", "POP/LDM with PC, LDR PC (N registers, PC included)",
        {"cortex-m0plus": "2 + N (POP {..., PC}: 3 + the low registers)",
         "cortex-m3": "1 + N + 3 (LDR PC: 2 + 3)", "cortex-m4f": "1 + N + 3 (LDR PC: 2 + 3)"},
        _src(M0P_TRM, M3_LS, M4_LS)),
    Row("branch", "B, B<c>, CBZ, CBNZ (immediate target)",
        {"cortex-m0plus": "1 untaken, 2 taken", "cortex-m3": "1 untaken, 1 + P taken; P = 1, "
         "2 if the target is a 32-bit instruction at a halfword address",
         "cortex-m4f": "1 untaken, 1 + P taken; P = 1, 2 if the target is a 32-bit instruction "
         "at a halfword address"}, _src(M0P_TRM, M3_TRM, M4_TRM)),
    Row("bl", "BL", {"cortex-m0plus": "3", "cortex-m3": "1 + P (P as for B)",
                     "cortex-m4f": "1 + P (P as for B)"}, _src(M0P_TRM, M3_TRM, M4_TRM)),
    Row("branch_reg", "BX, BLX, MOV PC, ADD PC (register target)",
        {"cortex-m0plus": "2", "cortex-m3": "1 + P; P = 2, 3 for a 32-bit target at a halfword "
         "address", "cortex-m4f": "1 + P; P = 2, 3 for a 32-bit target at a halfword address"},
        _src(M0P_TRM, M3_TRM, M4_TRM)),
    Row("tbb", "TBB, TBH", {"cortex-m0plus": "-", "cortex-m3": "6 (load 2, add 1, refill 3)",
                            "cortex-m4f": "6 (load 2, add 1, refill 3)"},
        _src(None, M3_LS, M4_LS)),
    Row("it", "IT", {"cortex-m0plus": "-", "cortex-m3": "1 (folding not modelled)",
                     "cortex-m4f": "1 (folding not modelled)"}, _src(None, M3_TRM, M4_TRM)),
    Row("skipped", "an instruction of an IT block whose condition fails",
        {"cortex-m0plus": "-", "cortex-m3": "1", "cortex-m4f": "1"},
        _src(None, ARMV7M_ARM, ARMV7M_ARM)),
    Row("barrier", "DMB, DSB, ISB", {"cortex-m0plus": "3", "cortex-m3": "1 + B, B taken 1",
                                     "cortex-m4f": "1 + B, B taken 1"},
        _src(M0P_TRM, M3_TRM, M4_TRM)),
    Row("vfp", "VABS, VADD, VSUB, VMUL, VNMUL, VNEG, VCMP(E), VCVT, VMOV (FP register or "
        "immediate), VMRS, VMSR", {"cortex-m0plus": "-", "cortex-m3": "-", "cortex-m4f": "1"},
        _src(None, None, M4_FPU)),
    Row("vmac", "VMLA, VMLS, VNMLA, VNMLS, VFMA, VFMS, VFNMA, VFNMS",
        {"cortex-m0plus": "-", "cortex-m3": "-", "cortex-m4f": "3"}, _src(None, None, M4_FPU)),
    Row("vdiv", "VDIV, VSQRT", {"cortex-m0plus": "-", "cortex-m3": "-", "cortex-m4f": "14"},
        _src(None, None, M4_FPU)),
    Row("vmov_core", "VMOV between core and FP registers",
        {"cortex-m0plus": "-", "cortex-m3": "-", "cortex-m4f": "1 for one core register, 2 for "
         "two (two singles or a double)"}, _src(None, None, M4_FPU)),
    Row("vldr", "VLDR, VSTR", {"cortex-m0plus": "-", "cortex-m3": "-",
                               "cortex-m4f": "2 single, 3 double; a single 1 right after a "
                               "single load, as LDR/STR"}, {"cortex-m4f": M4_FPU + ", " + M4_LS}),
    Row("vmultiple", "VLDM, VSTM, VPUSH, VPOP", {"cortex-m0plus": "-", "cortex-m3": "-",
                                                "cortex-m4f": "1 + N singles, 1 + 2 N doubles"},
        _src(None, None, M4_FPU)),
)

RULES = (
    "Cycles at zero wait states; each taken branch whose target is in flash and each 32-bit "
    "word a load reads from flash add the flash wait states W (sequential fetches hidden by the "
    "flash line and the prefetch buffer, no flash cache).",
    "P, the pipeline refill of the M3/M4 (1-3 in the TRM): 1 for an immediate branch target "
    "(fetched early by the decode stage), 2 for a register target, 3 for a target loaded from "
    "memory (the TRM's LDR PC and TBB figures); one more when the target is a 32-bit "
    "instruction at a halfword address (two fetches), at most 3.",
    "Load/store pipelining (M3/M4): a single load or store right after a single load costs 1 "
    "unless its address uses the register that load wrote; nothing is pipelined after a store, "
    "an LDRD/STRD or an LDM/STM. The M4's single-precision VLDR/VSTR go through the same "
    "load/store unit and pipeline the same way (the model's reading: Table 7-1 gives only their "
    "2 cycles).",
    "Data-dependent timings are taken from the operands at the time the instruction executes "
    "(read from the emulated registers): M3 long multiplies, SDIV/UDIV.",
    "Not modelled: FPU result latencies, fetch contention of literal loads, IT folding, a full "
    "write buffer, unaligned accesses.",
)


def table_markdown() -> str:
    """The timing table as Markdown (docs/cycle-model.md carries exactly this)."""
    lines = ["| class | instructions | Cortex-M0+ | Cortex-M3 | Cortex-M4F | source |",
             "|---|---|---|---|---|---|"]
    for r in TABLE:
        sources = []
        for c in CORES:
            s = r.source.get(c)
            if s and s not in sources:
                sources.append(s)
        lines.append(f"| {r.cls} | {r.instructions} | "
                     + " | ".join(r.cycles[c] for c in CORES) + f" | {', '.join(sources)} |")
    lines += ["", "Sources:", ""]
    lines += [f"- {key}: {text}" for key, text in REFERENCES.items()]
    lines += ["", "Rules:", ""]
    lines += [f"- {rule}" for rule in RULES]
    return "\n".join(lines) + "\n"


# -- decoding -------------------------------------------------------------------------------
def _ids(*names: str) -> frozenset[int]:
    from capstone import arm_const as C

    return frozenset(getattr(C, f"ARM_INS_{n}") for n in names)


def _classes() -> dict[int, str]:
    groups = {
        "alu": ("MOV", "MOVS", "MOVW", "MOVT", "MVN", "ADD", "ADDW", "ADC", "ADR", "SUB", "SUBS",
                "SUBW", "SBC", "RSB", "NEG", "CMP", "CMN", "AND", "ORR", "ORN", "EOR", "BIC",
                "TST", "TEQ", "LSL", "LSR", "ASR", "ROR", "RRX", "CLZ", "SSAT", "USAT", "SSAT16",
                "USAT16", "SXTB", "SXTH", "UXTB", "UXTH", "SXTAB", "SXTAH", "UXTAB", "UXTAH",
                "SXTB16", "UXTB16", "SXTAB16", "UXTAB16", "BFI", "BFC", "UBFX", "SBFX", "REV",
                "REV16", "REVSH", "RBIT", "NOP", "HINT", "SEL", "PKHBT", "PKHTB"),
        "mul": ("MUL",),
        "mla": ("MLA", "MLS"),
        "mull": ("UMULL", "SMULL"),
        "mlal": ("UMLAL", "SMLAL"),
        "dsp": ("SMULBB", "SMULBT", "SMULTB", "SMULTT", "SMULWB", "SMULWT", "SMLABB", "SMLABT",
                "SMLATB", "SMLATT", "SMLAWB", "SMLAWT", "SMMUL", "SMMULR", "SMMLA", "SMMLAR",
                "SMMLS", "SMMLSR", "SMLAD", "SMLADX", "SMLSD", "SMLSDX", "SMUAD", "SMUADX",
                "SMUSD", "SMUSDX", "SMLALBB", "SMLALBT", "SMLALTB", "SMLALTT", "SMLALD",
                "SMLALDX", "SMLSLD", "SMLSLDX", "UMAAL", "QADD", "QSUB", "QDADD", "QDSUB",
                "QADD16", "QADD8", "QSUB16", "QSUB8", "SADD16", "SADD8", "SSUB16", "SSUB8",
                "UADD16", "UADD8", "USUB16", "USUB8", "USAD8", "USADA8"),
        "div": ("SDIV", "UDIV"),
        "load": ("LDR", "LDRB", "LDRH", "LDRSB", "LDRSH", "LDREX", "LDREXB", "LDREXH"),
        "store": ("STR", "STRB", "STRH", "STREX", "STREXB", "STREXH"),
        "ldrd": ("LDRD", "STRD"),
        "multiple": ("LDM", "LDMDB", "STM", "STMDB", "PUSH", "POP"),
        "branch": ("B", "CBZ", "CBNZ"),
        "bl": ("BL",),
        "branch_reg": ("BX", "BLX"),
        "tbb": ("TBB", "TBH"),
        "it": ("IT",),
        "barrier": ("DMB", "DSB", "ISB"),
        "vfp": ("VABS", "VADD", "VSUB", "VMUL", "VNMUL", "VNEG", "VCMP", "VCMPE", "VCVT",
                "VCVTR", "VCVTB", "VCVTT", "VMRS", "VMSR", "FMSTAT", "FCONSTS", "FADDS", "FSUBS",
                "FCMPZS"),
        "vmac": ("VMLA", "VMLS", "VNMLA", "VNMLS", "VFMA", "VFMS", "VFNMA", "VFNMS"),
        "vdiv": ("VDIV", "VSQRT"),
        "vmov": ("VMOV",),  # split below into vfp / vmov_core by its operands
        "vldr": ("VLDR", "VSTR"),
        "vmultiple": ("VLDMIA", "VLDMDB", "VSTMIA", "VSTMDB", "VPUSH", "VPOP"),
    }
    out: dict[int, str] = {}
    for cls, names in groups.items():
        for i in _ids(*names):
            out[i] = cls
    return out


@dataclass(frozen=True)
class Decoded:
    """What the model needs of one instruction, decoded once per address."""
    address: int
    size: int
    text: str
    cls: str
    writes_pc: bool = False
    writes_sp: bool = False
    n_regs: int = 0  # registers transferred (multiple, vmultiple), PC included
    double: bool = False  # VLDR/VSTR/VLDM... of D registers
    single_load: bool = False  # LDR class or VLDR single: the next load/store can pipeline
    imm_offset: bool = False  # a store addressed by base + immediate (or base alone)
    addr_regs: frozenset[int] = frozenset()  # capstone ids of the address registers
    written: frozenset[int] = frozenset()  # capstone ids of the registers it writes
    operands: tuple[int, ...] = ()  # unicorn ids of the source registers a timing depends on
    signed: bool = False
    it_slots: int = 0  # IT: the instructions the block covers (IT, ITT, ITTE, ...: 1-4)
    # a load: the 32-bit words it reads, and its address as (unicorn id of the base register
    # or None for PC, unicorn id of the index or None, index scale and shift, displacement,
    # words below the base: LDMDB/VLDMDB)
    load_words: int = 0
    load_at: tuple = ()


class Decoder:
    """Capstone decode of Thumb instructions into ``Decoded``, cached per address."""

    def __init__(self) -> None:
        import capstone
        from capstone import arm_const as C
        from unicorn import arm_const as U

        self.C = C
        self.md = capstone.Cs(capstone.CS_ARCH_ARM, capstone.CS_MODE_THUMB
                              | capstone.CS_MODE_MCLASS)
        self.md.detail = True
        self.md.syntax = capstone.CS_OPT_SYNTAX_NOREGNAME
        self.classes = _classes()
        self.uc_reg = {getattr(C, f"ARM_REG_R{i}"): getattr(U, f"UC_ARM_REG_R{i}")
                       for i in range(13)}
        self.uc_reg.update({C.ARM_REG_SP: U.UC_ARM_REG_SP, C.ARM_REG_LR: U.UC_ARM_REG_LR})
        self.core_regs = set(self.uc_reg)
        self.cache: dict[int, Decoded] = {}

    def decode(self, code: bytes, address: int) -> Decoded:
        d = self.cache.get(address)
        if d is None:
            d = self.cache[address] = self._decode(code, address)
        return d

    def _decode(self, code: bytes, address: int) -> Decoded:
        C = self.C
        insn = next(self.md.disasm(code, address, 1), None)
        if insn is None:
            raise ValueError(f"cycle model: cannot decode {code.hex()} at {address:#x}")
        text = f"{insn.mnemonic} {insn.op_str}".strip()
        cls = self.classes.get(insn.id)
        if cls is None:
            raise ValueError(f"cycle model: no timing for '{text}' at {address:#x}")
        _, written = insn.regs_access()
        written = frozenset(written)
        regs = [o.reg for o in insn.operands if o.type == C.ARM_OP_REG]
        mems = [o.mem for o in insn.operands if o.type == C.ARM_OP_MEM]
        addr_regs = frozenset(r for m in mems for r in (m.base, m.index) if r)
        writes_pc = C.ARM_REG_PC in written or C.ARM_REG_PC in regs and cls in (
            "multiple", "load")
        kw: dict[str, Any] = {}
        if cls == "vmov":
            cls = "vmov_core" if any(r in self.core_regs for r in regs) else "vfp"
        if cls in ("multiple", "vmultiple"):
            if insn.id in _ids("PUSH", "POP", "VPUSH", "VPOP"):
                addr_regs = frozenset({C.ARM_REG_SP})
                written = written | {C.ARM_REG_SP}  # Capstone leaves SP out for VPUSH/VPOP
                listed = regs
            else:
                addr_regs = frozenset(regs[:1])
                listed = regs[1:]
            kw["n_regs"] = len(listed)
            kw["double"] = any(self.md.reg_name(r).startswith("d") for r in listed)
        if cls == "vldr":
            kw["double"] = self.md.reg_name(regs[0]).startswith("d")
            kw["single_load"] = not kw["double"] and insn.id in _ids("VLDR")
            kw["imm_offset"] = False  # VSTR: the table's 2, not STR's immediate-offset 1
        if cls == "vmov_core":
            kw["n_regs"] = sum(r in self.core_regs for r in regs)
        if cls == "store":
            kw["imm_offset"] = not any(m.index for m in mems)
        if cls in ("mull", "mlal"):
            # UMULL/SMULL/UMLAL/SMLAL RdLo, RdHi, Rn, Rm: the sources are the last two
            kw["operands"] = tuple(self.uc_reg[r] for r in regs[2:4])
            kw["signed"] = insn.id in _ids("SMULL", "SMLAL")
        if cls == "div":
            kw["operands"] = tuple(self.uc_reg[r] for r in regs[-2:])
            kw["signed"] = insn.id in _ids("SDIV")
        if cls == "it":
            kw["it_slots"] = len(insn.mnemonic.split(".")[0]) - 1  # 'itte' covers 3
        if cls in ("alu", "branch_reg") and writes_pc:
            cls = "branch_reg"  # MOV PC / ADD PC
        if cls == "load" and writes_pc:
            cls = "load_pc"
        if cls == "load":
            kw["single_load"] = True
        if cls == "multiple" and writes_pc:
            cls = "load_pc"
        kw.update(self._load(insn, regs, mems))
        return Decoded(address, insn.size, text, cls, writes_pc=writes_pc,
                       writes_sp=C.ARM_REG_SP in written, addr_regs=addr_regs, written=written,
                       **kw)


    def _load(self, insn, regs, mems) -> dict[str, Any]:
        """What a load reads: its words and how to find its address (the emulator counts the
        words it reads from flash, for the wait states, from these at execution)."""
        C = self.C
        name = insn.mnemonic.split(".")[0].upper()
        if not name.startswith(("LDR", "LDM", "POP", "TB", "VLDR", "VLDM", "VPOP")):
            return {}
        if name.startswith(("LDM", "POP", "VLDM", "VPOP")):
            dbl = any(self.md.reg_name(r).startswith("d") for r in regs)
            n = len(regs) - (0 if name.startswith(("POP", "VPOP")) else 1)
            words = n * (2 if dbl else 1)
            base = self.uc_reg.get(regs[0]) if not name.startswith(("POP", "VPOP")) else \
                self.uc_reg[C.ARM_REG_SP]
            return {"load_words": words,
                    "load_at": (base, None, 1, 0, 0, words if name.endswith("DB") else 0)}
        words = 2 if name == "LDRD" or (name == "VLDR" and self.md.reg_name(regs[0])
                                         .startswith("d")) else 1
        if not mems:
            return {}
        m = mems[0]
        base = None if m.base == C.ARM_REG_PC else self.uc_reg.get(m.base)
        index = self.uc_reg.get(m.index) if m.index else None
        return {"load_words": words,
                "load_at": (base, index, getattr(m, "scale", 1) or 1, m.disp,
                            getattr(m, "lshift", 0) or 0, 0)}


# -- counting -------------------------------------------------------------------------------
@dataclass
class CycleCount:
    """The cycles of one counted call: at zero wait states, and the accesses that pay them."""
    base: int = 0
    flash_fetches: int = 0  # taken branches to a target in flash
    flash_reads: int = 0  # 32-bit words read from flash by loads
    skipped: int = 0  # IT slots whose condition failed (not hooked by Unicorn, charged here)
    pipelined: int = 0  # single loads/stores that took 1 cycle behind a load (M3/M4)
    agu_stalls: int = 0  # loads/stores that waited a cycle for their address register (M3/M4)
    by_class: dict[str, int] = field(default_factory=dict)  # cycles at 0 wait states per class

    def at(self, wait_states: int) -> int:
        """Cycles with ``wait_states`` flash wait states."""
        return self.base + wait_states * (self.flash_fetches + self.flash_reads)


_P_IMMEDIATE, _P_REGISTER, _P_LOADED = 1, 2, 3
_MEMORY = ("load", "store", "ldrd", "multiple", "load_pc", "tbb", "vldr", "vmultiple")
_DATA_PROCESSING = ("alu", "mul", "mla", "mull", "mlal", "dsp", "div")


class CycleCounter:
    """Charges the instructions of one emulated core. Feed it every executed instruction
    (``instruction``), every flash read (``flash_read``), then ``finish``; ``count`` holds
    the result. ``reset`` starts a new call."""

    def __init__(self, core: str, flash: tuple[int, int], decoder: Decoder | None = None):
        if core not in CORES:
            raise ValueError(f"cycle model: unknown core {core!r}; expected one of {CORES}")
        self.core = core
        self.v6m = core == "cortex-m0plus"
        self.flash = flash  # [start, end)
        self.decoder = decoder or Decoder()
        col = {r.cls: r.cycles[core] for r in TABLE}
        self.available = {cls for cls, text in col.items() if text != "-"}
        self._mine: dict[int, Decoded] = {}  # decoded and checked against this core
        self.reset()

    def reset(self) -> None:
        self.count = CycleCount()
        self._prev: Decoded | None = None
        self._prev_values: tuple[int, ...] = ()
        self._last: Decoded | None = None  # the instruction finished before _prev
        self._it_slots: list[int] = []  # addresses of the pending IT slots

    # the hook side ----------------------------------------------------------------------
    def instruction(self, uc, address: int, size: int) -> bool:
        """An instruction at ``address`` is about to execute. Returns whether the one before
        it wrote SP (the emulator tracks the stack depth so)."""
        d = self._mine.get(address)
        if d is None:
            d = self.decoder.decode(bytes(uc.mem_read(address, size)), address)
            if d.cls not in self.available:
                raise ValueError(f"cycle model: '{d.text}' at {address:#x} is not an "
                                 f"instruction of {self.core}")
            self._mine[address] = d
        if d.load_words and self._in_flash(uc, d):
            self.count.flash_reads += d.load_words
        prev = self._prev
        self._settle(uc, address)
        if d.cls == "it":
            self._it_slots = self._slot_addresses(uc, d)
        self._prev = d
        if d.operands:
            self._prev_values = tuple(uc.reg_read(r) for r in d.operands)
        return prev is not None and prev.writes_sp

    def _in_flash(self, uc, d: Decoded) -> bool:
        """Whether the load ``d``, about to execute, reads flash (its address from the
        registers now; PC-relative: the word-aligned address of the instruction + 4)."""
        base, index, scale, disp, shift, below = d.load_at
        addr = (d.address + 4) & ~3 if base is None else uc.reg_read(base)
        if index is not None:
            addr += scale * (uc.reg_read(index) << shift)
        addr = (addr + disp - 4 * below) & 0xFFFFFFFF
        return self.flash[0] <= addr < self.flash[1]

    def flash_read(self, size: int) -> None:
        self.count.flash_reads += (size + 3) // 4

    def finish(self, uc, pc: int) -> CycleCount:
        """The call stopped with the next instruction at ``pc``."""
        self._settle(uc, pc)
        self._prev = None
        return self.count

    # the model --------------------------------------------------------------------------
    def _slot_addresses(self, uc, it: Decoded) -> list[int]:
        out, a = [], it.address + it.size
        for _ in range(it.it_slots):
            out.append(a)
            a += self._size_at(uc, a)
        return out

    def _size_at(self, uc, address: int) -> int:
        d = self.decoder.cache.get(address)
        if d is not None:
            return d.size
        half = int.from_bytes(bytes(uc.mem_read(address, 2)), "little")
        return 4 if (half >> 11) in (0b11101, 0b11110, 0b11111) else 2

    def _settle(self, uc, next_address: int) -> None:
        prev = self._prev
        if prev is not None:
            taken = prev.writes_pc or prev.cls in ("branch", "bl", "branch_reg", "tbb")
            taken = taken and next_address != prev.address + prev.size
            cycles = self._cost(prev, self._last, taken, uc, next_address)
            self._charge(prev.cls, cycles)
            if taken and self.flash[0] <= next_address < self.flash[1]:
                self.count.flash_fetches += 1
            self._last = prev
        while self._it_slots:
            slot = self._it_slots.pop(0)
            if slot == next_address:
                break
            self._charge("skipped", 1)  # condition failed: executed as a NOP
            self.count.skipped += 1
            self._last = None

    def _charge(self, cls: str, cycles: int) -> None:
        self.count.base += cycles
        self.count.by_class[cls] = self.count.by_class.get(cls, 0) + cycles

    def _refill(self, base: int, uc, target: int) -> int:
        """P of the M3/M4: ``base`` by the kind of target, +1 for a 32-bit target at a
        halfword address, at most 3."""
        wide_misaligned = target % 4 == 2 and self._size_at(uc, target) == 4
        return min(3, base + int(wide_misaligned))

    def _cost(self, d: Decoded, last: Decoded | None, taken: bool, uc, target: int) -> int:
        cls = d.cls
        if self.v6m:
            return self._cost_v6m(d, taken)
        agu = int(cls in _MEMORY and last is not None and last.cls in _DATA_PROCESSING
                  and bool(d.addr_regs & last.written))
        self.count.agu_stalls += agu
        if cls in ("alu", "it", "dsp", "mul", "vfp"):
            return 1
        if cls == "mla":
            return 2 if self.core == "cortex-m3" else 1
        if cls in ("mull", "mlal"):
            if self.core != "cortex-m3":
                return 1
            big = sum(_magnitude(v, d.signed) >= 1 << 16 for v in self._prev_values)
            extra = 0 if cls == "mull" else (2 if d.signed else 1)
            return 3 + big + extra
        if cls == "div":
            return _div_cycles(*self._prev_values, signed=d.signed)
        if cls in ("load", "store") or cls == "vldr" and not d.double:
            pipelined = (last is not None and last.single_load
                         and not (d.addr_regs & last.written))
            self.count.pipelined += pipelined and not (cls == "store" and d.imm_offset)
            if cls == "store":
                return (1 if d.imm_offset or pipelined else 2) + agu
            return (1 if pipelined else 2) + agu
        if cls == "ldrd":
            return 3 + agu
        if cls == "multiple":
            return 1 + d.n_regs + agu
        if cls == "load_pc":  # LDR PC: 2 + P; LDM/POP with PC: 1 + N + P
            load = 2 if d.n_regs == 0 else 1 + d.n_regs
            return load + self._refill(_P_LOADED, uc, target) + agu
        if cls == "tbb":
            return 3 + self._refill(_P_LOADED, uc, target) + agu
        if cls == "branch":
            return 1 + (self._refill(_P_IMMEDIATE, uc, target) if taken else 0)
        if cls == "bl":
            return 1 + self._refill(_P_IMMEDIATE, uc, target)
        if cls == "branch_reg":
            return 1 + self._refill(_P_REGISTER, uc, target)
        if cls == "barrier":
            return 2
        if cls == "vmac":
            return 3
        if cls == "vdiv":
            return 14
        if cls == "vmov_core":
            return 1 if d.n_regs == 1 else 2
        if cls == "vldr":  # a double (the single was priced above)
            return 3 + agu
        if cls == "vmultiple":
            return 1 + d.n_regs * (2 if d.double else 1) + agu
        raise AssertionError(cls)

    def _cost_v6m(self, d: Decoded, taken: bool) -> int:
        cls = d.cls
        if cls == "alu":
            return 1
        if cls == "mul":
            return M0P_MULS_CYCLES
        if cls in ("load", "store"):
            return 2
        if cls == "multiple":
            return 1 + d.n_regs
        if cls == "load_pc":  # POP {..., PC}: 3 + N low registers (TRM), = 2 + N with PC
            return 2 + d.n_regs
        if cls == "branch":
            return 2 if taken else 1
        if cls == "bl":
            return 3
        if cls == "branch_reg":
            return 2
        if cls == "barrier":
            return 3
        raise AssertionError(cls)


def _magnitude(value: int, signed: bool) -> int:
    value &= 0xFFFFFFFF
    if signed and value & 0x80000000:
        return (1 << 32) - value
    return value


def _div_cycles(n: int, d: int, signed: bool) -> int:
    """SDIV/UDIV: the TRM gives 2-12 with early termination on the operands' leading zeros
    (ones); the model is linear in the quotient's significant bits q: 2 + ceil(10 q / 32)."""
    n, d = _magnitude(n, signed), _magnitude(d, signed)
    q = 0 if d == 0 or n < d else n.bit_length() - d.bit_length() + 1
    return 2 + math.ceil(10 * q / 32)
