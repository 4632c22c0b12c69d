"""The batch C loop: N closed-loop runs stepped together, plant in struct-of-arrays C that the
compiler vectorises (``CLoop.run`` is the scalar loop it must agree with).

The runs of one call share the controller, the sample time, the number of samples and the
RK4 sub-steps; each brings its own plant, disturbances, controller parameters, noise, delay
and encoder scale (``CLoop.prepare``). The C (``templates/c_loop/batch.c.j2``) takes blocks of
``WIDTH`` runs (lanes): at each sample the contact force and the sensors of the whole block
(lane loops; ``sense()`` of ``sample.c.j2``, which the scalar loop's ``sample()`` uses too),
each lane's controller step as in the scalar loop (``control()``; one controller instance per
lane; the drop's sources are compiled in the same unit, so that the step is inlined), the
drive's commands (a lane loop), then the plant's RK4 sub-steps for the whole block, each
statement a loop over the lanes. The plant's right-hand side is the same SymPy expression as
the scalar loop's, printed so that it vectorises:

- each call of an elementary function (``tanh``, ``exp``, ``sin`` ...) is taken out of its
  ternary and computed for all lanes in a loop of its own; the call is skipped for a block
  when no lane's plant fields select the branch it is in (the friction law's switch), so a
  block pays only for the laws its lanes use;
- ``Max``, ``Min`` and ``sign`` as selects with ``fmax``/``fmin``'s NaN rule, without calls;
- the surface terms (eccentricity, tow steps, waviness) and the stiffness change are computed
  for a block when any of its lanes has them (a lane without adds an exact zero).

The elementary functions are not libm's but ours, ``templates/c_loop/elem.c.j2``
(``asmcgen_tanh``, ``asmcgen_sin`` ...: fdlibm's range reductions, polynomials, selects
instead of branches, no calls; tests/test_c_elem.py states their errors), which the scalar
loop calls too: a vector lane
computes what the scalar function computes. With the arithmetic of the scalar loop in the same
order (same printer ordering, -ffp-contract=off, no -ffast-math) the batch loop is the scalar
loop bit for bit, by construction and by test (tests/test_c_batch.py). ``-fno-trapping-math``
lets the compiler compute both arms of a select (it changes no value); both loops are built
for the host's vector ISA (``c_loop.host_isa_flags``: AVX-512 where the CPU has it, else AVX2
and FMA where it has them, FMA used only where elem.c.j2 writes it; the vector width changes no
value, tests/test_c_loop_isa.py). Elsewhere the same C vectorises for the target's
own vectors (or not at all), the two loops again alike.

Why bit for bit and not merely close: the loop quantises (the encoder count, the torque
quantum, the sliding-mode switch), so a difference of one ulp in the plant becomes, in some
runs, one encoder count and about 0.01 N (measured: every tanh and exp of the batch loop
scaled by 1 + 2^-52 moved one run of 208 by 0.011 N; 5 RK4 sub-steps instead of 10 moved
runs by up to 2.9 N). A tolerance such as 1e-6 N holds only for the same bits.
"""
from __future__ import annotations

import itertools
from typing import Any, Mapping, Sequence

import numpy as np
import sympy as sp
from sympy.printing.c import C99CodePrinter

from firmware_sim.c_loop import (MAX_DELAY_SAMPLES, PLANT_FIELDS, CLoop, Prepared, build_module,
                                 loop_cflags, loop_context, plant_rhs)

# lanes per block: 32 rather than 16 is about 10 % faster with AVX-512 (4 vectors per lane loop)
WIDTH = 32
# the elementary functions of the right-hand side, each asmcgen_<name> of elem.c.j2 (the
# names of c_loop.ELEMENTARY); sin and cos have a vectorised core and libm's beyond its range
VECTOR_FUNCS = {sp.sin: "sin", sp.cos: "cos", sp.exp: "exp", sp.tanh: "tanh"}
FIXUP_FUNCS = ("sin", "cos")
BATCH_TEMPLATES = ("c_loop/batch.c.j2", "c_loop/batch.h.j2")
ELEM_CHECK_TEMPLATES = ("c_loop/elem_check.c.j2", "c_loop/elem_check.h.j2")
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
            func = VECTOR_FUNCS[x.func]
            stages.append({"call": names[x], "func": func, "fixup": func in FIXUP_FUNCS,
                           "loads": _loads(_uses(x.args[0], names)),
                           "arg": pr.doprint(x.args[0])})
            continue
        name, e = x
        if not stages or "defs" not in stages[-1]:
            stages.append({"defs": [], "reads": set(), "local": [], "fixup": False})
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


def batch_cflags() -> tuple[str, ...]:
    """The batch loop's compiler flags: the scalar loop's, and what lets the lane loops
    vectorise and the step inline without changing a value (``-O3``: about 7 % faster than
    ``-O2`` here; ``-fno-semantic-interposition``: the drop's step, an exported function of
    the module, may be inlined)."""
    return (*loop_cflags(), "-fno-trapping-math", "-fopenmp-simd", "-O3",
            "-fno-semantic-interposition")


def batch_context(numeric: str, controllers, param_fields) -> dict[str, Any]:
    """Plain data for templates/c_loop/batch.*: the scalar loop's context (the sample-level
    code is the same) and the block's right-hand side (:func:`batch_rhs`)."""
    return {**loop_context(numeric, controllers, param_fields), **batch_rhs(), "width": WIDTH,
            "rk4": False}


def elementary_check(vector: bool) -> Any:
    """The cffi module of elem.c.j2's functions for their tests: ``check_<f>(x)`` as the
    scalar loop calls them, ``check_<f>_v(n, x, y)`` as the batch loop's lane loops do, built
    with the batch loop's flags (``vector``) or the scalar loop's."""
    from firmware_sim.c_loop import loop_sources_of

    funcs = sorted(VECTOR_FUNCS.values())
    src, cdef = loop_sources_of(ELEM_CHECK_TEMPLATES, {"funcs": funcs, "fixup": FIXUP_FUNCS})
    return build_module("elem_check", src, cdef, None, (),
                        batch_cflags() if vector else loop_cflags())


class BatchLoop:
    """The batch loop of a :class:`CLoop` (same drop, same parameters): the scalar loop's
    results bit for bit."""

    def __init__(self, loop: CLoop):
        self.loop = loop
        controllers = list(loop.param_fields)
        self.cflags = batch_cflags()
        from firmware_sim.c_loop import loop_sources_of
        from firmware_sim.cbuild import cached_drop

        ctx = batch_context(loop.numeric, controllers, loop.param_fields)
        src, cdef = loop_sources_of(BATCH_TEMPLATES, ctx)
        drop = cached_drop(loop.params, loop.numeric, controllers)
        self.mod = build_module("batch", src, cdef, drop, (), self.cflags)  # the drop's .c included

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
    cache = loop.__dict__.setdefault("_batch", {})
    if "batch" not in cache:
        cache["batch"] = BatchLoop(loop)
    return cache["batch"]
