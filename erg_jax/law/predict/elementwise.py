"""The prediction in element-wise form (``prediction_form = "elementwise"``): one arm per lane.

:func:`step_lists` computes what the prediction needs of one sample (τ̂, q̂̈, the joint
points and the flange twist) with every quantity a scalar (:mod:`erg_jax.law.predict.scalar`:
3-vectors are tuples of three, matrices tuples of rows), and the only operations are
element-wise (+, ×, ÷, √, sin, cos). Under the evaluator's ``vmap`` each scalar becomes a
(batch,) array, so a predicted step is a graph of element-wise operations over the batch
that XLA fuses into a few loops, with no small matrix products, reductions, library calls
(the 7×7 solve) or (7, 3) intermediates between them: the "one arm per thread, state in
registers" layout, written in plain JAX. :func:`predict` is the form's prediction, the
margins in the scan (:func:`closed_loop_margins`).

The dynamics are Featherstone's in world coordinates (spatial vectors about the
base origin, motion (ω, v), force (n, f)): forward kinematics; the composite
rigid-body algorithm for M (M_ij = S_jᵀ I^c_i S_i, j ≤ i); the recursive
Newton–Euler algorithm at q̈ = 0 without gravity for C q̇; g(q) from the composite
masses and first moments; a Cholesky solve of M q̈ = K_P e − K_D q̇ − C q̇ (g cancels
in the PD+g loop). Tested equal to :mod:`erg_jax.law.dynamics` (float64, ~1e-13)
and, as a prediction, to the array form (``tests/law/predict/test_forms.py``).

Measured on a 2-core CPU (``bench --workload layout``, docs/speed.md): no faster
than the array form for vmapped batches of 16–64 (XLA's CPU backend recomputes
shared scalars in each output's fusion; the form pays only where the parameters
are compile-time constants, which the evaluator's are not), slower for one arm,
and twice as long to compile. It is meant for accelerators, where the question is
the number of kernels per step; not measured there yet. So it is a choice of
:attr:`~erg_jax.law.params.LawStructure.prediction_form`, never the default.
"""

from __future__ import annotations

import jax.numpy as jnp

from erg_jax.law import dynamics
from erg_jax.law import robot as robot_lib
from erg_jax.law.params import LawStructure, Obstacles, Params
from erg_jax.law.predict.margins import scan_margins
from erg_jax.law.predict.scalar import (
    add, clip01, cross, dot, mat, matmul, matvec, max_list, maximum, min_list, minimum, safe_div, safe_norm,
    scale, sub, sym_matvec, vec,
)

__all__ = ["predict", "step_lists", "closed_loop_margins", "terms", "terms_and_axes", "frames", "gravity",
           "state_margins", "state_margin_list", "sample_slack_list", "closest_on_segment", "closest_segment_segment",
           "point_segment_distance", "segment_segment_distance"]

_N = robot_lib.N_JOINTS


def _inertia_times(m, h, j, w, v):
    """A body's spatial inertia about the origin (mass m, first moment h = m c, rotational
    inertia j about the origin as (xx, yy, zz, xy, xz, yz)) times the motion (ω, v):
    the momentum (L, p) = (J ω + h × v, m v − h × ω)."""
    return add(sym_matvec(j, w), cross(h, v)), sub(scale(m, v), cross(h, w))


def frames(model, q):
    """Forward kinematics element-wise: (rotations R_i (7 3×3 tuples), origins o_i (7
    3-tuples), the flange point, joint axes a_i (7 3-tuples), joint i's spatial axis
    S_i = (a_i, o_i × a_i)); q: 7 indexable scalars."""
    q = [q[i] for i in range(_N)]
    # forward kinematics: frame i = frame i−1 · (joint_pos_i, joint_rot_i · Rz(q_i))
    rots, origins = [], []
    rot, pos = None, None
    for i in range(_N):
        c, s = jnp.cos(q[i]), jnp.sin(q[i])
        a = mat(model.joint_rot[i])
        local = tuple((a[r][0] * c + a[r][1] * s, a[r][1] * c - a[r][0] * s, a[r][2]) for r in range(3))
        offset = vec(model.joint_pos[i])
        pos = offset if rot is None else add(pos, matvec(rot, offset))
        rot = local if rot is None else matmul(rot, local)
        rots.append(rot)
        origins.append(pos)
    flange = add(pos, matvec(rot, vec(model.flange_pos)))
    axes = [tuple(r[k][2] for k in range(3)) for r in rots]
    motion = [(axes[i], cross(origins[i], axes[i])) for i in range(_N)]  # joint i's spatial axis S_i
    return rots, origins, flange, axes, motion


def _bodies(model, rots, origins):
    """Each body's spatial inertia about the origin (m, h = m c, J = R I Rᵀ + m (|c|² 1 − c cᵀ)),
    and the composite inertias of the subtrees i..7."""
    bodies = []
    for i in range(_N):
        m, r = model.mass[i], rots[i]
        com = add(origins[i], matvec(r, vec(model.com[i])))
        ri = matmul(r, mat(model.inertia[i]))
        iw = [[ri[a][0] * r[b][0] + ri[a][1] * r[b][1] + ri[a][2] * r[b][2] for b in range(3)] for a in range(3)]
        cc = dot(com, com)
        j = (iw[0][0] + m * (cc - com[0] * com[0]), iw[1][1] + m * (cc - com[1] * com[1]),
             iw[2][2] + m * (cc - com[2] * com[2]), iw[0][1] - m * com[0] * com[1], iw[0][2] - m * com[0] * com[2],
             iw[1][2] - m * com[1] * com[2])
        bodies.append((m, scale(m, com), j))
    # composite inertias of the subtrees i..7 (a serial chain: suffix sums)
    composite = [None] * _N
    acc = None
    for i in reversed(range(_N)):
        b = bodies[i]
        acc = b if acc is None else (acc[0] + b[0], add(acc[1], b[1]), tuple(x + y for x, y in zip(acc[2], b[2])))
        composite[i] = acc
    return bodies, composite


def _gravity_torque(model, motion, composite, i):
    m_c, h_c, _ = composite[i]  # g_i = S_i · (I^c_i (0, −g))
    g_down = scale(-1.0, vec(model.gravity))
    return dot(motion[i][0], cross(h_c, g_down)) + dot(motion[i][1], scale(m_c, g_down))


def gravity(model, q):
    """g(q) (7 scalars): ``dynamics.gravity`` element-wise (the PD+g law's gravity term)."""
    rots, origins, _, _, motion = frames(model, q)
    _, composite = _bodies(model, rots, origins)
    return [_gravity_torque(model, motion, composite, i) for i in range(_N)]


def terms(model, q, qd):
    """The scalar form of ``dynamics.dynamics_terms`` plus the flange twist, for one arm.

    model: an :class:`~erg_jax.law.dynamics.ArmModel`; q, qd: (7,) (or 7 scalars).
    Returns (M as nested lists, lower triangle filled, [i][j] for j ≤ i; C q̇ (7 scalars);
    g (7 scalars); points: 8 3-tuples p_1..p_7 and the flange; twist: (ṗ_flange, ω_7)).
    """
    mass, coriolis, grav, points, twist, _ = terms_and_axes(model, q, qd)
    return mass, coriolis, grav, points, twist


def terms_and_axes(model, q, qd):
    """:func:`terms` and the joint axes a_i (7 3-tuples, world frame) last."""
    qd = [qd[i] for i in range(_N)]
    rots, origins, flange, axes, motion = frames(model, q)
    bodies, composite = _bodies(model, rots, origins)
    mass = [[None] * _N for _ in range(_N)]
    grav = []
    for i in range(_N):
        lin, mom = _inertia_times(*composite[i], *motion[i])
        for j in range(i + 1):
            mass[i][j] = dot(motion[j][0], lin) + dot(motion[j][1], mom)
        mass[i][i] = mass[i][i] + model.armature[i]
        grav.append(_gravity_torque(model, motion, composite, i))
    # C q̇: RNEA at q̈ = 0, no gravity. v_i = v_{i−1} + S_i q̇_i, a_i = a_{i−1} + (v_i × S_i) q̇_i,
    # f_i = I_i a_i + v_i ×* I_i v_i, τ_i = S_i · Σ_{b ≥ i} f_b
    zero = (0.0 * qd[0],) * 3
    vw, vv, aw, av = zero, zero, zero, zero
    forces = []
    for i in range(_N):
        sw, sv = motion[i]
        vw, vv = add(vw, scale(qd[i], sw)), add(vv, scale(qd[i], sv))
        aw = add(aw, scale(qd[i], cross(vw, sw)))
        av = add(av, scale(qd[i], add(cross(vw, sv), cross(vv, sw))))
        ia_n, ia_f = _inertia_times(*bodies[i], aw, av)
        iv_n, iv_f = _inertia_times(*bodies[i], vw, vv)
        forces.append((add(ia_n, add(cross(vw, iv_n), cross(vv, iv_f))), add(ia_f, cross(vw, iv_f))))
    coriolis = [None] * _N
    fn = ff = None
    for i in reversed(range(_N)):
        fn = forces[i][0] if fn is None else add(fn, forces[i][0])
        ff = forces[i][1] if ff is None else add(ff, forces[i][1])
        coriolis[i] = dot(motion[i][0], fn) + dot(motion[i][1], ff)
    twist = (add(vv, cross(vw, flange)), vw)  # the flange point's velocity, ω of link 7
    return mass, coriolis, grav, origins + [flange], twist, axes


def step_lists(params, q, qd, q_v):
    """τ̂ and q̈ (lists of 7 scalars), the points and the twist of one sample."""
    mass, coriolis, grav, points, twist = terms(params.model, q, qd)
    kp, kd = params.kp, params.kd
    tau = [kp[i] * (q_v[i] - q[i]) - kd[i] * qd[i] + grav[i] for i in range(_N)]
    rhs = [tau[i] - coriolis[i] - grav[i] for i in range(_N)]  # g cancels in the PD+g loop
    qdd = dynamics.cholesky_solve_entries(lambda i, j: mass[i][j], rhs)
    return tau, qdd, points, twist


# ---------------------------------------------------------------- constraint margins, element-wise


def closest_on_segment(p, a, b, tiny):
    """:func:`erg_jax.law.geometry.closest_on_segment` on 3-tuples: (λ, the point)."""
    ab = sub(b, a)
    lam = clip01(safe_div(dot(sub(p, a), ab), dot(ab, ab), tiny))
    return lam, add(a, scale(lam, ab))


def point_segment_distance(p, a, b, tiny):
    """:func:`erg_jax.law.geometry.point_segment_distance`'s distance, on 3-tuples."""
    return safe_norm(sub(p, closest_on_segment(p, a, b, tiny)[1]))


def closest_segment_segment(p0, p1, q0, q1, tiny, eps):
    """:func:`erg_jax.law.geometry.closest_segment_segment` on 3-tuples (the same clamped
    minimiser: skew formula, the parallel case at the overlap's middle): (λ, μ, the point on
    [p0, p1], the point on [q0, q1])."""
    a, b, r = sub(p1, p0), sub(q1, q0), sub(p0, q0)
    aa, bb, ab = dot(a, a), dot(b, b), dot(a, b)
    ar, br = dot(a, r), dot(b, r)
    denom = aa * bb - ab * ab
    skew = denom > 16.0 * eps * aa * bb + tiny
    lam_skew = clip01(safe_div(ab * br - bb * ar, denom, 0.0))
    lam_par = clip01(safe_div(-(ar - 0.5 * ab), aa, tiny))
    l0, l1 = safe_div(-ar, aa, tiny), safe_div(ab - ar, aa, tiny)
    middle = 0.5 * (clip01(minimum(l0, l1)) + clip01(maximum(l0, l1)))
    lam_par = jnp.where(bb > tiny, middle, lam_par)
    lam = jnp.where(skew, lam_skew, lam_par)
    mu = clip01(safe_div(ab * lam + br, bb, tiny))
    lam = clip01(safe_div(ab * mu - ar, aa, tiny))
    return lam, mu, add(p0, scale(lam, a)), add(q0, scale(mu, b))


def segment_segment_distance(p0, p1, q0, q1, tiny, eps):
    """:func:`erg_jax.law.geometry.segment_segment_distance`'s distance, on 3-tuples."""
    _, _, pc, qc = closest_segment_segment(p0, p1, q0, q1, tiny, eps)
    return safe_norm(sub(pc, qc))


def state_margins(params, structure, q, qd, tau, points, twist, obstacles):
    """:func:`erg_jax.law.predict.margins.state_margins` element-wise: points as 8 3-tuples, twist as
    (ṗ, ω) 3-tuples, q, qd, tau as (7,) (indexed). Returns the (7,) margins (+inf off/empty)."""
    dtype = q.dtype
    out = state_margin_list(params, structure, q, qd, tau, points, twist, obstacles, dtype)
    return jnp.stack([jnp.asarray(x, dtype) for x in out])


def state_margin_list(params, structure, q, qd, tau, points, twist, obstacles, dtype):
    """:func:`state_margins` as a list of 7 scalars (an absent term: the constant +inf),
    for callers without arrays (:mod:`erg_jax.law.predict.kernel`): every argument indexed only."""
    inf = jnp.asarray(jnp.inf, dtype)
    out = [inf] * 7
    n = range(_N)
    if structure.has("torque"):
        out[0] = min_list([params.tau_max[i] - jnp.abs(tau[i]) for i in n])
    if structure.has("joint"):
        out[1] = min_list([minimum(q[i] - params.q_min[i], params.q_max[i] - q[i]) for i in n])
    if structure.has("joint_speed"):
        out[2] = min_list([params.qd_max[i] - jnp.abs(qd[i]) for i in n])
    if structure.has("ee_speed"):
        out[3] = minimum(params.v_max - safe_norm(twist[0]), params.w_max - safe_norm(twist[1]))
    n_wall, n_sphere, n_capsule = obstacles.counts
    r = [params.link_radii[i] for i in n]
    tiny, eps = float(jnp.finfo(dtype).eps) ** 2, float(jnp.finfo(dtype).eps)
    if structure.has("wall") and n_wall:
        radii = [r[0]] + [maximum(r[i - 1], r[i]) for i in range(1, _N)] + [r[-1]]  # geometry.point_radii
        out[4] = min_list([obstacles.wall_offset[w] - dot(vec(obstacles.wall_normal[w]), p) - radius
                           for w in range(n_wall) for p, radius in zip(points, radii)])
    if structure.has("sphere") and n_sphere:
        out[5] = min_list([point_segment_distance(vec(obstacles.sphere_center[j]), points[i], points[i + 1], tiny)
                           - r[i] - obstacles.sphere_radius[j] for j in range(n_sphere) for i in n])
    if structure.has("cylinder") and n_capsule:
        out[6] = min_list([segment_segment_distance(points[i], points[i + 1], vec(obstacles.capsule_start[j]),
                                                    vec(obstacles.capsule_end[j]), tiny, eps) - r[i]
                           - obstacles.capsule_radius[j] for j in range(n_capsule) for i in n])
    return out


def sample_slack_list(params, qd, qdd):
    """:func:`erg_jax.law.predict.margins.sample_slack` element-wise (qd, qdd: 7 scalars each; the
    certificate's ``reach`` (7, 8) and ``dgrav`` (7, 7) indexed): a list of 7 scalars."""
    cert = params.certificate
    aqd, aqdd = [jnp.abs(x) for x in qd], [jnp.abs(x) for x in qdd]
    n = range(_N)

    def reach(v, k):  # (v @ reach)[k]
        return sum(v[j] * cert.reach[j, k] for j in n)

    point_speed = max_list([reach(aqd, k) for k in range(_N + 1)])
    rates = [
        max_list([jnp.abs(params.kp[i] * qd[i] + params.kd[i] * qdd[i]) + sum(cert.dgrav[i, j] * aqd[j] for j in n)
                  for i in n]),
        max_list(aqd),
        max_list(aqdd),
        maximum(reach(aqdd, _N), sum(aqdd)),
        point_speed, point_speed, point_speed,
    ]
    half = 0.5 * params.dt_pred
    return [half * r for r in rates]


def closed_loop_margins(params, structure, q, qd, q_v, obstacles):
    """One predicted sample element-wise: (τ̂ (7,), q̈ (7,), its margins (7,) as
    :func:`state_margins`): the step of :func:`predict`, without array intermediates."""
    tau, qdd, points, twist = step_lists(params, q, qd, q_v)
    m = state_margins(params, structure, q, qd, tau, points, twist, obstacles)
    return jnp.stack(tau), jnp.stack(qdd), m


def predict(params: Params, structure: LawStructure, q, qd, q_v, obstacles: Obstacles, velocities=None):
    """:func:`erg_jax.law.predict.predict` in this form: each predicted sample's closed loop and
    margins element-wise, in the scan (:func:`closed_loop_margins`); the last sample as the array
    form's (:func:`erg_jax.law.predict.margins.last_sample`, once per update)."""
    return scan_margins(params, structure, q, qd, q_v, obstacles, velocities,
                        lambda q_h, qd_h, obs_j: closed_loop_margins(params, structure, q_h, qd_h, q_v, obs_j))
