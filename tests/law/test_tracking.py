"""Tracked obstacle velocity: the least-squares slope against numpy's line fit, exact for
constant velocity, and far less noisy than the difference of two noisy samples."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax.errors import ConfigError
from erg_jax.law import tracking
from erg_jax.law.params import Obstacles
from erg_jax.sim.rollout import perceived

T_ERG = 0.01


def test_velocity_is_numpys_least_squares_slope_over_the_last_window():
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(14, 2, 3))
    state = tracking.init(jnp.zeros((2, 3)))
    push = jax.jit(tracking.push)
    vel = jax.jit(tracking.velocity, static_argnums=1)
    for k in range(xs.shape[0]):
        state = push(state, jnp.asarray(xs[k]))
        got = np.asarray(vel(state, T_ERG))
        n = min(k + 1, tracking.WINDOW)
        if n < 2:
            np.testing.assert_array_equal(got, 0.0, err_msg="one sample: no velocity yet")
            continue
        t = np.arange(k - n + 1, k + 1) * T_ERG
        want = np.polyfit(t, xs[k - n + 1: k + 1].reshape(n, -1), 1)[0].reshape(2, 3)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9, err_msg=f"slope after {k + 1} samples")
    with pytest.raises(ConfigError, match="tracking window = 1: must be an int >= 2"):
        tracking.init(jnp.zeros(3), window=1)


def _tracks(n, v_sphere, v_cap):
    """One sphere and one capsule moving at constant velocity (m/s), one static wall."""
    t = np.arange(n)[:, None, None] * T_ERG
    center = np.array([[0.5, 0.1, 0.4]]) + t * v_sphere
    start = np.array([[0.7, 0.0, 0.5]]) + t * v_cap
    end = np.array([[0.4, 0.1, 0.5]]) + t * v_cap
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    return Obstacles(
        wall_normal=f(np.tile([0.0, 1.0, 0.0], (n, 1, 1))), wall_offset=f(np.full((n, 1), 0.15)),
        sphere_center=f(center), sphere_radius=f(np.full((n, 1), 0.1)),
        capsule_start=f(start), capsule_end=f(end), capsule_radius=f(np.full((n, 1), 0.05)),
    )


V_SPHERE, V_CAP = np.array([0.3, -0.2, 0.1]), np.array([-0.5, 0.4, 0.0])
POSITIONS = ("sphere_center", "capsule_start", "capsule_end")
RATES = (V_SPHERE, V_CAP, V_CAP)
FIT = jax.jit(perceived, static_argnums=(3, 4, 5))


@pytest.mark.parametrize("delay", [0, 3])
def test_constant_velocity_is_tracked_exactly_after_warm_up(delay):
    n = 40
    tracks = _tracks(n, V_SPHERE, V_CAP)
    seen, vel = FIT(tracks, jax.random.key(0), jnp.asarray(0.0), delay, T_ERG, n)
    for name, v in zip(POSITIONS, RATES):
        got = np.asarray(getattr(vel, name))[:, 0]
        # the first `delay` + 1 samples are the start of the track, held: no motion seen yet
        np.testing.assert_array_equal(got[: delay + 1], 0.0, err_msg=name)
        np.testing.assert_allclose(got[delay + 1 + tracking.WINDOW:], np.broadcast_to(v, (n - delay - 1 - tracking.WINDOW, 3)),
                                   atol=1e-12, err_msg=f"{name}: after the warm-up the velocity is exact")
        if delay == 0:  # two samples already give the exact slope
            np.testing.assert_allclose(got[1:], np.broadcast_to(v, (n - 1, 3)), atol=1e-12, err_msg=name)
    for name in ("sphere_radius", "capsule_radius", "wall_normal", "wall_offset"):
        np.testing.assert_array_equal(np.asarray(getattr(vel, name)), 0.0, err_msg=f"{name} does not move")


def test_sensing_noise_gives_far_less_velocity_noise_than_a_two_sample_difference():
    """5 mm of noise at 100 Hz. The two-sample difference has noise σ·√2/T = 0.707 m/s;
    the slope over 8 samples σ/T·√(12/(8·63)) = 0.077 m/s (9.2x less)."""
    n, sigma = 800, 0.005
    tracks = _tracks(n, V_SPHERE, V_CAP)
    seen, vel = FIT(tracks, jax.random.key(3), jnp.asarray(sigma), 0, T_ERG, n)
    warm = tracking.WINDOW
    naive_err, fit_err = [], []
    for name, v in zip(POSITIONS, RATES):
        s = np.asarray(getattr(seen, name))[:, 0]
        np.testing.assert_allclose(np.std(s - np.asarray(getattr(tracks, name))[:, 0]), sigma, rtol=0.1)
        naive = np.diff(s, axis=0) / T_ERG  # what the rollout did before: (seen_k − seen_{k−1}) / T
        naive_err.append(naive[warm - 1:] - v)
        fit_err.append(np.asarray(getattr(vel, name))[warm:, 0] - v)
    naive_std, fit_std = np.std(np.concatenate(naive_err)), np.std(np.concatenate(fit_err))
    np.testing.assert_allclose(naive_std, sigma * np.sqrt(2) / T_ERG, rtol=0.1)
    np.testing.assert_allclose(fit_std, sigma / T_ERG * np.sqrt(12 / (8 * 63)), rtol=0.15)
    assert naive_std / fit_std > 5.0, (naive_std, fit_std)
