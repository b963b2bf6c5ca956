"""Trajectory-based dynamic safety margin Δ(q, q̇, q_v) (Sec. 4.2.2, eqs. 31–43).

With the corrections of errata 1–7: the prediction starts at (q, q̇); the
closed loop is integrated with symplectic Euler (velocity first, position
with the new velocity), as MuJoCo's Euler integrator; the terminal energy is
the Lyapunov function (11) at the last sample; the wall margin is signed and
covers every joint point and the flange; the Cartesian speed margins are on
the norms of the flange's linear and angular velocity. Each margin is a
minimum over the whole window, first sample included. Obstacles are static
over the horizon (the paper's assumption).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from erg_jax.law import certificate, dynamics, geometry
from erg_jax.law.predict import elementwise, kernel
from erg_jax.law import jitted
from erg_jax.law.params import DSM_TERMS, Obstacles, Params, LawStructure

__all__ = ["Margin", "margin", "closed_loop", "window_margin", "Window", "window_margins", "constraint_margins", "state_margins",
           "sample_slack", "obstacle_distances", "predict", "predicted_trajectory", "terminal_level", "terminal_energy"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Margin:
    """Result of one DSM evaluation.

    delta: Δ = max(min(Δ_T, Δ_V), 0) (eq. 43), what scales the update.
    raw: min(Δ_T, Δ_V) before clipping; negative = a predicted violation.
    terms: (8,) κ-scaled terms in the order of :data:`DSM_TERMS`; +inf for a
      term that is switched off or has nothing to act on.
    energy: J, V at the end of the horizon.
    level: J, the terminal level V is held to: E_term (paper) or Γ(q_v) (certified);
      +inf without the energy term.
    """

    delta: jax.Array
    raw: jax.Array
    terms: jax.Array
    energy: jax.Array
    level: jax.Array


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
    # min_of, elementwise.minimum: derivatives that rounding under jit cannot make NaN or lose
    if structure.has("torque"):
        out[0] = elementwise.min_of(params.tau_max - jnp.abs(tau))
    if structure.has("joint"):
        out[1] = elementwise.minimum(elementwise.min_of(q - params.q_min), elementwise.min_of(params.q_max - q))
    if structure.has("joint_speed"):
        out[2] = elementwise.min_of(params.qd_max - jnp.abs(qd))
    if structure.has("ee_speed"):
        out[3] = elementwise.minimum(params.v_max - geometry.safe_norm(twist[:3]),
                               params.w_max - geometry.safe_norm(twist[3:]))
    n_wall, n_sphere, n_capsule = obstacles.counts
    if (structure.has("wall") and n_wall) or (structure.has("sphere") and n_sphere) or (
        structure.has("cylinder") and n_capsule
    ):
        wall, sph, cap = obstacle_distances(params.link_radii, points, obstacles)
        if structure.has("wall") and n_wall:
            out[4] = elementwise.min_of(wall)
        if structure.has("sphere") and n_sphere:
            out[5] = elementwise.min_of(sph)
        if structure.has("cylinder") and n_capsule:
            out[6] = elementwise.min_of(cap)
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
    by :func:`sample_slack`; ``velocities``: as :func:`predict`)."""
    if structure.obstacle_motion != "velocity":
        velocities = None
    n = window.q.shape[0] - 1
    times = jnp.arange(n + 1, dtype=window.q.dtype) * params.dt_pred
    interior = jnp.arange(n + 1) < n

    def one(q_h, qd_h, tau, qdd_h, pts, twist, t, inner):
        m = state_margins(params, structure, q_h, qd_h, tau, pts, twist, _moved(obstacles, velocities, t))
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


def terminal_level(params: Params, structure: LawStructure, q_v, obstacles: Obstacles) -> jax.Array:
    """The energy the terminal term allows: E_term (paper, eq. 41) or Γ(q_v)
    (``structure.terminal`` "certified" or "certified_all", :mod:`erg_jax.law.certificate`)."""
    if structure.terminal != "paper":
        return certificate.level(params, structure, q_v, obstacles)
    return params.e_term


def closed_loop(params, q, qd, q_v):
    """τ̂, q̈ and kinematics of the PD+g closed loop at (q, q̇), internal model."""
    mass, coriolis, grav, kin = dynamics.dynamics_terms(params.model, q, qd)
    tau = params.kp * (q_v - q) - params.kd * qd + grav
    qdd = dynamics.spd_solve(mass, tau - coriolis - grav)
    return tau, qdd, mass, kin


def predicted_trajectory(params: Params, n_pred: int, q, qd, q_v):
    """The predicted samples k = 0..n_pred: (q̂ (n+1, 7), q̂̇ (n+1, 7), τ̂ (n+1, 7)).

    The same integrator as :func:`predict`, kept for inspection and tests.
    """
    dt = params.dt_pred

    def body(carry, _):
        q_h, qd_h = carry
        tau, qdd, _, _ = closed_loop(params, q_h, qd_h, q_v)
        qd_n = qd_h + dt * qdd
        return (q_h + dt * qd_n, qd_n), (q_h, qd_h, tau)

    (q_e, qd_e), (qs, qds, taus) = jax.lax.scan(body, (q, qd), None, length=n_pred)
    tau_e, _, _, _ = closed_loop(params, q_e, qd_e, q_v)
    cat = lambda a, b: jnp.concatenate([a, b[None]], axis=0)  # noqa: E731
    return cat(qs, q_e), cat(qds, qd_e), cat(taus, tau_e)


def _moved(obstacles: Obstacles, velocities: Obstacles | None, t):
    """Obstacles extrapolated by t seconds at their tracked velocity (radii and walls fixed)."""
    if velocities is None:
        return obstacles
    return jax.tree.map(lambda x, v: x + t * v, obstacles, velocities)


def predict(params: Params, structure: LawStructure, q, qd, q_v, obstacles: Obstacles, velocities=None):
    """Run the prediction; return (running-min margins (7,), V at t + T, last (q̂, q̂̇)).

    ``velocities`` (an :class:`Obstacles` of rates, zeros for radii and walls)
    is used when ``structure.obstacle_motion == "velocity"``: each predicted
    sample then meets the obstacles where their tracked velocity takes them.
    Otherwise obstacles are held still over the horizon (the paper).
    """
    dt = params.dt_pred
    if structure.obstacle_motion != "velocity":
        velocities = None

    if structure.kernel:
        worst, q_e, qd_e = kernel.predict_scan(params, structure, q, qd, q_v, obstacles, velocities)
    elif structure.margins_in_scan:
        def body(carry, j):
            q_h, qd_h, worst = carry
            obs_j = _moved(obstacles, velocities, j * dt)
            if structure.elementwise:
                tau, qdd, m = elementwise.closed_loop_margins(params, structure, q_h, qd_h, q_v, obs_j)
            else:
                tau, qdd, _, kin = closed_loop(params, q_h, qd_h, q_v)
                m = constraint_margins(params, structure, q_h, qd_h, tau, obs_j, kin)
            if structure.sample_margin:
                m = m - sample_slack(params, structure, qd_h, qdd)
            worst = jnp.minimum(worst, m)
            qd_n = qd_h + dt * qdd
            return (q_h + dt * qd_n, qd_n, worst), None

        worst0 = jnp.full((7,), jnp.inf, q.dtype)
        steps = jnp.arange(structure.n_pred, dtype=q.dtype)
        (q_e, qd_e, worst), _ = jax.lax.scan(body, (q, qd, worst0), steps, unroll=structure.unroll)
    if structure.kernel or structure.margins_in_scan:
        # the last sample t' = t + T
        mass, _, grav, kin = dynamics.dynamics_terms(params.model, q_e, qd_e)
        tau_e = params.kp * (q_v - q_e) - params.kd * qd_e + grav
        obs_e = _moved(obstacles, velocities, structure.n_pred * dt)
        worst = jnp.minimum(worst, constraint_margins(params, structure, q_e, qd_e, tau_e, obs_e, kin))
    else:
        def body(carry, _):
            q_h, qd_h = carry
            if structure.elementwise:
                tau, qdd, pts, twist = elementwise.closed_loop(params, q_h, qd_h, q_v)
                geo = (pts, twist)
            else:
                tau, qdd, _, geo = closed_loop(params, q_h, qd_h, q_v)
            qd_n = qd_h + dt * qdd
            return (q_h + dt * qd_n, qd_n), (q_h, qd_h, tau, geo, qdd)

        (q_e, qd_e), (qs, qds, taus, geo, qdds) = jax.lax.scan(body, (q, qd), None, length=structure.n_pred,
                                                               unroll=structure.unroll)
        # the last sample t' = t + T
        mass, _, grav, kin = dynamics.dynamics_terms(params.model, q_e, qd_e)
        tau_e = params.kp * (q_v - q_e) - params.kd * qd_e + grav
        cat = lambda a, b: jnp.concatenate([a, b[None]], axis=0)  # noqa: E731
        has_twist = structure.has("ee_speed")
        if structure.elementwise:
            pts, twist = geo
            twist_e = dynamics.ee_jacobian(params.model, q_e, kin) @ qd_e if has_twist else jnp.zeros(6, q.dtype)
            qs, qds = cat(qs, q_e), cat(qds, qd_e)
            points, twist = cat(pts, kin.points), cat(twist, twist_e)
        else:
            qs, qds, kins = cat(qs, q_e), cat(qds, qd_e), jax.tree.map(cat, geo, kin)
            points = kins.points
            if has_twist:
                twist = jax.vmap(lambda q_h, qd_h, k: dynamics.ee_jacobian(params.model, q_h, k) @ qd_h)(qs, qds, kins)
            else:
                twist = jnp.zeros((structure.n_pred + 1, 6), q.dtype)
        window = Window(q=qs, qd=qds, tau=cat(taus, tau_e), qdd=cat(qdds, jnp.zeros_like(qd_e)),
                        points=points, twist=twist)
        worst = window_margins(params, structure, window, obstacles, velocities)
    return worst, terminal_energy(params, q_v, q_e, qd_e, mass, structure.tilted), (q_e, qd_e)


def terminal_energy(params: Params, q_v, q_e, qd_e, mass, tilted: bool = False) -> jax.Array:
    """J, the Lyapunov function (11) at the last sample: ½ q̇ᵀ M q̇ + ½ (q_v − q)ᵀ K_P (q_v − q)
    (``mass``: M(q_e)); the tilted W = V − eᵀ diag(tilt) M q̇ where ``tilted``
    (:func:`erg_jax.law.certificate.terminal_function`)."""
    if tilted:
        return certificate.terminal_function(params, q_v, q_e, qd_e, mass, True)
    err = q_v - q_e
    return 0.5 * qd_e @ (mass @ qd_e) + 0.5 * jnp.sum(params.kp * err * err)


def margin(params: Params, structure: LawStructure, q, qd, q_v, obstacles: Obstacles, velocities=None) -> Margin:
    """Δ(q, q̇, q_v) for one arm (eqs. 31–43 with errata 1–7); see :func:`predict`."""
    worst, energy, _ = predict(params, structure, q, qd, q_v, obstacles, velocities)
    return _margin(params, structure, q_v, obstacles, worst, energy)


def window_margin(params: Params, structure: LawStructure, q_v, window: Window, obstacles: Obstacles,
                  velocities=None) -> Margin:
    """Δ from a prediction made elsewhere (its samples ``window``, :class:`Window`): the same
    margins, terminal energy and scaling as :func:`margin`."""
    worst = window_margins(params, structure, window, obstacles, velocities)
    q_e, qd_e = window.q[-1], window.qd[-1]
    energy = terminal_energy(params, q_v, q_e, qd_e, dynamics.mass_matrix(params.model, q_e), structure.tilted)
    return _margin(params, structure, q_v, obstacles, worst, energy)


def _margin(params, structure, q_v, obstacles, worst, energy) -> Margin:
    kappas = jnp.stack(
        [
            params.kappa_tau,
            params.kappa_q,
            params.kappa_qd,
            params.kappa_x,
            params.kappa_w,
            params.kappa_s,
            params.kappa_c,
        ]
    )
    inf = jnp.asarray(jnp.inf, q_v.dtype)
    # κ·(+inf) stays +inf for terms that are off; the inner where keeps +inf out of the product,
    # whose derivative in κ (the worst margin) would otherwise be 0·inf = NaN for a tuned κ
    off = jnp.isinf(worst) & (worst > 0)
    scaled = jnp.where(off, inf, kappas * jnp.where(off, 0.0, worst))
    cap = terminal_level(params, structure, q_v, obstacles) if structure.has("energy") else inf
    if structure.has("energy") and structure.terminal != "paper":
        # κ_E E_term (1 − V/Γ): zero at the same V as κ_E (Γ − V), as steep as the paper's term at Γ = E_term
        e_term = params.kappa_e * params.e_term * (1.0 - energy / jnp.maximum(cap, 1e-12))
    else:
        e_term = params.kappa_e * (cap - energy) if structure.has("energy") else inf
    terms = jnp.concatenate([scaled, jnp.reshape(e_term, (1,))])
    raw = elementwise.min_of(terms)
    assert len(DSM_TERMS) == terms.shape[0]
    return Margin(delta=jnp.maximum(raw, 0.0), raw=raw, terms=terms, energy=energy, level=jnp.asarray(cap, q_v.dtype))
