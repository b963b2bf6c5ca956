"""The controller's settings: every knob of PD+g and the ERG, in one declarative table.

Each row (:mod:`erg_jax.fields`) is the single definition of a knob: its
default (the paper's value, Sec. 5.2–5.5, with errata 17 for ``update_dt``),
its bounds, its unit and what it does. Scenario configs (``[robot]``, ``[pd]``,
``[erg]``), tuned controller files and :func:`default_params`
all read these rows, so the paper defaults exist once.

:class:`ControllerSettings` is what a robot integration needs (the sections
``robot``, ``pd`` and ``erg``); :func:`law` turns it into the traced
:class:`~erg_jax.law.params.Params` and the static
:class:`~erg_jax.law.params.LawStructure`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from erg_jax.fields import Checker, Section, choice, flag, integer, names, number, vector
from erg_jax.law import robot as robot_lib
from erg_jax.law.params import DSM_TERMS, NF_TERMS

__all__ = ["ROBOT", "PD", "ERG", "ControllerSettings", "validate", "law", "default_params", "robot_config",
           "PARAM_FIELDS", "STRUCTURE_FIELDS", "discrete_update_ratio", "warn_discrete_update"]

N = robot_lib.N_JOINTS


def _check_robot(r: dict, c: Checker, prefix: str) -> None:
    xx, yy, zz, xy, xz, yz = r["payload_inertia"]
    eig = np.linalg.eigvalsh(np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]))
    if eig.min() < -1e-12 or eig.sum() - 2 * eig.max() < -1e-12:
        c.fail(f"{prefix}.payload_inertia", r["payload_inertia"],
               "must be a physical inertia (xx, yy, zz, xy, xz, yz): positive semi-definite, "
               "principal moments obeying the triangle inequality")


#: The robot a model describes: the controller's belief (``[robot]``) or the plant's truth (``[plant.robot]``).
ROBOT = Section("robot", "the robot the controller models (payload, rotors, damping)", [
    number("payload_mass", 2.5, "kg", "payload rigidly tied to the flange (paper: 2.5 kg); 0 = none", ge=0.0),
    vector("payload_com", [0.0] * 3, 3, "m (flange frame)", "payload centre of mass from the flange origin"),
    vector("payload_inertia", [0.0] * 6, 6, "kg·m² (xx, yy, zz, xy, xz, yz about the CoM)",
           "payload inertia about its CoM in flange axes; zeros = a point mass"),
    vector("armature", [0.0] * N, N, "kg·m²", "rotor inertia reflected to each joint (added to M's diagonal)", ge=0.0),
    vector("damping", [0.0] * N, N, "N·m·s/rad", "viscous joint damping", ge=0.0),
    number("friction_scale", 0.0, "1", "multiplies Gaz et al.'s identified joint friction (plant only); 0 = none",
           ge=0.0),
], check=_check_robot)

PD = Section("pd", "PD + gravity compensation (eq. 9), 1 kHz", [
    vector("kp", [120.0, 120.0, 120.0, 100.0, 50.0, 45.0, 15.0], N, "N·m/rad",
           "proportional gains; stiffer = faster, less compliant on contact", gt=0.0),
    vector("kd", [8.0, 8.0, 8.0, 5.0, 2.0, 2.0, 1.0], N, "N·m·s/rad", "derivative gains", gt=0.0),
])


def discrete_update_ratio(kp, erg: dict) -> float:
    """h · κ^τ · max_i K_P,i: one update is torque-safe for every |ρ_i| ≤ 1 only if ≤ 1.

    The torque margin τ_max − |τ| moves with q_v at gain K_P, so an update of
    h·ρ·Δ changes Δ_τ by up to κ^τ·K_P,i·h·|ρ_i|·Δ (errata 17): beyond 1 one step
    can carry Δ from ≥ 0 to < 0 (the attraction part of ρ has norm ≤ 1).
    """
    return float(erg["update_dt"] * erg["kappa_tau"] * max(kp))


def warn_discrete_update(pd: dict, erg: dict, prefix: str = "erg") -> None:
    """Warn where the certified terminal set is asked for but one update can leave it
    (:func:`discrete_update_ratio` > 1 with the torque term on and no step check)."""
    import warnings

    from erg_jax.errors import ErgJaxWarning

    ratio = discrete_update_ratio(pd["kp"], erg)
    if erg["terminal"] != "paper" and "torque" in erg["dsm"] and not erg["step_check"] and ratio > 1.0:
        warnings.warn(
            f"{prefix}.terminal = {erg['terminal']!r} with {prefix}.update_dt·kappa_tau·max(pd.kp) = "
            f"{erg['update_dt']:g}·{erg['kappa_tau']:g}·{max(pd['kp']):g} = {ratio:.3g} > 1: one update can carry "
            f"Δ below 0 and void the guarantee; set {prefix}.step_check = true, or kappa_tau <= "
            f"{1.0 / (erg['update_dt'] * max(pd['kp'])):.4g}", ErgJaxWarning, stacklevel=3)


def _check_erg(e: dict, c: Checker, prefix: str) -> None:
    for cls in ("q", "w", "s", "c"):
        if not e[f"zeta_{cls}"] > e[f"delta_{cls}"]:
            c.fail(f"{prefix}.zeta_{cls}", e[f"zeta_{cls}"],
                   f"must be > {prefix}.delta_{cls} = {e[f'delta_{cls}']} (influence margin beyond the safety margin)")
    if e["terminal"] == "paper" and any(x > 0 for x in e["tilt"]):
        c.fail(f"{prefix}.tilt", e["tilt"], f"tilts the certified terminal set only: set {prefix}.terminal = "
                                            f"'certified' (or 'certified_all'), or the tilt to zeros")
    for i in range(N):
        if not e["q_min"][i] < e["q_max"][i]:
            c.fail(f"{prefix}.q_min[{i}]", e["q_min"][i], f"must be < {prefix}.q_max[{i}] = {e['q_max'][i]}")


_POS = {"gt": 0.0}
ERG = Section("erg", "the explicit reference governor: navigation field × dynamic safety margin, 100 Hz", [
    names("dsm", DSM_TERMS, DSM_TERMS, "DSM terms that enter Δ", item="constraint name",
          nonempty="must name at least one DSM term (an empty Δ would be unbounded)"),
    names("nf", NF_TERMS, NF_TERMS, "repulsion terms of the navigation field", item="constraint name"),
    integer("n_pred", 100, "steps", "prediction samples over the horizon (paper: 100)", ge=1),
    choice("obstacle_motion", "static", ("static", "velocity"),
           "static: obstacles held still over the horizon (paper); velocity: extrapolated at their tracked velocity"),
    choice("terminal", "paper", ("paper", "certified", "certified_all"),
           "terminal set of the energy term: paper = V ≤ e_term (eq. 41, not inside the constraints); certified = "
           "V ≤ Γ(q_v) ≤ e_term, the largest level whose set provably keeps the joint ranges, walls, spheres, "
           "capsules and torques; certified_all = the speeds too (far slower on a Panda)"),
    vector("tilt", [0.0] * N, N, "1/s", "ε of the tilted certified set W = V − eᵀ diag(ε) M q̇ (certified terminals; "
           "0 = V's set): leans the set along the torque strip q̇_i = (K_P,i/K_D,i) e_i; θ and the invariance level "
           "are computed for the configured gains", ge=0.0),
    flag("step_check", False, "accept an update only where Δ at the new q_v stays ≥ 0, else half the step, else hold "
         "q_v (one prediction more per update, of two candidates)"),
    flag("sample_margin", False, "tighten each predicted sample's margins by their first-order change over half a "
         "prediction step (what can happen between samples)"),
    number("t_erg", 0.01, "s", "ERG period; the applied reference is held between updates", **_POS),
    number("dt_pred", 0.002, "s", "prediction sampling time (paper: 2 ms)", **_POS),
    number("update_dt", 0.001, "s", "step of the discrete update q_v ← q_v + update_dt·ρ·Δ (errata 17: the 1 ms "
           "control period; only update_dt·κ matters)", **_POS),
    number("eta", 0.05, "rad", "attraction smoothing (eq. 14); larger = slower final approach", **_POS),
    number("eta_w", 1e-3, "rad", "wall repulsion-direction smoothing (eq. 20)", **_POS),
    number("eta_s", 1e-3, "rad", "sphere repulsion-direction smoothing (eq. 24)", **_POS),
    number("eta_c", 1e-3, "rad", "capsule repulsion-direction smoothing (eq. 28)", **_POS),
    number("zeta_q", 0.15, "rad", "joint influence margin: repulsion starts there", **_POS),
    number("delta_q", 0.1, "rad", "joint static safety margin: repulsion at full strength", **_POS),
    number("zeta_w", 0.25, "m", "wall influence margin", **_POS),
    number("delta_w", 0.01, "m", "wall static safety margin", **_POS),
    number("zeta_s", 0.40, "m", "sphere influence margin", **_POS),
    number("delta_s", 0.01, "m", "sphere static safety margin", **_POS),
    number("zeta_c", 0.40, "m", "capsule influence margin", **_POS),
    number("delta_c", 0.01, "m", "capsule static safety margin", **_POS),
    number("kappa_tau", 9.0, "rad/(s·N·m)", "DSM gain of the torque term; larger = faster near the limit, less "
           "margin against the 100 Hz discretisation", **_POS),
    number("kappa_q", 115.0, "1/s", "DSM gain of the joint-range term", **_POS),
    number("kappa_qd", 70.0, "1", "DSM gain of the joint-speed term", **_POS),
    number("kappa_x", 70.0, "rad/m", "DSM gain of the Cartesian-speed term", **_POS),
    number("kappa_w", 100.0, "rad/(s·m)", "DSM gain of the wall term", **_POS),
    number("kappa_s", 150.0, "rad/(s·m)", "DSM gain of the sphere term", **_POS),
    number("kappa_c", 150.0, "rad/(s·m)", "DSM gain of the capsule term", **_POS),
    number("kappa_e", 7.5, "rad/(s·J)", "DSM gain of the terminal-energy term", **_POS),
    number("e_term", 12.0, "J", "terminal energy bound on V at the horizon's end (eq. 41)", **_POS),
    number("pinv_damping", 1e-3, "m/rad", "damping λ of the link-point pseudo-inverse Jᵀ(J Jᵀ + λ²I)⁻¹", **_POS),
    vector("link_radii", [0.0] * N, N, "m", "link capsule radii the controller assumes (paper: 0)", ge=0.0),
    vector("tau_max", robot_lib.TAU_MAX.tolist(), N, "N·m", "torque limits the DSM enforces", **_POS),
    vector("q_min", robot_lib.Q_MIN.tolist(), N, "rad", "lower joint limits the DSM enforces"),
    vector("q_max", robot_lib.Q_MAX.tolist(), N, "rad", "upper joint limits the DSM enforces"),
    vector("qd_max", robot_lib.QD_MAX.tolist(), N, "rad/s", "joint speed limits the DSM enforces", **_POS),
    number("v_max", robot_lib.V_MAX, "m/s", "flange linear speed limit", **_POS),
    number("w_max", robot_lib.W_MAX, "rad/s", "flange angular speed limit", **_POS),
], check=_check_erg)

#: ERG rows that are traced fields of Params (the rest are structure: which terms, horizon, period)
STRUCTURE_FIELDS = ("dsm", "nf", "n_pred", "obstacle_motion", "t_erg", "terminal", "step_check", "sample_margin")
PARAM_FIELDS = tuple(k for k in ERG.fields if k not in STRUCTURE_FIELDS)


@dataclasses.dataclass(frozen=True)
class ControllerSettings:
    """What a robot integration needs to run the law: validated ``robot``, ``pd``, ``erg`` sections."""

    name: str
    robot: dict
    pd: dict
    erg: dict


def validate(raw: dict, source: str | None = None, name: str = "controller") -> ControllerSettings:
    """The ``robot``, ``pd`` and ``erg`` sections of ``raw`` checked row by row (defaults filled in)."""
    c = Checker(source)
    out = ControllerSettings(name=name, robot=ROBOT.validate(raw.get("robot"), c), pd=PD.validate(raw.get("pd"), c),
                             erg=ERG.validate(raw.get("erg"), c))
    warn_discrete_update(out.pd, out.erg)
    return out


def defaults() -> ControllerSettings:
    """The paper's controller."""
    return validate({}, name="paper")


def robot_config(section: dict) -> robot_lib.RobotConfig:
    """The :class:`~erg_jax.law.robot.RobotConfig` of a validated robot section."""
    return robot_lib.RobotConfig(
        payload_mass=section["payload_mass"], payload_com=tuple(section["payload_com"]),
        payload_inertia=tuple(section["payload_inertia"]), armature=tuple(section["armature"]),
        damping=tuple(section["damping"]), friction_scale=section["friction_scale"],
    )


def law(settings: ControllerSettings, dtype, model=None):
    """(Params, LawStructure) of ``settings``: gains, margins, limits and the controller's
    robot model (``model``, default the one ``settings.robot`` describes) in ``dtype``;
    which terms exist, horizon and period."""
    import jax.numpy as jnp

    from erg_jax.law import certificate, dynamics
    from erg_jax.law.params import LawStructure, Params

    f = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64), dtype)  # noqa: E731
    erg, pd = settings.erg, settings.pd
    model = dynamics.arm_model(robot_config(settings.robot), dtype) if model is None else model
    tilted = erg["terminal"] != "paper" and any(x > 0 for x in erg["tilt"])
    if erg["terminal"] != "paper" or erg["sample_margin"]:
        lo = np.minimum(erg["q_min"], robot_lib.Q_MIN)  # the box q can reach: the DSM's limits or the robot's
        hi = np.maximum(erg["q_max"], robot_lib.Q_MAX)
        cert = certificate.constants(model, lo, hi, dtype)
        if tilted:
            cert = certificate.with_tilt(cert, model, lo, hi, pd["kp"], pd["kd"], erg["tilt"], dtype)
    else:
        cert = certificate.unknown(model, dtype)
    params = Params(kp=f(pd["kp"]), kd=f(pd["kd"]), **{k: f(erg[k]) for k in PARAM_FIELDS}, model=model,
                    certificate=cert)
    structure = LawStructure(dsm=tuple(erg["dsm"]), nf=tuple(erg["nf"]), n_pred=erg["n_pred"], t_erg=erg["t_erg"],
                             obstacle_motion=erg["obstacle_motion"], terminal=erg["terminal"], tilted=tilted,
                             step_check=erg["step_check"], sample_margin=erg["sample_margin"])
    return params, structure


def default_params(cfg: robot_lib.RobotConfig = robot_lib.RobotConfig(), dtype=None):
    """The paper's values (Sec. 5.2–5.5; the rows of this module) as Params for the robot
    ``cfg`` (float32 unless ``dtype``): ``law(defaults(), dtype, model=arm_model(cfg))``."""
    import jax.numpy as jnp

    from erg_jax.law import dynamics

    dtype = jnp.float32 if dtype is None else dtype
    return law(defaults(), dtype, model=dynamics.arm_model(cfg, dtype))[0]
