"""Parameter file: schema, loading, overrides and validation.

The parameter file is TOML. Every entry is an inline table ``{value = ..., source = "..."}``;
the unit is part of the key name. :func:`schema` is the single list of keys the tool accepts
(the core sections here, one section per controller from ``codegen.controllers``), with the type
and range of each. :func:`load_params` returns a :class:`Params` whose values have
all been checked, or raises :class:`ConfigError` naming the file, the key, the value and what was
expected.

This module touches nothing but the file it is asked to read.
"""
from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping

from codegen import controllers
from codegen.schema import Spec, choice, integer, nonneg, number, positive

DEFAULT_PARAMS_NAME = "default_params.toml"
# The force-deviation counter counts samples: at most this many, so that every count is exact
# in float32 (2^24) and fits the fixed-point formats with room to spare.
MAX_DEVIATION_SAMPLES = 1_000_000
# significant bits of a fixed-point product coefficient (fixed.coefficient_bits)
COEFFICIENT_BITS = (16, 32)


class ConfigError(Exception):
    """A parameter file or override is not acceptable. The message is meant for the user."""


# The sections that belong to no controller; each controller brings its own section
# (codegen.controllers), so the full schema is :func:`schema`.
CORE_SCHEMA: dict[str, dict[str, Spec]] = {
    "motor": {
        "rotor_inertia_kg_m2": positive(10.0),
        "damping_nm_s_per_rad": nonneg(100.0),
        "resistance_ohm": positive(1e3),
        "pole_pairs": integer(1, 64),
        "pole_arc_coefficient": positive(100.0),
        "flux_mwb": positive(1e4),
        "turns": integer(1, 100000),
    },
    "screw": {
        "lead_mm": positive(100.0),
        "diameter_mm": positive(200.0),
        "length_mm": positive(1e4),
        "density_kg_m3": positive(3e4),
        "damping_nm_s_per_rad": nonneg(100.0),
    },
    "slide": {
        "mass_kg": positive(1e4),
        "damping_n_s_per_m": nonneg(1e6),
    },
    "friction": {
        "coefficient": nonneg(2.0),
        "slope_deg": number(0.0, 90.0),
        "k_prime": nonneg(10.0),
        "gravity_m_s2": nonneg(100.0),
        "smoothing_velocity_m_s": positive(1.0),
    },
    "guide": {
        "model": integer(0, 1),
        "static_coefficient": nonneg(2.0),
        "stribeck_velocity_m_s": positive(1.0),
        "preload_n": nonneg(1e5),
        "roller_arm_mm": nonneg(1e4),
        "pad_spacing_mm": positive(1e4),
        "screw_drag_nm": nonneg(100.0),
        "stick_velocity_m_s": positive(1.0),
        "stick_time_constant_s": positive(1.0),
    },
    "contact": {
        "stiffness_n_per_m": positive(1e10),
        "damping_n_s_per_m": nonneg(1e7),
    },
    "drive": {
        "torque_limit_nm": positive(1e4),
        "current_loop_tau_s": nonneg(1.0),
        "torque_ripple_nm": nonneg(1e3),
        "ripple_periods_per_rev": integer(0, 1000),
        "torque_constant_error": number(-0.9, 10.0),
        "torque_quantum_nm": nonneg(1e3),
        "command_delay_samples": integer(0, 64),
    },
    "sensors": {
        "encoder_counts_per_rev": integer(4, 2**31 - 1),
        "velocity_filter_tau_s": nonneg(1.0),
        "load_cell_noise_n": nonneg(1e4),
        "noise_seed": integer(0, 2**32 - 1),
        "load_cell_n_per_lsb": positive(1e3),
        "load_cell_offset_lsb": number(-(2.0**31), 2.0**31 - 1),
    },
    "controller": {
        "sample_time_s": number(1e-6, 1.0),
        "discretisation": choice("euler", "tustin"),
        "prefilter_bandwidth_rad_s": positive(1e5),
    },
    "reference": {
        "force_step_n": nonneg(1e6),
        "step_time_s": nonneg(1e3),
        "duration_s": positive(1e3),
        "settle_window_s": nonneg(1e3),
    },
    "disturbance": {
        "waviness_amplitude_um": nonneg(1e4),
        "waviness_wavelength_mm": positive(1e5),
        "feed_speed_m_s": nonneg(100.0),
        "ripple_scale": nonneg(1e3),
        "load_pulse_nm": number(-1e4, 1e4),
        "load_pulse_start_s": nonneg(1e3),
        "load_pulse_length_s": nonneg(1e3),
    },
    "process": {
        "tow_step_height_um": nonneg(1e4),
        "tow_step_spacing_mm": positive(1e5),
        "tow_step_width_mm": positive(1e5),
        "tow_step_edge_mm": nonneg(1e5),
        "tow_step_start_s": nonneg(1e3),
        "eccentricity_um": nonneg(1e4),
        "roller_radius_mm": positive(1e4),
        "stiffness_change": number(-0.9, 10.0),
        "stiffness_change_start_s": nonneg(1e3),
        "stiffness_change_ramp_s": nonneg(1e3),
    },
    "fixed": {
        "theta_min_rad": number(-1e3, 1e3),
        "theta_max_rad": number(-1e3, 1e3),
        "omega_max_rad_s": positive(1e5),
        "force_ref_max_n": positive(1e6),
        "force_min_n": number(-1e6, 1e6),
        "force_max_n": number(-1e6, 1e6),
        "margin_pct": nonneg(400.0),
        "coefficient_bits": integer(16, 32),
    },
    "faults": {
        "encoder_jump_max_rad": positive(1e3),
        "load_cell_stuck_angle_rad": positive(1e3),
        "force_deviation_band_n": positive(1e6),
        "force_deviation_time_s": positive(1e3),
    },
    "trim": {
        "enabled": integer(0, 1),
        "gain_rad_s": nonneg(1e4),
        "max_rad": positive(1e3),
    },
    "layup": {
        "plies": integer(1, 10000),
        "ply_thickness_mm": positive(100.0),
        "platform_thickness_mm": positive(1e4),
        "modulus_ratio": positive(1e6),
        "outer_ply_force_n": nonneg(1e6),
    },
    "layup_run": {
        "ply_duration_s": positive(1e3),
        "thickness_scale": positive(10.0),
        "stiffness_change_per_ply": number(-0.5, 1.0),
        "ply_ramp_s": nonneg(10.0),
    },
    "mismatch": {
        "inertia_scale": positive(100.0),
        "damping_scale": nonneg(100.0),
        "stiffness_scale": positive(100.0),
        "friction_scale": nonneg(100.0),
    },
}


# The section of commissioning ranges: ``"<section>.<key>" = {value = [lo, hi], ...}`` for a
# parameter the drop's ``<c>_params_compute()`` may retune. Its keys are optional (only those
# present are declared); a key is one of SHARED_TUNABLE or a number of a controller's section.
TUNING = "tuning"
SHARED_TUNABLE = ("drive.torque_limit_nm", "trim.gain_rad_s")


def schema() -> dict[str, dict[str, Spec]]:
    """Every section the tool accepts now: the core ones, one per registered controller and
    [tuning] (whose keys are optional)."""
    full = dict(CORE_SCHEMA)
    for c in controllers.all_controllers():
        if c.name in CORE_SCHEMA or c.name == TUNING:
            raise ConfigError(f"{c.origin}: controller name '{c.name}' clashes with the "
                              f"parameter section [{c.name}]")
        full[c.name] = dict(c.section)
    full[TUNING] = {dotted: Spec("range") for dotted in tunable_keys(full)}
    return full


def tunable_keys(full: Mapping[str, Mapping[str, Spec]]) -> list[str]:
    """The keys [tuning] may declare a range of: the shared ones, then every number of every
    controller's section."""
    own = [f"{c.name}.{k}" for c in controllers.all_controllers()
           for k, spec in full[c.name].items() if spec.kind == "float"]
    return [*SHARED_TUNABLE, *own]


def tuning_ranges(params: "Params") -> dict[str, tuple[float, float]]:
    """The declared commissioning ranges: dotted key -> (lo, hi), in schema order."""
    declared = params.values.get(TUNING, {})
    return {k: (float(v[0]), float(v[1])) for k, v in declared.items()}


@dataclass(frozen=True)
class Params:
    """Validated parameter values. ``values[section][key]`` is a float, int or str."""

    values: Mapping[str, Mapping[str, Any]]
    sources: Mapping[str, Mapping[str, str]]
    origin: str

    def __getitem__(self, dotted: str) -> Any:
        section, key = dotted.split(".", 1)
        return self.values[section][key]

    def section(self, name: str) -> Mapping[str, Any]:
        return self.values[name]

    def replace(self, changes: Mapping[str, Any]) -> "Params":
        """A copy with some values changed (dotted keys), validated again."""
        values = {s: dict(v) for s, v in self.values.items()}
        sources = {s: dict(v) for s, v in self.sources.items()}
        for dotted, value in changes.items():
            section, key = _split_key(dotted, self.origin)
            _check_known(section, key, self.origin)
            values[section][key] = _check_value(self.origin, dotted, schema()[section][key],
                                                value)
            sources[section][key] = "derived"
        _check_cross(self.origin, values)
        return Params(values, sources, self.origin)

    def canonical_json(self) -> str:
        """The values as sorted JSON: the same parameters always give the same bytes."""
        return json.dumps(self.values, sort_keys=True, separators=(",", ":"), allow_nan=False)

    def sha256(self) -> str:
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()


def _split_key(dotted: str, origin: str) -> tuple[str, str]:
    parts = dotted.split(".")
    if parts[0] == TUNING and len(parts) == 3 and all(parts):  # tuning.<section>.<key>
        return TUNING, f"{parts[1]}.{parts[2]}"
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"{origin}: key '{dotted}': expected 'section.key', e.g. 'motor.turns'")
    return parts[0], parts[1]


def _check_known(section: str, key: str, origin: str) -> None:
    full = schema()
    if section not in full:
        raise ConfigError(
            f"{origin}: unknown section '{section}': expected one of {', '.join(full)} (a "
            "controller's section needs its controller: --controller-file)"
        )
    if key not in full[section]:
        raise ConfigError(
            f"{origin}: unknown key '{section}.{key}': expected one of "
            + ", ".join(full[section])
        )


def _check_value(origin: str, dotted: str, spec: Spec, value: Any) -> Any:
    def bad() -> ConfigError:
        return ConfigError(f"{origin}: key '{dotted}' = {value!r}: expected {spec.describe()}")

    if spec.kind == "choice":
        if not isinstance(value, str) or value not in spec.choices:
            raise bad()
        return value
    if spec.kind == "range":
        return _check_range(origin, dotted, value)
    if isinstance(value, bool):
        raise bad()
    if spec.kind == "int":
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int):
            raise bad()
    else:
        if not isinstance(value, (int, float)):
            raise bad()
        value = float(value)
        if not math.isfinite(value):
            raise bad()
    if spec.lo is not None and (value <= spec.lo if spec.lo_open else value < spec.lo):
        raise bad()
    if spec.hi is not None and value > spec.hi:
        raise bad()
    return value


def _check_range(origin: str, dotted: str, value: Any) -> list[float]:
    """A [tuning] entry: [lo, hi], lo <= hi, both accepted by the key's own spec."""
    section, key = dotted.split(".", 1)[1].split(".", 1)
    spec = schema()[section][key]
    expected = f"expected [lo, hi] with lo <= hi, each {spec.describe()}"
    if (not isinstance(value, list) or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)):
        raise ConfigError(f"{origin}: key '{dotted}' = {value!r}: {expected}")
    lo, hi = (float(v) for v in value)
    if not lo <= hi:
        raise ConfigError(f"{origin}: key '{dotted}' = {value!r}: {expected}")
    for v in (lo, hi):
        _check_value(origin, dotted, spec, v)
    return [lo, hi]


def check_tuning(params: "Params", names: Iterable[str]) -> None:
    """Every [tuning] range of the controllers ``names`` (their own keys and the shared
    ones) holds its parameter's nominal value, a ConfigError naming the one that does not.
    Checked where a drop is made (after the rules of ``codegen.checks``, whose fixes are
    more use than this), not on loading: ``simulate`` has no use for the ranges. A value the
    tool derived itself (``Params.replace``: a perturbation, a study's sample) is exempt:
    the box of the format design is widened to hold it."""
    wanted = set(names)
    for dotted, (lo, hi) in tuning_ranges(params).items():
        section, key = dotted.split(".")
        if section not in wanted and dotted not in SHARED_TUNABLE:
            continue
        nominal = params.values[section][key]
        if params.sources[section][key] == "derived" or lo <= nominal <= hi:
            continue
        source = params.sources[TUNING][dotted]
        origin = source if source.startswith("--set") else params.origin
        raise ConfigError(
            f"{origin}: key '{TUNING}.{dotted}' = [{lo:g}, {hi:g}]: expected a range that "
            f"holds the nominal value {dotted} = {nominal:g} ({params.sources[section][key]})")


def _check_cross(origin: str, values: Mapping[str, Mapping[str, Any]]) -> None:
    """Rules that tie two keys together (a controller's own: Controller.check)."""
    for c in controllers.all_controllers():
        if c.name in values:
            broken = c.check(values[c.name])
            if broken is not None:
                key, expected = broken
                raise ConfigError(f"{origin}: key '{c.name}.{key}' = "
                                  f"{values[c.name][key]!r}: {expected}")
    r = values["reference"]
    if r["step_time_s"] + r["settle_window_s"] >= r["duration_s"]:
        raise ConfigError(
            f"{origin}: key 'reference.duration_s' = {r['duration_s']!r}: expected more than "
            f"step_time_s + settle_window_s = {r['step_time_s'] + r['settle_window_s']:g} s"
        )
    pr = values["process"]
    if not 2.0 * pr["tow_step_edge_mm"] <= pr["tow_step_width_mm"] <= pr["tow_step_spacing_mm"]:
        raise ConfigError(
            f"{origin}: key 'process.tow_step_width_mm' = {pr['tow_step_width_mm']!r}: expected "
            f"from 2 * process.tow_step_edge_mm ({2.0 * pr['tow_step_edge_mm']:g}) to "
            f"process.tow_step_spacing_mm ({pr['tow_step_spacing_mm']:g})")
    fx = values["fixed"]
    if fx["coefficient_bits"] not in COEFFICIENT_BITS:
        raise ConfigError(f"{origin}: key 'fixed.coefficient_bits' = {fx['coefficient_bits']!r}: "
                          f"expected one of {', '.join(map(str, COEFFICIENT_BITS))}")
    for lo, hi in (("theta_min_rad", "theta_max_rad"), ("force_min_n", "force_max_n")):
        if not fx[lo] < fx[hi]:
            raise ConfigError(f"{origin}: key 'fixed.{hi}' = {fx[hi]!r}: expected more than "
                              f"fixed.{lo} = {fx[lo]:g}")
    ts = values["controller"]["sample_time_s"]
    dev = values["faults"]["force_deviation_time_s"]
    if not 1 <= round(dev / ts) <= MAX_DEVIATION_SAMPLES:
        raise ConfigError(
            f"{origin}: key 'faults.force_deviation_time_s' = {dev!r}: expected "
            f"{ts:g} .. {MAX_DEVIATION_SAMPLES * ts:g} s (1 .. {MAX_DEVIATION_SAMPLES:g} "
            f"samples at controller.sample_time_s = {ts:g})"
        )
    if r["duration_s"] / ts > 5e6:
        raise ConfigError(
            f"{origin}: key 'reference.duration_s' = {r['duration_s']!r}: expected at most "
            f"5e6 controller samples ({5e6 * ts:g} s at sample_time_s = {ts:g})"
        )


def _parse_override(item: str) -> tuple[str, Any]:
    if "=" not in item:
        raise ConfigError(f"--set '{item}': expected section.key=value")
    dotted, text = item.split("=", 1)
    dotted = dotted.strip()
    text = text.strip()
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text  # a bare word such as euler is taken as a string
    return dotted, value


def default_params_path() -> Path:
    return Path(str(resources.files("codegen").joinpath(DEFAULT_PARAMS_NAME)))


def load_params(path: str | Path | None = None, overrides: Iterable[str] = ()) -> Params:
    """Read, override and validate a parameter file (the packaged default when path is None)."""
    path = default_params_path() if path is None else Path(path)
    origin = str(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{origin}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{origin}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{origin}: not valid TOML: {exc}") from None

    values: dict[str, dict[str, Any]] = {}
    sources: dict[str, dict[str, str]] = {}
    for section, table in raw.items():
        if section not in schema():
            _check_known(section, "", origin)
        if not isinstance(table, dict):
            raise ConfigError(f"{origin}: '{section}' must be a table [{section}]")
        for key, entry in table.items():
            _check_known(section, key, origin)
            dotted = f"{section}.{key}"
            if not isinstance(entry, dict) or set(entry) != {"value", "source"}:
                raise ConfigError(
                    f"{origin}: key '{dotted}' = {entry!r}: expected an inline table "
                    "{value = ..., source = \"Table 1\" or \"assumed: reason\"}"
                )
            if not isinstance(entry["source"], str) or not entry["source"].strip():
                raise ConfigError(
                    f"{origin}: key '{dotted}.source' = {entry['source']!r}: expected a "
                    "non-empty string"
                )
            values.setdefault(section, {})[key] = entry["value"]
            sources.setdefault(section, {})[key] = entry["source"]

    for item in overrides:
        dotted, value = _parse_override(item)
        section, key = _split_key(dotted, f"--set {item}")
        _check_known(section, key, f"--set {item}")
        values.setdefault(section, {})[key] = value
        sources.setdefault(section, {})[key] = f"--set {item}"

    # A controller from outside the package brings the defaults of its section.
    for c in controllers.all_controllers():
        for key, (value, source) in c.defaults.items():
            if key not in values.get(c.name, {}):
                values.setdefault(c.name, {})[key] = value
                sources.setdefault(c.name, {})[key] = f"{c.origin}: {source}"

    checked: dict[str, dict[str, Any]] = {}
    for section, specs in schema().items():
        checked[section] = {}
        for key, spec in specs.items():
            dotted = f"{section}.{key}"
            if section == TUNING and key not in values.get(section, {}):
                continue  # a commissioning range is optional
            if key not in values.get(section, {}):
                raise ConfigError(f"{origin}: missing key '{dotted}': expected {spec.describe()}")
            where = sources[section][key]
            where = where if where.startswith("--set") else origin
            checked[section][key] = _check_value(where, dotted, spec, values[section][key])
    _check_cross(origin, checked)
    return Params(checked, sources, origin)
