"""IK on random reachable poses: ≥ 99 % solved to 1e-4 m and 1e-3 rad, failures reported."""

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.law import dynamics, ik, robot

MODEL = dynamics.arm_model(robot.RobotConfig(), jnp.float64)
LO, HI = jnp.asarray(robot.Q_MIN), jnp.asarray(robot.Q_MAX)


def _targets(seed, n):
    rng = np.random.default_rng(seed)
    qs = rng.uniform(robot.Q_MIN + 0.05, robot.Q_MAX - 0.05, size=(n, 7))
    kin = jax.vmap(lambda q: dynamics.kinematics(MODEL, q))(jnp.asarray(qs))
    return kin.flange, kin.rot[:, -1]


def test_random_reachable_poses_are_solved_and_failures_reported():
    pos, rot = _targets(seed=1, n=400)  # not the seed the defaults were chosen on
    inits = ik.starts(jnp.asarray(robot.Q0), LO, HI, jax.random.key(7))
    res = jax.jit(jax.vmap(lambda p, r: ik.solve_multi(MODEL, p, r, inits, LO, HI)))(pos, rot)
    ok = np.asarray(res.success)
    # independent check of every claimed success and failure by forward kinematics
    kin = jax.vmap(lambda q: dynamics.kinematics(MODEL, q))(res.q)
    pos_err = np.linalg.norm(np.asarray(kin.flange - pos), axis=1)
    rot_err = np.asarray(jax.vmap(ik.rotation_angle)(kin.rot[:, -1], rot))
    truly = (pos_err <= 1e-4) & (rot_err <= 1e-3)
    np.testing.assert_array_equal(ok, truly, err_msg="success flags must match the actual pose error")
    assert np.all(np.asarray(res.q) >= robot.Q_MIN) and np.all(np.asarray(res.q) <= robot.Q_MAX)
    assert ok.mean() >= 0.99, (
        f"solved {ok.mean():.1%}; failures: pos err {pos_err[~ok]}, rot err {rot_err[~ok]}"
    )


def test_warm_start_tracks_a_moving_pose():
    """A pose moving 1 cm and 0.02 rad per step is followed from the previous solution alone."""
    q = jnp.asarray(robot.Q0)
    kin = dynamics.kinematics(MODEL, q)
    p, r = kin.flange, kin.rot[-1]
    step = jax.jit(lambda q, p, r: ik.solve(MODEL, p, r, q, LO, HI, iterations=20))
    for k in range(30):
        c, s = np.cos(0.02 * k), np.sin(0.02 * k)
        rz = jnp.asarray([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        res = step(q, p + jnp.asarray([0.0, 0.01 * k, 0.0]), rz @ r)
        assert bool(res.success), (k, float(res.pos_err), float(res.rot_err))
        q = res.q


def test_unreachable_pose_is_a_reported_failure():
    far = jnp.asarray([2.0, 0.0, 0.5])  # beyond the arm's reach
    res = ik.solve_multi(MODEL, far, jnp.eye(3), ik.starts(jnp.asarray(robot.Q0), LO, HI, jax.random.key(0)), LO, HI)
    assert not bool(res.success) and float(res.pos_err) > 0.5


def test_pick_and_place_sequences_are_seeded_in_their_boxes_and_solved():
    from erg_jax.sim import scenarios

    q0 = jnp.asarray(robot.Q0)
    rot0 = dynamics.kinematics(MODEL, q0).rot[-1]
    f = jnp.asarray
    box = (f([0.45, -0.25, 0.25]), f([0.08, 0.08, 0.0]), f([0.45, 0.25, 0.25]), f([0.08, 0.08, 0.0]))
    sample = jax.jit(jax.vmap(lambda k: scenarios.pick_and_place(k, 2, *box, 0.15, rot0, 0.5)))
    pos, rot = sample(jax.random.split(jax.random.key(3), 8))
    again, _ = sample(jax.random.split(jax.random.key(3), 8))
    np.testing.assert_array_equal(np.asarray(pos), np.asarray(again))
    assert pos.shape == (8, 12, 3) and np.abs(np.diff(np.asarray(pos[:, 1]), axis=0)).max() > 1e-3
    pos_np = np.asarray(pos).reshape(8, 2, 6, 3)
    pick, place = pos_np[:, :, 1], pos_np[:, :, 4]
    assert np.all(np.abs(pick - [0.45, -0.25, 0.25]) <= [0.08, 0.08, 1e-12])
    assert np.all(np.abs(place - [0.45, 0.25, 0.25]) <= [0.08, 0.08, 1e-12])
    np.testing.assert_allclose(pos_np[:, :, 0] - pick, np.broadcast_to([0, 0, 0.15], pick.shape), atol=1e-12)
    # the flange keeps pointing down; yaw within ±0.5 rad of rot0
    np.testing.assert_allclose(np.asarray(rot)[..., 2, 2], -1.0, atol=1e-12)
    yaw = np.asarray(jax.vmap(jax.vmap(lambda r: ik.rotation_angle(r, rot0)))(rot))
    assert yaw.max() <= 0.5 + 1e-9

    solve = jax.jit(jax.vmap(lambda p, r: scenarios.ik_sequence(MODEL, p, r, q0, LO, HI)))
    qs, ok = solve(pos, rot)
    kin = jax.vmap(jax.vmap(lambda q: dynamics.kinematics(MODEL, q)))(qs)
    pos_err = np.linalg.norm(np.asarray(kin.flange - pos), axis=-1)
    rot_err = np.asarray(jax.vmap(jax.vmap(ik.rotation_angle))(kin.rot[..., -1, :, :], rot))
    np.testing.assert_array_equal(np.asarray(ok), (pos_err <= 1e-4) & (rot_err <= 1e-3))
    assert np.asarray(ok).all(), f"{(~np.asarray(ok)).sum()} of {ok.size} waypoints unsolved"


def test_an_unreachable_pose_in_a_plate_track_holds_the_previous_target():
    """scenarios.ik_track: a pose beyond reach in the middle of the plate's track is
    reported unsolved and its joint target is the previous one, exactly; the track
    is picked up again after it."""
    from erg_jax.sim import scenarios

    q0 = jnp.asarray(robot.Q0)
    rot0 = np.asarray(dynamics.kinematics(MODEL, q0).rot[-1])
    pos, rot = scenarios.plate_track(24, 0.01, [0.45, 0.0, 0.30], [0.10, 0.25, 0.05], 0.5, 0.25, rot0, 0.3)
    bad = 12
    pos[bad] = [2.0, 0.0, 0.5]  # 2 m away: beyond the arm's reach
    qs, ok = jax.jit(scenarios.ik_track)(MODEL, jnp.asarray(pos), jnp.asarray(rot), q0, LO, HI)
    qs, ok = np.asarray(qs), np.asarray(ok)
    assert not ok[bad] and ok[:bad].all() and ok[bad + 1:].all(), ok
    np.testing.assert_array_equal(qs[bad], qs[bad - 1], err_msg="the unsolved pose keeps the previous target")
    # every claimed solution does reach its pose (forward kinematics), the held one does not
    kin = jax.vmap(lambda q: dynamics.kinematics(MODEL, q))(jnp.asarray(qs))
    pos_err = np.linalg.norm(np.asarray(kin.flange) - pos, axis=1)
    rot_err = np.asarray(jax.vmap(ik.rotation_angle)(kin.rot[:, -1], jnp.asarray(rot)))
    np.testing.assert_array_equal(ok, (pos_err <= 1e-4) & (rot_err <= 1e-3))
    assert np.abs(np.diff(qs[:bad], axis=0)).max() > 1e-3, "the track moves: holding is not the default"
