"""Contact kinematics against MuJoCo C and finite differences; contacts of a fast intrusion."""

import functools
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from erg_jax import config
from erg_jax.law import dynamics, geometry, robot
from erg_jax.sim import metrics, rollout as simulate
from erg_jax.law.params import Obstacles
from erg_jax.sim.step.array import contact_kinematics

from mj_reference import full_mass
from paths import REPO

CFG = robot.RobotConfig()
ARM = dynamics.arm_model(CFG, jnp.float64)
CONFIGS = REPO / "configs"


def _obstacles(center):
    z3, z = jnp.zeros((0, 3)), jnp.zeros((0,))
    return Obstacles(z3, z, jnp.asarray([center]), jnp.asarray([0.1]), z3, z3, z)


def test_speed_towards_and_effective_mass_match_references():
    m = robot.load_mjmodel(CFG)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(4)
    radii = jnp.zeros(7)
    # jitted, each: eagerly every operation is a small program to compile
    kinematics, kinematics_of = jax.jit(dynamics.kinematics), jax.jit(contact_kinematics)
    points = jax.jit(dynamics.points)
    segment = jax.jit(jax.vmap(geometry.point_segment_distance, in_axes=(None, 0, 0)))
    on_segment = jax.jit(jax.vmap(geometry.closest_on_segment, in_axes=(None, 0, 0)))
    for _ in range(5):
        q = robot.Q0 + rng.normal(scale=0.3, size=7)
        qd = rng.normal(scale=0.5, size=7)
        kin = kinematics(ARM, jnp.asarray(q))
        center = np.asarray(kin.flange) + rng.normal(scale=0.15, size=3)
        obs = _obstacles(center)
        d_sig, speed, m_r = kinematics_of(ARM, radii, jnp.asarray(q), jnp.asarray(qd), kin, obs)

        def dist(qq):
            pts = points(ARM, jnp.asarray(qq))
            return float(np.min(np.asarray(segment(jnp.asarray(center), pts[:-1], pts[1:])[0])))

        np.testing.assert_allclose(float(d_sig[0]), dist(q) - 0.1, atol=1e-12, err_msg="signed surface distance")

        h = 1e-6
        fd = (dist(q + h * qd) - dist(q - h * qd)) / (2 * h)
        np.testing.assert_allclose(float(speed[0]), -fd, atol=1e-6, err_msg="speed towards = −d(distance)/dt")

        # MuJoCo: Jacobian of the same robot point, mass matrix, u^T J M^-1 J^T u
        pts = np.asarray(kin.points)
        closest = np.asarray(on_segment(jnp.asarray(center), pts[:-1], pts[1:])[1])  # (7, 3)
        i = int(np.argmin(np.linalg.norm(closest - center, axis=-1)))
        p = closest[i]
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i + 1}")
        jacp = np.zeros((3, 7))
        mujoco.mj_jac(m, d, jacp, None, p, body)
        u = (center - p) / np.linalg.norm(center - p)
        w = jacp.T @ u
        ref = 1.0 / (w @ np.linalg.solve(full_mass(m, d), w))
        np.testing.assert_allclose(float(m_r[0]), ref, rtol=1e-9, err_msg="effective mass")
        np.testing.assert_allclose(float(speed[0]), u @ jacp @ qd, atol=1e-12)


def test_energy_ratio_follows_iso_ts_15066():
    rec = simulate.Record(**{f: None for f in simulate.Record.__dataclass_fields__})
    dist = np.array([[0.1, 0.1], [0.05, -0.01], [-0.02, -0.02], [0.03, 0.01]])
    nan = np.nan
    rec = rec.__class__(**{**vars(rec),
                           "contact_dist_min": jnp.asarray(dist),
                           "contact_onsets": jnp.asarray([[0, 0], [0, 1], [1, 0], [0, 0]]),
                           "contact_onset_time": jnp.asarray([[nan, nan], [nan, 0.013], [0.021, nan], [nan, nan]]),
                           "contact_time": jnp.asarray([0.0, 0.008, 0.01, 0.0]),
                           "contact_speed": jnp.asarray([[0.0, 0.0], [0.3, 0.5], [0.4, 0.1], [0.0, 0.0]]),
                           "contact_mass": jnp.asarray(np.full((4, 2), 8.0)),
                           "moving_margin": jnp.asarray(np.full((4, 2), 0.1)),
                           "contact_force": jnp.asarray([0.0, 0.0, 31.5, 2.0])})
    out = metrics.contact_metrics(rec, jnp.asarray([4.4, 2.0]), jnp.asarray([0.11, 1.3]), 0.02)
    # onsets: capsule at row 1 (v 0.5, forearm), sphere at row 2 (v 0.4, head)
    mu_head, mu_arm = 1 / (1 / 4.4 + 1 / 8.0), 1 / (1 / 2.0 + 1 / 8.0)
    expect = max(0.5 * mu_head * 0.4**2 / 0.11, 0.5 * mu_arm * 0.5**2 / 1.3)
    assert int(out["contact_count"]) == 2 and int(out["contact_robot_moving"]) == 2
    np.testing.assert_allclose(float(out["contact_energy_ratio_max"]), expect, rtol=1e-12)
    np.testing.assert_allclose(float(out["contact_time"]), 0.018, rtol=1e-12)
    np.testing.assert_allclose(float(out["first_contact_time"]), 0.013, rtol=1e-12)
    np.testing.assert_allclose(float(out["min_distance"]), -0.02)
    assert float(out["contact_force_max"]) == 31.5


PHYSICAL = "[" + ", ".join(repr(float(r)) for r in robot.SAFETY_SHIELD_RADII) + "]"
POINTS = "[0,0,0,0,0,0,0]"
T_ERG = 0.01


@pytest.mark.parametrize("radii,shoulder_x", [
    (POINTS, 0.45),  # the paper's point robot, judged as such
    (PHYSICAL, 0.60),  # the physical capsules, known to the controller (the person starts clear of them)
])
def test_fast_intrusion_finds_the_robot_at_standstill(radii, shoulder_x):
    """Paper (Sec. 5.5.1): when the person is faster than the robot, Δ = 0 and the
    robot is at standstill when contact begins. A 2 m/s reach at the robot's
    shoulder (links 1–2 sit on the base: the arm cannot get them out of the way).
    Measured (points): the first plant step inside is at t = 1.326 s, within the period
    after Δ = 0.40, and Δ = 0 from the next update; the robot's closest points move away
    (−0.05 and −0.18 m/s); 2.6 mm of penetration by the kinematic arm. It holds as long
    as the controller knows the robot's thickness (see the next test)."""
    rec, m = _intrusion(radii, radii, shoulder_x)
    onsets = np.asarray(rec.contact_onsets)
    assert onsets.any(), "the intrusion must reach the robot"
    k = int(np.argmax(onsets.any(axis=1)))
    which = np.flatnonzero(onsets[k])
    v = np.asarray(rec.contact_speed)[k, which]
    assert float(rec.delta[k]) < 1.0 and float(rec.delta[k + 1]) == 0.0, np.asarray(rec.delta[k - 2:k + 2])
    assert np.all(v < 0.02), f"robot speed towards the person at onset: {v} m/s"
    assert int(m["contact_robot_moving"]) == 0 and float(m["contact_energy_ratio_max"]) < 1e-3
    assert k * T_ERG <= m["first_contact_time"] < (k + 1) * T_ERG


def test_a_controller_that_assumes_thin_links_is_still_moving_at_contact():
    """The same intrusion, the physical capsules judging, the controller assuming 0 (the
    paper's setting): contact that the controller does not see coming, at Δ > 10 where the
    informed controller had already stopped."""
    rec, m = _intrusion(POINTS, PHYSICAL, 0.60)
    rec_known, m_known = _intrusion(PHYSICAL, PHYSICAL, 0.60)
    k = int(np.argmax(np.asarray(rec.contact_onsets).any(axis=1)))
    assert int(m["contact_count"]) > 0 and float(rec.delta[k]) > 10.0, float(rec.delta[k])
    assert float(rec_known.delta[k]) < 1.0
    # the harm score: < 0 exactly where a contact onset had the robot moving towards the person
    for r, mm in ((rec, m), (rec_known, m_known)) + tuple(_intrusion(x, x, sx) for x, sx in ((POINTS, 0.45),
                                                                                          (PHYSICAL, 0.60))):
        assert (mm["moving_contact_margin"] < 0) == (mm["contact_robot_moving"] > 0), mm


@functools.lru_cache(maxsize=None)
def _intrusion(controller_radii: str, true_radii: str, shoulder_x: float):
    cfg = config.load(CONFIGS / "exp5.toml", ["human.peak_speed=2.0", "human.target=[0.0, 0.0, 0.40]",
                                              f"human.shoulder=[{shoulder_x}, 0.0, 0.55]", "scenario.duration=4.0",
                                              f"erg.link_radii={controller_radii}",
                                              f"plant.robot.link_radii={true_radii}"])
    ex = config.build(cfg, backend="jax")
    assert ex.t_erg == T_ERG
    rec = jax.jit(simulate.rollout, static_argnums=3)(ex.params, ex.world, jax.random.key(0), ex.shape)
    m = metrics.to_json(metrics.summarize(rec, ex.ref_start, 0.05, ex.t_erg, ex.body_mass, ex.energy_limit, 0.02))
    return rec, m
