"""Processor in the loop: cross-compile a drop for Cortex-M and run it on an emulated core.

``cross_build`` compiles the drop's library and self-test sources with Debian's
``arm-none-eabi-gcc`` (the host build's warning flags, ``-fstack-usage``) and links them into
an ELF with flash at 0x0 and RAM at 0x20000000; no start-up code is needed because the
emulator calls the functions directly. ``Emulator`` loads the ELF into Unicorn, calls
functions through the AAPCS calling convention (pointers in r0-r2, result in r0), counts the
instructions each call executes, charges them their cycles (``firmware_sim.cycles``: the
Technical Reference Manuals' timings, at zero wait states and the flash accesses that pay wait
states) and tracks the lowest stack pointer it reaches. Unicorn does not hook the instructions
of an IT block whose condition fails: they are not in the instruction count, and the cycle
model charges them.

Floating point: the cross build uses ``-ffp-contract=off``, like the host build, so that the
M4F computes exactly the operations the source writes; GCC's ARM default would fuse a*b + c
into ``vfma`` (one rounding instead of two), which changes float32 results by up to one ulp
per fused operation. ``cross_build(..., fp_contract="fast")`` builds that variant; its
deviation from the host is measured by the tests and stays within the self-test tolerance.
``extra_flags`` adds flags a drive project may build with (``-ffast-math``, ...: the flag
matrix, ``firmware_sim.flag_matrix``).
"""
from __future__ import annotations

import json
import re
import shutil
import struct
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from codegen.backends import get_backend
from codegen.build_flags import WARNINGS  # the drop's warning set
from firmware_sim.cycles import CycleCount, CycleCounter
from firmware_sim.harness import DropController


@dataclass(frozen=True)
class Target:
    name: str  # also the core of the cycle model (firmware_sim.cycles.CORES)
    cflags: tuple[str, ...]
    cpu_model: str  # unicorn.arm_const name
    clock_hz: float  # for the CPU-load figure
    numeric: str  # the drop this core runs
    wait_states: int  # flash wait states of the stated part at clock_hz, no flash cache
    part: str  # the part clock and wait states stand for


TARGETS = {
    "cortex-m4f": Target("cortex-m4f", ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard",
                                        "-mfpu=fpv4-sp-d16"), "UC_CPU_ARM_CORTEX_M4", 168e6,
                         "float32", 5, "STM32F407 at 168 MHz, 2.7-3.6 V: 5 wait states "
                         "(RM0090 flash latency table), ART accelerator off"),
    "cortex-m0plus": Target("cortex-m0plus", ("-mcpu=cortex-m0plus", "-mthumb"),
                            "UC_CPU_ARM_CORTEX_M0", 48e6, "fixed", 1,
                            "SAMD21 at 48 MHz: 1 wait state (NVM read wait states above "
                            "24 MHz)"),
    "cortex-m3": Target("cortex-m3", ("-mcpu=cortex-m3", "-mthumb"), "UC_CPU_ARM_CORTEX_M3",
                        72e6, "fixed", 2, "STM32F103 at 72 MHz: 2 wait states (RM0008 flash "
                        "latency), prefetch buffer on"),
}
OPT_LEVELS = ("-O2", "-Os")
FLASH, FLASH_SIZE = 0x00000000, 0x00100000
RAM, RAM_SIZE = 0x20000000, 0x00040000
LINKER_SCRIPT = f"""
MEMORY {{ FLASH (rx) : ORIGIN = {FLASH:#x}, LENGTH = {FLASH_SIZE:#x}
         RAM (rwx)  : ORIGIN = {RAM:#x}, LENGTH = {RAM_SIZE:#x} }}
SECTIONS {{
  .text : {{ *(.text*) *(.rodata*) }} > FLASH
  .data : {{ *(.data*) }} > RAM AT > FLASH
  .bss (NOLOAD) : {{ *(.bss*) *(COMMON) }} > RAM
}}
"""


def toolchain() -> str | None:
    return shutil.which("arm-none-eabi-gcc")


@dataclass
class CrossBuild:
    target: Target
    opt: str
    elf: Path
    objects: dict[str, Path]  # source file -> object
    stack_usage: dict[str, int]  # function -> static stack bytes (-fstack-usage)
    manifest: dict[str, Any]


def cross_build(drop: Path, target: str, opt: str, out: Path,
                fp_contract: str = "off", extra_flags: Sequence[str] = ()) -> CrossBuild:
    gcc = toolchain()
    if gcc is None:
        raise RuntimeError("arm-none-eabi-gcc not found (apt-get install gcc-arm-none-eabi)")
    t = TARGETS[target]
    drop = Path(drop)
    man = json.loads((drop / "manifest.json").read_text())
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    flags = [*t.cflags, opt, *WARNINGS, "-ffreestanding", f"-ffp-contract={fp_contract}",
             "-ffunction-sections", "-fdata-sections", "-fstack-usage", *extra_flags,
             "-I", str(drop)]
    objects: dict[str, Path] = {}
    for src in man["sources"] + man["selftest_sources"]:
        obj = out / (Path(src).stem + ".o")
        subprocess.run([gcc, *flags, "-c", str(drop / src), "-o", str(obj)], check=True,
                       capture_output=True, text=True)
        objects[src] = obj
    script = out / "link.ld"
    script.write_text(LINKER_SCRIPT)
    elf = out / "drop.elf"
    subprocess.run([gcc, *t.cflags, *extra_flags, "-nostdlib", "-nostartfiles", "-T", str(script),
                    *[str(o) for o in objects.values()], "-lgcc", "-o", str(elf)],
                   check=True, capture_output=True, text=True)
    stack: dict[str, int] = {}
    for su in out.glob("*.su"):
        for line in su.read_text().splitlines():
            m = re.match(r".*:\d+:\d+:(\w+)\s+(\d+)\s+(\w+)", line)
            if m:
                stack[m.group(1)] = int(m.group(2))
    return CrossBuild(t, opt, elf, objects, stack, man)


def section_sizes(obj: Path) -> dict[str, int]:
    """Bytes per output section kind of one object (.text, .rodata, .data, .bss)."""
    from elftools.elf.elffile import ELFFile

    sizes = {"text": 0, "rodata": 0, "data": 0, "bss": 0}
    with open(obj, "rb") as fh:
        for sec in ELFFile(fh).iter_sections():
            for kind in sizes:
                if sec.name == f".{kind}" or sec.name.startswith(f".{kind}."):
                    sizes[kind] += sec["sh_size"]
    return sizes


class Emulator:
    """One emulated core with one ELF loaded."""

    RETURN = FLASH_SIZE - 0x100  # a halt address inside flash (holds a 'b .')

    def __init__(self, build: CrossBuild):
        import unicorn
        from unicorn import arm_const
        from elftools.elf.elffile import ELFFile

        self.uc = unicorn.Uc(unicorn.UC_ARCH_ARM, unicorn.UC_MODE_THUMB | unicorn.UC_MODE_MCLASS)
        self.uc.ctl_set_cpu_model(getattr(arm_const, build.target.cpu_model))
        self.uc.mem_map(FLASH, FLASH_SIZE)
        self.uc.mem_map(RAM, RAM_SIZE)
        self.A = arm_const
        self.manifest = build.manifest
        self.symbols: dict[str, tuple[int, int]] = {}
        with open(build.elf, "rb") as fh:
            elf = ELFFile(fh)
            for seg in elf.iter_segments():
                if seg["p_type"] == "PT_LOAD" and seg["p_filesz"]:
                    self.uc.mem_write(seg["p_paddr"], seg.data())
                    if seg["p_vaddr"] != seg["p_paddr"]:  # .data: copy to RAM
                        self.uc.mem_write(seg["p_vaddr"], seg.data())
            for sym in elf.get_section_by_name(".symtab").iter_symbols():
                if sym.name and sym["st_info"]["type"] in ("STT_FUNC", "STT_OBJECT"):
                    self.symbols[sym.name] = (sym["st_value"], sym["st_size"])
        self.uc.mem_write(self.RETURN, b"\xfe\xe7")  # b .
        self.heap = RAM + 0x1000  # scratch for structs
        self.stack_top = RAM + RAM_SIZE - 16
        self._count = 0
        self._min_sp = self.stack_top
        self.cycle_counter = CycleCounter(build.target.name, (FLASH, FLASH + FLASH_SIZE))
        self.cycles = CycleCount()  # of the last counted call
        counter = self.cycle_counter

        def on_code(uc, address, size, data):
            self._count += 1
            if counter.instruction(uc, address, size):  # the instruction before moved SP
                sp = uc.reg_read(arm_const.UC_ARM_REG_SP)
                if sp < self._min_sp:
                    self._min_sp = sp

        self._hooks = (on_code,)
        self._hook_handles: tuple[int, ...] = ()

    def address(self, symbol: str) -> int:
        return self.symbols[symbol][0]

    def alloc(self, size: int) -> int:
        addr = self.heap
        self.heap += (size + 7) & ~7
        return addr

    def call(self, func: str, *args: int, count: bool = False,
             until: int | None = None) -> tuple[int, int, int]:
        """Call ``func`` with integer/pointer arguments. Returns (r0, instructions, stack bytes);
        with ``count`` the call's cycles are in ``self.cycles`` afterwards. ``until``: stop
        at this address instead of the return (the tests time instruction sequences so)."""
        A = self.A
        for reg, value in zip((A.UC_ARM_REG_R0, A.UC_ARM_REG_R1, A.UC_ARM_REG_R2,
                               A.UC_ARM_REG_R3), args):
            self.uc.reg_write(reg, value & 0xFFFFFFFF)
        self.uc.reg_write(A.UC_ARM_REG_SP, self.stack_top)
        self.uc.reg_write(A.UC_ARM_REG_LR, self.RETURN | 1)
        self._count, self._min_sp = 0, self.stack_top
        self.cycle_counter.reset()
        if count and not self._hook_handles:
            import unicorn

            (on_code,) = self._hooks
            # flash reads are counted from the decoded loads (CycleCounter), not with a
            # UC_HOOK_MEM_READ: Unicorn loses the IT state when a memory hook fires on a
            # conditional load inside an IT block and then skips the instructions after it
            # (unicorn-engine/unicorn#2309)
            self._hook_handles = (self.uc.hook_add(unicorn.UC_HOOK_CODE, on_code),)
        elif not count and self._hook_handles:
            for h in self._hook_handles:
                self.uc.hook_del(h)
            self._hook_handles = ()
        stop = self.RETURN if until is None else until
        self.uc.emu_start(self.address(func) | 1, stop)
        if count:
            self.cycles = self.cycle_counter.finish(self.uc, self.uc.reg_read(A.UC_ARM_REG_PC))
        return self.uc.reg_read(A.UC_ARM_REG_R0), self._count, self.stack_top - self._min_sp

    PAINT = 0x8000  # bytes below the stack top filled with a pattern by painted_call

    def painted_call(self, func: str, *args: int, entry_of: str | None = None
                     ) -> tuple[int, int, int]:
        """Call ``func`` without the instruction hook (fast, for long calls such as the
        self-test) and measure its stack by painting: the bytes below the stack top are filled
        with a pattern first, the deepest word written gives the stack used (a slot reserved
        and never written hides below it: a lower bound). With ``entry_of`` a function it
        calls, also the deepest stack at that function's entry, from a hook on its first
        instruction only (exact, and cheap). Returns (r0, painted bytes, entry bytes)."""
        import unicorn

        pattern = 0xA5
        base = self.stack_top - self.PAINT
        self.uc.mem_write(base, bytes([pattern]) * self.PAINT)
        lowest = [self.stack_top]
        handle = None
        if entry_of is not None:
            addr = self.address(entry_of) & ~1

            def on_entry(uc, address, size, data):
                lowest[0] = min(lowest[0], uc.reg_read(self.A.UC_ARM_REG_SP))

            handle = self.uc.hook_add(unicorn.UC_HOOK_CODE, on_entry, begin=addr, end=addr)
        try:
            r0, _, _ = self.call(func, *args)
        finally:
            if handle is not None:
                self.uc.hook_del(handle)
        painted = bytes(self.uc.mem_read(base, self.PAINT))
        untouched = len(painted) - len(painted.lstrip(bytes([pattern])))
        if untouched == 0:
            raise RuntimeError(f"{func}: more than {self.PAINT} bytes of stack")
        return r0, (self.PAINT - untouched + 3) // 4 * 4, self.stack_top - lowest[0]

    def read_words(self, addr: int, n: int) -> bytes:
        return bytes(self.uc.mem_read(addr, 4 * n))

    def write(self, addr: int, data: bytes) -> None:
        self.uc.mem_write(addr, data)


class PILController(DropController):
    """A controller of a drop running on the emulated core.

    Struct layouts follow from the C rules for the drop's types: every field is 4 bytes
    (float or int32_t), the state starts with the parameter pointer and ends with ``ready``.
    """

    def __init__(self, emu: Emulator, name: str, count: bool = False):
        super().__init__(emu.manifest, name)
        c = self.fn
        self.emu, self.count = emu, count
        self.fmt = "<" + self.backend.struct_code
        self.st = emu.alloc(4 * (len(self.states) + 2))
        self.inp = emu.alloc(4 * len(self.inputs))
        self.out = emu.alloc(4 * (len(self.outputs) + 1))
        emu.call(c["init"], self.st, emu.address(c["params_default"]))
        self.instructions: list[int] = []
        self.cycles: list[CycleCount] = []
        self.stack: list[int] = []

    def _put_inputs(self, values):
        self.emu.write(self.inp, b"".join(struct.pack(self.fmt, v) for v in values))

    def _call_reset(self):
        self.emu.call(self.fn["reset"], self.st, self.inp)

    def _call_step(self):
        _, n, stack = self.emu.call(self.fn["step"], self.st, self.inp, self.out, count=self.count)
        if self.count:
            self.instructions.append(n)
            self.cycles.append(self.emu.cycles)
            self.stack.append(stack)
        raw = self.emu.read_words(self.out, len(self.outputs) + 1)
        outs = [struct.unpack_from(self.fmt, raw, 4 * i)[0] for i in range(len(self.outputs))]
        return outs, struct.unpack_from("<I", raw, 4 * len(self.outputs))[0]

    def _get_state_values(self):
        raw = self.emu.read_words(self.st + 4, len(self.states))
        return [struct.unpack_from(self.fmt, raw, 4 * i)[0] for i in range(len(self.states))]

    def _put_state_values(self, values):
        self.emu.write(self.st + 4, b"".join(struct.pack(self.fmt, v) for v in values))
        self.emu.write(self.st + 4 + 4 * len(self.states), b"\x01\x00\x00\x00")


def selftest_on_target(emu: Emulator) -> tuple[int, float | int]:
    """Run the drop's own self-test on the emulated core: (failures, worst deviation)."""
    dev = emu.alloc(8)
    failures, _, _ = emu.call("asmcgen_selftest", dev)
    raw = emu.read_words(dev, 1)
    worst = struct.unpack("<" + get_backend(emu.manifest["numeric"]).struct_code, raw)[0]
    return struct.unpack("<i", struct.pack("<I", failures))[0], worst


def selftest_cost(build: CrossBuild, name: str, step_stack: int) -> dict[str, int]:
    """One controller's self-test on the emulated core: failures, flash (its functions, its
    golden and guard vectors, as linked) and its stack: the deepest stack at the entry of the step plus
    ``step_stack``, the step's own stack traced by ``step_cost`` (exact for the deepest call),
    or the painted depth of the whole run if that is larger."""
    emu = Emulator(build)
    dev = emu.alloc(8)
    failures, painted, at_step = emu.painted_call(f"{name}_selftest", dev,
                                                  entry_of=f"{name}_step")
    # its function, its one-case function (when not inlined), its vectors and guard vectors
    flash = sum(emu.symbols[s][1] for s in (f"{name}_selftest", f"{name}_case",
                                             f"{name}_vectors", f"{name}_guards")
                if s in emu.symbols)
    return {"failures": failures, "rom_bytes": flash,
            "stack_bytes": max(painted, at_step + step_stack)}


def step_cost(build: CrossBuild, name: str, cases: Sequence[Mapping[str, Sequence]]) -> dict[str, Any]:
    """Instructions, cycles and stack of one step over the given raw cases (state and inputs):
    cycles at zero wait states and at the target's flash wait states; ``per_case``: each
    case's (status, instructions, cycles at zero wait states), in order."""
    emu = Emulator(build)
    ctrl = PILController(emu, name, count=True)
    statuses = []
    for case in cases:
        ctrl.set_state_values(case["state"])
        statuses.append(ctrl.step_values(case["inputs"])[1])
    n = ctrl.instructions
    ws = build.target.wait_states
    c0 = [c.at(0) for c in ctrl.cycles]
    cw = [c.at(ws) for c in ctrl.cycles]
    return {"mean": sum(n) / len(n), "worst": max(n), "stack_measured": max(ctrl.stack),
            "cycles_mean": sum(c0) / len(c0), "cycles_worst": max(c0),
            "cycles_mean_ws": sum(cw) / len(cw), "cycles_worst_ws": max(cw),
            "wait_states": ws, "per_case": list(zip(statuses, n, c0))}
