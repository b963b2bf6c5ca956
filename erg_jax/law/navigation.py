"""Navigation field ρ(q_v, q_r): attraction plus repulsion (Sec. 4.2.1, eqs. 13–30).

With the corrections of errata 8–12: the pseudo-inverse is taken of the
interpolated Jacobian of the closest link point (exact, since that point is
rigidly attached to its link), damped near singularities; J_i† acts on the
joints that move p_i only (zeros elsewhere, by construction of J_i);
closest points are robust for zero-length and parallel segments; distances
are surface to surface with the robot's link radii (0 reproduces the paper).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from erg_jax.law import dynamics, geometry
from erg_jax.law import jitted
from erg_jax.law.params import Obstacles, Params, LawStructure

__all__ = ["NavigationField", "field", "damped_pinv_apply", "link_point_jacobian"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NavigationField:
    """ρ and its parts, each (7,) rad (a direction scaled by 0..1 amplitudes)."""

    rho: jax.Array
    attraction: jax.Array
    joint: jax.Array
    wall: jax.Array
    sphere: jax.Array
    cylinder: jax.Array


def _solve_sym3(a: jax.Array, b: jax.Array) -> jax.Array:
    """Solve a x = b for a symmetric positive definite (3, 3) a, by cofactors."""
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    c11 = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    c12 = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    c22 = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    adj = jnp.stack([jnp.stack([c00, c01, c02]), jnp.stack([c01, c11, c12]), jnp.stack([c02, c12, c22])])
    return jnp.sum(adj * b[None, :], axis=-1) / det


@jitted.once
def damped_pinv_apply(jac: jax.Array, v: jax.Array, damping: jax.Array) -> jax.Array:
    """J† v with J† = Jᵀ (J Jᵀ + λ² I)⁻¹ for a (3, n) Jacobian; → 0 as J → 0."""
    jjt = jnp.sum(jac[:, None, :] * jac[None, :, :], axis=-1) + (damping**2) * jnp.eye(3, dtype=jac.dtype)
    return jnp.sum(jac * _solve_sym3(jjt, v)[:, None], axis=0)


def link_point_jacobian(jacs: jax.Array, link: int | jax.Array, lam: jax.Array) -> jax.Array:
    """(3, 7) Jacobian of the point (1−λ) p_i + λ p_{i+1} of link i (0-based)."""
    return (1.0 - lam) * jacs[link] + lam * jacs[link + 1]


def _unit(x: jax.Array, eta: jax.Array) -> jax.Array:
    return x / jnp.maximum(geometry.safe_norm(x), eta)


def _repulsion(zeta, delta, eta, dist, jac, v, damping):
    """Amplitude max((ζ − d)/(ζ − δ), 0) times the unit joint-space direction J†v."""
    amplitude = jnp.maximum((zeta - dist) / (zeta - delta), 0.0)
    return amplitude * _unit(damped_pinv_apply(jac, v, damping), eta)


def field(
    params: Params,
    structure: LawStructure,
    q_v: jax.Array,
    q_r: jax.Array,
    obstacles: Obstacles,
) -> NavigationField:
    """ρ(q_v, q_r) for one arm: eqs. (13)–(30) with errata 8–12."""
    diff = q_r - q_v
    attraction = diff / jnp.maximum(geometry.safe_norm(diff), params.eta)
    zero = jnp.zeros_like(q_v)

    joint = zero
    if "joint" in structure.nf:
        span = params.zeta_q - params.delta_q
        joint = jnp.maximum((params.zeta_q - jnp.abs(q_v - params.q_min)) / span, 0.0) - jnp.maximum(
            (params.zeta_q - jnp.abs(q_v - params.q_max)) / span, 0.0
        )

    n_wall, n_sphere, n_capsule = obstacles.counts
    need_geometry = (
        ("wall" in structure.nf and n_wall)
        or ("sphere" in structure.nf and n_sphere)
        or ("cylinder" in structure.nf and n_capsule)
    )
    wall = sphere = cylinder = zero
    if need_geometry:
        kin = dynamics.kinematics(params.model, q_v)
        pts = kin.points  # (8, 3)
        jacs = dynamics.point_jacobians(params.model, q_v, kin)  # (8, 3, 7)
        damping = params.pinv_damping
        links = jnp.arange(pts.shape[0] - 1)

        if "wall" in structure.nf and n_wall:
            r_pt = geometry.point_radii(params.link_radii)

            def wall_term(c, d):
                def per_point(p, jac, r):
                    dist = geometry.wall_distance(c, d, p) - r
                    return _repulsion(params.zeta_w, params.delta_w, params.eta_w, dist, jac, -c, damping)

                # eq. (22): the end points of the links, p_2..p_{n+1}
                return jnp.sum(jax.vmap(per_point)(pts[1:], jacs[1:], r_pt[1:]), axis=0)

            wall = jnp.sum(jax.vmap(wall_term)(obstacles.wall_normal, obstacles.wall_offset), axis=0)

        if "sphere" in structure.nf and n_sphere:

            def sphere_term(center, radius):
                def per_link(i):
                    lam, p = geometry.closest_on_segment(center, pts[i], pts[i + 1])
                    v = p - center
                    dist = geometry.safe_norm(v) - radius - params.link_radii[i]
                    jac = link_point_jacobian(jacs, i, lam)
                    return _repulsion(params.zeta_s, params.delta_s, params.eta_s, dist, jac, v, damping)

                return jnp.sum(jax.vmap(per_link)(links), axis=0)

            sphere = jnp.sum(jax.vmap(sphere_term)(obstacles.sphere_center, obstacles.sphere_radius), axis=0)

        if "cylinder" in structure.nf and n_capsule:

            def capsule_term(start, end, radius):
                def per_link(i):
                    lam, _, p, t = geometry.closest_segment_segment(pts[i], pts[i + 1], start, end)
                    v = p - t
                    dist = geometry.safe_norm(v) - radius - params.link_radii[i]
                    jac = link_point_jacobian(jacs, i, lam)
                    return _repulsion(params.zeta_c, params.delta_c, params.eta_c, dist, jac, v, damping)

                return jnp.sum(jax.vmap(per_link)(links), axis=0)

            cylinder = jnp.sum(
                jax.vmap(capsule_term)(obstacles.capsule_start, obstacles.capsule_end, obstacles.capsule_radius),
                axis=0,
            )

    rho = attraction + joint + wall + sphere + cylinder
    return NavigationField(rho=rho, attraction=attraction, joint=joint, wall=wall, sphere=sphere, cylinder=cylinder)
