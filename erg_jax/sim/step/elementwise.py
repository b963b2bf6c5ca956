"""The rollout's 1 kHz plant step in element-wise form: one arm per lane.

Each ERG period of :func:`erg_jax.sim.rollout.rollout` runs ``substeps`` plant steps,
and each computes, besides the plant's own step, what the metrics judge: the PD+g
command, the true robot's wall distances, and per sphere and capsule the signed
distance, the speed of the closest robot point towards it and the robot's effective
mass there (``rollout.contact_kinematics``: point Jacobians, M, a 7×7 solve per
obstacle). In the array form that is ~180 small kernels per plant step on an
accelerator (the CPU profile, README "Speed"), a fifth of an update's kernels
beside the prediction's; with the prediction as one kernel
(``plant.prediction_form = "kernel"``) it is most of them.

:func:`step` is the same step with every quantity a scalar (3-vectors tuples of
three, M nested lists), built from :mod:`erg_jax.law.predict.elementwise`'s kinematics and
dynamics: the effective mass as 1 / ‖L⁻¹ Jᵀu‖² from one Cholesky factor L of M per
step (shared by every obstacle), the closest link chosen by a running comparison
(the first minimum, as ``argmin``), the point Jacobian's columns aᵢ × (p − oᵢ) for
the joints that move the link. Under the evaluator's ``vmap`` each scalar is a
(batch,) array, so XLA can fuse the step into a few loops. It is
``plant.physics_form = "elementwise"`` (the JAX plant only: MJX's step is MJX's),
tested equal to the array form through whole rollouts (float64, ``tests/sim/step/test_physics.py``).
"""

from __future__ import annotations

import types

import jax.numpy as jnp

from erg_jax.law import dynamics, robot
from erg_jax.law.predict import elementwise, kernel

__all__ = ["step", "step_kernel", "step_lists", "FORMS"]

#: the forms of the rollout's plant step (``plant.physics_form``)
FORMS = ("array", "elementwise", "kernel")

_N = robot.N_JOINTS


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _vec(a):
    return (a[0], a[1], a[2])


def _min(values):
    out = values[0]
    for v in values[1:]:
        out = elementwise.minimum(out, v)
    return out


def _norm(v):
    """‖v‖ with a zero gradient at 0 (``geometry.safe_norm``)."""
    n2 = _dot(v, v)
    pos = n2 > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0)


def _closest(candidates):
    """The first of ``candidates`` [(d, i, p, t), ...] with the smallest d (argmin's choice)."""
    best = candidates[0]
    for c in candidates[1:]:
        better = c[0] < best[0]
        pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
        best = (pick(c[0], best[0]), pick(c[1], best[1]), tuple(pick(x, y) for x, y in zip(c[2], best[2])),
                tuple(pick(x, y) for x, y in zip(c[3], best[3])))
    return best


def step(plant, params, q, qd, q_v, tau_prev, lagged, truth):
    """One 1 kHz plant step of the JAX plant, element-wise.

    plant: :class:`~erg_jax.sim.plant.JaxPlant`; params: the controller's Params (its
    PD gains and gravity model); q, qd: (7,) the plant state; q_v: (7,) the applied
    reference; tau_prev: (7,) last step's command; lagged: bool, whether the plant
    applies tau_prev (``World.control_latency``); truth: the true Obstacles now.

    Returns (q_next, qd_next, tau_cmd, tau_in, tau_applied, twist (6,), wall (Nw,),
    dist (K,), speed (K,), mass (K,)), spheres then capsules in the last three, as the
    array form's ``governor.pd_torque``, ``JaxPlant.step``, ``dsm.obstacle_distances``
    and ``rollout.contact_kinematics`` compute them (the true link radii
    ``plant.link_radii``; M⁻¹ from the true model).
    """
    dtype = q.dtype
    out = step_lists(plant, params, q, qd, q_v, tau_prev, lagged, truth, dtype)
    vec = lambda xs: jnp.stack([jnp.asarray(x, dtype) for x in xs]) if xs else jnp.zeros((0,), dtype)  # noqa: E731
    return tuple(vec(x) for x in out)


def _sigmoid(x):
    return 1.0 / (1.0 + jnp.exp(-x))


def step_lists(plant, params, q, qd, q_v, tau_prev, lagged, truth, dtype):
    """:func:`step` with every argument only indexed (arrays, or numpy object arrays of a
    kernel's vectors) and every output a list of scalars (for :mod:`erg_jax.law.predict.kernel`)."""
    h = plant.dt
    g_ctrl = elementwise.gravity(params.model, q)
    tau_cmd = [params.kp[i] * (q_v[i] - q[i]) - params.kd[i] * qd[i] + g_ctrl[i] for i in range(_N)]
    tau_in = [jnp.where(lagged, tau_prev[i], tau_cmd[i]) for i in range(_N)]
    mass, coriolis, grav, points, twist, axes = elementwise.terms_and_axes(plant.model, q, qd)
    tau_app = [elementwise.clip(tau_in[i], -plant.tau_max[i], plant.tau_max[i]) for i in range(_N)]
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
    point_r = [radii[0]] + [elementwise.maximum(radii[i - 1], radii[i]) for i in range(1, _N)] + [radii[-1]]
    n_wall = truth.wall_offset.shape[0]
    wall = [_min([truth.wall_offset[w] - _dot(_vec(truth.wall_normal[w]), p) - r
                        for p, r in zip(points, point_r)]) for w in range(n_wall)]

    tiny, eps = float(jnp.finfo(dtype).eps) ** 2, float(jnp.finfo(dtype).eps)
    low, inv_diag = dynamics.cholesky_factor_entries(lambda i, j: mass[i][j], _N)
    origins = points[:_N]

    def judged(d, i, p, t, radius):
        """(distance, approach speed, effective mass) at the closest link point p (link i) to t."""
        u = _sub(t, p)
        norm = jnp.sqrt(_dot(u, u))
        u = tuple(x / elementwise.maximum(norm, 1e-9) for x in u)
        w = [jnp.where(j <= i, _dot(u, _cross(axes[j], _sub(p, origins[j]))), 0.0) for j in range(_N)]
        speed = sum(w[j] * qd[j] for j in range(_N))
        y = dynamics.cholesky_forward(low, inv_diag, w)
        m_r = 1.0 / elementwise.maximum(sum(x * x for x in y), 1e-12)
        return d - radius, speed, m_r

    out = []
    for s in range(truth.sphere_radius.shape[0]):
        c = _vec(truth.sphere_center[s])
        cands = []
        for i in range(_N):
            _, p = elementwise.closest_on_segment(c, points[i], points[i + 1], tiny)
            cands.append((_norm(_sub(p, c)) - radii[i], i, p, c))
        out.append(judged(*_closest(cands), truth.sphere_radius[s]))
    for s in range(truth.capsule_radius.shape[0]):
        a, b = _vec(truth.capsule_start[s]), _vec(truth.capsule_end[s])
        cands = []
        for i in range(_N):
            _, _, p, t = elementwise.closest_segment_segment(points[i], points[i + 1], a, b, tiny, eps)
            cands.append((_norm(_sub(p, t)) - radii[i], i, p, t))
        out.append(judged(*_closest(cands), truth.capsule_radius[s]))

    return (q_next, qd_next, tau_cmd, tau_in, tau_app, list(twist[0]) + list(twist[1]), wall, [o[0] for o in out],
            [o[1] for o in out], [o[2] for o in out])


def _kernel_body(static, read, block, dtype):
    """:func:`step_lists` of a block of arms inside the kernel: its outputs as one list."""
    inv, var = read[0](), read[1]()
    params = types.SimpleNamespace(**inv["params"])
    out = step_lists(inv["plant"], params, var["q"], var["qd"], var["q_v"], var["tau_prev"], var["lagged"] > 0.5,
                     var["truth"], dtype)
    return [x for group in out for x in group]


def step_kernel(plant, params, q, qd, q_v, tau_prev, lagged, truth):
    """:func:`step` as one Pallas kernel per plant step over whatever batch the caller vmaps
    it over (:func:`erg_jax.law.predict.kernel.lanes`: one arm per lane; Triton on a GPU, interpret
    mode elsewhere): the plant's and the controller's parameters packed apart from the state,
    so that their packing can be hoisted out of the rollout's loops. Same returns."""
    dtype = q.dtype
    invariant = {"plant": plant, "params": {"kp": params.kp, "kd": params.kd, "model": params.model}}
    varying = {"q": q, "qd": qd, "q_v": q_v, "tau_prev": tau_prev, "lagged": jnp.asarray(lagged, dtype), "truth": truth}
    n_wall, n_k = truth.wall_offset.shape[0], truth.sphere_radius.shape[0] + truth.capsule_radius.shape[0]
    sizes = [_N] * 5 + [6, n_wall, n_k, n_k, n_k]
    out = kernel.lanes(_kernel_body, None, sum(sizes), "erg_plant_step", invariant, varying, dtype)
    ends = list(_accumulate(sizes))
    return tuple(out[e - n:e] for e, n in zip(ends, sizes))


def _accumulate(sizes):
    total = 0
    for n in sizes:
        total += n
        yield total
