"""The rollout's 1 kHz plant step in element-wise form (``physics_form = "elementwise"``): one
arm per lane.

Each ERG period of :func:`erg_jax.sim.rollout.rollout` runs ``substeps`` plant steps,
and each computes, besides the plant's own step, what the metrics judge: the PD+g
command, the true robot's wall distances, and per sphere and capsule the signed
distance, the speed of the closest robot point towards it and the robot's effective
mass there (:func:`erg_jax.sim.step.array.contact_kinematics`: point Jacobians, M, a 7×7
solve per obstacle). In the array form that is ~180 small kernels per plant step on an
accelerator (the CPU profile, docs/speed.md), a fifth of an update's kernels
beside the prediction's; with the prediction as one kernel
(``plant.prediction_form = "kernel"``) it is most of them.

:func:`step` is the same step with every quantity a scalar (3-vectors tuples of
three, M nested lists: :mod:`erg_jax.law.predict.scalar`), built from
:mod:`erg_jax.law.predict.elementwise`'s kinematics and dynamics: the effective mass as
1 / ‖L⁻¹ Jᵀu‖² from one Cholesky factor L of M per step (shared by every obstacle), the
closest link chosen by a running comparison (the first minimum, as ``argmin``), the point
Jacobian's columns aᵢ × (p − oᵢ) for the joints that move the link. Under the evaluator's
``vmap`` each scalar is a (batch,) array, so XLA can fuse the step into a few loops. The JAX
plant only (MJX's step is MJX's); tested equal to the array form, one step and through whole
rollouts (float64, ``tests/sim/step/test_physics.py``).
"""

from __future__ import annotations

import jax.numpy as jnp

from erg_jax.law import dynamics, robot
from erg_jax.law.predict import elementwise
from erg_jax.law.predict import scalar as sc
from erg_jax.sim.plant import PlantState

__all__ = ["step", "step_lists"]

_N = robot.N_JOINTS


def _closest(candidates):
    """The first of ``candidates`` [(d, i, p, t), ...] with the smallest d (argmin's choice)."""
    best = candidates[0]
    for c in candidates[1:]:
        better = c[0] < best[0]
        pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
        best = (pick(c[0], best[0]), pick(c[1], best[1]), tuple(pick(x, y) for x, y in zip(c[2], best[2])),
                tuple(pick(x, y) for x, y in zip(c[3], best[3])))
    return best


def step(plant, params, structure, state, q_v, tau_prev, lagged, truth):
    """:func:`erg_jax.sim.step.step` in this form (the JAX plant only; ``structure`` unread: the
    solve is always the unrolled Cholesky one)."""
    dtype = state.q.dtype
    out = step_lists(plant, params, state.q, state.qd, q_v, tau_prev, lagged, truth, dtype)
    vec = lambda xs: jnp.stack([jnp.asarray(x, dtype) for x in xs]) if xs else jnp.zeros((0,), dtype)  # noqa: E731
    q_n, qd_n, *rest = (vec(x) for x in out)
    return (PlantState(q=q_n, qd=qd_n), *rest)


def _sigmoid(x):
    return 1.0 / (1.0 + jnp.exp(-x))


def step_lists(plant, params, q, qd, q_v, tau_prev, lagged, truth, dtype):
    """:func:`step` with every argument only indexed (arrays, or numpy object arrays of a
    kernel's vectors) and every output a list of scalars (for :mod:`erg_jax.sim.step.kernel`): (q_next,
    qd_next, tau_cmd, tau_in, tau_applied, twist, wall, dist, speed, mass) of q, qd (7,)."""
    h = plant.dt
    g_ctrl = elementwise.gravity(params.model, q)
    tau_cmd = [params.kp[i] * (q_v[i] - q[i]) - params.kd[i] * qd[i] + g_ctrl[i] for i in range(_N)]
    tau_in = [jnp.where(lagged, tau_prev[i], tau_cmd[i]) for i in range(_N)]
    mass, coriolis, grav, points, twist, axes = elementwise.terms_and_axes(plant.model, q, qd)
    tau_app = [sc.clip(tau_in[i], -plant.tau_max[i], plant.tau_max[i]) for i in range(_N)]
    phi, scale = plant.friction_phi, plant.friction_scale
    force = []
    for i in range(_N):
        tau_f = phi[0, i] * _sigmoid(phi[1, i] * (qd[i] + phi[2, i])) - phi[0, i] * _sigmoid(phi[1, i] * phi[2, i])
        force.append(tau_app[i] - scale * tau_f - coriolis[i] - grav[i] - plant.damping[i] * qd[i])
    damped = lambda i, j: mass[i][j] + h * plant.damping[i] if i == j else mass[i][j]  # noqa: E731
    qdd = dynamics.cholesky_solve_entries(damped, force)
    qd_next = [qd[i] + h * qdd[i] for i in range(_N)]
    q_next = [q[i] + h * qd_next[i] for i in range(_N)]

    radii = [plant.link_radii[i] for i in range(_N)]
    point_r = [radii[0]] + [sc.maximum(radii[i - 1], radii[i]) for i in range(1, _N)] + [radii[-1]]
    n_wall = truth.wall_offset.shape[0]
    wall = [sc.min_list([truth.wall_offset[w] - sc.dot(sc.vec(truth.wall_normal[w]), p) - r
                        for p, r in zip(points, point_r)]) for w in range(n_wall)]

    tiny, eps = float(jnp.finfo(dtype).eps) ** 2, float(jnp.finfo(dtype).eps)
    low, inv_diag = dynamics.cholesky_factor_entries(lambda i, j: mass[i][j], _N)
    origins = points[:_N]

    def judged(d, i, p, t, radius):
        """(distance, approach speed, effective mass) at the closest link point p (link i) to t."""
        u = sc.sub(t, p)
        norm = jnp.sqrt(sc.dot(u, u))
        u = tuple(x / sc.maximum(norm, 1e-9) for x in u)
        w = [jnp.where(j <= i, sc.dot(u, sc.cross(axes[j], sc.sub(p, origins[j]))), 0.0) for j in range(_N)]
        speed = sum(w[j] * qd[j] for j in range(_N))
        y = dynamics.cholesky_forward(low, inv_diag, w)
        m_r = 1.0 / sc.maximum(sum(x * x for x in y), 1e-12)
        return d - radius, speed, m_r

    out = []
    for s in range(truth.sphere_radius.shape[0]):
        c = sc.vec(truth.sphere_center[s])
        cands = []
        for i in range(_N):
            _, p = elementwise.closest_on_segment(c, points[i], points[i + 1], tiny)
            cands.append((sc.safe_norm(sc.sub(p, c)) - radii[i], i, p, c))
        out.append(judged(*_closest(cands), truth.sphere_radius[s]))
    for s in range(truth.capsule_radius.shape[0]):
        a, b = sc.vec(truth.capsule_start[s]), sc.vec(truth.capsule_end[s])
        cands = []
        for i in range(_N):
            _, _, p, t = elementwise.closest_segment_segment(points[i], points[i + 1], a, b, tiny, eps)
            cands.append((sc.safe_norm(sc.sub(p, t)) - radii[i], i, p, t))
        out.append(judged(*_closest(cands), truth.capsule_radius[s]))

    return (q_next, qd_next, tau_cmd, tau_in, tau_app, list(twist[0]) + list(twist[1]), wall, [o[0] for o in out],
            [o[1] for o in out], [o[2] for o in out])
