"""Source-drop generation: derivation -> context -> templates -> files, written atomically.

Stages, each inspectable on its own:

1. :func:`drop_context` -- plain data (no SymPy) from the parameters: one controller context
   per controller and the golden vectors, made by the numeric back end
   (``codegen.backends``), the resolved parameter file (``parameters.toml``) and the command
   that regenerates the drop from it;
2. :func:`render_drop` -- the back end's template list rendered with Jinja2 (undefined
   variables are errors) into ``{file name: text}``;
3. :func:`write_drop` -- the files written to a temporary folder beside the target, then
   renamed into place. A target that exists and does not carry this tool's manifest is never
   touched; a failed run leaves the old drop as it was.

Output is deterministic: the same parameters and options give byte-identical files.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shlex
import shutil
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import jinja2

from codegen import __version__, checks
from codegen import controllers as registry
from codegen import build_flags, cost_table
from codegen.errors import GenerateError
from codegen.backends import Backend, BackendError, get_backend
from codegen.backends.inputs import input_ranges
from codegen.derive_control import plant_values
from codegen.evidence import Evidence
from codegen.params import ConfigError, Params, check_tuning
from codegen.params_toml import params_toml
from codegen.status import header_context, manifest_bits, trip_context, trip_mask
from codegen.templates_dir import templates_dir

GENERATOR = {"name": "asmcgen", "version": __version__}
# 2: parameters.toml and the "parameters", "regenerate" and "cost" keys; every field has a
# "format", every input its declared "range"
MANIFEST_SCHEMA = 2

SELFTEST_SOURCES = ("asmcgen_selftest.c",)
PARAMETERS_FILE = "parameters.toml"  # the full resolved parameters, in every drop
# build files of the drop (CMake; a Make fragment ends in .mk): the manifest's "build_files"
BUILD_FILES = ("CMakeLists.txt",)
EXAMPLE_SOURCES = ("example_integration.c",)
PARAMS_SUFFIX = "_params.c"
EXAMPLE_HEADERS = ("example_integration.h",)



# Where the step reads its parameters: "runtime", the struct given to init (commissioning
# changes it), or "const", the default values bound at compile time (the compiler folds them).
PARAMS_BINDINGS = ("runtime", "const")


def inputs_sha256(params: Params, numeric: str, controllers: Sequence[str],
                  schedule: bool = False, params_binding: str = "runtime") -> str:
    doc = {"parameters": json.loads(params.canonical_json()), "numeric": numeric,
           "controllers": list(controllers), "generator": GENERATOR}
    if schedule:
        doc["schedule"] = True
    if params_binding != "runtime":
        doc["params"] = params_binding
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def controller_files() -> tuple[str, ...]:
    """The ``--controller-file`` paths (as given) of the registered laws from outside the
    package, in table order: their sections are in the parameters, so regeneration needs them."""
    builtin = set(registry.builtin_names())
    return tuple(dict.fromkeys(c.origin for c in registry.all_controllers()
                               if c.name not in builtin))


def _command(numeric: str, controllers: Sequence[str], schedule: bool = False,
             cost_file: str | None = None, files: Sequence[str] = (),
             coefficient_bits: int | None = None, params_binding: str = "runtime") -> str:
    """The command that regenerates the drop, its parameters read from the drop's own
    parameters.toml (the paths of the cost table and of controller files as given)."""
    which = "all" if tuple(controllers) == registry.names() else ",".join(controllers)
    words = ["asmcgen", "generate", "--numeric", numeric, "--controller", which]
    for f in files:
        words += ["--controller-file", f]
    if schedule:
        words.append("--schedule")
    if coefficient_bits is not None:
        words += ["--coefficient-bits", str(coefficient_bits)]
    if params_binding != "runtime":
        words += ["--params", params_binding]
    if cost_file:
        words += ["--cost", cost_file]
    words += ["--config", PARAMETERS_FILE]
    return shlex.join(words)


def drop_context(params: Params, numeric: str = "float32",
                 controllers: Sequence[str] | None = None, schedule: bool = False,
                 cost: Sequence[Mapping[str, str]] | None = None, *,
                 evidence: Evidence, cost_file: str | None = None,
                 params_binding: str = "runtime") -> dict[str, Any]:
    """The plain render context of a drop. ``evidence`` runs the closed loops the golden
    vectors and the fixed-point ranges need (``firmware_sim.evidence``; codegen has no plant).
    ``cost_file``: the path (as given) of the table ``cost`` was read from, for the command
    that regenerates the drop (``drop.command``). ``params_binding``: one of
    ``PARAMS_BINDINGS``.
    """
    if params_binding not in PARAMS_BINDINGS:
        raise GenerateError(f"--params '{params_binding}': expected one of "
                            f"{', '.join(PARAMS_BINDINGS)}")
    controllers = registry.names() if controllers is None else tuple(controllers)
    ctx = _controllers_context(params, numeric, controllers, evidence)
    ctx["cost"] = cost_table.readme_rows(cost or (), numeric, controllers)
    if schedule:
        ctx["schedule"] = _schedule_context(params, _backend(numeric), ctx)
    drop = ctx["drop"]
    files = controller_files()
    drop["params_binding"] = params_binding
    drop["inputs_sha256"] = inputs_sha256(params, numeric, controllers, schedule,
                                          params_binding)
    bits = params["fixed.coefficient_bits"]
    drop["coefficient_bits"] = bits if numeric == "fixed" else None
    drop["command"] = _command(numeric, controllers, schedule, cost_file, files,
                               bits if numeric == "fixed" and bits != 32 else None,
                               params_binding)
    drop["regenerate"] = {"command": drop["command"], "config": PARAMETERS_FILE,
                          "numeric": numeric, "controllers": list(controllers),
                          "schedule": bool(schedule), "params": params_binding,
                          "cost_file": cost_file,
                          "controller_files": list(files)}
    ctx["parameters_toml"] = params_toml(params, (
        f"The resolved parameters of this {GENERATOR['name']} drop: every section and key, with",
        "the value the drop was generated from and its source (\"--set ...\": an override given",
        "on the command line). Copy it elsewhere to edit; in the drop it stays as generated.",
        f"GENERATED by {GENERATOR['name']} {GENERATOR['version']}. "
        f"Inputs sha256 {drop['inputs_sha256']}.",
        f"Parameters sha256 {params.sha256()}.",
        f"Regenerate the drop with: {drop['command']}",
    ))
    return ctx


def _schedule_context(params: Params, backend: Backend, ctx: dict[str, Any]) -> dict[str, Any]:
    from codegen.schedule import schedule

    lay = params.section("layup")
    # the set-point's field: its format (integer back ends), None for a float type
    frac = next(i.get("frac") for i in ctx["controllers"][0]["inputs"] if i["name"] == "force_ref")
    plies = []
    for p in schedule(params):
        plies.append({"index": p.index, "force_n": p.force_n,
                      "literal": backend.literal(p.force_n, frac)})
    return {**lay, "rows": plies, "frac": frac, "ctype": ctx["ctype"]}


def _backend(numeric: str) -> Backend:
    try:
        return get_backend(numeric)
    except BackendError as exc:
        raise GenerateError(str(exc)) from None


def _controllers_context(params: Params, numeric: str, controllers: Sequence[str],
                         evidence: Evidence) -> dict[str, Any]:
    backend = _backend(numeric)
    for c in controllers:
        if c not in registry.names():
            raise GenerateError(f"--controller '{c}': expected one of "
                                f"{', '.join(registry.names())}, all")
    problems = checks.check(params, controllers, backend)  # parameters that cannot work
    if problems:
        raise GenerateError(checks.refusal(problems))
    try:
        check_tuning(params, controllers)  # every [tuning] range holds its nominal value
    except ConfigError as exc:
        raise GenerateError(str(exc)) from None
    try:
        ctrl_ctx, vectors = backend.controllers_context(params, controllers, evidence)
        for ctx in ctrl_ctx:
            ctx["tuning"] = _tuning_context(params, backend, ctx, evidence)
    except BackendError as exc:
        raise GenerateError(str(exc)) from None
    return _finish_context(params, backend, controllers, ctrl_ctx, vectors)


def _tuning_context(params: Params, backend: Backend, ctx: dict[str, Any],
                    evidence: Evidence) -> dict[str, Any]:
    """``<c>_params_compute()`` of one controller (``codegen.tuning``), with the checks of
    ``codegen.checks`` that a tuned value can break."""
    from codegen.derive_control import system_for
    from codegen.tuning import box, compute_context

    name = ctx["name"]
    system = system_for(params, name)
    out = compute_context(box(params, name, system), system,
                          backend.tuning_fields(params, name, evidence, ctx), backend.ctype,
                          get_backend("float64"), checks.block_limits(system))
    return {**out, **backend.tuning_limits()}


def _finish_context(params: Params, backend: Backend, controllers: Sequence[str],
                    ctrl_ctx: list[dict[str, Any]], vectors: dict[str, Any]) -> dict[str, Any]:
    numeric = backend.name
    ts = params["controller.sample_time_s"]
    plant = plant_values(params)  # the nominal model every stage used (kept per hash)
    drop = {
        "generator": GENERATOR,
        "numeric": numeric,
        "controller_names": list(controllers),
        "parameters_sha256": params.sha256(),
        "sample_time_s": ts,
        "input_ranges": {k: [iv.lo, iv.hi] for k, iv in input_ranges(params).items()},
        "plant": {
            "inertia_kg_m2": plant["A"],
            "damping_nm_s_per_rad": plant["B"],
            "lead_m": params["screw.lead_mm"] * 1e-3,
            "contact_stiffness_n_per_m": params["contact.stiffness_n_per_m"],
            "torque_limit_nm": params["drive.torque_limit_nm"],
        },
        "sensors": _sensors_context(params),
        "supervision": {  # the force loop and the supervisor's thresholds, for the README
            "trim": bool(params["trim.enabled"]),
            "trim_gain_rad_s": params["trim.gain_rad_s"],
            "trim_max_rad": params["trim.max_rad"],
            "stuck_angle_rad": params["faults.load_cell_stuck_angle_rad"],
            "force_deviation_band_n": params["faults.force_deviation_band_n"],
            "force_deviation_time_s": params["faults.force_deviation_time_s"],
        },
    }
    return {
        "drop": drop,
        "backend": backend.template_context(),
        "build": build_flags.context(backend),
        "status_bits": header_context(),
        "status_trips": trip_context(),
        "controllers": ctrl_ctx,
        "vectors": vectors,
        "ctype": backend.ctype,
        **backend.drop_constants(),
        "example": next(c for c in ctrl_ctx if c["name"] == (
            "asmc_dob" if "asmc_dob" in controllers else controllers[0])),
    }


def _sensors_context(params: Params) -> dict[str, Any]:
    """The sensor scales of the parameter file, for the README's conversions."""
    s = params.section("sensors")
    n = s["encoder_counts_per_rev"]
    ts = params["controller.sample_time_s"]
    return {"counts_per_rev": n, "rad_per_count": f"{2 * math.pi / n:.9g}",
            "rad_s_per_count_per_sample": f"{2 * math.pi / (n * ts):.9g}",
            "n_per_lsb": s["load_cell_n_per_lsb"], "offset_lsb": s["load_cell_offset_lsb"]}


def _environment() -> jinja2.Environment:
    folder = templates_dir()
    if not folder.is_dir():
        raise GenerateError(f"{folder}: template folder not found (a checkout needs the "
                            "symlink codegen/templates -> ../templates; a wheel built from the "
                            "checkout ships the folder)")
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(folder)),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
        autoescape=False,
    )


def manifest(ctx: dict[str, Any], files: Sequence[str]) -> dict[str, Any]:
    """The drop described for tools: functions, types and fields in struct order, the format
    of every field and the declared range of every input, the parameters and the command it
    was generated from, the measured cost (``asmcgen diff`` compares two of them)."""
    drop = ctx["drop"]
    numeric = drop["numeric"]
    ctype = ctx["ctype"]
    ranges = drop["input_ranges"]

    def field(f, **extra):
        frac = f.get("frac")
        return {"name": f["name"], "unit": f.get("unit", ""), "ctype": ctype, "frac_bits": frac,
                # fixed point: Qm.n of an int32_t, value = raw / 2^frac_bits; a float type: itself
                "format": numeric if frac is None else f["format"], **extra}

    status = {"name": "status", "unit": "", "ctype": "uint32_t", "frac_bits": None,
              "format": "bits"}
    controllers = {}
    for c in ctx["controllers"]:
        n = c["name"]
        controllers[n] = {
            "init": f"{n}_init", "reset": f"{n}_reset", "step": f"{n}_step",
            "selftest": f"{n}_selftest",
            "params_default": f"{n}_params_default",
            "state_type": f"{n}_state_t", "params_type": f"{n}_params_t",
            "input_type": f"{n}_input_t", "output_type": f"{n}_output_t",
            "header": f"{n}.h", "source": f"{n}.c",
            "tuning": _tuning_manifest(n, c["tuning"]),
            "discretisation": c["method"],
            "inputs": [field(f, range=ranges[f["name"]]) for f in c["inputs"]],
            "outputs": [field(f) for f in c["outputs"]] + [status],
            "state": [field(f) for f in c["states"]],
            "params": [field(p, value=p["value"], **({"bits": p["bits"]} if "bits" in p else {}))
                       for p in c["params"]],
            "vectors": len(ctx["vectors"][n]["rows"]),
            "guard_vectors": len(ctx["vectors"][n]["guard_rows"]),
        }
    return {
        "schema": MANIFEST_SCHEMA,
        "generator": drop["generator"],
        "numeric": numeric,
        "sample_time_s": drop["sample_time_s"],
        **_file_lists(files),
        "build_files": sorted(f for f in files if f in BUILD_FILES or f.endswith(".mk")),
        "build": {"cflags": ctx["build"]["cflags_text"].split(),
                  "ldflags": ctx["build"]["ldflags_text"].split(),
                  "make_fragment": "asmcgen.mk"},
        "inputs_sha256": drop["inputs_sha256"],
        "parameters": {"file": PARAMETERS_FILE, "sha256": drop["parameters_sha256"]},
        **({"coefficient_bits": drop["coefficient_bits"]}
           if drop.get("coefficient_bits") is not None else {}),
        "regenerate": drop["regenerate"],
        "status_bits": manifest_bits(),
        "status_trip_mask": trip_mask(),
        "controllers": controllers,
        "plant": drop["plant"],
        "cost": [dict(r) for r in ctx["cost"]],
        **({"schedule": {"plies": len(ctx["schedule"]["rows"]), "source": "asmcgen_schedule.c",
                         "table": "asmcgen_schedule_force", "lookup": "asmcgen_schedule_lookup",
                         "ctype": ctype, "frac_bits": ctx["schedule"]["frac"],
                         "force_n": [p["force_n"] for p in ctx["schedule"]["rows"]]}}
           if "schedule" in ctx else {}),
    }


def _tuning_manifest(n: str, t: dict[str, Any]) -> dict[str, Any]:
    """``<c>_params_compute()``: its files, types, the tuned fields with their ranges and the
    error codes."""
    return {"compute": f"{n}_params_compute", "header": f"{n}_params.h",
            "source": f"{n}_params.c", "type": f"{n}_tuning_t",
            "default": f"{n}_tuning_default", "status_type": f"{n}_tune_status_t",
            "fields": [{"name": f["field"], "key": f["key"], "ctype": "double",
                        "range": f["range"], "value": f["value"]} for f in t["tunables"]],
            "codes": {e["name"]: e["value"] for e in t["codes"]}}


def _file_lists(names: Sequence[str]) -> dict[str, list[str]]:
    """The drop's files by role (manifest and Make fragment): library sources and headers,
    self-test sources, example sources and headers."""
    return {
        "sources": sorted(f for f in names if f.endswith(".c") and f not in EXAMPLE_SOURCES
                          and f not in SELFTEST_SOURCES and not f.endswith(PARAMS_SUFFIX)),
        "selftest_sources": list(SELFTEST_SOURCES),
        # <c>_params_compute(): commissioning, double arithmetic (libgcc's soft float on a
        # core without a double FPU), a library of its own
        "params_sources": sorted(f for f in names if f.endswith(PARAMS_SUFFIX)),
        "example_sources": list(EXAMPLE_SOURCES),
        "headers": sorted(f for f in names if f.endswith(".h") and f not in EXAMPLE_HEADERS),
        "example_headers": list(EXAMPLE_HEADERS),
    }


def _file_names(backend: Backend, ctx: dict[str, Any]) -> list[str]:
    names = []
    for _, pattern, scope in backend.templates:
        names += ([pattern] if scope == "drop"
                  else [pattern.format(name=c["name"]) for c in ctx["controllers"]])
    if "schedule" in ctx:
        names += ["asmcgen_schedule.h", "asmcgen_schedule.c"]
    return names


def render_drop(ctx: dict[str, Any]) -> dict[str, str]:
    backend = _backend(ctx["drop"]["numeric"])
    env = _environment()
    lists = _file_lists(_file_names(backend, ctx))
    files: dict[str, str] = {}
    vector_bytes = 0
    for c in ctx["controllers"]:
        v = ctx["vectors"][c["name"]]
        per_row = backend.field_bytes * (len(c["inputs"]) + 2 * len(c["states"])
                                         + len(c["outputs"])) + 4
        vector_bytes += per_row * (len(v["rows"]) + len(v["guard_rows"]))
    for template, pattern, scope in backend.templates:
        tpl = env.get_template(template)
        if scope == "drop":
            files[pattern] = tpl.render(**ctx, e=ctx["example"], vector_bytes=vector_bytes,
                                        files=lists)
        else:
            for c in ctx["controllers"]:
                files[pattern.format(name=c["name"])] = tpl.render(
                    **ctx, c=c, v=ctx["vectors"][c["name"]])
    if "schedule" in ctx:
        for template, name in (("schedule.h.j2", "asmcgen_schedule.h"),
                               ("schedule.c.j2", "asmcgen_schedule.c")):
            files[name] = env.get_template(template).render(**ctx, s=ctx["schedule"])
    files[PARAMETERS_FILE] = ctx["parameters_toml"]
    files["manifest.json"] = json.dumps(manifest(ctx, list(files)), indent=2) + "\n"
    return dict(sorted(files.items()))


def _is_our_drop(path: Path) -> bool:
    try:
        doc = json.loads((path / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("generator", {}).get("name") == GENERATOR["name"]


def write_drop(files: dict[str, str], out: Path) -> None:
    """Replace ``out`` with exactly ``files``; see the module docstring for the rules."""
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise GenerateError(f"{out}: exists and is not a folder; not overwritten")
        if any(out.iterdir()) and not _is_our_drop(out):
            raise GenerateError(f"{out}: exists and has no asmcgen manifest.json; not overwritten")
    parent = out.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.new-", dir=parent))
    except OSError as exc:
        raise GenerateError(f"{parent}: cannot create the output folder: {exc.strerror}") from None
    old = None
    try:
        for name, text in files.items():
            (tmp / name).write_bytes(text.encode("utf-8"))
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=parent))
            os.replace(out, old / out.name)
        os.replace(tmp, out)
    except OSError as exc:
        if old is not None and (old / out.name).exists() and not out.exists():
            os.replace(old / out.name, out)  # put the previous drop back
        shutil.rmtree(tmp, ignore_errors=True)
        raise GenerateError(f"{out}: cannot write the drop: {exc.strerror or exc}") from None
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def generate(params: Params, numeric: str = "float32", controllers: Sequence[str] | None = None,
             out: Path | str = "generated/float32", schedule: bool = False,
             cost: Sequence[Mapping[str, str]] | None = None, *,
             evidence: Evidence, cost_file: str | None = None,
             params_binding: str = "runtime") -> dict[str, str]:
    files = render_drop(drop_context(params, numeric, controllers, schedule, cost,
                                     evidence=evidence, cost_file=cost_file,
                                     params_binding=params_binding))
    write_drop(files, Path(out))
    return files
