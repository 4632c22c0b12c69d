"""The batch C loop: N closed-loop runs stepped together, plant in struct-of-arrays C that the
compiler vectorises (``CLoop.run`` is the scalar loop it must agree with).

The runs of one call share the controller, the sample time, the number of samples and the
RK4 sub-steps; each brings its own plant, disturbances, controller parameters, noise, delay
and encoder scale (``CLoop.prepare``). The C (``templates/c_loop/batch.c.j2``) takes blocks of
``WIDTH`` runs (lanes): at each sample every lane's contact force, sensors and controller step
as in the scalar loop (one controller instance per lane), then the plant's RK4 sub-steps for
the whole block, each statement a loop over the lanes. The plant's right-hand side is the
same SymPy expression as the scalar loop's, printed so that it vectorises:

- each call of an elementary function (``tanh``, ``exp``, ``sin`` ...) is taken out of its
  ternary and computed for all lanes in a loop of its own (the vector math library, glibc's
  libmvec, when there is one); the call is skipped for a block when no lane's plant fields
  select the branch it is in (the friction law's switch), so a block pays only for the laws
  its lanes use;
- ``Max``, ``Min`` and ``sign`` as selects with ``fmax``/``fmin``'s NaN rule, without calls;
- the surface terms (eccentricity, tow steps, waviness) and the stiffness change are computed
  for a block when any of its lanes has them (a lane without adds an exact zero).

The arithmetic is the scalar loop's, in the same order (same printer ordering, -ffp-contract=off,
no -ffast-math); ``-fno-trapping-math`` lets the compiler compute both arms of a select (it
changes no value). Two modes (``batch_for(loop, vector)``):

- exact (the default, what robustness and the study run): the elementary functions are the
  scalar libm's, called per lane: the scalar loop's results bit for bit (tests/test_c_batch.py),
  about 1.7x its speed (libm is most of the time left);
- vector: libmvec's AVX2 variants, about 5x the scalar loop. They differ from libm's in the
  last bits of about half of all calls, and the closed loop does not always forget that: with
  the load-cell trim, ASMC-DOB now and then amplifies a last-bit difference about tenfold per
  100 samples (seed 49 of paper-step: 6e-14 N at sample 581, 3.3e-6 N at 1.5 s), so no
  function that is not libm's bit for bit keeps every run within 1e-6 N. Most runs agree to
  1e-9 N or better.

Without libmvec (or off x86-64) the vector mode is built with the scalar libm, with a one-line
note on stderr.
"""
from __future__ import annotations

import functools
import itertools
import platform
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import sympy as sp
from sympy.printing.c import C99CodePrinter

from firmware_sim.c_loop import (MAX_DELAY_SAMPLES, PLANT_FIELDS, CLoop, Prepared, build_module,
                                 loop_context, plant_rhs)
from firmware_sim.cbuild import HOST_CFLAGS

WIDTH = 16  # lanes per block
# elementary functions of the right-hand side with a vector variant in glibc's libmvec (x86-64)
VECTOR_FUNCS = {sp.sin: "sin", sp.cos: "cos", sp.exp: "exp", sp.tanh: "tanh", sp.log: "log"}
BATCH_TEMPLATES = ("c_loop/batch.c.j2", "c_loop/batch.h.j2")
STATE = ("theta", "omega", "torque", "cmd", "h", "dh", "ks")


def _fields() -> set[sp.Symbol]:
    return {sp.Symbol(n, real=True) for n in PLANT_FIELDS}


def switches(exprs: Sequence[sp.Expr]) -> list[sp.Basic]:
    """The ternaries' conditions on the plant fields alone (first-seen order): the same for
    every sample of a run, so a block whose lanes all agree on one can drop the other arm."""
    out: list[sp.Basic] = []
    for e in exprs:
        for pw in sp.preorder_traversal(e):
            if isinstance(pw, sp.Piecewise):
                for _, cond in pw.args:
                    if cond not in (sp.true, sp.false) and cond.free_symbols <= _fields() \
                            and cond not in out:
                        out.append(cond)
    return out


def vector_calls(exprs: Sequence[sp.Expr]) -> list[sp.Expr]:
    """The elementary-function calls of ``exprs``, first seen first (inner before outer)."""
    out: list[sp.Expr] = []
    for e in exprs:
        for c in sp.postorder_traversal(e):
            if getattr(c, "func", None) in VECTOR_FUNCS and c not in out:
                out.append(c)
    return out


class BatchPrinter(C99CodePrinter):
    """The right-hand side at lane ``l`` over locals: plant field f as ``p_f``, the state,
    the shared subexpressions and the elementary calls as ``name_`` (loaded from their
    arrays at the top of the lane loop, so that no load sits in a ternary's arm: those would
    be masked loads), the time ``t`` (common); Max, Min and sign as selects."""

    def __init__(self, calls: Mapping[sp.Expr, str] | None = None):
        super().__init__()
        self.calls = dict(calls or {})

    def _print_Symbol(self, e):
        if e.name in PLANT_FIELDS:
            return f"p_{e.name}"
        return "t" if e.name == "t" else f"{e.name}_"

    def _print_Function(self, e):
        if e in self.calls:
            return f"{self.calls[e]}_"
        return super()._print_Function(e)

    def _fold(self, fn: str, args) -> str:
        out = self._print(args[0])
        for a in args[1:]:
            out = f"{fn}({out}, {self._print(a)})"
        return out

    def _print_Max(self, e):
        return self._fold("sel_max", e.args)

    def _print_Min(self, e):
        return self._fold("sel_min", e.args)

    def _print_sign(self, e):
        return f"sel_sign({self._print(e.args[0])})"


for _f in VECTOR_FUNCS:  # the printer finds _print_<name> before _print_Function
    setattr(BatchPrinter, f"_print_{_f.__name__}", BatchPrinter._print_Function)


def _uses(expr: sp.Expr, calls: Mapping[sp.Expr, str]) -> set[str]:
    """The locals an expression reads (as the printer names them, without the suffix): its
    symbols, and its elementary calls instead of what is inside them."""
    out: set[str] = set()
    todo = [expr]
    while todo:
        e = todo.pop()
        if e in calls:
            out.add(calls[e])
        elif isinstance(e, sp.Symbol):
            out.add(e.name)
        else:
            todo.extend(e.args)
    return out


def _loads(names: set[str]) -> list[tuple[str, str]]:
    """(local, source) for the names a lane loop reads: plant fields from the block, the
    rest from their arrays (the time t is no array)."""
    return [(f"p_{n}", f"pp->{n}[l]") if n in PLANT_FIELDS else (f"{n}_", f"{n}[l]")
            for n in sorted(names - {"t"})]


MAX_SWITCHES = 3  # 3**k variants of the right-hand side; more switches: the general one only


def rhs_stages(items: Sequence[tuple[str, sp.Expr]]) -> dict[str, Any]:
    """The lane loops of assignments ``items`` (name, expression) in dependency order, each
    either ``{"loads": [(local, source)], "defs": [(local, C)], "stores": [(array, local)]}``
    or a call ``{"call": name, "func": C name, "loads", "arg": C}`` (a loop of its own);
    ``arrays``: the temporaries a later loop reads; ``calls``: the calls' arrays."""
    calls = vector_calls([e for _, e in items])
    names = {c: f"f{i}" for i, c in enumerate(calls)}
    pr = BatchPrinter(names)
    order: list[tuple[str, Any]] = []  # ("def", (name, expr)) or ("call", c)
    done: set = set()
    for name, e in items:
        for c in sp.postorder_traversal(e):
            if c in names and c not in done:
                order.append(("call", c))
                done.add(c)
        order.append(("def", (name, e)))
    # only what the derivatives need (a variant may leave a subexpression unused)
    live, kept = {"dth", "dom", "dtq"}, []
    for kind, x in reversed(order):
        if (kind == "call" and names[x] in live) or (kind == "def" and x[0] in live):
            live |= _uses(x.args[0] if kind == "call" else x[1], names)
            kept.append((kind, x))
    order = kept[::-1]
    stages: list[dict[str, Any]] = []
    for kind, x in order:
        if kind == "call":
            stages.append({"call": names[x], "func": VECTOR_FUNCS[x.func],
                           "loads": _loads(_uses(x.args[0], names)),
                           "arg": pr.doprint(x.args[0])})
            continue
        name, e = x
        if not stages or "defs" not in stages[-1]:
            stages.append({"defs": [], "reads": set(), "local": []})
        st = stages[-1]
        st["reads"] |= _uses(e, names) - set(st["local"])
        st["local"].append(name)
        st["defs"].append((f"{name}_", pr.doprint(e)))
    for st in stages:
        if "defs" in st:
            st["loads"] = _loads(st.pop("reads"))
    # a lane loop stores what a later loop reads, and the derivatives
    outputs = {"dth", "dom", "dtq"}
    for i, st in enumerate(stages):
        if "defs" in st:
            later = {src.split("[")[0] for s2 in stages[i + 1:] for _, src in s2["loads"]}
            st["stores"] = [(f"{n}[l]", f"{n}_") for n in st.pop("local")
                            if n in later or n in outputs]
    stored = {a.split("[")[0] for st in stages for a, _ in st.get("stores", ())}
    return {"stages": stages, "arrays": [n for n, _ in items if n in stored - outputs],
            "calls": list(names.values())}


def batch_rhs() -> dict[str, Any]:
    """The right-hand side as the batch template writes it: ``switches``, the C conditions
    over ``p->`` of :func:`switches`; ``variants``, one per way a block's lanes can agree on
    them (index: a base-3 digit per switch, 0 all true, 1 all false, 2 mixed), each the
    :func:`rhs_stages` of the expressions with the agreed conditions put in; the all-mixed
    variant is the whole expression."""
    shared, (domega, dtorque) = plant_rhs()
    omega = sp.Symbol("omega", real=True)
    items = [(sym.name, e) for sym, e in shared] + [("dth", omega), ("dom", domega),
                                                    ("dtq", dtorque)]
    conds = switches([e for _, e in items])
    if len(conds) > MAX_SWITCHES:
        conds = []

    class Guard(C99CodePrinter):
        def _print_Symbol(self, e):
            return f"p->{e.name}"

    variants = []
    for digits in itertools.product((0, 1, 2), repeat=len(conds)):
        put = {c: (sp.true, sp.false)[d] for c, d in zip(conds, digits) if d < 2}
        index = sum(d * 3 ** k for k, d in enumerate(digits))
        variants.append({"index": index, **rhs_stages([(n, e.subs(put) if put else e)
                                                       for n, e in items])})
    return {"switches": [Guard().doprint(c) for c in conds], "variants": variants}


def isa_flags() -> tuple[str, ...]:
    """``-mavx2`` on an x86-64 CPU that has it (4 doubles per vector; no FMA, so no value
    changes), else nothing."""
    x86 = platform.machine() in ("x86_64", "AMD64")
    return ("-mavx2",) if x86 and _cpu_has("avx2") else ()


def vector_math() -> tuple[tuple[str, ...], tuple[str, ...], str | None]:
    """(extra compiler flags, libraries, note): libmvec's vector functions on x86-64;
    elsewhere the scalar libm and a note saying so."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return (), ("m",), (f"batch loop: no vector math library for {platform.machine()} "
                            "(libmvec is x86-64): scalar libm, slower")
    return ("-fopenmp-simd", *isa_flags()), ("mvec", "m"), None


def _cpu_has(flag: str) -> bool:
    try:
        return any(flag in line.split() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("flags"))
    except OSError:
        return False


@functools.lru_cache(maxsize=None)
def _links(flags: tuple[str, ...], libs: tuple[str, ...]) -> bool:
    """Whether a vector tanh call compiles and links with these flags and libraries."""
    src = ("#include <math.h>\n__attribute__((simd(\"notinbranch\"))) double tanh(double);\n"
           "double a[16], b[16];\nint main(void) {\n#pragma omp simd\n"
           "for (int i = 0; i < 16; ++i) b[i] = tanh(a[i]);\nreturn (int)b[3]; }\n")
    with tempfile.TemporaryDirectory() as d:
        c = Path(d) / "t.c"
        c.write_text(src)
        r = subprocess.run(["cc", "-O2", *flags, str(c), "-o", str(Path(d) / "t"),
                            *[f"-l{x}" for x in libs]], capture_output=True)
        return r.returncode == 0


_NOTED: set[str] = set()


def batch_build_options(vector: bool = True) -> tuple[tuple[str, ...], tuple[str, ...], bool]:
    """(flags, libraries, simd): the vector math library if it links here (and ``vector``),
    else the scalar libm with a one-line note on stderr (once per process) when it was
    asked for."""
    exact = (*HOST_CFLAGS, "-fno-trapping-math", "-fopenmp-simd", *isa_flags())
    if not vector:
        return exact, ("m",), False
    flags, libs, note = vector_math()
    simd = note is None and _links(flags, libs)
    if note is None and not simd:
        note = "batch loop: libmvec (glibc >= 2.35, x86-64) not found: scalar libm, slower"
    if note and note not in _NOTED:
        _NOTED.add(note)
        print(note, file=sys.stderr)
    if not simd:
        return exact, ("m",), False
    return (*HOST_CFLAGS, "-fno-trapping-math", *flags), libs, simd


def batch_context(numeric: str, controllers, param_fields, simd: bool) -> dict[str, Any]:
    """Plain data for templates/c_loop/batch.*: the scalar loop's context (the sample-level
    code is the same) and the block's right-hand side (:func:`batch_rhs_stages`)."""
    rhs = batch_rhs()
    # the surface's sin and cos, and the right-hand side's calls
    funcs = {"sin", "cos"} | {s["func"] for v in rhs["variants"] for s in v["stages"]
                              if "call" in s}
    return {**loop_context(numeric, controllers, param_fields), **rhs, "width": WIDTH, "rk4": False,
            "simd_funcs": sorted(funcs) if simd else []}


class BatchLoop:
    """The batch loop of a :class:`CLoop` (same drop, same parameters). ``vector`` False
    builds it with the scalar libm: the scalar loop's results bit for bit (what the tests
    use to show the struct-of-arrays arithmetic is the scalar loop's)."""

    def __init__(self, loop: CLoop, vector: bool = True):
        self.loop = loop
        controllers = list(loop.param_fields)
        flags, libs, self.simd = batch_build_options(vector)
        self.cflags = flags
        from firmware_sim.c_loop import loop_sources_of
        from firmware_sim.cbuild import cached_drop

        ctx = batch_context(loop.numeric, controllers, loop.param_fields, self.simd)
        src, cdef = loop_sources_of(BATCH_TEMPLATES, ctx)
        drop = cached_drop(loop.params, loop.numeric, controllers)
        self.mod = build_module("batch", src, cdef, drop, controllers, flags, libs)

    def run(self, controller: str, runs: Sequence[Mapping[str, Any]],
            substeps: int | None = None) -> list[dict[str, np.ndarray]]:
        """The runs (each a mapping of :meth:`CLoop.run`'s keyword arguments, ``scenario``
        included, ``substeps`` excepted), in order; each record as :meth:`CLoop.run` returns
        it. Runs of different lengths or sample times go in separate calls of the C."""
        prepared = [self.loop.prepare(controller=controller, **r) for r in runs]
        k = self.loop.substeps if substeps is None else int(substeps)
        out: list[dict[str, np.ndarray] | None] = [None] * len(prepared)
        groups: dict[tuple[int, float, float], list[int]] = {}
        for i, p in enumerate(prepared):
            groups.setdefault((p.n, p.ts, p.alpha), []).append(i)
        for idx in groups.values():
            for i, rec in zip(idx, self._call(controller, [prepared[i] for i in idx], k)):
                out[i] = rec
        return out  # type: ignore[return-value]

    def _call(self, controller: str, runs: Sequence[Prepared], substeps: int):
        ffi, lib = self.mod.ffi, self.mod.lib
        nb, n = len(runs), runs[0].n
        pp = ffi.new("plant_params_t[]", [r.pp for r in runs])
        dbl = lambda a: ffi.cast("double *", a.ctypes.data)  # noqa: E731
        cpar = np.ascontiguousarray(np.stack([r.cpar for r in runs]))
        noise = np.ascontiguousarray(np.stack([r.noise for r in runs]))
        q = np.array([r.q_enc for r in runs])
        f_step = np.array([r.f_step for r in runs])
        t_step = np.array([r.t_step for r in runs])
        delay = np.array([r.delay for r in runs], dtype=np.int32)
        force, torque = np.empty((nb, n)), np.empty((nb, n))
        status = np.empty((nb, n), dtype=np.uint32)
        rc = getattr(lib, f"runb_{controller}")(
            nb, pp, dbl(cpar), cpar.shape[1], n, runs[0].ts, substeps, dbl(q), runs[0].alpha,
            dbl(noise), dbl(f_step), dbl(t_step), ffi.cast("int *", delay.ctypes.data),
            dbl(force), dbl(torque), ffi.cast("uint32_t *", status.ctypes.data))
        if rc != 0:
            raise RuntimeError(f"runb_{controller} returned {rc}")
        return [r.result(force[j], torque[j], status[j]) for j, r in enumerate(runs)]


def batch_for(loop: CLoop, vector: bool = False) -> BatchLoop:
    """The batch loop of ``loop`` (built once per loop and mode): by default with the scalar
    libm, the scalar loop's results bit for bit; ``vector`` True with the vector math library
    (faster, within an ulp-level difference per call; see the module's note)."""
    cache = loop.__dict__.setdefault("_batch", {})
    if vector not in cache:
        cache[vector] = BatchLoop(loop, vector)
    return cache[vector]
