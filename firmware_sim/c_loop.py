"""Closed loop with plant and controller both in C, for sweeps of thousands of runs.

The plant's equation of motion is printed to C from the SymPy model of
``codegen.derive_plant`` (A, B and T_d = (b/2pi)(F_pn + f), with the contact and friction laws
of the simulated plant substituted), integrated with the same RK4 on the same sub-steps as
``firmware_sim.plant``; the sensors are the same (encoder rounding, filtered backward
difference, load-cell noise taken from the same random sequence, passed in). The controller is
the generated drop's, called directly. Host-only code: it uses <math.h>. The C is
``templates/c_loop/loop.c.j2`` (and ``loop.h.j2``, the cffi declarations) rendered with the
environment of ``codegen.generate`` from the plain context of :func:`loop_context`.

Run-time perturbations for Monte Carlo sweeps (``CLoop.run``; none needs a rebuild): the axis
scales of ``AxisConstants.scaled``, the load-cell noise scale, whole samples of extra delay on
the torque command and a scale on the encoder count. The defaults give the loop of
``firmware_sim.closed_loop`` exactly. ``firmware_sim.c_batch`` steps many runs together (the
same inputs, :meth:`CLoop.prepare`; the same sample-level C, ``sample.c.j2``; the plant in
struct-of-arrays form).
"""
from __future__ import annotations

import hashlib
import math
import platform
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import sympy as sp
from sympy.printing.c import C99CodePrinter

from codegen.derive_plant import F_pn, derive_plant, f
from codegen import controllers as registry
from codegen.params import Params
from codegen.backends import get_backend
from codegen.files import atomic_write
from firmware_sim.cbuild import (DEFAULT_CACHE, HOST_CFLAGS, cached_drop, cached_extension,
                                 host_cpu_flags)
from firmware_sim.scenarios import Scenario, build_scenario

PLANT_FIELDS = ("inv_inertia", "damping", "r", "fc", "inv_vs", "kc", "cc", "inv_tau", "tmax",
                "ripple", "n_ripple", "wav_a", "wav_w", "pulse", "pulse_t0", "pulse_t1",
                "wav_ph", "kt", "karnopp", "mu_c", "mu_s", "inv_vstr", "n0", "n_f", "t_sd",
                "v_st", "a_over_tst", "ecc_a", "ecc_w", "ecc_ph", "tow_h", "tow_p", "tow_w",
                "tow_e", "tow_t0", "k_change", "k_t0", "k_ramp", "quantum")


def plant_rhs() -> tuple[list[tuple[sp.Symbol, sp.Expr]], list[sp.Expr]]:
    """omega' and T_m' of the SymPy model over the plant fields, the state (theta, omega,
    torque), the time t, the command cmd and the locals h, dh (surface height and rate) and ks
    (contact stiffness scale) of the time point: their common subexpressions (canonical
    order) and the two expressions."""
    s = {n: sp.Symbol(n, real=True) for n in PLANT_FIELDS}
    theta, omega, torque, t, cmd = sp.symbols("theta omega torque t cmd", real=True)
    h, dh, ks = sp.symbols("h dh ks", real=True)
    r = s["r"]
    v = r * omega
    delta = r * theta - h
    vrel = v - dh
    force = sp.Piecewise((sp.Max(0, s["kc"] * ks * delta + s["cc"] * ks * vrel), delta > 0),
                         (0, True))
    load = sp.Piecewise((s["pulse"], (t >= s["pulse_t0"]) & (t < s["pulse_t1"])), (0, True))
    ripple = s["ripple"] * sp.sin(s["n_ripple"] * theta)
    motor = s["kt"] * torque
    # Karnopp (karnopp = 1): the torque every other term leaves, the normal force of the guide
    # (weight and gib preload, plus the moment of the roller force), stuck or sliding
    net = motor + ripple + load - r * force - s["damping"] * omega
    normal = s["n0"] + s["n_f"] * force
    brk = r * normal * s["mu_s"] + s["t_sd"]
    stuck = sp.Min(sp.Max(net + s["a_over_tst"] * omega, -brk), brk)
    g = s["mu_c"] + (s["mu_s"] - s["mu_c"]) * sp.exp(-(v * s["inv_vstr"]) ** 2)
    sliding = sp.sign(v) * (r * normal * g + s["t_sd"])
    karnopp = sp.Piecewise((stuck, sp.Abs(v) < s["v_st"]), (sliding, True))
    friction = sp.Piecewise((s["fc"] * sp.tanh(v * s["inv_vs"]), s["karnopp"] < 0.5),
                            (karnopp / r, True))
    derived = derive_plant()
    b = sp.Symbol("b", positive=True)
    # T_d of the reduced model with the simulated contact and friction laws substituted
    t_d = derived.T_d.subs({F_pn: force, f: friction}).subs(b / (2 * sp.pi), r).subs(b, 2 * sp.pi * r)
    domega = (motor + ripple + load - t_d - s["damping"] * omega) * s["inv_inertia"]
    dtorque = (cmd - torque) * s["inv_tau"]
    return sp.cse([domega, dtorque], symbols=sp.numbered_symbols("x", real=True),
                  order="canonical")


# the elementary functions of the loops' C: ours (templates/c_loop/elem.c.j2), the same in the
# scalar and the batch loop, which vectorise; libm's are not what a vector lane computes
ELEMENTARY = {"sin": "asmcgen_sin", "cos": "asmcgen_cos", "tanh": "asmcgen_tanh",
              "exp": "asmcgen_exp"}


def plant_rhs_c() -> tuple[list[tuple[str, str]], str, str]:
    """C of omega' and T_m' from the SymPy model, over pp->... and the locals h, dh (surface
    height and rate) and ks (contact stiffness scale) of the time point: (shared
    subexpressions as (name, C), omega', T_m')."""
    shared, (domega, dtorque) = plant_rhs()

    class P(C99CodePrinter):
        def _print_Symbol(self, e):
            return f"pp->{e.name}" if e.name in PLANT_FIELDS else e.name

    pr = P({"user_functions": ELEMENTARY})
    return [(n.name, pr.doprint(e)) for n, e in shared], pr.doprint(domega), pr.doprint(dtorque)


AVX2 = ("-mavx2", "-mfma")
AVX512 = (*AVX2, "-mavx512f", "-mavx512dq", "-mavx512vl", "-mprefer-vector-width=512")


def host_isa_flags() -> tuple[str, ...]:
    """The host's vector ISA for the C loops, the scalar and the batch loop alike: on an
    x86-64 CPU with AVX2 and FMA, ``-mavx2 -mfma`` (4 doubles per vector), and with AVX-512
    (F, DQ, VL) as well, those and 512-bit vectors (8 doubles per vector: the batch loop runs
    about 1.4x faster); else nothing. FMA only where elem.c.j2 writes it (``-ffp-contract=off``
    stays), so the vector width changes no value: tests/test_c_loop_isa.py holds the scalar
    loop built for AVX-512 against the one built for AVX2, bit for bit."""
    x86 = platform.machine() in ("x86_64", "AMD64")
    cpu = host_cpu_flags()
    if not (x86 and {"avx2", "fma"} <= cpu):
        return ()
    return AVX512 if {"avx512f", "avx512dq", "avx512vl"} <= cpu else AVX2


def loop_cflags() -> tuple[str, ...]:
    """The scalar C loop's compiler flags: the host build's and the host's vector ISA."""
    return (*HOST_CFLAGS, *host_isa_flags())


MAX_DELAY_SAMPLES = 64
# the C of the loop: Jinja templates rendered with codegen.generate's environment
LOOP_TEMPLATES = ("c_loop/loop.c.j2", "c_loop/loop.h.j2")


def loop_context(numeric: str, controllers,
                 param_fields: Mapping[str, Sequence[str]] | None = None) -> dict[str, Any]:
    """Plain data for templates/c_loop/: the plant's right-hand side as C expressions, the
    controllers' names and C type, the fields of each controller's parameter struct (the
    run may bring its own values for them), the delay line's length."""
    shared, domega, dtorque = plant_rhs_c()
    param_fields = param_fields or {}
    return {
        "fields": list(PLANT_FIELDS),
        "shared": [{"name": n, "expr": e} for n, e in shared],
        "domega": domega,
        "dtorque": dtorque,
        "controllers": list(controllers),
        "param_fields": {c: list(param_fields.get(c, ())) for c in controllers},
        "ctype": get_backend(numeric).ctype,
        "max_delay": MAX_DELAY_SAMPLES,
        "nhist": MAX_DELAY_SAMPLES + 1,
        "rk4": True,  # the scalar RK4 of plant.c.j2 (the batch loop has its own)
    }


def loop_sources(ctx: dict[str, Any]) -> tuple[str, str]:
    """(loop.c, loop.h) for a context of :func:`loop_context`; loop.h is also the cffi cdef."""
    return loop_sources_of(LOOP_TEMPLATES, ctx)


def loop_sources_of(templates: tuple[str, str], ctx: dict[str, Any]) -> tuple[str, str]:
    """(source, header) of a C loop's two templates rendered from ``ctx``."""
    from codegen.generate import _environment

    env = _environment()
    source, header = templates
    return env.get_template(source).render(**ctx), env.get_template(header).render(**ctx)


def controller_param_values(params: Params, name: str, fields: Sequence[str],
                            derived_ts: float | None = None) -> list[float]:
    """The values of a controller's parameter struct (``fields``, the drop's order) for the
    nominal parameters ``params``: what a drop generated from ``params`` holds in
    ``<name>_params_default`` (its parameters by the tuning rule, then the hoisted
    coefficients), computed as ``codegen.c_context`` does. The discrete system's structure
    and coefficient expressions do not depend on the sample time (Ts is a parameter of them),
    so ``derived_ts`` may name the sample time of a system already derived (default
    ``params``' own)."""
    from codegen.derive_control import derive_controller, param_values

    ts = params["controller.sample_time_s"] if derived_ts is None else derived_ts
    system = derive_controller(name, params["controller.discretisation"], ts,
                               bool(params["trim.enabled"]))
    values = param_values(name, params)
    values = {**values, **system.coefficient_values(values)}
    return [float(values[f]) for f in fields]


def build_module(stem: str, src: str, cdef: str, drop: Path | None, controllers: Sequence[str],
                 cflags: Sequence[str], libraries: Sequence[str] = ("m",)) -> Any:
    """The cffi module of a C loop (``stem``.c = ``src``, ``stem``.h = ``cdef``) with the drop's
    controllers (``drop`` None: no drop), compiled with ``cflags`` and linked with
    ``libraries``; cached by a hash of all of them (build cache), loaded once per process."""
    key = "\0".join([src, str(drop), *cflags, *libraries])
    modname = f"_asmcgen_{stem}_{hashlib.sha256(key.encode()).hexdigest()[:16]}"

    def configure(ffi, outdir):
        ffi.cdef(cdef)
        atomic_write(outdir / f"{stem}.h", cdef.encode())  # same bytes from any process
        atomic_write(outdir / f"{stem}.c", src.encode())
        ffi.set_source(modname, f'#include "{stem}.h"\n', sources=[str(outdir / f"{stem}.c")]
                       + [str(drop / f"{c}.c") for c in controllers],
                       include_dirs=[*([str(drop)] if drop else []), str(outdir)],
                       extra_compile_args=list(cflags), libraries=list(libraries))

    return cached_extension(modname, DEFAULT_CACHE / modname, configure)


class CLoop:
    """Plant and controller in C for one parameter file and numeric type (float drops).

    The drop is generated from ``params``; a run may bring other nominal parameters for the
    controller (``controller_params``: another bandwidth, switching gain or sample time), whose
    parameter-struct values are computed as the generator would and passed in; the law's
    structure (discretisation, load-cell trim) must be the drop's."""

    def __init__(self, params: Params, numeric: str = "float64", substeps: int = 10):
        if get_backend(numeric).integer:
            raise ValueError(f"numeric '{numeric}': the C loop runs the float drops")
        self.params, self.numeric, self.substeps = params, numeric, substeps
        controllers = registry.names()
        drop = cached_drop(params, numeric, controllers)
        man = json.loads((drop / "manifest.json").read_text())
        self.param_fields = {c: [p["name"] for p in man["controllers"][c]["params"]]
                             for c in controllers}
        self.mod = self._build(drop, controllers)
        self._values: dict[tuple[str, str], Any] = {}
        self._scenarios: dict[str, Scenario] = {}
        self._by_object: dict[tuple[str, int], tuple[Params, tuple[str, str]]] = {}

    def _build(self, drop: Path, controllers) -> Any:
        src, cdef = loop_sources(loop_context(self.numeric, controllers, self.param_fields))
        return build_module("loop", src, cdef, drop, controllers, loop_cflags())

    def controller_values(self, name: str, params: Params) -> np.ndarray:
        """The parameter struct of controller ``name`` for the nominal parameters ``params``
        (cached by the hash of the sections it can depend on, and by the object: a sweep passes
        the same one again and again)."""
        seen = self._by_object.get((name, id(params)))
        if seen is not None and seen[0] is params:
            return self._values[seen[1]]
        for key in ("controller.discretisation", "trim.enabled"):
            if params[key] != self.params[key]:
                raise ValueError(f"controller parameters: {key} = {params[key]!r}, the drop "
                                 f"was generated with {self.params[key]!r}")
        # a law's numbers come from the shared sections and its own (Controller.gains reads its
        # section only): the other controllers' sections do not enter the key
        others = set(registry.names()) - {name}
        doc = {k: v for k, v in params.values.items() if k not in others}
        key = (name, hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest())
        if key not in self._values:
            self._values[key] = np.array(
                controller_param_values(params, name, self.param_fields[name],
                                        self.params["controller.sample_time_s"]), dtype=float)
        self._by_object[(name, id(params))] = (params, key)  # the object kept: its id stays its
        return self._values[key]

    def plant_params(self, scenario: "str | Scenario", **scale: float
                     ) -> tuple[dict[str, float], Scenario]:
        """The fields of ``plant_params_t`` for a scenario and the axis scales, and the
        scenario."""
        if isinstance(scenario, str):  # built once per name (the loop's parameters are fixed)
            if scenario not in self._scenarios:
                self._scenarios[scenario] = build_scenario(scenario, self.params)
            scenario = self._scenarios[scenario]
        sc = scenario
        ax = sc.plant.scaled(**scale) if scale else sc.plant
        d = sc.disturbances
        tow = d.tow_step_m != 0.0 and d.feed_speed_m_s > 0.0
        tow_p, tow_w, tow_e = d.tow_periods_s() if tow else (1.0, 0.0, 0.0)
        values = {
            "inv_inertia": 1.0 / ax.inertia_kg_m2, "damping": ax.damping_nm_s_per_rad,
            "r": ax.lead_over_2pi_m_per_rad, "fc": ax.coulomb_friction_n,
            "inv_vs": 1.0 / ax.friction_smoothing_m_s, "kc": ax.contact_stiffness_n_per_m,
            "cc": ax.contact_damping_n_s_per_m,
            "inv_tau": 1.0 / ax.current_loop_tau_s if ax.current_loop_tau_s > 0 else 0.0,
            "tmax": ax.torque_limit_nm, "ripple": ax.torque_ripple_nm * d.ripple_scale,
            "n_ripple": float(ax.ripple_periods_per_rev),
            "wav_a": d.waviness_amplitude_m,
            "wav_w": d.waviness_rad_s if d.waviness_amplitude_m else 0.0,
            "pulse": d.load_pulse_nm, "pulse_t0": d.load_pulse_start_s,
            "pulse_t1": d.load_pulse_start_s + d.load_pulse_length_s,
            "wav_ph": d.waviness_phase_rad, "kt": ax.torque_constant_scale,
            "karnopp": float(ax.friction_model == 1), "mu_c": ax.kinetic_coefficient,
            "mu_s": ax.static_coefficient, "inv_vstr": 1.0 / ax.stribeck_velocity_m_s,
            "n0": ax.normal_force_n, "n_f": ax.normal_per_force, "t_sd": ax.screw_drag_nm,
            "v_st": ax.stick_velocity_m_s,
            "a_over_tst": ax.inertia_kg_m2 / ax.stick_time_constant_s,
            "ecc_a": d.eccentricity_m,
            "ecc_w": d.eccentricity_rad_s if d.eccentricity_m else 0.0,
            "ecc_ph": d.eccentricity_phase_rad,
            "tow_h": d.tow_step_m if tow else 0.0, "tow_p": tow_p, "tow_w": tow_w,
            "tow_e": tow_e, "tow_t0": d.tow_start_s,
            "k_change": d.stiffness_change, "k_t0": d.stiffness_change_start_s,
            "k_ramp": d.stiffness_change_ramp_s, "quantum": float(sc.torque_quantum_nm),
        }
        if d.surface_offset_m != 0.0:
            raise ValueError("the C loop has no surface offset (layup): use the Python loop")
        return {k: float(v) for k, v in values.items()}, sc

    def run(self, scenario: "str | Scenario", controller: str, noise_scale: float = 1.0,
            delay_samples: int = 0, encoder_scale: float = 1.0, seed: int | None = None,
            controller_params: Params | None = None, substeps: int | None = None,
            **scale: float) -> dict[str, np.ndarray]:
        """One closed-loop run; run-time perturbations, no rebuild:

        - ``scenario``: a name (built from the loop's parameters) or a :class:`Scenario` (its
          true plant, disturbances, reference and drive I/O);
        - ``noise_scale``: multiplies the load-cell noise sigma (same random sequence);
        - ``delay_samples``: whole samples of extra delay on the torque command, added to the
          scenario's ``command_delay_samples``, in all 0 to ``MAX_DELAY_SAMPLES`` (the plant
          receives the command of that many samples earlier, torque 0 before the first); 0 is
          the loop of ``firmware_sim.closed_loop``;
        - ``encoder_scale``: multiplies the encoder count (the angle quantisation step), so
          the quantisation noise of the angle and of the speed estimate derived from it;
        - ``seed``: the load-cell noise seed (default ``sensors.noise_seed``);
        - ``controller_params``: the controller's nominal parameters (default the loop's);
          their sample time is the loop's;
        - ``substeps``: RK4 sub-steps per sample (default the loop's);
        - ``**scale``: ``inertia``, ``damping``, ``stiffness``, ``friction``,
          ``torque_constant`` multipliers of the simulated axis (``AxisConstants.scaled``).

        ``torque`` is the controller's command at each sample (before the delay);
        ``status`` its status bits; ``force_meas`` what the load cell reported.
        """
        run = self.prepare(scenario, controller, noise_scale, delay_samples, encoder_scale, seed,
                           controller_params, **scale)
        n = run.n
        force, torque, status = np.empty(n), np.empty(n), np.empty(n, dtype=np.uint32)
        ffi = self.mod.ffi
        rc = getattr(self.mod.lib, f"run_{controller}")(
            ffi.new("plant_params_t *", run.pp), ffi.cast("double *", run.cpar.ctypes.data), n, run.ts,
            self.substeps if substeps is None else int(substeps), run.q_enc, run.alpha,
            ffi.cast("double *", run.noise.ctypes.data), run.f_step, run.t_step, run.delay,
            ffi.cast("double *", force.ctypes.data), ffi.cast("double *", torque.ctypes.data),
            ffi.cast("uint32_t *", status.ctypes.data))
        if rc != 0:
            raise RuntimeError(f"run_{controller} returned {rc}")
        return run.result(force, torque, status)

    def prepare(self, scenario: "str | Scenario", controller: str, noise_scale: float = 1.0,
                delay_samples: int = 0, encoder_scale: float = 1.0, seed: int | None = None,
                controller_params: Params | None = None, **scale: float) -> "Prepared":
        """The inputs of one run of :meth:`run` (same arguments, checked), as the C takes
        them: shared by the scalar loop and the batch loop (``firmware_sim.c_batch``)."""
        pp, sc = self.plant_params(scenario, **scale)
        d = int(delay_samples) + int(sc.command_delay_samples)
        if int(delay_samples) != delay_samples or not 0 <= d <= MAX_DELAY_SAMPLES:
            raise ValueError(f"delay_samples {delay_samples!r}: expected an integer in "
                             f"[0, {MAX_DELAY_SAMPLES}] with the scenario's own")
        if not (math.isfinite(encoder_scale) and encoder_scale > 0):
            raise ValueError(f"encoder_scale {encoder_scale!r}: expected a finite value > 0")
        p = self.params if controller_params is None else controller_params
        cpar = self.controller_values(controller, p)
        ts = p["controller.sample_time_s"]
        n = int(round(sc.duration_s / ts)) + 1
        s = p.section("sensors")
        q = 2.0 * math.pi / s["encoder_counts_per_rev"] * encoder_scale
        tau = s["velocity_filter_tau_s"]
        alpha = math.exp(-ts / tau) if tau > 0 else 0.0
        rng = np.random.default_rng(s["noise_seed"] if seed is None else seed)
        noise = np.ascontiguousarray(rng.standard_normal(n) * s["load_cell_noise_n"] * noise_scale)
        return Prepared(pp, cpar, n, ts, q, alpha, noise, float(sc.force_step_n),
                        float(sc.step_time_s), d)


@dataclass(frozen=True)
class Prepared:
    """One run's inputs as the C loop takes them (:meth:`CLoop.prepare`)."""
    pp: dict[str, float]  # the fields of plant_params_t
    cpar: np.ndarray  # the controller's parameter struct values
    n: int  # samples
    ts: float  # sample time (s)
    q_enc: float  # encoder quantisation step (rad)
    alpha: float  # velocity filter pole
    noise: np.ndarray  # load-cell noise per sample (N)
    f_step: float
    t_step: float
    delay: int  # whole samples of command delay, the scenario's included

    def result(self, force: np.ndarray, torque: np.ndarray,
               status: np.ndarray) -> dict[str, np.ndarray]:
        """The record of :meth:`CLoop.run` from the loop's outputs."""
        return {"t": np.arange(self.n) * self.ts, "force": force, "torque": torque,
                "status": status, "force_meas": force + self.noise}
