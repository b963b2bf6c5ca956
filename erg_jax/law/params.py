"""The pytrees the control law runs on: traced parameters, obstacles, static structure.

What is traced and what is static is decided by type (as in MJX): fields of
:class:`Params` and :class:`Obstacles` are arrays, so a batch of parameter
sets or obstacle placements is a ``vmap``; :class:`LawStructure` is a frozen,
hashable dataclass of Python values (which constraint classes exist, the
horizon length) and selects what is compiled.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from erg_jax.errors import InputError
from erg_jax.law import certificate as certificate_lib
from erg_jax.law import dynamics

__all__ = ["Params", "Obstacles", "LawStructure", "DSM_TERMS", "NF_TERMS", "PREDICTION_FORMS", "BATCH_PREDICTION",
           "ONE_ARM_PREDICTION", "with_moving"]

#: Order of the DSM components everywhere they are stacked (records, plots).
DSM_TERMS = ("torque", "joint", "joint_speed", "ee_speed", "wall", "sphere", "cylinder", "energy")
#: Repulsion terms of the navigation field that can be switched.
NF_TERMS = ("joint", "wall", "sphere", "cylinder")
#: The computational forms of the DSM's prediction (:attr:`LawStructure.prediction_form`; the
#: config's ``plant.prediction_form``), one module each in :mod:`erg_jax.law.predict`. They compute
#: the same values (float64: ~1e-15 between the array forms, ~1e-12 element-wise); speed differs:
#:   "array"        small matrix operations, each predicted sample's margins inside the scan;
#:   "window"       the same closed loop, the margins of all samples in one vectorised pass
#:                  after the scan, leaving only the integration sequential;
#:   "elementwise"  every quantity a scalar, one arm per lane under vmap (for accelerators; on a
#:                  CPU measured no faster for batches, slower for one arm, twice as long to compile);
#:   "kernel"       the element-wise scan as one Pallas kernel, a block of arms per program
#:                  (Triton on a GPU, Pallas' slow interpret mode elsewhere; no derivatives through it).
PREDICTION_FORMS = ("array", "window", "elementwise", "kernel")
#: The default form of a batch (LawStructure's: the evaluator's vmapped rollouts) and of one arm
#: (the single-instance controller's). Measured on a 2-core CPU (docs/speed.md): the margins in
#: the scan are faster for vmapped batches, after it ~1.5x faster for one arm.
BATCH_PREDICTION = "array"
ONE_ARM_PREDICTION = "window"


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Gains, margins and limits of PD+g and the trajectory-based ERG (traced: sweepable with vmap).

    One field per row of :data:`erg_jax.law.settings.PD` (kp, kd: (7,)) and of
    :data:`erg_jax.law.settings.ERG` that is a number or a vector (those rows give
    each field's unit, default and meaning; they are the single definition), plus
    ``model``, the :class:`~erg_jax.law.dynamics.ArmModel` the controller believes in, and
    ``certificate``, that model's constants for the certified terminal set
    (:class:`~erg_jax.law.certificate.Certificate`).
    In short: PD gains (eq. 9); navigation-field smoothing η, influence margins ζ and
    static safety margins δ (ζ > δ > 0; eqs. 13–30); DSM gains κ and the terminal
    energy (eqs. 31–43; larger κ = faster near that constraint, less margin against the
    discrete update); prediction step ``dt_pred``; the update step ``update_dt`` of
    q_v ← q_v + update_dt · ρ · Δ (errata 17; only update_dt · κ matters); the limits
    the DSM enforces; link capsule radii; the tilt of the certified terminal set
    (:mod:`erg_jax.law.certificate`).
    """

    kp: jax.Array
    kd: jax.Array
    eta: jax.Array
    eta_w: jax.Array
    eta_s: jax.Array
    eta_c: jax.Array
    zeta_q: jax.Array
    delta_q: jax.Array
    zeta_w: jax.Array
    delta_w: jax.Array
    zeta_s: jax.Array
    delta_s: jax.Array
    zeta_c: jax.Array
    delta_c: jax.Array
    pinv_damping: jax.Array
    kappa_tau: jax.Array
    kappa_q: jax.Array
    kappa_qd: jax.Array
    kappa_x: jax.Array
    kappa_w: jax.Array
    kappa_s: jax.Array
    kappa_c: jax.Array
    kappa_e: jax.Array
    e_term: jax.Array
    dt_pred: jax.Array
    update_dt: jax.Array
    tau_max: jax.Array
    q_min: jax.Array
    q_max: jax.Array
    qd_max: jax.Array
    v_max: jax.Array
    w_max: jax.Array
    link_radii: jax.Array
    tilt: jax.Array
    model: dynamics.ArmModel
    certificate: certificate_lib.Certificate


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Obstacles:
    """What the robot must avoid, in the base frame (m).

    wall_normal: (Nw, 3) unit normals c_j, pointing into the forbidden side;
    wall_offset: (Nw,) d_j, so that c_j·p ≤ d_j is admissible (eq. 6).
    sphere_center: (Ns, 3), sphere_radius: (Ns,).
    capsule_start, capsule_end: (Nc, 3), capsule_radius: (Nc,) (the paper's cylinders).
    """

    wall_normal: jax.Array
    wall_offset: jax.Array
    sphere_center: jax.Array
    sphere_radius: jax.Array
    capsule_start: jax.Array
    capsule_end: jax.Array
    capsule_radius: jax.Array

    @property
    def counts(self) -> tuple[int, int, int]:
        return self.wall_offset.shape[-1], self.sphere_radius.shape[-1], self.capsule_radius.shape[-1]


def with_moving(static: Obstacles, moving: Obstacles) -> Obstacles:
    """Obstacle tracks (T, ...): the ``static`` obstacles (held at every update) followed
    by the ``moving`` ones (tracks with a leading axis T), walls from ``static`` only.
    The order (static spheres, then moving spheres; the same for capsules) is the one
    the metrics' per-primitive body regions follow."""
    n = moving.sphere_center.shape[0]
    tile = lambda x: jnp.broadcast_to(x, (n,) + x.shape)  # noqa: E731
    cat = lambda a, b: jnp.concatenate([tile(a), b], axis=1)  # noqa: E731
    return Obstacles(
        wall_normal=tile(static.wall_normal), wall_offset=tile(static.wall_offset),
        sphere_center=cat(static.sphere_center, moving.sphere_center),
        sphere_radius=cat(static.sphere_radius, moving.sphere_radius),
        capsule_start=cat(static.capsule_start, moving.capsule_start),
        capsule_end=cat(static.capsule_end, moving.capsule_end),
        capsule_radius=cat(static.capsule_radius, moving.capsule_radius),
    )


@dataclasses.dataclass(frozen=True)
class LawStructure:
    """Static structure of the control law (selects what is compiled).

    dsm: the DSM terms that enter Δ (a subset of :data:`DSM_TERMS`).
    nf: the repulsion terms of the navigation field (subset of :data:`NF_TERMS`).
    n_pred: prediction samples (paper: 100).
    t_erg: s, ERG period (paper: 0.01); the applied reference is held between updates.
    unroll: unroll factor of the prediction scan (speed only; results are identical).
    obstacle_motion: "static" (the paper: obstacles held still over the horizon)
      or "velocity" (each obstacle extrapolated at its tracked velocity).
    terminal: "paper" (Δ_V = κ_E (E_term − V(t + T)), eq. 41), "certified" or
      "certified_all" (Δ_V = κ_E E_term (1 − V(t + T)/Γ(q_v)), :mod:`erg_jax.law.certificate`).
    tilted: the certified terminal function is W = V − eᵀ diag(tilt) M q̇ (``erg.tilt`` ≠ 0)
      in place of V, with W's levels (:mod:`erg_jax.law.certificate`).
    step_check: accept an update only where Δ at the new q_v stays ≥ 0, else
      try half the step, else hold q_v (:func:`erg_jax.law.governor.update`).
    sample_margin: tighten every sampled constraint margin of the prediction by
      its first-order change over half a prediction step (:func:`erg_jax.law.predict.margins.sample_slack`).
    prediction_form: how the prediction is computed, one of :data:`PREDICTION_FORMS` (the same
      values; speed only). Default :data:`BATCH_PREDICTION`; the config's ``plant.prediction_form``
      sets the evaluator's, the single-instance controller uses :data:`ONE_ARM_PREDICTION`.
    solver: how the 7×7 solves M x = b of the prediction (array forms) and of the JAX plant's
      step are computed, one of :data:`erg_jax.law.dynamics.SOLVERS` (``dynamics.spd_solve``;
      the element-wise forms always use their unrolled Cholesky solve).
    kernel_block: the most arms per program of the Pallas kernels (the "kernel" prediction and
      plant step; a power of two: 128 = four warps of one arm per thread on a GPU).
    """

    dsm: tuple[str, ...] = DSM_TERMS
    nf: tuple[str, ...] = NF_TERMS
    n_pred: int = 100
    t_erg: float = 0.01
    unroll: int = 1
    obstacle_motion: str = "static"
    terminal: str = "paper"
    tilted: bool = False
    step_check: bool = False
    sample_margin: bool = False
    prediction_form: str = BATCH_PREDICTION
    solver: str = "auto"
    kernel_block: int = 128

    def __post_init__(self):
        if self.prediction_form not in PREDICTION_FORMS:
            raise InputError("LawStructure.prediction_form", self.prediction_form, f"allowed: {list(PREDICTION_FORMS)}")
        if self.solver not in dynamics.SOLVERS:
            raise InputError("LawStructure.solver", self.solver, f"allowed: {list(dynamics.SOLVERS)}")
        block = self.kernel_block
        if isinstance(block, bool) or not isinstance(block, int) or block < 1 or block & (block - 1):
            raise InputError("LawStructure.kernel_block", block, "must be a power of two (arms per kernel program)")

    def has(self, term: str) -> bool:
        return term in self.dsm
