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
no -ffast-math); only the elementary functions differ (libmvec: within 4 ulp), so the runs agree
with the scalar loop to far below the 1e-6 N the tests ask. ``-fno-trapping-math`` lets the
compiler compute both arms of a select (it changes no value). Without libmvec (or off x86-64)
the same C is built with the scalar libm, with a one-line note on stderr: same results, the
speed of the scalar loop or a little better.
"""
from __future__ import annotations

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


def _field_only(conds: Sequence[sp.Basic]) -> sp.Basic:
    """The conjunction of the conditions that depend on the plant fields alone (the others,
    on the state, are dropped: the result holds wherever the path can be taken)."""
    fields = {sp.Symbol(n, real=True) for n in PLANT_FIELDS}
    keep = [c for c in conds if c.free_symbols <= fields]
    return sp.And(*keep) if keep else sp.true


def vector_calls(exprs: Sequence[sp.Expr]) -> dict[sp.Expr, sp.Basic]:
    """Each elementary-function call of ``exprs`` (in first-seen order) -> the condition on
    the plant fields under which some ternary path to it is taken (``true``: always)."""
    calls: dict[sp.Expr, list[sp.Basic]] = {}

    def walk(e: sp.Basic, path: tuple) -> None:
        if isinstance(e, sp.Piecewise):
            prev: tuple = ()
            for expr, cond in e.args:
                walk(cond, path + prev)
                walk(expr, path + prev + (cond,))
                prev += (sp.Not(cond),)
            return
        for a in e.args:
            walk(a, path)
        if e.func in VECTOR_FUNCS:
            calls.setdefault(e, []).append(_field_only(path))

    for e in exprs:
        walk(e, ())
    return {e: sp.Or(*conds) for e, conds in calls.items()}


class BatchPrinter(C99CodePrinter):
    """The right-hand side over lane ``l``: plant fields ``pp->f[l]``, the state and the
    shared subexpressions ``x[l]``, the time ``t`` (common), the elementary calls as the
    arrays of their own loops; Max, Min and sign as selects."""

    def __init__(self, calls: Mapping[sp.Expr, str] | None = None):
        super().__init__()
        self.calls = dict(calls or {})

    def _print_Symbol(self, e):
        if e.name in PLANT_FIELDS:
            return f"pp->{e.name}[l]"
        return "t" if e.name == "t" else f"{e.name}[l]"

    def _print_Function(self, e):
        if e in self.calls:
            return f"{self.calls[e]}[l]"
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


def batch_rhs_stages() -> dict[str, Any]:
    """The right-hand side as the batch template writes it: ``stages`` in dependency order,
    each either ``{"assign": [(lvalue, C)]}`` (one loop over the lanes) or a call ``{"call":
    name, "func": C name, "arg": C, "need": index or None}`` (a loop of its own, skipped when
    the block's ``need[index]`` is 0); ``arrays``: the per-lane temporaries; ``needs``: the
    C condition over ``p->`` of each guarded call."""
    shared, (domega, dtorque) = plant_rhs()
    calls = vector_calls([e for _, e in shared] + [domega])
    names = {c: f"f{i}" for i, c in enumerate(calls)}
    pr = BatchPrinter(names)

    class Guard(C99CodePrinter):
        def _print_Symbol(self, e):
            return f"p->{e.name}"

    needs, stages, done = [], [], set()

    def emit_calls(expr: sp.Expr, known: set) -> None:
        """The calls in ``expr`` whose arguments are computed, before their first use."""
        for c in sp.preorder_traversal(expr):
            if c in names and c not in done:
                emit_calls(c.args[0], known)
                need = None
                if calls[c] != sp.true:
                    need = len(needs)
                    needs.append(Guard().doprint(calls[c]))
                stages.append({"call": names[c], "func": VECTOR_FUNCS[c.func],
                               "arg": pr.doprint(c.args[0]), "need": need})
                done.add(c)

    def assign(lhs: str, expr: sp.Expr) -> None:
        emit_calls(expr, set())
        if not stages or "assign" not in stages[-1]:
            stages.append({"assign": []})
        stages[-1]["assign"].append((lhs, pr.doprint(expr)))

    for sym, e in shared:
        assign(f"{sym.name}[l]", e)
    assign("dth[l]", sp.Symbol("omega", real=True))
    assign("dom[l]", domega)
    assign("dtq[l]", dtorque)
    return {"stages": stages, "arrays": [s.name for s, _ in shared] + list(names.values()),
            "needs": needs}


def vector_math() -> tuple[tuple[str, ...], tuple[str, ...], str | None]:
    """(extra compiler flags, libraries, note): libmvec's vector functions on x86-64 with
    AVX2 when the CPU has it; else the scalar libm and a note saying so."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return (), ("m",), (f"batch loop: no vector math library for {platform.machine()} "
                            "(libmvec is x86-64): scalar libm, slower")
    isa = ("-mavx2",) if _cpu_has("avx2") else ()
    return ("-fopenmp-simd", *isa), ("mvec", "m"), None


def _cpu_has(flag: str) -> bool:
    try:
        return any(flag in line.split() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("flags"))
    except OSError:
        return False


def _links(flags: Sequence[str], libs: Sequence[str]) -> bool:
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
    if not vector:
        return (*HOST_CFLAGS, "-fno-trapping-math", "-fopenmp-simd"), ("m",), False
    flags, libs, note = vector_math()
    simd = note is None and _links(flags, libs)
    if note is None and not simd:
        note = "batch loop: libmvec (glibc >= 2.35, x86-64) not found: scalar libm, slower"
    if note and note not in _NOTED:
        _NOTED.add(note)
        print(note, file=sys.stderr)
    if not simd:
        flags, libs = ("-fopenmp-simd",), ("m",)
    return (*HOST_CFLAGS, "-fno-trapping-math", *flags), libs, simd


def batch_context(numeric: str, controllers, param_fields, simd: bool) -> dict[str, Any]:
    """Plain data for templates/c_loop/batch.*: the scalar loop's context (the sample-level
    code is the same) and the block's right-hand side (:func:`batch_rhs_stages`)."""
    rhs = batch_rhs_stages()
    # the surface's sin and cos, and the right-hand side's calls
    funcs = {"sin", "cos"} | {s["func"] for s in rhs["stages"] if "call" in s}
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


def batch_for(loop: CLoop) -> BatchLoop:
    """The batch loop of ``loop`` (built once per loop)."""
    b = getattr(loop, "_batch", None)
    if b is None:
        b = loop._batch = BatchLoop(loop)
    return b

