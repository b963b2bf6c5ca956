"""What the DSM reads of predicted samples, shared by every form of the prediction: the
constraint margins of one state, of a window of samples, the last sample's margins and
the terminal energy.

With the corrections of errata 1–7: the wall margin is signed and covers every joint point
and the flange; the Cartesian speed margins are on the norms of the flange's linear and
angular velocity; each margin is a minimum over the whole window, first sample included.
The last sample t + T (its margins and its energy) is computed here in the array form for
every form of the scan (:func:`last_sample`): once per update, outside the scan.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from erg_jax.law import certificate, dynamics, geometry, jitted
from erg_jax.law.params import LawStructure, Obstacles, Params
from erg_jax.law.predict.scalar import min_of, minimum

__all__ = ["obstacle_distances", "constraint_margins", "state_margins", "Window", "window_margins", "sample_slack",
           "moved", "terminal_energy", "last_sample", "scan_margins"]


@jitted.once
def obstacle_distances(link_radii: jax.Array, pts: jax.Array, obstacles: Obstacles):
    """Signed surface distances of the arm (joint points ``pts`` (8, 3), link
    capsules of ``link_radii``) to each wall (Nw,), sphere (Ns,) and capsule (Nc,).

    Walls: eq. (38) with errata 4 over every joint point and the flange;
    spheres and capsules: eqs. (39)–(40), the closest link.
    """
    wall = jnp.min(
        obstacles.wall_offset[:, None] - obstacles.wall_normal @ pts.T - geometry.point_radii(link_radii)[None, :],
        axis=1,
        initial=jnp.inf,
    )

    def sphere(center, radius):
        d = jax.vmap(lambda a, b: geometry.point_segment_distance(center, a, b)[0])(pts[:-1], pts[1:])
        return jnp.min(d - link_radii) - radius

    def capsule(start, end, radius):
        d = jax.vmap(lambda a, b: geometry.segment_segment_distance(a, b, start, end)[0])(pts[:-1], pts[1:])
        return jnp.min(d - link_radii) - radius

    sph = jax.vmap(sphere)(obstacles.sphere_center, obstacles.sphere_radius)
    cap = jax.vmap(capsule)(obstacles.capsule_start, obstacles.capsule_end, obstacles.capsule_radius)
    return wall, sph, cap


def constraint_margins(
    params: Params,
    structure: LawStructure,
    q: jax.Array,
    qd: jax.Array,
    tau: jax.Array,
    obstacles: Obstacles,
    kin: dynamics.Kinematics,
) -> jax.Array:
    """(7,) unscaled margins (torque, joint, joint speed, ee speed, wall, sphere,
    cylinder) of one state; +inf where switched off or empty. Positive = inside.
    """
    twist = dynamics.ee_jacobian(params.model, q, kin) @ qd if structure.has("ee_speed") else None
    return state_margins(params, structure, q, qd, tau, kin.points, twist, obstacles)


def state_margins(params: Params, structure: LawStructure, q, qd, tau, points, twist, obstacles: Obstacles):
    """:func:`constraint_margins` from the state's joint points ``points`` (8, 3) m and
    flange twist ``twist`` (6,) (ṗ, ω; only read with the ee_speed term, may be None
    without it) instead of its kinematics: what a prediction outside JAX provides
    (:mod:`erg_jax.deploy.mujoco_prediction`)."""
    inf = jnp.asarray(jnp.inf, q.dtype)
    out = [inf] * 7
    # min_of, minimum: derivatives that rounding under jit cannot make NaN or lose
    if structure.has("torque"):
        out[0] = min_of(params.tau_max - jnp.abs(tau))
    if structure.has("joint"):
        out[1] = minimum(min_of(q - params.q_min), min_of(params.q_max - q))
    if structure.has("joint_speed"):
        out[2] = min_of(params.qd_max - jnp.abs(qd))
    if structure.has("ee_speed"):
        out[3] = minimum(params.v_max - geometry.safe_norm(twist[:3]), params.w_max - geometry.safe_norm(twist[3:]))
    n_wall, n_sphere, n_capsule = obstacles.counts
    if (structure.has("wall") and n_wall) or (structure.has("sphere") and n_sphere) or (
        structure.has("cylinder") and n_capsule
    ):
        wall, sph, cap = obstacle_distances(params.link_radii, points, obstacles)
        if structure.has("wall") and n_wall:
            out[4] = min_of(wall)
        if structure.has("sphere") and n_sphere:
            out[5] = min_of(sph)
        if structure.has("cylinder") and n_capsule:
            out[6] = min_of(cap)
    return jnp.stack([jnp.asarray(x, q.dtype) for x in out])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Window:
    """The samples k = 0..n of one prediction, all the margins read of it.

    q, qd, tau: (n+1, 7) rad, rad/s, N·m: q̂, q̂̇ and τ̂ = K_P (q_v − q̂) − K_D q̂̇ + g(q̂).
    qdd: (n+1, 7) rad/s², q̂̈ (the last sample's is unused: no interval follows it).
    points: (n+1, 8, 3) m, joint points p_1..p_7 and the flange.
    twist: (n+1, 6), the flange's (ṗ, ω) in the base frame (zeros where the
      ee_speed term is off and the prediction did not compute it).
    """

    q: jax.Array
    qd: jax.Array
    tau: jax.Array
    qdd: jax.Array
    points: jax.Array
    twist: jax.Array


def window_margins(params: Params, structure: LawStructure, window: Window, obstacles: Obstacles,
                   velocities: Obstacles | None = None) -> jax.Array:
    """(7,) the running minimum of :func:`state_margins` over a prediction's samples, in
    one vectorised pass (``structure.sample_margin``: each sample but the last tightened
    by :func:`sample_slack`; ``velocities``: as :func:`erg_jax.law.predict.predict`)."""
    if structure.obstacle_motion != "velocity":
        velocities = None
    n = window.q.shape[0] - 1
    times = jnp.arange(n + 1, dtype=window.q.dtype) * params.dt_pred
    interior = jnp.arange(n + 1) < n

    def one(q_h, qd_h, tau, qdd_h, pts, twist, t, inner):
        m = state_margins(params, structure, q_h, qd_h, tau, pts, twist, moved(obstacles, velocities, t))
        if structure.sample_margin:
            m = m - jnp.where(inner, sample_slack(params, structure, qd_h, qdd_h), 0.0)
        return m

    w = window
    return jnp.min(jax.vmap(one)(w.q, w.qd, w.tau, w.qdd, w.points, w.twist, times, interior), axis=0)


def sample_slack(params: Params, structure: LawStructure, qd: jax.Array, qdd: jax.Array) -> jax.Array:
    """(7,) how far each margin of :func:`constraint_margins` can fall within half a
    prediction step after a sample (``structure.sample_margin``), to first order.

    From the sample's q̇ and q̈ and the certificate's constants: joint range
    |q̇_i|; joint speed |q̈_i|; torque |K_P,i q̇_i + K_D,i q̈_i| + Σ_j sup|∂g_i/∂q_j| |q̇_j|;
    point speeds (walls, spheres, capsules) Σ_j ℓ_jk |q̇_j|; flange speeds
    Σ_j ℓ_j,flange |q̈_j| and Σ_j |q̈_j| (the J̇ q̇ term, second order in q̇, is left
    out). Each times dt_pred / 2, the largest over joints or points. Subtracted from
    samples 0..n−1: between two samples a margin with that rate cannot dip by more
    (the last sample ends the window; the terminal set takes over there).
    """
    cert = params.certificate
    aqd, aqdd = jnp.abs(qd), jnp.abs(qdd)
    half = 0.5 * params.dt_pred
    point_speed = jnp.max(aqd @ cert.reach)  # (7,) @ (7, 8)
    rates = jnp.stack([
        jnp.max(jnp.abs(params.kp * qd + params.kd * qdd) + cert.dgrav @ aqd),
        jnp.max(aqd),
        jnp.max(aqdd),
        jnp.maximum(aqdd @ cert.reach[:, -1], jnp.sum(aqdd)),
        point_speed, point_speed, point_speed,
    ])
    return half * rates


def moved(obstacles: Obstacles, velocities: Obstacles | None, t):
    """Obstacles extrapolated by t seconds at their tracked velocity (radii and walls fixed);
    ``obstacles`` themselves where ``velocities`` is None."""
    if velocities is None:
        return obstacles
    return jax.tree.map(lambda x, v: x + t * v, obstacles, velocities)


def terminal_energy(params: Params, q_v, q_e, qd_e, mass, tilted: bool = False) -> jax.Array:
    """J, the Lyapunov function (11) at the last sample: ½ q̇ᵀ M q̇ + ½ (q_v − q)ᵀ K_P (q_v − q)
    (``mass``: M(q_e)); the tilted W = V − eᵀ diag(tilt) M q̇ where ``tilted``
    (:func:`erg_jax.law.certificate.terminal_function`)."""
    if tilted:
        return certificate.terminal_function(params, q_v, q_e, qd_e, mass, True)
    err = q_v - q_e
    return 0.5 * qd_e @ (mass @ qd_e) + 0.5 * jnp.sum(params.kp * err * err)


def scan_margins(params: Params, structure: LawStructure, q, qd, q_v, obstacles: Obstacles, velocities, step):
    """The prediction's scan, shared by the forms that compute each sample's margins in it: ``step(q, q̇,
    obstacles at that sample)`` → (τ̂, q̈, margins (7,)) of one predicted sample (the form's own closed loop and
    margins); the sample slack, the running minimum and the semi-implicit Euler step here; the last sample
    by :func:`last_sample`."""
    dt = params.dt_pred

    def body(carry, j):
        q_h, qd_h, worst = carry
        tau, qdd, m = step(q_h, qd_h, moved(obstacles, velocities, j * dt))
        if structure.sample_margin:
            m = m - sample_slack(params, structure, qd_h, qdd)
        worst = jnp.minimum(worst, m)
        qd_n = qd_h + dt * qdd
        return (q_h + dt * qd_n, qd_n, worst), None

    worst0 = jnp.full((7,), jnp.inf, q.dtype)
    steps = jnp.arange(structure.n_pred, dtype=q.dtype)
    (q_e, qd_e, worst), _ = jax.lax.scan(body, (q, qd, worst0), steps, unroll=structure.unroll)
    return last_sample(params, structure, q_v, q_e, qd_e, worst, obstacles, velocities)


def last_sample(params: Params, structure: LawStructure, q_v, q_e, qd_e, worst, obstacles: Obstacles, velocities):
    """What a form whose scan holds the margins of samples 0..n−1 (``worst`` (7,), their
    running minimum) returns, with the last sample t + T = (q_e, qd_e) added: (the running
    minimum over every sample (7,), the terminal energy J, (q_e, qd_e))."""
    mass, _, grav, kin = dynamics.dynamics_terms(params.model, q_e, qd_e)
    tau_e = params.kp * (q_v - q_e) - params.kd * qd_e + grav
    obs_e = moved(obstacles, velocities, structure.n_pred * params.dt_pred)
    worst = jnp.minimum(worst, constraint_margins(params, structure, q_e, qd_e, tau_e, obs_e, kin))
    return worst, terminal_energy(params, q_v, q_e, qd_e, mass, structure.tilted), (q_e, qd_e)
