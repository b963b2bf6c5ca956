"""Human motion sampler: speed caps by construction, rigid segments, determinism, diversity."""

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.law import dynamics, robot
from erg_jax.sim import human

ROBOT_POINTS = np.asarray(dynamics.points(dynamics.arm_model(robot.RobotConfig(), jnp.float64), jnp.asarray(robot.Q0)))
HP = human.default_human(ROBOT_POINTS, jnp.float64)
DT = 0.002  # finer than the 100 Hz the controller sees, so speed peaks are not missed
N_STEPS = 2500  # 5 s


def _batch(n, seed=0):
    keys = jax.random.split(jax.random.key(seed), n)
    return jax.jit(jax.vmap(lambda k: human.sample(k, HP, N_STEPS, DT)))(keys)


def test_speed_caps_hold_over_thousands_of_samples():
    m = _batch(2000)
    speed = lambda x: np.linalg.norm(np.diff(np.asarray(x), axis=1), axis=-1) / DT  # noqa: E731
    arm = max(speed(m.wrist).max(), speed(m.elbow).max())
    head = speed(m.head).max()
    assert arm <= 2.0, f"arm point at {arm:.3f} m/s"
    assert head <= 1.6, f"head at {head:.3f} m/s"
    fam = np.asarray(m.family)
    assert set(np.unique(fam)) == {0, 1, 2, 3}, "every family is drawn"
    # the caps are reached, not avoided by moving slowly: intrusions come near 2 m/s
    assert speed(m.wrist)[fam == 1].max() > 1.5


def test_segment_lengths_stay_fixed():
    m = _batch(300, seed=1)
    upper = np.linalg.norm(np.asarray(m.elbow - m.shoulder), axis=-1)
    fore = np.linalg.norm(np.asarray(m.wrist - m.elbow), axis=-1)
    np.testing.assert_allclose(upper, 0.29, atol=1e-9)
    np.testing.assert_allclose(fore, 0.27, atol=1e-9)


def test_same_key_same_motion_different_keys_differ():
    a = human.sample(jax.random.key(5), HP, 500, 0.01)
    b = human.sample(jax.random.key(5), HP, 500, 0.01)
    c = human.sample(jax.random.key(6), HP, 500, 0.01)
    for f in ("head", "shoulder", "elbow", "wrist"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
    assert np.abs(np.asarray(a.shoulder - c.shoulder)).max() > 1e-3


def test_obstacle_tracks_have_one_entry_per_step():
    m = human.sample(jax.random.key(0), HP, 300, 0.01)
    obs = human.to_obstacles(m, HP)
    assert obs.sphere_center.shape == (300, 1, 3) and obs.capsule_start.shape == (300, 2, 3)
    np.testing.assert_array_equal(np.asarray(obs.capsule_end[:, 0]), np.asarray(obs.capsule_start[:, 1]))


FULL = human.Body(hand=True, second_arm=True, torso=True)


def test_optional_parts_keep_caps_and_lengths():
    keys = jax.random.split(jax.random.key(3), 600)

    def one(k):
        m = human.sample(k, HP, N_STEPS, DT, FULL)
        return m, human.parts(m, HP, FULL)

    m, extra = jax.jit(jax.vmap(one))(keys)
    speed = lambda x: np.linalg.norm(np.diff(np.asarray(x), axis=1), axis=-1) / DT  # noqa: E731
    hand = speed(extra["hand"]).max()
    assert hand <= 2.0, f"hand at {hand:.3f} m/s"
    assert speed(extra["torso_top"]).max() <= 1.6
    fam = np.asarray(m.family)
    assert speed(extra["hand"])[fam == 1].max() > 1.5, "intrusions still come near the cap"
    assert speed(extra["torso_top"])[fam == 2].max() > 0.1, "the torso leans with the head"
    length = lambda a, b: np.linalg.norm(np.asarray(extra[b] - extra[a]), axis=-1)  # noqa: E731
    np.testing.assert_allclose(length("shoulder2", "elbow2"), 0.29, atol=1e-9)
    np.testing.assert_allclose(length("elbow2", "wrist2"), 0.27, atol=1e-9)
    np.testing.assert_allclose(length("torso_bottom", "torso_top"), FULL.torso_length, atol=1e-9)
    hand_off = np.linalg.norm(np.asarray(extra["hand"] - m.wrist), axis=-1)
    np.testing.assert_allclose(hand_off, FULL.hand_offset, atol=1e-9)
    # the second arm is the first one's mirror image about the head
    np.testing.assert_allclose(np.asarray(extra["shoulder2"] - m.shoulder)[..., 1], 2 * 0.18, atol=1e-12)


def test_obstacles_follow_the_region_order():
    m = human.sample(jax.random.key(1), HP, 50, 0.01, FULL)
    obs = human.to_obstacles(m, HP, body=FULL)
    spheres, capsules = human.regions(FULL)
    assert obs.sphere_center.shape == (50, len(spheres), 3) and obs.capsule_start.shape == (50, len(capsules), 3)
    np.testing.assert_allclose(np.asarray(obs.sphere_radius[0]), [0.10, FULL.hand_radius])
    np.testing.assert_allclose(np.asarray(obs.capsule_radius[0]), [0.05] * 4 + [FULL.torso_radius])
    assert spheres == [(4.4, 0.11), (0.6, 0.49)]
    assert capsules[-1] == (40.0, 1.6)
    assert human.regions() == ([(4.4, 0.11)], [(3.0, 1.5), (2.0, 1.3)])


def test_a_bad_body_size_is_a_named_error():
    import re

    import pytest

    from erg_jax.errors import InputError

    for name, value in (("hand_radius", -0.1), ("torso_length", float("nan")), ("hand_offset", "9 cm")):
        with pytest.raises(InputError, match="^" + re.escape(f"Body.{name} = {value!r}: must be a positive length in m") + "$"):
            human.Body(**{name: value})
