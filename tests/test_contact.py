"""Contact kinematics against MuJoCo C and finite differences; contacts of a fast intrusion."""

import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from erg_jax import config
from erg_jax.law import dynamics, geometry, robot
from erg_jax.sim import metrics, rollout as simulate
from erg_jax.law.params import Obstacles

from mj_reference import full_mass

CFG = robot.RobotConfig()
ARM = dynamics.arm_model(CFG, jnp.float64)
CONFIGS = pathlib.Path(__file__).resolve().parent.parent / "configs"


def _obstacles(center):
    z3, z = jnp.zeros((0, 3)), jnp.zeros((0,))
    return Obstacles(z3, z, jnp.asarray([center]), jnp.asarray([0.1]), z3, z3, z)


def test_speed_towards_and_effective_mass_match_references():
    m = robot.load_mjmodel(CFG)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(4)
    radii = jnp.zeros(7)
    for _ in range(5):
        q = robot.Q0 + rng.normal(scale=0.3, size=7)
        qd = rng.normal(scale=0.5, size=7)
        kin = dynamics.kinematics(ARM, jnp.asarray(q))
        center = np.asarray(kin.flange) + rng.normal(scale=0.15, size=3)
        obs = _obstacles(center)
        speed, m_r = simulate.contact_kinematics(ARM, radii, jnp.asarray(q), jnp.asarray(qd), kin, obs)

        def dist(qq):
            pts = dynamics.points(ARM, jnp.asarray(qq))
            return min(float(geometry.point_segment_distance(jnp.asarray(center), pts[i], pts[i + 1])[0]) for i in range(7))

        h = 1e-6
        fd = (dist(q + h * qd) - dist(q - h * qd)) / (2 * h)
        np.testing.assert_allclose(float(speed[0]), -fd, atol=1e-6, err_msg="speed towards = −d(distance)/dt")

        # MuJoCo: Jacobian of the same robot point, mass matrix, u^T J M^-1 J^T u
        pts = np.asarray(kin.points)
        cands = [geometry.closest_on_segment(jnp.asarray(center), pts[i], pts[i + 1]) for i in range(7)]
        i = int(np.argmin([np.linalg.norm(np.asarray(c[1]) - center) for c in cands]))
        p = np.asarray(cands[i][1])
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
    rec = rec.__class__(**{**vars(rec),
                           "sphere_dist": jnp.asarray(dist[:, :1]), "capsule_dist": jnp.asarray(dist[:, 1:]),
                           "contact_speed": jnp.asarray([[0.0, 0.0], [0.3, 0.5], [0.4, 0.1], [0.0, 0.0]]),
                           "contact_mass": jnp.asarray(np.full((4, 2), 8.0)),
                           "contact_force": jnp.asarray([0.0, 0.0, 31.5, 2.0])})
    out = metrics.contact_metrics(rec, jnp.asarray([4.4, 2.0]), jnp.asarray([0.11, 1.3]), 0.01, 0.02)
    # onsets: capsule at row 1 (v 0.5, forearm), sphere at row 2 (v 0.4, head)
    mu_head, mu_arm = 1 / (1 / 4.4 + 1 / 8.0), 1 / (1 / 2.0 + 1 / 8.0)
    expect = max(0.5 * mu_head * 0.4**2 / 0.11, 0.5 * mu_arm * 0.5**2 / 1.3)
    assert int(out["contact_count"]) == 2 and int(out["contact_robot_moving"]) == 2
    np.testing.assert_allclose(float(out["contact_energy_ratio_max"]), expect, rtol=1e-12)
    np.testing.assert_allclose(float(out["contact_time"]), 0.02, rtol=1e-12)
    np.testing.assert_allclose(float(out["min_distance"]), -0.02)
    assert float(out["contact_force_max"]) == 31.5


def test_fast_intrusion_finds_the_robot_at_standstill():
    """Paper (Sec. 5.5.1): when the person is faster than the robot, Δ = 0 and the
    robot is at standstill when contact begins. A 2 m/s reach at the robot's
    shoulder (links 1–2 sit on the base: the arm cannot get them out of the way).
    Measured: contact at t = 1.33 s with Δ = 0, the robot's closest points moving
    away (−0.05 and −0.19 m/s), 2.6 mm of penetration by the kinematic arm."""
    cfg = config.load(CONFIGS / "exp5.toml", ["human.peak_speed=2.0", "human.target=[0.0, 0.0, 0.40]",
                                              "human.shoulder=[0.45, 0.0, 0.55]", "scenario.duration=4.0"])
    ex = config.build(cfg, backend="jax")
    rec = jax.jit(simulate.rollout, static_argnums=3)(ex.params, ex.world, jax.random.key(0), ex.shape)
    m = metrics.summarize(rec, ex.ref_start, 0.05, ex.t_erg, ex.body_mass, ex.energy_limit, 0.02)
    dist = np.concatenate([np.asarray(rec.sphere_dist), np.asarray(rec.capsule_dist)], axis=1)
    inside = dist < 0
    assert inside.any(), "the intrusion must reach the robot"
    k = int(np.argmax(inside.any(axis=1)))
    which = np.flatnonzero(inside[k])
    v = np.asarray(rec.contact_speed)[k, which]
    assert float(rec.delta[k]) == 0.0, f"Δ at onset {float(rec.delta[k]):.3g}"
    assert np.all(v < 0.02), f"robot speed towards the person at onset: {v} m/s"
    assert int(m["contact_robot_moving"]) == 0 and float(m["contact_energy_ratio_max"]) < 1e-3
