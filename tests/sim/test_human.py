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


#: one motion, jitted: eagerly each of the sampler's ~150 operations is a program of its own to compile
_sample = jax.jit(human.sample, static_argnums=(2, 3, 4))
_obstacles = jax.jit(human.to_obstacles, static_argnames=("body",))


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
    a = _sample(jax.random.key(5), HP, 500, 0.01, human.Body())
    b = _sample(jax.random.key(5), HP, 500, 0.01, human.Body())
    c = _sample(jax.random.key(6), HP, 500, 0.01, human.Body())
    for f in ("head", "shoulder", "elbow", "wrist"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
    assert np.abs(np.asarray(a.shoulder - c.shoulder)).max() > 1e-3


def test_obstacle_tracks_have_one_entry_per_step():
    m = _sample(jax.random.key(0), HP, 300, 0.01, human.Body())
    obs = _obstacles(m, HP)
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
    m = _sample(jax.random.key(1), HP, 50, 0.01, FULL)
    obs = _obstacles(m, HP, body=FULL)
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


# ---------------------------------------------------------------- the person's unit cube


def test_sample_is_the_cube_map_at_the_keys_point_and_the_draws_as_before():
    """sample(key) = from_unit(point(key)); the motions are the sampler's of before the cube, as
    tests/human_reference.py computes them apart from the module (numpy, from the documented
    formulas): family exactly, every track to 1e-12 m (the two do their arithmetic in other orders).
    Fails on a fault in the module's helpers that the reference used to import and so repeated:
    the way back of the phase starting before the dwell (``t0 + dur`` for ``t0 + dur + dwell`` in
    human._phase), the rest pose 1 cm higher (human._rest), the speed bound's share of the cap
    (0.97 in human._duration_for_cap), the elbow bent upwards (human.elbow_position)."""
    from human_reference import sample_before_the_cube

    keys = jax.random.split(jax.random.key(11), 600)
    now = jax.jit(jax.vmap(lambda k: human.sample(k, HP, 400, DT)))(keys)
    before = sample_before_the_cube(keys, HP, 400, DT)
    via = jax.jit(jax.vmap(lambda k: human.from_unit(human.point(k, HP), HP, 400, DT)))(keys)
    np.testing.assert_array_equal(np.asarray(now.family), before["family"], err_msg="family")
    assert set(before["family"].tolist()) == {0, 1, 2, 3}, "every family compared"
    for name in ("shoulder", "head", "elbow", "wrist"):
        np.testing.assert_allclose(np.asarray(getattr(now, name)), before[name], rtol=0, atol=1e-12, err_msg=name)
    for name in ("family", "shoulder", "head", "elbow", "wrist"):
        np.testing.assert_array_equal(np.asarray(getattr(via, name)), np.asarray(getattr(now, name)), err_msg=name)


def test_uniform_points_give_the_sampler_distribution_on_every_parameter():
    """Numpy's uniform points of the cube, mapped (human.draws), against what the sampler of
    before drew from random keys: Kolmogorov–Smirnov on every continuous parameter (within its
    family where it belongs to one), χ² on the family and on the aimed segment; and the keys'
    own points are uniform on every coordinate."""
    from scipy import stats

    from human_reference import draws_before_the_cube

    n, steps = 8000, 300
    u = np.random.default_rng(5).random((n, human.DIM))
    a = jax.jit(jax.vmap(lambda x: human.draws(x, HP, steps, 0.01)))(jnp.asarray(u))
    keys = jax.random.split(jax.random.key(6), n)
    b = draws_before_the_cube(keys, HP, steps, 0.01)
    a = {k: np.asarray(v) for k, v in a.items()}
    fam_a, fam_b = a["family"], b["family"]
    table = np.stack([np.bincount(fam_a, minlength=4), np.bincount(fam_b, minlength=4)])
    assert stats.chi2_contingency(table).pvalue > 1e-3, table

    def ks(x, y, what):
        p = stats.ks_2samp(x, y).pvalue
        assert p > 1e-3, f"{what}: KS p = {p:.2g}"

    for j in range(3):
        ks(a["shoulder"][:, j], b["shoulder"][:, j], f"shoulder[{j}]")
        ks(a["target"][fam_a == 0, j], b["target"][fam_b == 0, j], f"reach target[{j}]")
        ks(a["target"][fam_a == 1, j], b["target"][fam_b == 1, j], f"intrusion aim[{j}]")
    for fam in (0, 1):
        ks(a["peak"][fam_a == fam], b["peak"][fam_b == fam], f"peak speed of family {fam}")
    for name in ("start", "dwell"):
        ks(a[name], b[name], name)
    ks(a["lean"][:, 0], b["lean"][:, 0], "lean")
    # the aim of an intrusion: its segment of robot_points (χ²) and its fraction along it (KS), read back
    pts = np.asarray(HP.robot_points)

    def on_segment(d, f):
        rest = d["shoulder"][f == 1] + np.asarray([-0.12, 0.0, -0.48])
        tgt = d["target"][f == 1]
        best = np.full(len(tgt), np.inf), np.zeros(len(tgt), int), np.zeros(len(tgt))
        lam = np.linspace(0.0, 1.0, 2001)
        for i in range(len(pts) - 1):  # the aim is 10 cm beyond a segment point p, along p − rest: brute force
            p = pts[i] + lam[:, None] * (pts[i + 1] - pts[i])
            away = p[None] - rest[:, None]
            err = np.linalg.norm(p[None] + 0.1 * away / np.linalg.norm(away, axis=-1, keepdims=True) - tgt[:, None],
                                 axis=-1)
            j = np.argmin(err, axis=1)
            e = err[np.arange(len(tgt)), j]
            better = e < best[0]
            best = np.where(better, e, best[0]), np.where(better, i, best[1]), np.where(better, lam[j], best[2])
        assert best[0].max() < 1e-3, "every aim lies 10 cm beyond a point of robot_points' segments"
        return best[1], best[2]

    (seg_a, frac_a), (seg_b, frac_b) = on_segment(a, fam_a), on_segment(b, fam_b)
    ks(frac_a, frac_b, "the aim's fraction along its segment")
    seg = np.stack([np.bincount(x, minlength=len(pts) - 1) for x in (seg_a, seg_b)])
    seg = seg[:, seg.sum(axis=0) > 0]
    assert stats.chi2_contingency(seg).pvalue > 1e-3, seg
    own = np.asarray(jax.vmap(lambda k: human.point(k, HP))(keys))
    for j in range(human.DIM):
        p = stats.kstest(own[:, j], "uniform").pvalue
        assert p > 1e-3, f"coordinate {j} of the keys' points: KS p = {p:.2g}"


def test_the_speed_caps_hold_at_every_point_of_the_cube_by_construction():
    """ISO 13855's caps at random points, at the cube's corners of the speed-setting coordinates
    and at its faces (u = 0 or 1 in every coordinate), for each family."""
    rng = np.random.default_rng(2)
    u = rng.random((400, human.DIM))
    corners = rng.random((256, human.DIM))
    corners[:, [9, 10, 12]] = rng.integers(0, 2, (256, 3))  # peak speed, lean, dwell at their ends
    faces = rng.integers(0, 2, (128, human.DIM)).astype(float)
    fams = np.repeat(np.asarray([0.1, 0.6, 0.77, 0.95]), 32)  # every family's bin (weights 0.5/0.2/0.15/0.15)
    forced = rng.random((128, human.DIM))
    forced[:, 3] = fams
    forced[:, 9] = 1.0  # the fastest peak speed asked for
    pts = jnp.asarray(np.concatenate([u, corners, faces, forced]))

    def one(x):
        m = human.from_unit(x, HP, N_STEPS, DT, human.Body(hand=True))
        return m, human.parts(m, HP, human.Body(hand=True))["hand"]  # held to the arm's cap too

    m, hand = jax.jit(jax.vmap(one))(pts)
    speed = lambda x: np.linalg.norm(np.diff(np.asarray(x), axis=1), axis=-1) / DT  # noqa: E731
    assert max(speed(m.wrist).max(), speed(m.elbow).max(), speed(hand).max()) <= 2.0
    assert speed(m.head).max() <= 1.6
    assert set(np.unique(np.asarray(m.family[-128:]))) == {0, 1, 2, 3}
