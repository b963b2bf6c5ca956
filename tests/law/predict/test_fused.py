"""The element-wise closed-loop step (erg_jax.law.predict.elementwise) against the array form:
M, C q̇, g, the points and the flange twist (float64) and the DSM of one arm in both
margin layouts. A vmapped rollout of the evaluator's workload in this form: tests/sim/step/test_physics.py."""

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.law import dsm, dynamics, geometry, robot
from erg_jax.law.predict import elementwise
from erg_jax.law.params import Obstacles
from erg_jax.law import settings as settings_lib
from paths import REPO as ROOT



@pytest.mark.parametrize("cfg", [
    robot.RobotConfig(),
    robot.RobotConfig(payload_mass=1.2, payload_com=(0.02, -0.01, 0.04), payload_inertia=(0.003, 0.002, 0.001, 0.0, 0.0, 0.0),
                      armature=(0.2, 0.15, 0.1, 0.1, 0.05, 0.05, 0.02)),
])
def test_terms_equal_the_array_form(cfg):
    jax.config.update("jax_enable_x64", True)
    model = dynamics.arm_model(cfg, jnp.float64)
    rng = np.random.default_rng(5)
    run = jax.jit(elementwise.terms)  # the model traced: both robots share one compilation
    for _ in range(4):
        q, qd = jnp.asarray(rng.uniform(-2.5, 2.5, 7)), jnp.asarray(rng.uniform(-2.0, 2.0, 7))
        mass, coriolis, grav, points, twist = run(model, q, qd)
        m_ref, c_ref, g_ref, kin = dynamics.dynamics_terms(model, q, qd)
        full = np.array([[mass[max(i, j)][min(i, j)] for j in range(7)] for i in range(7)])
        np.testing.assert_allclose(full, m_ref, rtol=0, atol=1e-12, err_msg="M")
        np.testing.assert_allclose(np.asarray(coriolis), c_ref, rtol=0, atol=1e-12, err_msg="C q̇")
        np.testing.assert_allclose(np.asarray(grav), g_ref, rtol=0, atol=1e-11, err_msg="g")
        np.testing.assert_allclose(np.asarray(points), kin.points, rtol=0, atol=1e-14, err_msg="points")
        twist_ref = dynamics.ee_jacobian(model, q, kin) @ qd
        np.testing.assert_allclose(np.concatenate([np.asarray(twist[0]), np.asarray(twist[1])]), twist_ref,
                                   rtol=0, atol=1e-13, err_msg="twist")


def test_segment_distances_equal_the_geometry_module_on_hard_cases():
    """Random pairs, parallel and anti-parallel overlapping segments, a degenerate (point)
    segment on either side, and touching ends: the same distances as erg_jax.law.geometry."""
    jax.config.update("jax_enable_x64", True)
    rng = np.random.default_rng(9)
    a = rng.standard_normal((6, 4, 3))
    a[0, 3] = a[0, 2] + 2.0 * (a[0, 1] - a[0, 0])  # parallel, overlapping
    a[1, 3] = a[1, 2] - 0.5 * (a[1, 1] - a[1, 0])  # anti-parallel
    a[2, 1] = a[2, 0]  # the first segment a point
    a[3, 3] = a[3, 2]  # the second a point
    a[4, 2] = a[4, 1]  # touching ends
    a = jnp.asarray(a)
    tiny, eps = float(jnp.finfo(jnp.float64).eps) ** 2, float(jnp.finfo(jnp.float64).eps)
    vec = lambda v: (v[0], v[1], v[2])  # noqa: E731
    ours = jax.vmap(lambda s: elementwise.segment_segment_distance(vec(s[0]), vec(s[1]), vec(s[2]), vec(s[3]), tiny, eps))(a)
    want = jax.vmap(lambda s: geometry.segment_segment_distance(s[0], s[1], s[2], s[3])[0])(a)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(want), rtol=0, atol=1e-14, err_msg="segment-segment")
    assert float(want[4]) < 1e-12 and float(want.min()) >= 0.0  # touching: 0 up to rounding
    ours = jax.vmap(lambda s: elementwise.point_segment_distance(vec(s[0]), vec(s[1]), vec(s[2]), tiny))(a)
    want = jax.vmap(lambda s: geometry.point_segment_distance(s[0], s[1], s[2])[0])(a)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(want), rtol=0, atol=1e-14, err_msg="point-segment")


@pytest.mark.parametrize("margins_in_scan", [True, False])
def test_margin_equals_the_array_form(margins_in_scan):
    jax.config.update("jax_enable_x64", True)
    cfg = config.load(ROOT / "configs" / "exp6.toml", [
        "erg.sample_margin=true", "erg.obstacle_motion='velocity'",
        "erg.dsm=['torque','joint','joint_speed','ee_speed','wall','sphere','cylinder','energy']",
        "erg.link_radii=[0.135, 0.110, 0.110, 0.086, 0.086, 0.085, 0.112]"])
    params, structure = settings_lib.law(cfg.controller, jnp.float64)
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    obstacles = Obstacles(wall_normal=f([[-1.0, 0.0, 0.0]]), wall_offset=f([0.4]),
                          sphere_center=f([[0.55, 0.25, 0.80]]), sphere_radius=f([0.10]),
                          capsule_start=f([[0.80, 0.20, 0.55]]), capsule_end=f([[0.60, 0.15, 0.40]]),
                          capsule_radius=f([0.05]))
    velocities = jax.tree.map(lambda x: 0.3 * jnp.ones_like(x), obstacles)
    rng = np.random.default_rng(2)
    q = jnp.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]) + 0.2 * rng.standard_normal(7)
    qd, q_v = jnp.asarray(0.5 * rng.standard_normal(7)), q + 0.3
    out = {}
    for form in (False, True):
        s = dataclasses.replace(structure, margins_in_scan=margins_in_scan, elementwise=form)
        out[form] = jax.jit(lambda q, qd, qv, s=s: dsm.margin(params, s, q, qd, qv, obstacles, velocities))(q, qd, q_v)
    assert np.isfinite(np.asarray(out[False].terms)).any()
    np.testing.assert_allclose(np.asarray(out[True].terms), np.asarray(out[False].terms), rtol=0, atol=1e-9,
                               err_msg="DSM terms")
    np.testing.assert_allclose(float(out[True].energy), float(out[False].energy), rtol=0, atol=1e-10)


def test_min_of_and_max_of_are_jnp_min_and_max_with_a_one_hot_derivative():
    """Values equal jnp.min / jnp.max on random arrays along either axis (ties and NaN
    included), and the derivative is 1 at the first extreme element and 0 elsewhere, ties too
    (jnp.min's shares a tie: 1/count, the division that rounding under jit can make 0/0), also
    under jit and vmap."""
    jax.config.update("jax_enable_x64", True)
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.integers(-3, 4, size=(6, 5)).astype(np.float64))  # many ties
    for axis in (0, 1, -1):
        np.testing.assert_array_equal(elementwise.min_of(x, axis), jnp.min(x, axis=axis))
        np.testing.assert_array_equal(elementwise.max_of(x, axis), jnp.max(x, axis=axis))
    with_nan = x.at[2, 3].set(jnp.nan)
    assert np.isnan(elementwise.min_of(with_nan, -1)[2]) and np.isnan(elementwise.max_of(with_nan, -1)[2])
    np.testing.assert_array_equal(np.delete(np.asarray(elementwise.min_of(with_nan, -1)), 2), np.delete(np.asarray(jnp.min(x, -1)), 2))
    row = jnp.asarray([2.0, -1.0, 4.0, -1.0, 0.5])
    g_min = np.asarray(jax.grad(elementwise.min_of)(row))
    g_max = np.asarray(jax.grad(elementwise.max_of)(row))
    np.testing.assert_array_equal(g_min, [0.0, 1.0, 0.0, 0.0, 0.0])  # the first of the tied minima
    np.testing.assert_array_equal(g_max, [0.0, 0.0, 1.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(jax.grad(jnp.min)(row)), [0.0, 0.5, 0.0, 0.5, 0.0])  # what it replaces
    rows = jnp.stack([row, -row])
    np.testing.assert_array_equal(jax.jit(jax.vmap(jax.grad(elementwise.min_of)))(rows), [g_min, [0.0, 0.0, 1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(jax.jacfwd(lambda a: elementwise.min_of(a, 0))(x)[0], np.eye(6)[int(np.argmin(x[:, 0]))][:, None]
                                  * np.eye(5)[0][None, :])
