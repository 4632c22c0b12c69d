"""Build a generated source drop with cffi (API mode) and drive it from Python.

The drop is compiled as it is, from its folder (no edited copy). The cffi declarations are
made from the drop's ``manifest.json``, so nothing here parses C. Builds are cached by the
SHA-256 of the drop's files.
"""
from __future__ import annotations

import functools
import hashlib
import importlib.util
import json
import os
import sys
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, Mapping

from codegen.generate import controller_files, inputs_sha256, render_drop, write_drop
from firmware_sim.drops import drop_context
from firmware_sim.harness import DropController

# The host build: strict C99, no contraction into fused multiply-add (so the host computes
# exactly the operations the source writes), optimised.
HOST_CFLAGS = ("-std=c99", "-O2", "-ffp-contract=off")
DEFAULT_CACHE = Path(os.environ.get("ASMCGEN_BUILD_DIR", Path.home() / ".cache" / "asmcgen"))


@functools.cache
def host_cpu_flags() -> frozenset[str]:
    """The feature flags of the host CPU as Linux lists them (``flags`` in /proc/cpuinfo:
    ``avx2``, ``fma``, ``avx512f`` ...); empty where there is no such file. Read once per
    process."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return frozenset()
    return frozenset(w for line in lines if line.startswith("flags")
                     for w in line.split(":", 1)[-1].split())


def drop_digest(drop: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(Path(drop).iterdir()):
        if f.is_file():
            h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def cdef_from_manifest(man: Mapping[str, Any]) -> str:
    lines: list[str] = []
    for name, c in man["controllers"].items():
        def struct(fields, tname, extra=()):
            body = "".join(f"    {f['ctype']} {f['name']};\n" for f in fields)
            body += "".join(f"    {x};\n" for x in extra)
            return f"typedef struct {{\n{body}    ...;\n}} {tname};\n"

        lines.append(struct(c["inputs"], c["input_type"]))
        lines.append(struct(c["outputs"], c["output_type"]))
        lines.append(struct(c["params"], c["params_type"]))
        lines.append(struct(c["state"], c["state_type"],
                            (f"const {c['params_type']} *p", "_Bool ready")))
        ct = c["inputs"][0]["ctype"]
        lines.append(f"extern const {c['params_type']} {c['params_default']};\n")
        lines.append(f"void {c['init']}({c['state_type']} *st, const {c['params_type']} *p);\n")
        lines.append(f"void {c['reset']}({c['state_type']} *st, const {c['input_type']} *in);\n")
        lines.append(f"void {c['step']}({c['state_type']} *st, const {c['input_type']} *in, "
                     f"{c['output_type']} *out);\n")
        lines.append(f"int32_t {c['selftest']}({ct} *max_dev);\n")
        t = c.get("tuning")
        if t is not None:  # <c>_params_compute() and its types
            fields = t["fields"] or [{"name": "unused", "ctype": "double"}]
            codes = ", ".join(f"{name.upper()}_TUNE_{k.upper()} = {v}" for k, v in t["codes"].items())
            lines.append(f"typedef enum {{ {codes} }} {t['status_type']};\n")
            lines.append(struct(fields, t["type"]))
            lines.append(f"extern const {t['type']} {t['default']};\n")
            lines.append(f"{t['status_type']} {t['compute']}(const {t['type']} *t, "
                         f"{c['params_type']} *out);\n")
    ct = next(iter(man["controllers"].values()))["inputs"][0]["ctype"]
    lines.append(f"int32_t asmcgen_selftest({ct} *max_dev);\n")
    if "schedule" in man:
        s = man["schedule"]
        lines.append(f"extern const {s['ctype']} {s['table']}[{s['plies']}];\n")
        lines.append(f"{s['ctype']} {s['lookup']}(uint32_t ply);\n")
    return "".join(lines)


def cached_extension(modname: str, outdir: Path, configure: Callable[[Any, Path], None],
                     **compile_args: Any) -> ModuleType:
    """The cffi extension ``modname`` from the build cache folder ``outdir``, built first if it
    is not there (``configure(ffi, outdir)`` gives its cdef and sources), loaded once per
    process. It is compiled in a private folder and moved into ``outdir`` in one rename: the
    cache is shared by every process of the user (test runs, study workers), and one that
    finds the extension there must find it whole."""
    import tempfile

    import cffi

    if modname in sys.modules:
        return sys.modules[modname]
    outdir.mkdir(parents=True, exist_ok=True)
    existing = sorted(outdir.glob(f"{modname}*.so"))
    if existing:
        so = existing[0]
    else:
        ffi = cffi.FFI()
        configure(ffi, outdir)
        with tempfile.TemporaryDirectory(dir=outdir, prefix=".build-") as tmp:
            built = Path(ffi.compile(tmpdir=tmp, **compile_args))
            so = outdir / built.name
            os.replace(built, so)
    spec = importlib.util.spec_from_file_location(modname, so)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    sys.modules[modname] = mod
    return mod


def build(drop: Path | str, cache: Path | None = None, with_selftest: bool = True) -> ModuleType:
    """Compile the drop into a Python extension and import it (cached)."""
    drop = Path(drop).resolve()
    man = json.loads((drop / "manifest.json").read_text())
    modname = f"_asmcgen_{man['numeric']}_{drop_digest(drop)[:16]}"

    def configure(ffi, _outdir):
        ffi.cdef(cdef_from_manifest(man))
        headers = "".join(f'#include "{h}"\n' for h in man["headers"] if not h.endswith("_vectors.h"))
        sources = [str(drop / s) for s in man["sources"] + man.get("params_sources", [])]
        if with_selftest:
            sources += [str(drop / s) for s in man["selftest_sources"]]
        ffi.set_source(modname, headers, sources=sources, include_dirs=[str(drop)],
                       extra_compile_args=list(HOST_CFLAGS))

    mod = cached_extension(modname, Path(cache or DEFAULT_CACHE) / modname, configure,
                           verbose=False)
    mod.manifest = man
    return mod


class CController(DropController):
    """A controller of a drop built with :func:`build`, on the host (cffi)."""

    def __init__(self, mod: ModuleType, name: str):
        super().__init__(mod.manifest, name)
        c = self.fn
        self.mod, self.ffi, self.lib = mod, mod.ffi, mod.lib
        self._st = self.ffi.new(f"{c['state_type']} *")
        self._in = self.ffi.new(f"{c['input_type']} *")
        self._out = self.ffi.new(f"{c['output_type']} *")
        self._step = getattr(self.lib, c["step"])
        self._reset = getattr(self.lib, c["reset"])
        # A RAM copy of the const default parameters (cffi reads a const struct by value).
        self.params = self.ffi.new(f"{c['params_type']} *", getattr(self.lib, c["params_default"]))
        getattr(self.lib, c["init"])(self._st, self.params)

    def _put_inputs(self, values):
        for n, v in zip(self.inputs, values):
            setattr(self._in, n, v)

    def _call_reset(self):
        self._reset(self._st, self._in)

    def _call_step(self):
        self._step(self._st, self._in, self._out)
        return [getattr(self._out, n) for n in self.outputs], int(self._out.status)

    def _get_state_values(self):
        return [getattr(self._st, n) for n in self.states]

    def _put_state_values(self, values):
        for n, v in zip(self.states, values):
            setattr(self._st, n, v)
        self._st.ready = True

    @property
    def ready(self) -> bool:
        return bool(self._st.ready)

    def state_bytes(self) -> bytes:
        return bytes(self.ffi.buffer(self._st))

    def load_state_bytes(self, data: bytes) -> None:
        self.ffi.buffer(self._st)[:] = data


@functools.lru_cache(maxsize=1)
def generator_digest() -> str:
    """SHA-256 of the generator's own code: the ``codegen`` package (the laws, the back ends),
    its parameter file and the templates. The inputs' hash of a drop names the parameters and
    the version, not the code, so the build cache keys its drops by both: a changed law (or a
    checkout with another) never gets a drop generated by the old one."""
    import codegen
    from codegen.templates_dir import templates_dir

    h = hashlib.sha256()
    for root in (Path(codegen.__file__).parent, templates_dir()):
        for f in sorted(root.rglob("*")):
            if f.is_file() and f.suffix in (".py", ".toml", ".j2"):
                h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def cached_drop(params, numeric: str, controllers) -> Path:
    """The drop for these parameters, numeric type and controllers, generated once into the
    build cache (keyed by the hash of its inputs and of the generator's code)."""
    h = hashlib.sha256((inputs_sha256(params, numeric, controllers)
                        + generator_digest()).encode())
    for f in controller_files():  # laws from outside the package: their code too
        h.update(Path(f).read_bytes() if Path(f).is_file() else f.encode())
    key = h.hexdigest()
    drop = DEFAULT_CACHE / "drops" / key[:16]
    if not (drop / "manifest.json").exists():
        write_drop(render_drop(drop_context(params, numeric, controllers)), drop)
    return drop


def c_controllers(params, numeric: str, controllers):
    """Generate the drop for these parameters into the build cache, build it, and return a
    factory ``make(name, params)`` of C controllers for the closed loop."""
    mod = build(cached_drop(params, numeric, controllers))
    return lambda name, _params: CController(mod, name)
