"""Closest points and signed distances between the primitives of the ERG.

Robot links are segments (capsules when given a radius), obstacles are
planes (walls), spheres (points with a radius) and capsules (the paper's
"cylinders", measured as segments: errata 11). Every routine returns finite,
correct results for zero-length segments and for parallel segments: there is
no branch that divides by a vanishing length, only clamped parameters.
All functions are for one pair; ``vmap`` them over entities.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from erg_jax.law import jitted

__all__ = [
    "safe_norm",
    "closest_on_segment",
    "closest_segment_segment",
    "wall_distance",
    "point_segment_distance",
    "segment_segment_distance",
    "quat_z_to",
    "point_radii",
]


def point_radii(link_radii: jax.Array) -> jax.Array:
    """(8,) radius at each joint point: the larger of its two links' radii (links 1..7, (7,)).

    The capsule union's distance to a plane is attained at a joint point, with
    the radius of the thicker adjacent link.
    """
    r = link_radii
    return jnp.concatenate([r[:1], jnp.maximum(r[:-1], r[1:]), r[-1:]])


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """‖x‖ along ``axis``, with a finite gradient (0) at x = 0.

    ``jnp.linalg.norm`` has a NaN gradient at the zero vector, and the control
    law meets zero vectors all the time (q_v = q_r, an arm at rest, the
    Panda's zero-length links p_1p_2 and p_5p_6 whose Jacobians vanish), so a
    gradient through a rollout would be NaN. Forward values are identical, NaN included: a
    non-finite vector's norm is NaN (or inf), never 0."""
    n2 = jnp.sum(x * x, axis=axis)
    zero = n2 == 0.0
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, n2)))


def _tiny(dtype) -> float:
    return float(jnp.finfo(dtype).eps) ** 2


def _safe_div(num, den, tiny):
    """num / den where den > tiny, else 0 (the degenerate segment's λ = 0)."""
    ok = den > tiny
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def closest_on_segment(p: jax.Array, a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Point of segment [a, b] closest to p (eqs. 44–47).

    Args: p, a, b: (3,).
    Returns: (λ ∈ [0, 1], point (3,)). For a == b, λ = 0 and the point is a.
    """
    ab = b - a
    lam = jnp.clip(_safe_div(jnp.dot(p - a, ab), jnp.dot(ab, ab), _tiny(ab.dtype)), 0.0, 1.0)
    return lam, a + lam * ab


@jitted.once
def closest_segment_segment(
    p0: jax.Array, p1: jax.Array, q0: jax.Array, q1: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Closest points of segments [p0, p1] and [q0, q1] (Appendix B, robustly).

    The minimiser of |p0 + λ a − q0 − μ b|² over [0, 1]²: λ from the
    unconstrained solution (0.5 when the segments are parallel, where every
    λ of the overlap is a minimiser), clamped, then μ as the clamped
    projection of that point, then λ re-projected from the clamped μ
    (Ericson, Real-Time Collision Detection, 5.1.9). Degenerate segments
    take λ = 0 (or μ = 0).

    Returns: (λ, μ, point on [p0, p1], point on [q0, q1]).
    """
    a = p1 - p0
    b = q1 - q0
    r = p0 - q0
    aa, bb, ab = jnp.dot(a, a), jnp.dot(b, b), jnp.dot(a, b)
    ar, br = jnp.dot(a, r), jnp.dot(b, r)
    tiny = _tiny(a.dtype)
    denom = aa * bb - ab * ab  # >= 0; ~0 when parallel or degenerate
    # Relative test for parallel lines: sin² of the angle below ~16 eps (the
    # rounding level of denom), where the skew formula is noise.
    skew = denom > 16.0 * float(jnp.finfo(a.dtype).eps) * aa * bb + tiny
    lam_skew = jnp.clip(_safe_div(ab * br - bb * ar, denom, 0.0), 0.0, 1.0)
    # Parallel (or a degenerate segment): take the λ that puts p near the
    # middle of the overlap, so that ties resolve to an interior point.
    lam_par = jnp.clip(_safe_div(-(ar - 0.5 * ab), aa, tiny), 0.0, 1.0)
    lam_par = jnp.where(bb > tiny, _parallel_lambda(aa, ab, ar, bb, tiny), lam_par)
    lam = jnp.where(skew, lam_skew, lam_par)
    mu = jnp.clip(_safe_div(ab * lam + br, bb, tiny), 0.0, 1.0)
    lam = jnp.clip(_safe_div(ab * mu - ar, aa, tiny), 0.0, 1.0)
    return lam, mu, p0 + lam * a, q0 + mu * b


def _parallel_lambda(aa, ab, ar, bb, tiny):
    """λ at the middle of the overlap of two parallel segments, clamped.

    Along a, q0 and q1 sit at λ = −ar/aa and λ = (ab − ar)/aa; the overlap of
    [0, 1] with that interval has its middle at the average of the clamped
    ends (if there is no overlap this is the near end, which is right too).
    """
    l0 = _safe_div(-ar, aa, tiny)
    l1 = _safe_div(ab - ar, aa, tiny)
    lo = jnp.clip(jnp.minimum(l0, l1), 0.0, 1.0)
    hi = jnp.clip(jnp.maximum(l0, l1), 0.0, 1.0)
    return 0.5 * (lo + hi)


def wall_distance(normal: jax.Array, offset: jax.Array, p: jax.Array) -> jax.Array:
    """Signed distance d − c·p of point p to the wall c·p ≤ d (errata 4).

    Positive on the admissible side, negative when penetrated. normal: (3,)
    unit, pointing into the inadmissible side.
    """
    return offset - jnp.dot(normal, p)


def point_segment_distance(p, a, b):
    """Distance from p to segment [a, b] and the closest point on it."""
    _, c = closest_on_segment(p, a, b)
    return safe_norm(p - c), c


def segment_segment_distance(p0, p1, q0, q1):
    """Distance between two segments and their closest points."""
    _, _, pc, qc = closest_segment_segment(p0, p1, q0, q1)
    return safe_norm(pc - qc), pc, qc


def quat_z_to(u: jax.Array) -> jax.Array:
    """(4,) unit quaternion (w, x, y, z), MuJoCo's order, of a rotation taking +z onto
    the direction of u (3,) (any length; u = 0 gives the identity).

    For u_z ≥ 0 the shortest one, the half-way quaternion (1 + u_z, −u_y, u_x, 0)
    normalised; for u_z < 0 a half turn about x followed by the shortest rotation onto
    (u_x, −u_y, −u_z): (−u_y, 1 − u_z, 0, u_x) normalised. Both have norm² ≥ 2 where
    used, so directions at (or within rounding of) −z are exact too. The twist about u
    jumps at u_z = 0: right for what is symmetric about its axis (capsules).
    """
    u = u / jnp.maximum(safe_norm(u), jnp.finfo(u.dtype).tiny)
    zero = jnp.zeros_like(u[0])
    up = jnp.stack([1.0 + u[2], -u[1], u[0], zero])
    down = jnp.stack([-u[1], 1.0 - u[2], zero, u[0]])
    q = jnp.where(u[2] >= 0.0, up, down)
    return q / safe_norm(q)
