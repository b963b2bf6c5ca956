"""Contacts at the plant rate (docs/configuration.md, judged on the true robot): a contact
shorter than one ERG period, between two ERG updates, is counted with its 1 kHz onset time,
speed, effective mass and ISO energy. References: MuJoCo C (the closed loop replayed with
``mj_step``, ``mj_jac``, ``mj_fullM``) and numpy geometry written here (not erg_jax.law.geometry)."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from erg_jax import config
from erg_jax.law import robot, settings
from erg_jax.law.params import Obstacles
from erg_jax.sim import metrics, rollout

from mj_reference import full_mass, gravity

# The controller ignores the sphere (no "sphere" in dsm or nf), so the robot moves as
# if it were not there and the sphere's place does not change the trajectory.
TOML = """
name = "graze"
[scenario]
duration = 1.0
references = [ { time = 0.0, q = [0.72, 0.21, 0.05, -2.47, -0.07, 2.69, 0.75] } ]
spheres = [ { center = [5.0, 5.0, 5.0], radius = 0.03 } ]
[erg]
dsm = ["torque", "joint", "joint_speed", "ee_speed", "energy"]
nf = ["joint"]
[plant]
backend = "jax"
dtype = "float64"
"""
HAND_MASS, HAND_ENERGY = 0.6, 0.49  # kg, J: ISO/TS 15066's hand region
GRAZE_PERIOD = 40  # the ERG period (t = 0.40-0.41 s, the flange near 1 m/s) the graze falls in
GRAZE_STEPS = 5  # plant steps inside: fewer than the 10 of one ERG period
MJ_BODIES = [f"link{i}" for i in range(1, 8)]

_rollout = jax.jit(rollout.rollout, static_argnums=3)


def _closest_on_segment(c, a, b):
    """Closest point to c (..., 3) on the segments a -> b (..., 3), closed form:
    (lam (...), point (..., 3)); a zero-length segment is its point a."""
    ab = b - a
    den = np.sum(ab * ab, axis=-1)
    lam = np.clip(np.sum((c - a) * ab, axis=-1) / np.where(den > 0, den, 1.0), 0.0, 1.0)
    return lam, a + lam[..., None] * ab


def _capsule_points(m, d):
    """(8, 3) m: the origins of links 1..7 and the flange site, from MuJoCo's kinematics."""
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in MJ_BODIES]
    return np.concatenate([d.xpos[ids], d.site_xpos[[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")]]])


def _sphere_distance(pts, radii, center, radius):
    """Signed surface distance (m) of a sphere (centre (3,) or (N, 3)) to the link capsules
    pts[i] -> pts[i+1] of ``radii``, for pts (N, 8, 3) or (1, 8, 3): (dist (N,), the closest
    segment (N,), its axis point (N, 3))."""
    c = np.reshape(center, (-1, 1, 3))
    _, p = _closest_on_segment(c, pts[:, :-1], pts[:, 1:])  # (N, 7, 3)
    d = np.linalg.norm(c - p, axis=-1) - radii[None] - radius
    i = np.argmin(d, axis=1)
    n = np.arange(d.shape[0])
    return d[n, i], i, p[n, i]


def _mj_replay(m, q0, q_v, kp, kd, substeps=10):
    """PD+g at 1 kHz in MuJoCo C: τ = kp (q_v − q) − kd q̇ + g(q), q_v (T, 7) held over each
    ERG period. Returns q, q̇ (T·substeps, 7) at the start of every plant step and the
    capsule points (T·substeps, 8, 3) there."""
    d, scratch = mujoco.MjData(m), mujoco.MjData(m)
    d.qpos[:] = q0
    qs, qds, pts = [], [], []
    for n in range(q_v.shape[0] * substeps):
        mujoco.mj_kinematics(m, d)
        qs.append(d.qpos.copy())
        qds.append(d.qvel.copy())
        pts.append(_capsule_points(m, d))
        d.ctrl[:] = kp * (q_v[n // substeps] - d.qpos) - kd * d.qvel + gravity(m, scratch, d.qpos)
        mujoco.mj_step(m, d)
    return np.array(qs), np.array(qds), np.array(pts)


def _mj_contact(m, q, qd, segment, p, center):
    """At one plant state: the robot's speed towards ``center`` (m/s) at its axis point p of
    link ``segment`` + 1, and the effective mass (uᵀ J M⁻¹ Jᵀ u)⁻¹ (kg), from MuJoCo C."""
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q, qd
    mujoco.mj_forward(m, d)
    jacp = np.zeros((3, m.nv))
    mujoco.mj_jac(m, d, jacp, None, p, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, MJ_BODIES[segment]))
    u = (center - p) / np.linalg.norm(center - p)
    w = jacp.T @ u
    return float(u @ jacp @ qd), float(1.0 / (w @ np.linalg.solve(full_mass(m, d), w)))


def _onsets(inside):
    """(N,) bool -> the plant steps that are inside after one outside (outside before t = 0)."""
    return np.flatnonzero(inside & ~np.concatenate([[False], inside[:-1]]))


def _with_sphere(world, center, radius):
    obs = dataclasses.replace(world.obstacles, sphere_center=jnp.asarray([center]), sphere_radius=jnp.asarray([radius]))
    return dataclasses.replace(world, obstacles=obs)


@pytest.fixture(scope="module")
def graze():
    """The sphere-free closed loop, its MuJoCo replay, and a sphere placed from the replay
    beside the fastest link point at the middle of ERG period GRAZE_PERIOD, so that the
    link grazes it for GRAZE_STEPS plant steps."""
    ex = config.build(config.loads(TOML), backend="jax")
    dt = ex.config.plant["dt"]
    free = _rollout(ex.params, ex.world, jax.random.key(0), ex.shape)
    m = robot.load_mjmodel(settings.robot_config(ex.config.plant["robot"]), dt)
    q_v = np.asarray(free.q_v)
    qs, qds, pts = _mj_replay(m, np.asarray(ex.world.q0), q_v, np.asarray(ex.config.pd["kp"]),
                               np.asarray(ex.config.pd["kd"]), ex.shape.substeps)
    radii = np.asarray(ex.world.plant.link_radii)

    # the fastest point of all link axes (mid-points) at the graze instant
    n_star = GRAZE_PERIOD * ex.shape.substeps + ex.shape.substeps // 2
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qs[n_star], qds[n_star]
    mujoco.mj_forward(m, d)
    mids = 0.5 * (pts[n_star, :-1] + pts[n_star, 1:])
    vel = []
    for i in range(7):
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jacp, None, mids[i], mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, MJ_BODIES[i]))
        vel.append(jacp @ qds[n_star])
    i = int(np.argmax(np.linalg.norm(vel, axis=1)))
    axis = pts[n_star, i + 1] - pts[n_star, i]
    side = np.cross(axis, vel[i])
    side /= np.linalg.norm(side)  # beside the link, across its motion: the link sweeps past
    radius = 0.03
    # the side away from the rest of the arm
    clear = [min(np.linalg.norm(mids[i] + s * side * 0.3 - mids[j]) for j in range(7) if j != i) for s in (1, -1)]
    side *= 1 if clear[0] >= clear[1] else -1

    # the smallest depth h that keeps the link inside for GRAZE_STEPS plant steps
    for h in np.geomspace(1e-7, 1e-2, 400):
        center = mids[i] + side * (radii[i] + radius - h)
        dist, _, _ = _sphere_distance(pts, radii, center, radius)
        if np.sum(dist < 0) >= GRAZE_STEPS:
            break
    return dict(ex=ex, free=free, m=m, qs=qs, qds=qds, pts=pts, radii=radii, center=center, radius=radius,
                dist=dist)


def test_reference_replays_the_rollout(graze):
    """MuJoCo C, driven by the rollout's q_v, reproduces the rollout's q and q̇ at every update."""
    rec, qs, qds, sub = graze["free"], graze["qs"], graze["qds"], graze["ex"].shape.substeps
    np.testing.assert_allclose(qs[::sub], np.asarray(rec.q), atol=1e-9, err_msg="q at the ERG updates")
    np.testing.assert_allclose(qds[::sub], np.asarray(rec.qd), atol=1e-7, err_msg="qd at the ERG updates")


def test_contact_between_two_updates_is_counted_with_its_onset_and_energy(graze):
    ex, m, center, radius, dist = graze["ex"], graze["m"], graze["center"], graze["radius"], graze["dist"]
    sub, dt = ex.shape.substeps, ex.config.plant["dt"]
    inside = dist < 0.0
    onsets = _onsets(inside)
    # the reference graze: one short contact strictly between two updates, no step at the
    # boundary (|d| well above the two replays' difference)
    assert len(onsets) == 1 and 1 <= inside.sum() < sub, f"inside at plant steps {np.flatnonzero(inside)}"
    assert onsets[0] // sub == (np.flatnonzero(inside)[-1]) // sub == GRAZE_PERIOD
    assert onsets[0] % sub > 0, "the contact must start after the update instant"
    assert np.min(np.abs(dist)) > 1e-8, f"a plant step within {np.min(np.abs(dist)):.2g} m of the surface"
    assert np.all(dist[::sub] > 0.0), "the 100 Hz samples would have seen the contact"

    rec = _rollout(ex.params, _with_sphere(ex.world, center, radius), jax.random.key(0), ex.shape)
    np.testing.assert_array_equal(np.asarray(rec.q_v), np.asarray(graze["free"].q_v),
                                  err_msg="the controller must ignore the sphere")
    out = metrics.summarize(rec, ex.ref_start, 0.05, ex.t_erg, [HAND_MASS], [HAND_ENERGY])

    # what the old metrics sampled: the distances at the update instants, all outside
    sampled = np.asarray(rec.sphere_dist)[:, 0]
    np.testing.assert_allclose(sampled, dist[::sub], atol=1e-9, err_msg="sphere_dist at the updates")
    assert np.all(sampled > 0.0)

    n0 = int(onsets[0])
    _, seg, p = _sphere_distance(graze["pts"][n0:n0 + 1], graze["radii"], center, radius)
    v, m_r = _mj_contact(m, graze["qs"][n0], graze["qds"][n0], int(seg[0]), p[0], center)
    assert v > 0.0, f"the link approaches the sphere at the onset: {v} m/s"
    mu = 1.0 / (1.0 / HAND_MASS + 1.0 / m_r)
    ratio = 0.5 * mu * v**2 / HAND_ENERGY

    assert int(out["contact_count"]) == len(onsets)
    assert abs(float(out["first_contact_time"]) - n0 * dt) < 1e-12, (
        f"first_contact_time {float(out['first_contact_time'])} s, reference {n0 * dt} s")
    np.testing.assert_allclose(float(out["contact_time"]), inside.sum() * dt, rtol=1e-12, err_msg="contact_time")
    np.testing.assert_allclose(float(out["contact_speed_max"]), v, rtol=1e-6, err_msg="contact_speed_max")
    np.testing.assert_allclose(float(out["contact_energy_ratio_max"]), ratio, rtol=1e-6,
                               err_msg="contact_energy_ratio_max")
    np.testing.assert_allclose(float(np.asarray(rec.contact_mass)[GRAZE_PERIOD, 0]), m_r, rtol=1e-6,
                               err_msg="contact_mass at the onset")
    np.testing.assert_allclose(float(out["min_distance"]), dist.min(), atol=1e-9, err_msg="min_distance")


def test_moving_sphere_between_two_track_entries_is_counted_on_its_interpolated_path():
    """A sphere whose track jumps across a link between two ERG updates: both entries are
    outside, the straight path between them (what the plant meets between entries) cuts
    through the link capsule for a few milliseconds. The robot holds q0 (the controller
    ignores the sphere). Reference: the path c(t) = A + (t − t_k)/T_erg · (B − A), sampled
    densely in numpy, against the capsules of MuJoCo's kinematics at q0."""
    ex = config.build(config.loads(TOML), backend="jax")
    sub, dt, t_erg = ex.shape.substeps, ex.config.plant["dt"], ex.t_erg
    n_updates, k0, radius = 30, 12, 0.05
    m = robot.load_mjmodel(settings.robot_config(ex.config.plant["robot"]), dt)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(ex.world.q0)
    mujoco.mj_kinematics(m, d)
    pts = _capsule_points(m, d)
    radii = np.asarray(ex.world.plant.link_radii)

    # the forearm capsule (link 4 -> link 5): a chord of its cross-section 0.12 m off the axis
    i = 3
    mid, axis = 0.5 * (pts[i] + pts[i + 1]), (pts[i + 1] - pts[i]) / np.linalg.norm(pts[i + 1] - pts[i])
    across = np.cross(axis, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    off = np.cross(axis, across)
    entry_a, entry_b = mid + 0.12 * off + 0.2 * across, mid + 0.12 * off - 0.2 * across
    for e in (entry_a, entry_b):
        assert _sphere_distance(pts[None], radii, e, radius)[0][0] > 0.02, "both entries must be outside"

    centers = np.where((np.arange(n_updates) <= k0)[:, None], entry_a, entry_b)  # (T, 3)
    z3, z = np.zeros((n_updates, 0, 3)), np.zeros((n_updates, 0))
    tracks = Obstacles(jnp.asarray(z3), jnp.asarray(z), jnp.asarray(centers[:, None]),
                       jnp.full((n_updates, 1), radius), jnp.asarray(z3), jnp.asarray(z3), jnp.asarray(z))
    q0 = ex.world.q0
    world = dataclasses.replace(ex.world, obstacles=tracks, ref_q=q0[None], ref_start=jnp.zeros(1, jnp.int32))
    shape = dataclasses.replace(ex.shape, n_updates=n_updates, moving_obstacles=True)
    rec = _rollout(ex.params, world, jax.random.key(0), shape)
    out = metrics.summarize(rec, world.ref_start, 0.05, t_erg, [HAND_MASS], [HAND_ENERGY])
    np.testing.assert_allclose(np.asarray(rec.q), np.broadcast_to(np.asarray(q0), (n_updates, 7)), atol=1e-9,
                               err_msg="the robot holds q0")

    # reference: the path between entries k0 and k0 + 1, densely (0.1 µs) and at the plant steps
    t_k = k0 * t_erg
    path = lambda t: entry_a + ((t - t_k) / t_erg)[:, None] * (entry_b - entry_a)  # noqa: E731
    dense_t = t_k + np.linspace(0.0, t_erg, 100_001)
    dense = _sphere_distance(pts[None], radii, path(dense_t), radius)[0]
    t_in, t_out = dense_t[dense < 0].min(), dense_t[dense < 0].max()
    assert t_k + dt < t_in < t_out < t_k + t_erg - dt, "the contact lies strictly between two updates"
    steps = np.arange(k0 * sub, (k0 + 1) * sub)
    at_steps = _sphere_distance(pts[None], radii, path(steps * dt), radius)[0]
    inside = steps[at_steps < 0]
    assert np.min(np.abs(at_steps)) > 1e-4, "no plant step on the surface"
    n_on = int(np.ceil(t_in / dt))  # the first plant step at or after the path enters
    assert inside[0] == n_on and len(inside) == inside[-1] - n_on + 1 < sub, f"inside at plant steps {inside}"

    assert np.all(np.asarray(rec.sphere_dist) > 0.0), "the 100 Hz samples would have seen the contact"
    assert int(out["contact_count"]) == 1
    assert abs(float(out["first_contact_time"]) - n_on * dt) < 1e-12, (
        f"first_contact_time {float(out['first_contact_time'])} s, reference {n_on * dt} s")
    np.testing.assert_allclose(float(out["contact_time"]), len(inside) * dt, rtol=1e-12, err_msg="contact_time")
    np.testing.assert_allclose(float(out["min_distance"]), at_steps.min(), atol=1e-9, err_msg="min_distance")
    assert float(out["contact_speed_max"]) < 1e-9, "the robot stands still: no speed towards the sphere"
