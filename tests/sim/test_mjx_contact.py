"""People in the MJX plant: mocap primitives collide with the arm's link capsules,
and the recorded contact force equals MuJoCo C's (mj_contactForce)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from erg_jax.law import dynamics, robot
from erg_jax.sim import plant
from erg_jax.law.params import Obstacles
from paths import REPO

PEOPLE = robot.PeopleGeometry(sphere_radius=(0.10,), capsule_radius=(0.05, 0.05), capsule_length=(0.29, 0.27))
RADII = robot.SAFETY_SHIELD_RADII


def _obstacles(sphere, caps):
    caps = np.asarray(caps, np.float64)
    return Obstacles(
        wall_normal=jnp.zeros((0, 3)), wall_offset=jnp.zeros((0,)),
        sphere_center=jnp.asarray([sphere]), sphere_radius=jnp.asarray([0.10]),
        capsule_start=jnp.asarray(caps[:, 0]), capsule_end=jnp.asarray(caps[:, 1]),
        capsule_radius=jnp.asarray([0.05, 0.05]),
    )


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def test_people_collide_and_forces_match_mujoco_c():
    the_plant = plant.mjx_plant(robot.RobotConfig(), jnp.float64, people=PEOPLE, link_radii=RADII)
    arm = dynamics.arm_model(robot.RobotConfig(), jnp.float64)
    q0 = jnp.asarray(robot.Q0)
    pts = np.asarray(dynamics.points(arm, q0))
    # sphere pressed 5 mm (along z) onto the link-4 capsule; upper-arm capsule
    # across the link-7 capsule (horizontal, along x), 2 cm into it from the
    # side; forearm capsule far away. (Parallel capsules are avoided: MuJoCo C
    # then makes two contacts at the ends of the overlap and MJX one, so the
    # summed forces differ by a few per cent.)
    mid4 = 0.5 * (pts[3] + pts[4])
    sphere = mid4 + np.array([0.0, 0.0, RADII[3] + 0.10 - 0.005])
    mid7 = 0.5 * (pts[6] + pts[7])
    a = mid7 + np.array([0.145, RADII[6] + 0.05 - 0.02, 0.0])
    caps = [[a, a - np.array([0.29, 0.0, 0.0])], [[2.0, 0.0, 0.0], [2.0, 0.27, 0.0]]]
    obs = _obstacles(sphere, caps)
    tau = dynamics.gravity(arm, q0)

    state0 = jax.device_put(the_plant.init(q0), jax.devices()[0])  # committed, as step's outputs are: one compile (test_plant._drive)
    assert len(the_plant.touch_adr) == 3
    step = jax.jit(lambda s, o: the_plant.step(s, tau, o))  # the people an argument: one compile for both placings
    state1, _, _ = step(state0, obs)
    ours = float(jax.jit(the_plant.contact_force)(state1))

    m = robot.load_mjmodel(robot.RobotConfig(), people=PEOPLE, link_radii=RADII)
    d = mujoco.MjData(m)
    d.qpos[:] = robot.Q0
    placed = the_plant._mocap(state0.data, obs)
    d.mocap_pos[:] = np.asarray(placed.mocap_pos)
    d.mocap_quat[:] = np.asarray(placed.mocap_quat)
    mujoco.mj_forward(m, d)
    # the mocap capsules lie exactly on their tracks (brute force from MuJoCo's frames)
    for j, (start, end) in enumerate(caps):
        g = m.geom(f"person_capsule{j}_geom").id
        axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
        half = m.geom_size[g][1]
        got = sorted([d.geom_xpos[g] - half * axis, d.geom_xpos[g] + half * axis], key=lambda p: tuple(p))
        want = sorted([np.asarray(start), np.asarray(end)], key=lambda p: tuple(p))
        np.testing.assert_allclose(got, want, atol=1e-12)
    d.ctrl[:] = np.asarray(tau)
    mujoco.mj_step(m, d)
    pairs = {frozenset((m.geom(c.geom1).name, m.geom(c.geom2).name)) for c in d.contact[: d.ncon]}
    assert pairs == {
        frozenset(("person_sphere0_geom", "link4_geom")),
        frozenset(("person_capsule0_geom", "link7_geom")),
    }, pairs
    ref = 0.0
    for i in range(d.ncon):
        f = np.zeros(6)
        mujoco.mj_contactForce(m, d, i, f)
        ref += f[0]
    assert ref > 10.0, "the test must press the people into the arm"
    assert abs(ours - ref) < 1e-4 * ref, (ours, ref)
    assert np.abs(d.qpos - np.asarray(state1.q)).max() < 1e-8

    # moved away: no contact, zero force
    far = _obstacles([2.0, 0.0, 0.0], [[[2.0, 0.5, 0.0], [2.0, 0.5, 0.29]], [[2.0, 1.0, 0.0], [2.0, 1.27, 0.0]]])
    state2, _, _ = step(state1, far)
    assert float(jax.jit(the_plant.contact_force)(state2)) == 0.0


def test_quaternion_takes_z_onto_any_direction():
    """geometry.quat_z_to, MuJoCo's (w, x, y, z): MuJoCo C rotates +z onto u with it, for
    random directions of any length, ±z, and directions within rounding of −z."""
    from erg_jax.law import geometry

    rng = np.random.default_rng(0)
    dirs = [v * s for v, s in zip(rng.normal(size=(50, 3)), rng.uniform(0.01, 5.0, 50))]
    dirs += [np.array([0, 0, 1.0]), np.array([0, 0, -1.0]), np.array([0, 0, -3.0]), np.array([1e-9, 0, -1.0]),
             np.array([0, -1e-12, -1.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 1e-15])]
    f = jax.jit(geometry.quat_z_to)
    for u in dirs:
        q = np.asarray(f(jnp.asarray(u)))
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
        res = np.zeros(3)
        mujoco.mju_rotVecQuat(res, np.array([0.0, 0.0, 1.0]), q)
        np.testing.assert_allclose(res, _unit(u), atol=1e-12, err_msg=f"u = {u}")
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, q)
        np.testing.assert_allclose(mat.reshape(3, 3)[:, 2], _unit(u), atol=1e-12)
    np.testing.assert_array_equal(np.asarray(f(jnp.zeros(3))), [1.0, 0.0, 0.0, 0.0])  # u = 0: the identity


def test_the_plant_reads_contacts_through_mjx_public_api_only():
    """Defect 8: contact forces come from the people's touch sensors (sensordata), not
    from MJX's private ``Data._impl``."""
    import inspect

    assert "_impl" not in inspect.getsource(plant)
    the_plant = plant.mjx_plant(robot.RobotConfig(), jnp.float64, people=PEOPLE, link_radii=RADII)
    assert len(the_plant.touch_adr) == 3  # one per primitive: a sphere, two capsules


def test_mjx_rollout_records_contact_forces():
    """The fast intrusion of test_contact on the MJX plant (physical link capsules, the
    person starting clear of them): identical to the JAX plant until the person touches
    the arm, then MuJoCo's contact force is recorded (the JAX plant reports null: it has
    no contact dynamics); the first onset's time and whether the robot was moving then agree."""
    import pathlib

    from erg_jax import config
    from erg_jax.sim import metrics, rollout as simulate

    cfg = config.load(
        REPO / "configs" / "exp5.toml",
        ["human.peak_speed=2.0", "human.target=[0.0, 0.0, 0.40]", "human.shoulder=[0.60, 0.0, 0.55]",
         "scenario.duration=1.5"],
    )
    recs, mets = {}, {}
    for backend in ("jax", "mjx"):
        ex = config.build(cfg, backend=backend)
        sc = ex.world  # closed over: an mjx.Model as a jit argument costs ~1 s per call
        rec = jax.jit(lambda p, sc=sc, ex=ex: simulate.rollout(p, sc, jax.random.key(0), ex.shape))(ex.params)
        recs[backend] = rec
        mets[backend] = metrics.to_json(
            metrics.summarize(rec, ex.ref_start, 0.05, ex.t_erg, ex.body_mass, ex.energy_limit, 0.02)
        )
    onsets = np.asarray(recs["jax"].contact_onsets)
    assert onsets.any(), "the intrusion must reach the arm"
    onset = int(np.argmax(onsets.any(axis=1)))  # the period of the first plant step inside
    dq = np.abs(np.asarray(recs["mjx"].q[: onset + 1]) - np.asarray(recs["jax"].q[: onset + 1])).max()
    assert dq < 1e-9, f"before contact the plants agree: {dq:.3g} rad"
    force = np.asarray(recs["mjx"].contact_force)
    assert np.all(force[: onset - 1] == 0.0), "no force before the person gets there"
    assert mets["mjx"]["contact_force_max"] > 0.0
    assert mets["mjx"]["contact_count"] >= 1
    assert mets["jax"]["contact_force_max"] is None
    # what is decided at the first onset, before any contact force acts, is the same on both plants
    for name in ("first_contact_time", "first_contact_robot_moving"):
        assert mets["mjx"][name] == mets["jax"][name], (name, mets["mjx"][name], mets["jax"][name])
    assert (mets["mjx"]["first_contact_moving_margin"] < 0) == (mets["jax"]["first_contact_moving_margin"] < 0)
    # the metrics as running reductions (what the batch evaluator computes) equal summarize on both
    # plants' records, the MJX plant's contact forces included (tests/running_reference.py)
    from running_reference import check_record

    for backend, rec in recs.items():
        check_record(rec, ex.ref_start, ex.body_mass, ex.energy_limit, 0.05, ex.t_erg, 0.02, where=backend)
