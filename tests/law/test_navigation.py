"""Navigation field: pseudo-inverse Jacobians against finite differences and numpy; field terms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax.law import dynamics, navigation, robot
from erg_jax.law.params import Obstacles, LawStructure
from erg_jax.law.settings import default_params

P = default_params(dtype=jnp.float64)
Q0 = jnp.asarray(robot.Q0)


def _obstacles(walls=(), spheres=(), capsules=()):
    f = lambda rows, w: jnp.asarray(np.asarray(rows, np.float64).reshape((len(rows),) + w))  # noqa: E731
    return Obstacles(
        wall_normal=f([w[0] for w in walls], (3,)),
        wall_offset=f([w[1] for w in walls], ()),
        sphere_center=f([s[0] for s in spheres], (3,)),
        sphere_radius=f([s[1] for s in spheres], ()),
        capsule_start=f([c[0] for c in capsules], (3,)),
        capsule_end=f([c[1] for c in capsules], (3,)),
        capsule_radius=f([c[2] for c in capsules], ()),
    )


def test_link_point_jacobian_is_exact_against_finite_differences():
    """errata 8: the point (1−λ)p_i + λp_{i+1} at fixed λ has Jacobian (1−λ)J_i + λJ_{i+1}."""
    rng = np.random.default_rng(0)
    eps = 1e-6
    for q in rng.uniform(robot.Q_MIN, robot.Q_MAX, size=(4, 7)):
        q = jnp.asarray(q)
        jacs = dynamics.point_jacobians(P.model, q)
        for link in range(7):
            lam = float(rng.uniform())

            def point(qq, link=link, lam=lam):
                pts = dynamics.points(P.model, qq)
                return (1 - lam) * pts[link] + lam * pts[link + 1]

            fd = np.stack([(point(q.at[j].add(eps)) - point(q.at[j].add(-eps))) / (2 * eps) for j in range(7)], -1)
            np.testing.assert_allclose(navigation.link_point_jacobian(jacs, link, lam), fd, atol=1e-8)


def test_damped_pseudo_inverse_matches_numpy_and_vanishes_for_zero_jacobian():
    rng = np.random.default_rng(1)
    for _ in range(10):
        jac = rng.normal(size=(3, 7))
        v = rng.normal(size=3)
        ours = navigation.damped_pinv_apply(jnp.asarray(jac), jnp.asarray(v), jnp.asarray(1e-6))
        np.testing.assert_allclose(ours, np.linalg.pinv(jac) @ v, rtol=1e-8, atol=1e-10)
    zero = navigation.damped_pinv_apply(jnp.zeros((3, 7)), jnp.ones(3), jnp.asarray(1e-3))
    assert np.all(np.asarray(zero) == 0.0)


def test_attraction_and_joint_repulsion_follow_eqs_14_16():
    qr = Q0 + 0.01  # ‖q_r − q_v‖ = 0.026 < eta: linear, not unit
    nf = navigation.field(P, LawStructure(nf=("joint",)), Q0, qr, _obstacles())
    np.testing.assert_allclose(nf.attraction, (qr - Q0) / 0.05, rtol=1e-12)
    far = Q0.at[0].add(1.0)
    nf = navigation.field(P, LawStructure(nf=("joint",)), Q0, far, _obstacles())
    np.testing.assert_allclose(float(jnp.linalg.norm(nf.attraction)), 1.0, rtol=1e-12)
    # joint 4 at 0.12 rad above its lower limit: inside zeta_q = 0.15, amplitude (0.15 − 0.12)/0.05
    qv = Q0.at[3].set(robot.Q_MIN[3] + 0.12)
    nf = navigation.field(P, LawStructure(nf=("joint",)), qv, qv, _obstacles())
    expect = np.zeros(7)
    expect[3] = (0.15 - 0.12) / (0.15 - 0.1)
    np.testing.assert_allclose(nf.joint, expect, atol=1e-12)
    np.testing.assert_allclose(nf.rho, expect, atol=1e-12)


def _first_order_distance_change(fn_dist, q, rho, h=1e-6):
    return (fn_dist(q + h * rho) - fn_dist(q)) / h


@pytest.mark.parametrize("kind", ["wall", "sphere", "cylinder"])
def test_repulsion_moves_away_and_vanishes_outside_influence(kind):
    pts0 = np.asarray(dynamics.points(P.model, Q0))
    flange = pts0[-1]
    if kind == "wall":
        normal = np.array([1.0, 0.0, 0.0])
        near = _obstacles(walls=[(normal, flange[0] + 0.1)])
        far = _obstacles(walls=[(normal, flange[0] + 0.3)])

        def dist(q):
            return float(jnp.min(0.0 + near.wall_offset[0] - dynamics.points(P.model, q)[1:] @ near.wall_normal[0]))

    elif kind == "sphere":
        center = flange + np.array([0.15, 0.0, 0.0])
        near = _obstacles(spheres=[(center, 0.05)])
        far = _obstacles(spheres=[(center + np.array([0.5, 0.0, 0.0]), 0.05)])

        def dist(q):
            pts = np.asarray(dynamics.points(P.model, q))
            from erg_jax.law import geometry

            return min(float(geometry.point_segment_distance(jnp.asarray(center), pts[i], pts[i + 1])[0]) for i in range(7))

    else:
        start = flange + np.array([0.15, -0.2, 0.0])
        end = flange + np.array([0.15, 0.2, 0.0])
        near = _obstacles(capsules=[(start, end, 0.05)])
        far = _obstacles(capsules=[(start + np.array([0.5, 0, 0]), end + np.array([0.5, 0, 0]), 0.05)])

        def dist(q):
            pts = np.asarray(dynamics.points(P.model, q))
            from erg_jax.law import geometry

            return min(
                float(geometry.segment_segment_distance(pts[i], pts[i + 1], jnp.asarray(start), jnp.asarray(end))[0])
                for i in range(7)
            )

    s = LawStructure(nf=(kind,))
    nf = navigation.field(P, s, Q0, Q0, near)
    term = np.asarray(getattr(nf, kind))
    assert np.linalg.norm(term) > 0.1, "inside the influence margin the repulsion acts"
    assert _first_order_distance_change(dist, Q0, jnp.asarray(term)) > 0.0, "repulsion increases the distance"
    nf_far = navigation.field(P, s, Q0, Q0, far)
    assert np.all(np.asarray(getattr(nf_far, kind)) == 0.0), "outside zeta nothing acts"
    assert np.all(np.isfinite(np.asarray(nf.rho)))
