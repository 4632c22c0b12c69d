"""What every control law shares: inputs, common parameters, the reference prefilter, the
load-cell trim, the supervisor (encoder jump, stuck load cell, force deviation) and the torque
saturation; and :func:`assemble`, which
puts a law's own part (:class:`~codegen.controllers.api.LawParts`) into a full
:class:`~codegen.discrete.ContinuousLaw`.

Paper equations (21)-(35) as corrected in paper-notes.md. Every controller acts on the motor
angle: the force set-point maps to an angle reference through the nominal contact model
(theta_ref = F_ref / (K_c * b/2pi), angles counted from first contact), and a triple-pole
prefilter supplies theta_d, theta_d' and theta_d''.

Pure SymPy: no file access, no numbers.
"""
from __future__ import annotations

from functools import lru_cache

import sympy as sp

from codegen.discrete import ContinuousLaw, Param, Signal, StateLaw


def sym(name: str) -> sp.Symbol:
    """The real symbol ``name``: a signal, state, intermediate or parameter of a law."""
    return sp.Symbol(name, real=True)


# -- inputs ---------------------------------------------------------------------------------
INPUTS = (
    Signal("theta", "rad", "motor angle past first contact of the roller (encoder)"),
    Signal("omega", "rad/s", "motor speed estimate"),
    Signal("force_ref", "N", "placement-pressure set-point"),
    Signal("force", "N", "measured contact force (load cell)"),
)
theta, omega, force_ref, force = (sym(s.name) for s in INPUTS)

# -- parameters every law may use (numbers: codegen.laws.common_values) ----------------------
COMMON_PARAMS = {p.name: p for p in (
    Param("Ts", "s", "sample time"),
    Param("torque_limit", "N*m", "symmetric torque saturation"),
    Param("inertia", "kg*m^2", "A: lumped inertia at the motor shaft"),
    Param("damping", "N*m*s/rad", "B: lumped viscous damping at the motor shaft"),
    Param("lead_over_2pi", "m/rad", "b/(2 pi): slide travel per radian"),
    Param("force_per_rad", "N/rad", "nominal K_c * b/(2 pi)"),
    Param("wn", "rad/s", "prefilter bandwidth (triple pole)"),
    Param("k_trim", "1/s", "integral gain of the load-cell trim"),
    Param("jump_max", "rad", "largest encoder change per sample accepted"),
    Param("stuck_angle", "rad", "angle the axis may move with an unchanged load-cell reading"),
    Param("trim_max", "rad", "bound of the load-cell trim"),
    Param("dev_band", "N", "force-deviation band: |force_ref - force| above it counts"),
    Param("dev_samples", "samples", "force-deviation time in samples (at least 1)"),
)}
Ts, Tmax = sym("Ts"), sym("torque_limit")
A, B, r = sym("inertia"), sym("damping"), sym("lead_over_2pi")
k_lin, wn = sym("force_per_rad"), sym("wn")
# Parameters every law reads, whatever its own part uses.
BASE_PARAMS = ("Ts", "torque_limit", "force_per_rad", "wn", "jump_max", "stuck_angle",
               "dev_band", "dev_samples")
TRIM_PARAMS = ("k_trim", "trim_max")

# -- the reference and the errors the laws act on -------------------------------------------
pf_pos, pf_vel, pf_acc = sym("pf_pos"), sym("pf_vel"), sym("pf_acc")  # theta_d, ', ''
theta_d, e, e_dot = sym("theta_d"), sym("e"), sym("e_dot")  # reference (with trim), errors

# Held outputs: the state update reads what the step applied.
applied_torque = sym("y_torque")
y_saturated = sp.Symbol("y_saturated")
y_encoder_fault = sp.Symbol("y_encoder_fault")
y_load_cell_fault = sp.Symbol("y_load_cell_fault")
# Integrators and adaptation hold while the torque saturates or on an encoder fault.
held = sp.Or(y_saturated, y_encoder_fault)

# Names a law's own part may not take: they belong to the shared part.
COMMON_STATES = ("pf_pos", "pf_vel", "pf_acc", "trim", "th_prev", "f_prev", "anchor",
                 "dev_count")
COMMON_INTERMEDIATES = ("theta_ref", "theta_d", "e", "e_dot", "u_raw")
COMMON_OUTPUTS = ("torque", "theta_d", "error")


@lru_cache(maxsize=None)  # pure: built once per process (SymPy construction costs)
def _prefilter() -> tuple[list[tuple[str, sp.Expr]], list[StateLaw]]:
    """theta_d''' = wn^3 (theta_ref - theta_d) - 3 wn^2 theta_d' - 3 wn theta_d''."""
    inter = [("theta_ref", force_ref / k_lin)]
    states = [
        StateLaw(Signal("pf_pos", "rad", "prefiltered angle reference theta_d"), pf_vel, theta,
                 block="prefilter", freeze=y_encoder_fault),
        StateLaw(Signal("pf_vel", "rad/s", "theta_d'"), pf_acc, omega, block="prefilter",
                 freeze=y_encoder_fault),
        StateLaw(Signal("pf_acc", "rad/s^2", "theta_d''"),
                 wn**3 * (sym("theta_ref") - pf_pos) - 3 * wn**2 * pf_vel - 3 * wn * pf_acc,
                 sp.S.Zero, block="prefilter", freeze=y_encoder_fault),
    ]
    return tuple(inter), tuple(states)


def _tracking(trim: bool) -> list[tuple[str, sp.Expr]]:
    """theta_d is the prefilter output, plus the load-cell trim when it is on."""
    return [("theta_d", pf_pos + (sym("trim") if trim else 0)), ("e", theta_d - theta),
            ("e_dot", pf_vel - omega)]


@lru_cache(maxsize=None)  # pure: built once per process (SymPy construction costs)
def _supervisor() -> tuple[list[StateLaw], sp.Basic, sp.Basic, sp.Basic]:
    """Sampled-data supervision shared by every controller, on the (clamped) inputs.

    - encoder jump: |theta - theta_prev| > jump_max, theta_prev the last accepted angle. The
      step then commands zero torque and holds every state of the law, theta_prev included, so
      a one-sample glitch recovers at the next sample and a lasting jump keeps the torque at
      zero until the next reset.
    - load cell stuck or dropped out: the reading has not changed while the axis moved by more
      than stuck_angle *past first contact* since the reading last changed. In contact the
      force changes by K_c b/(2 pi) per radian (1.3 N over the default 0.005 rad), so a reading
      that stays put over that travel is not a load cell reading the force. Above first contact
      (theta <= 0, the angle's own origin) the roller touches nothing and a constant reading
      (0 N, or a zero-clamped amplifier) is what a good load cell shows: the travel is measured
      on the angle clipped at first contact, |max(theta, 0) - max(anchor, 0)|, so a free-air
      approach or retraction never counts, a stuck or dropped-out cell in contact still does
      (at the same travel), and a move that crosses contact counts only its part in contact.
      The trim is then held.
    - force deviation: |force_ref - force| > dev_band for more than dev_samples consecutive
      samples (faults.force_deviation_time_s / Ts): the laminate is not being compacted as
      asked. dev_count counts the samples outside the band, up to dev_samples, and restarts at
      0 on the first sample inside it and at reset. It is a judgement on the measurements, so
      it goes on counting through an encoder fault (torque 0: the force does fall) and a
      load-cell fault (the two bits together: the reading is suspect). A step refused before
      the law (NOT_READY, INPUT_FAULT) or after it (NUMERIC_FAULT) does not advance any state,
      the count included. The band is absolute, in N, on the clamped inputs: the same 30 N at a
      30 N ply as at 300 N. Counting whole samples keeps it exact in every numeric type; the bit
      compares the count with dev_samples - 1/2, half a count from any value the count takes.
    """
    th_prev, f_prev, anchor, count = sym("th_prev"), sym("f_prev"), sym("anchor"), sym("dev_count")
    encoder = sp.StrictGreaterThan(sp.Abs(theta - th_prev), sym("jump_max"))
    unchanged = sp.Eq(force, f_prev)
    travel = sp.Abs(sp.Max(theta, sp.S.Zero) - sp.Max(anchor, sp.S.Zero))
    load_cell = sp.And(unchanged, sp.StrictGreaterThan(travel, sym("stuck_angle")))
    outside = sp.StrictGreaterThan(sp.Abs(force_ref - force), sym("dev_band"))
    deviation = sp.And(outside, sp.StrictGreaterThan(count, sym("dev_samples") - sp.S.Half))
    states = [
        StateLaw(Signal("th_prev", "rad", "last accepted encoder angle"), sp.S.Zero, theta,
                 discrete=sp.Piecewise((th_prev, y_encoder_fault), (theta, True))),
        StateLaw(Signal("f_prev", "N", "previous load-cell reading"), sp.S.Zero, force,
                 discrete=force),
        StateLaw(Signal("anchor", "rad", "angle at the last change of the load-cell reading"),
                 sp.S.Zero, theta, discrete=sp.Piecewise((anchor, unchanged), (theta, True))),
        StateLaw(Signal("dev_count", "samples",
                        "consecutive samples with |force_ref - force| above the band"),
                 sp.S.Zero, sp.S.Zero, discrete=sp.Piecewise((count + 1, outside), (0, True)),
                 clamp=(sp.S.Zero, sym("dev_samples"))),
    ]
    return tuple(states), encoder, load_cell, deviation


@lru_cache(maxsize=None)  # pure: built once per process (SymPy construction costs)
def _trim_state() -> StateLaw:
    """trim' = k_trim (max(theta - trim, 0) - F_meas / (K_c b/2pi)): the integral of the force
    error in angle units, the force asked for taken at the reference less the angle loop's own
    tracking error (pf - e = theta - trim, e = theta_d - theta); frozen while the torque
    saturates, on an encoder or load-cell fault, kept within +-trim_max.

    The tracking error is the part of the force error that the angle loop removes by itself;
    the trim integrates only the rest, the error of the nominal contact model: in contact the
    integrand is theta - F_meas / (K_c b/2pi) - trim, the model error seen at the measured
    angle less the trim. Integrating the prefiltered reference pf instead (issue 6) wound the
    trim up during the approach of a raw set-point jump (a 40 N overshoot that took the steady
    window to decay: SMC ended 0.23 N off); at rest (e = 0: every law has integral action) the
    two are the same, so the set-point is reached exactly. An encoder slip shows in theta at
    once.

    A reference above first contact (theta - trim < 0: a bumpless start or an approach in free
    air) asks for no force, not a negative one, which no contact can give. Without the clip the
    trim would wind up during every free-air approach (-0.35 rad, 88 N, from 0.4 rad above
    contact) and delay contact."""
    asked = sp.Max(theta - sym("trim"), sp.S.Zero)
    return StateLaw(Signal("trim", "rad", "load-cell trim of the angle reference"),
                    sym("k_trim") * (asked - force / k_lin), sp.S.Zero,
                    freeze=sp.Or(y_saturated, y_encoder_fault, y_load_cell_fault),
                    clamp=(-sym("trim_max"), sym("trim_max")))


@lru_cache(maxsize=None)  # pure: built once per process (SymPy construction costs)
def _saturation(u_raw: sp.Expr) -> tuple[sp.Expr, sp.Basic]:
    """Torque command clipped to +-Tmax, zero on an encoder fault; and whether it clipped."""
    clipped = sp.Min(sp.Max(u_raw, -Tmax), Tmax)
    return (sp.Piecewise((sp.S.Zero, y_encoder_fault), (clipped, True)),
            sp.StrictGreaterThan(sp.Abs(u_raw), Tmax))


def assemble(name: str, doc: str, parts, trim: bool) -> ContinuousLaw:
    """The full continuous law of a controller from its own part ``parts`` (a LawParts).

    Order of the intermediates: the prefilter input, the reference and errors, the law's own
    intermediates, the raw torque ``u_raw``. Order of the states: prefilter, trim (when on),
    supervisor, the law's own states. Outputs: torque, theta_d, error, then the law's own.
    """
    pf_inter, states = (list(x) for x in _prefilter())
    inter = pf_inter + _tracking(trim)
    if trim:
        states = states + [_trim_state()]
    sup_states, encoder, load_cell, deviation = _supervisor()
    states = states + list(sup_states) + list(parts.states)
    inter = inter + list(parts.intermediates) + [("u_raw", parts.u_raw)]
    torque, sat = _saturation(sym("u_raw"))
    outputs = [(Signal("torque", "N*m", "torque command, saturated"), torque),
               (Signal("theta_d", "rad", "angle reference"), theta_d),
               (Signal("error", "rad", "angle tracking error theta_d - theta"), e),
               *parts.outputs]
    common = BASE_PARAMS + (TRIM_PARAMS if trim else ())
    used = common + tuple(p for p in parts.uses if p not in common)
    params = tuple(COMMON_PARAMS[p] for p in used) + tuple(parts.params)
    return ContinuousLaw(
        name=name, doc=doc, inputs=INPUTS, params=params,
        intermediates=tuple(inter),
        outputs=tuple((Signal(f"y_{sig.name}", sig.unit, sig.doc), ex) for sig, ex in outputs),
        flags=(  # in evaluation order: saturation is not reported on an encoder fault
            (Signal("y_encoder_fault", "", "encoder jump: torque 0, states held"), encoder),
            (Signal("y_load_cell_fault", "", "load cell stuck or dropped out: trim held"),
             load_cell),
            (Signal("y_saturated", "", "the torque command hit the limit this step"),
             sp.And(sat, sp.Not(y_encoder_fault))),
            (Signal("y_force_deviation", "",
                    "|force_ref - force| above the band for longer than the time"), deviation),
        ),
        states=tuple(states),
        # the encoder fault holds every state of the law, the saturation the integrators
        gates=("y_encoder_fault", "y_saturated"),
    )
