"""The controller's internal model of the arm: kinematics, Jacobians, M, C q̇, g.

Pure JAX, for one arm; dtype follows the :class:`ArmModel` arrays (float32 or
float64). Batch it with ``vmap`` at the edge.

Everything is written in the world (base) frame with the joint-axis
formulation: for a point ``x`` rigidly attached to body ``i`` the translational
Jacobian column ``j <= i`` is ``z_j × (x − o_j)``. Mass matrix and bias forces
follow from the Newton–Euler equations of every body projected through its
Jacobians. This is O(n²) but made of a few wide element-wise operations,
which XLA fuses far better (on CPU and GPU) than the n-step recursions of
RNEA/CRBA; for n = 7 it is also fewer flops than it sounds. Small matrix
products are written as broadcast-multiply-sum for the same reason.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.law import robot as robot_lib
from erg_jax.law import jitted

__all__ = [
    "ArmModel",
    "arm_model",
    "Kinematics",
    "kinematics",
    "points",
    "point_jacobians",
    "ee_jacobian",
    "mass_matrix",
    "bias",
    "gravity",
    "dynamics_terms",
    "spd_solve",
    "cholesky_solve_entries",
    "cholesky_factor_entries",
    "cholesky_forward",
    "SOLVERS",
    "resolved_solver",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ArmModel:
    """Rigid-body parameters of the arm (all traced, so they can be swept).

    joint_pos: (7, 3) m, origin of frame i in frame i−1.
    joint_rot: (7, 3, 3) rotation of frame i (at q_i = 0) in frame i−1.
    flange_pos: (3,) m, flange origin in frame 7.
    mass: (7,) kg; link 7 includes the payload.
    com: (7, 3) m, CoM in link axes.
    inertia: (7, 3, 3) kg·m², about the CoM, link axes.
    armature: (7,) kg·m², added to diag(M).
    gravity: (3,) m/s², gravity acceleration in the base frame.
    """

    joint_pos: jax.Array
    joint_rot: jax.Array
    flange_pos: jax.Array
    mass: jax.Array
    com: jax.Array
    inertia: jax.Array
    armature: jax.Array
    gravity: jax.Array


def arm_model(cfg: robot_lib.RobotConfig = robot_lib.RobotConfig(), dtype=jnp.float32) -> ArmModel:
    """The :class:`ArmModel` of a Panda set up as ``cfg``."""
    pos, rot, flange = robot_lib.fixed_transforms()
    mass, com, inertia = robot_lib.merged_link_inertials(cfg)
    arr = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64), dtype=dtype)  # noqa: E731
    return ArmModel(
        joint_pos=arr(pos),
        joint_rot=arr(rot),
        flange_pos=arr(flange),
        mass=arr(mass),
        com=arr(com),
        inertia=arr(inertia),
        armature=arr(cfg.armature),
        gravity=arr([0.0, 0.0, -9.81]),
    )


def _mm(a, b):
    """(..., 3, 3) @ (..., 3, 3) as an element-wise product and sum."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _mv(a, v):
    """(..., 3, 3) @ (..., 3)."""
    return jnp.sum(a * v[..., None, :], axis=-1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Kinematics:
    """Body frames in the base frame (with leading batch axes where vmapped: the
    properties work on either).

    rot: (7, 3, 3) orientation of link frames 1..7.
    origin: (7, 3) m, joint points p_1..p_7 (origins of frames 1..7).
    flange: (3,) m, p_8.
    """

    rot: jax.Array
    origin: jax.Array
    flange: jax.Array

    @property
    def axes(self) -> jax.Array:
        """(7, 3) joint axes z_1..z_7 in the base frame."""
        return self.rot[..., :, :, 2]

    @property
    def points(self) -> jax.Array:
        """(8, 3) joint points p_1..p_7 and the flange p_8."""
        return jnp.concatenate([self.origin, self.flange[..., None, :]], axis=-2)


@jitted.once  # traced once per input shapes, its jaxpr reused: erg_jax.law.jitted
def kinematics(model: ArmModel, q: jax.Array) -> Kinematics:
    """Forward kinematics. q: (7,) rad."""
    c, s = jnp.cos(q), jnp.sin(q)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    rz = jnp.stack(
        [jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1), jnp.stack([zero, zero, one], -1)], -2
    )
    local = _mm(model.joint_rot, rz)  # (7, 3, 3)
    rot_w = jnp.eye(3, dtype=q.dtype)
    pos_w = jnp.zeros(3, dtype=q.dtype)
    rots, origins = [], []
    for i in range(robot_lib.N_JOINTS):
        pos_w = pos_w + _mv(rot_w, model.joint_pos[i])
        rot_w = _mm(rot_w, local[i])
        rots.append(rot_w)
        origins.append(pos_w)
    flange = pos_w + _mv(rot_w, model.flange_pos)
    return Kinematics(rot=jnp.stack(rots), origin=jnp.stack(origins), flange=flange)


def points(model: ArmModel, q: jax.Array) -> jax.Array:
    """(8, 3) m: joint points p_1..p_7 and the flange p_8."""
    return kinematics(model, q).points


# Point k (0-based: p_{k+1}) is the origin of body k, which joint k does not
# move: its Jacobian has columns j < k. The flange (k = 7) moves with all.
_POINT_MASK = np.tril(np.ones((robot_lib.N_POINTS, robot_lib.N_JOINTS)), k=-1)
# Body i (0-based) moves with joints j <= i.
_BODY_MASK = np.tril(np.ones((robot_lib.N_JOINTS, robot_lib.N_JOINTS)))


def _jac_columns(axes, origins, x, mask):
    """Translational Jacobians of points x: (P, 3) -> (P, 3, 7)."""
    lever = x[:, None, :] - origins[None, :, :]  # (P, 7, 3)
    cols = jnp.cross(jnp.broadcast_to(axes[None], lever.shape), lever)  # (P, 7, 3)
    return jnp.swapaxes(cols * mask[:, :, None], -1, -2)


def point_jacobians(model: ArmModel, q: jax.Array, kin: Kinematics | None = None) -> jax.Array:
    """(8, 3, 7): translational Jacobians J_1..J_8 of the joint points and flange.

    J_i is zero in the columns of joints that do not move p_i (the paper's
    ``J_i(q_{1:i})`` padded with zeros).
    """
    kin = kinematics(model, q) if kin is None else kin
    return _jac_columns(kin.axes, kin.origin, kin.points, jnp.asarray(_POINT_MASK, q.dtype))


def ee_jacobian(model: ArmModel, q: jax.Array, kin: Kinematics | None = None) -> jax.Array:
    """(6, 7): flange twist Jacobian, rows (ṗ_x, ṗ_y, ṗ_z, ω_x, ω_y, ω_z)."""
    kin = kinematics(model, q) if kin is None else kin
    lin = jnp.swapaxes(jnp.cross(kin.axes, kin.flange[None] - kin.origin), 0, 1)
    return jnp.concatenate([lin, kin.axes.T], axis=0)


@jitted.once
def _body_terms(model: ArmModel, kin: Kinematics):
    mask = jnp.asarray(_BODY_MASK, kin.rot.dtype)
    com_w = kin.origin + _mv(kin.rot, model.com)  # (7, 3)
    jv = _jac_columns(kin.axes, kin.origin, com_w, mask)  # (7, 3, 7)
    jw = jnp.swapaxes(kin.axes[None, :, :] * mask[:, :, None], -1, -2)  # (7, 3, 7)
    inertia_w = _mm(_mm(kin.rot, model.inertia), jnp.swapaxes(kin.rot, -1, -2))  # (7, 3, 3)
    return com_w, jv, jw, inertia_w, mask


def _mass_matrix(model, jv, jw, inertia_w):
    lin = jnp.einsum("b,bki,bkj->ij", model.mass, jv, jv)
    iw = jnp.sum(inertia_w[:, :, :, None] * jw[:, None, :, :], axis=2)  # (7, 3, 7)
    ang = jnp.sum(jw[:, :, :, None] * iw[:, :, None, :], axis=(0, 1))
    return lin + ang + jnp.diag(model.armature)


def _gravity(model, jv):
    return -jnp.einsum("b,bki,k->i", model.mass, jv, model.gravity)


@jitted.once
def _velocity_product(model, kin, com_w, jv, jw, inertia_w, mask, qd):
    axes, origin = kin.axes, kin.origin
    omega = jnp.cumsum(axes * qd[:, None], axis=0)  # (7, 3): ω of bodies 1..7
    zdot = jnp.cross(omega, axes)  # (7, 3): ż_j = ω_j × z_j
    alpha = jnp.cumsum(zdot * qd[:, None], axis=0)  # angular acceleration at q̈ = 0
    # origin velocities: o_j moves with joints < j
    j_orig = _jac_columns(axes, origin, origin, jnp.asarray(_POINT_MASK[:-1], qd.dtype))  # (7,3,7)
    v_orig = jnp.sum(j_orig * qd[None, None, :], axis=-1)  # (7, 3)
    v_com = jnp.sum(jv * qd[None, None, :], axis=-1)  # (7, 3)
    lever = com_w[:, None, :] - origin[None, :, :]  # (body, joint, 3)
    rel_v = v_com[:, None, :] - v_orig[None, :, :]
    z_b = jnp.broadcast_to(axes[None], lever.shape)
    terms = jnp.cross(jnp.broadcast_to(zdot[None], lever.shape), lever) + jnp.cross(z_b, rel_v)
    acc = jnp.sum(terms * (mask * qd[None, :])[:, :, None], axis=1)  # (7, 3) CoM acceleration at q̈ = 0
    force = model.mass[:, None] * acc
    torque = _mv(inertia_w, alpha) + jnp.cross(omega, _mv(inertia_w, omega))
    return jnp.einsum("bki,bk->i", jv, force) + jnp.einsum("bki,bk->i", jw, torque)


def mass_matrix(model: ArmModel, q: jax.Array) -> jax.Array:
    """(7, 7) kg·m²: joint-space inertia M(q), armature included."""
    kin = kinematics(model, q)
    _, jv, jw, inertia_w, _ = _body_terms(model, kin)
    return _mass_matrix(model, jv, jw, inertia_w)


def gravity(model: ArmModel, q: jax.Array) -> jax.Array:
    """(7,) N·m: g(q), the torque that holds the arm still against gravity."""
    kin = kinematics(model, q)
    _, jv, _, _, _ = _body_terms(model, kin)
    return _gravity(model, jv)


def bias(model: ArmModel, q: jax.Array, qd: jax.Array) -> jax.Array:
    """(7,) N·m: C(q, q̇) q̇ + g(q) (MuJoCo's ``qfrc_bias``)."""
    _, coriolis, grav, _ = dynamics_terms(model, q, qd)
    return coriolis + grav


def dynamics_terms(model: ArmModel, q: jax.Array, qd: jax.Array, kin: Kinematics | None = None):
    """M(q), C(q, q̇) q̇ and g(q) sharing one kinematics pass.

    Returns (M (7, 7), coriolis (7,), grav (7,), kin).
    """
    kin = kinematics(model, q) if kin is None else kin
    com_w, jv, jw, inertia_w, mask = _body_terms(model, kin)
    mass = _mass_matrix(model, jv, jw, inertia_w)
    cq = _velocity_product(model, kin, com_w, jv, jw, inertia_w, mask, qd)
    return mass, cq, _gravity(model, jv), kin


#: how :func:`spd_solve` solves (``LawStructure.solver``): "cholesky" (unrolled, element-wise),
#: "lu" (``jnp.linalg.solve``) or "auto" (the default): "lu" where the computation is traced for
#: a CPU, "cholesky" elsewhere. On a CPU LAPACK's call is cheap and the unrolled solve brought no
#: measured speed but more compile time (docs/speed.md: a gradient through a rollout 55 against
#: 41 s; results/bench/2026-12-18-cpu-layout.json); on a GPU each library call is a kernel launch
#: per predicted step that cannot fuse.
SOLVERS = ("auto", "cholesky", "lu")


def resolved_solver(solver: str = "auto") -> str:
    """The solve :func:`spd_solve` traces with ``solver`` (one of :data:`SOLVERS`): "cholesky"
    or "lu", "auto" resolved by the backend JAX computes on. Another name raises an
    :class:`~erg_jax.errors.InputError` (when traced: before anything compiles)."""
    if solver not in SOLVERS:
        from erg_jax.errors import InputError

        raise InputError("solver", solver, f"must be one of {list(SOLVERS)}")
    if solver != "auto":
        return solver
    return "lu" if jax.default_backend() == "cpu" else "cholesky"


def spd_solve(a: jax.Array, b: jax.Array, solver: str = "auto") -> jax.Array:
    """x with a x = b, for a symmetric positive definite (n, n) ``a`` and (n,) ``b``.

    ``solver``: one of :data:`SOLVERS` (:func:`resolved_solver`). "cholesky": an unrolled
    Cholesky factorisation and two triangular substitutions in element-wise operations
    (n = 7: 7 square roots, ~200 multiply-adds), which XLA fuses with the code around it.
    "lu": ``jnp.linalg.solve``, an LU factorisation with pivoting and two triangular solves:
    library calls (cuSOLVER/cuBLAS on a GPU, LAPACK on a CPU) that cannot fuse, one launch
    each per predicted step. The Cholesky solve reads only the lower triangle of ``a``, and
    a matrix that is not positive definite gives NaN
    (nothing raises inside jit).
    """
    if resolved_solver(solver) == "lu":
        return jnp.linalg.solve(a, b)
    n = a.shape[-1]
    return jnp.stack(cholesky_solve_entries(lambda i, j: a[i, j], [b[i] for i in range(n)]))


def cholesky_solve_entries(entry, b: list) -> list:
    """The unrolled Cholesky solve of :func:`spd_solve` on scalars: ``entry(i, j)`` gives
    a[i, j] for j ≤ i (only the lower triangle is read), ``b`` is a list of n scalars;
    returns x as a list (used as well by :mod:`erg_jax.law.predict.elementwise`, whose matrices are
    nested lists of scalars)."""
    n = len(b)
    low, inv_diag = cholesky_factor_entries(entry, n)
    y = cholesky_forward(low, inv_diag, b)
    x = [None] * n
    for i in reversed(range(n)):  # Lᵀ x = y
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, n))) * inv_diag[i]
    return x


def cholesky_factor_entries(entry, n: int):
    """The lower Cholesky factor L (nested lists, [i][j] for j ≤ i) of the n × n matrix
    whose lower triangle ``entry(i, j)`` gives, and 1 / L_jj (a list)."""
    low = [[None] * n for _ in range(n)]
    inv_diag = [None] * n
    for j in range(n):
        d = jnp.sqrt(entry(j, j) - sum(low[j][k] * low[j][k] for k in range(j)))
        low[j][j], inv_diag[j] = d, 1.0 / d
        for i in range(j + 1, n):
            low[i][j] = (entry(i, j) - sum(low[i][k] * low[j][k] for k in range(j))) * inv_diag[j]
    return low, inv_diag


def cholesky_forward(low, inv_diag, b: list) -> list:
    """y with L y = b (L from :func:`cholesky_factor_entries`; b a list of scalars):
    ‖y‖² = bᵀ A⁻¹ b."""
    y = [None] * len(b)
    for i in range(len(b)):
        y[i] = (b[i] - sum(low[i][k] * y[k] for k in range(i))) * inv_diag[i]
    return y
