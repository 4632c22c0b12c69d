"""The controllers' SymPy laws and their numbers: registry -> continuous law -> discrete system.

Every controller is a module of ``codegen.controllers`` (or a file loaded with
``--controller-file``); this module is the one way in for the stages after it: the continuous
law with the shared part added, the discrete system for a sample time and method, and the
numbers of the law's parameters from a parameter file.

Pure but for one read: the committed derivation of the built-in laws
(:mod:`codegen.derived_laws`).
"""
from __future__ import annotations

from functools import lru_cache

from codegen import controllers, derived_laws
from codegen.controllers import common
from codegen.derive_plant import derive_plant
from codegen.discrete import ContinuousLaw, DiscreteSystem, discretise
from codegen.params import Params


def continuous_law(name: str, trim: bool = False) -> ContinuousLaw:
    return _law(controllers.get(name), bool(trim))


@lru_cache(maxsize=64)
def _law(c, trim: bool) -> ContinuousLaw:
    """The law of controller object ``c`` (immutable: assembled once per process)."""
    return controllers.assembled(c, trim)


@lru_cache(maxsize=64)
def _derive(c, method: str, sample_time_s: float, trim: bool) -> DiscreteSystem:
    law = _law(c, trim)
    if controllers.is_builtin(c):  # the committed derivation, if it is up to date
        stored = derived_laws.load(c.name, method, trim, law, sample_time_s)
        if stored is not None:
            return stored
    try:
        return discretise(law, method, sample_time_s, common.Ts)
    except ValueError as exc:
        if "circular" in str(exc):
            raise controllers.ControllerError(f"{c.origin}: algebraic loop in '{c.name}': "
                                              f"{exc}") from None
        raise


def derive_controller(name: str, method: str, sample_time_s: float,
                      trim: bool = False) -> DiscreteSystem:
    return _derive(controllers.get(name), method, float(sample_time_s), bool(trim))


def system_for(params: Params, name: str) -> DiscreteSystem:
    """The discrete system of controller ``name`` with the options of a parameter file."""
    return derive_controller(name, params["controller.discretisation"],
                             params["controller.sample_time_s"], bool(params["trim.enabled"]))


@lru_cache(maxsize=1)
def _plant_derivation():
    return derive_plant()  # pure: the same expressions every time


_PLANT_VALUES: dict[str, dict[str, float]] = {}


def plant_values(params: Params) -> dict[str, float]:
    """The controller's nominal model: the SymPy plant derivation at the file's values (kept
    per parameter hash: every stage of a drop asks for it)."""
    key = params.sha256()
    if key not in _PLANT_VALUES:
        _PLANT_VALUES[key] = _plant_derivation().numeric(params)
    return dict(_PLANT_VALUES[key])


def common_values(params: Params, plant: dict[str, float] | None = None) -> dict[str, float]:
    """Numbers of the shared parameters (codegen.controllers.common.COMMON_PARAMS)."""
    plant = plant_values(params) if plant is None else plant
    c = params.section("controller")
    return {
        "Ts": c["sample_time_s"], "torque_limit": params["drive.torque_limit_nm"],
        "inertia": plant["A"], "damping": plant["B"], "lead_over_2pi": plant["lead_over_2pi"],
        "force_per_rad": params["contact.stiffness_n_per_m"] * plant["lead_over_2pi"],
        "wn": c["prefilter_bandwidth_rad_s"],
        "k_trim": params["trim.gain_rad_s"], "trim_max": params["trim.max_rad"],
        "jump_max": params["faults.encoder_jump_max_rad"],
        "stuck_angle": params["faults.load_cell_stuck_angle_rad"],
        "dev_band": params["faults.force_deviation_band_n"],
        "dev_samples": float(round(params["faults.force_deviation_time_s"] / c["sample_time_s"])),
    }


def param_values(name: str, params: Params) -> dict[str, float]:
    """Numbers for the parameter symbols of controller ``name``: the shared ones, and the
    law's own from its tuning rule (``Controller.gains``) on its parameter section. A and B
    come from the SymPy plant derivation evaluated at the parameter file's values (the
    controller's nominal model)."""
    c = controllers.get(name)
    plant = plant_values(params)
    values = {**common_values(params, plant), **c.gains(params.section(name), plant)}
    law = continuous_law(name, bool(params["trim.enabled"]))
    missing = [p.name for p in law.params if p.name not in values]
    if missing:
        raise controllers.ControllerError(
            f"{c.origin}: gains() of '{name}' gives no value for {', '.join(missing)}")
    return {p.name: float(values[p.name]) for p in law.params}
