"""Obstacle velocity from sensed positions: the least-squares slope over the last samples.

A tracker sees each obstacle once per ERG update (period T), with noise of
standard deviation σ on every position. The difference of the last two
samples turns that into velocity noise σ·√2 / T (5 mm at 100 Hz: 0.71 m/s).
Here the velocity is the slope of the least-squares line through the last
``n`` samples, n = min(samples seen, :data:`WINDOW`):

* exact for motion at constant velocity as soon as two samples exist;
* noise standard deviation σ / T · √(12 / (n (n² − 1))): for n = 8,
  0.154 σ / T, 9.2x below the two-sample difference (5 mm at 100 Hz:
  0.077 m/s);
* the price is lag: under acceleration a the slope is the velocity at the
  window's middle, (n − 1)/2 · T = 35 ms ago, an error of a · 35 ms
  (a 3 m/s² reach: 0.1 m/s).

The state is a small pytree (optax style: :func:`init`, :func:`push`, and
:func:`velocity` as pure functions), so a rollout carries it in its scan and
the single-instance controller keeps one between updates; both then compute
the same velocities from the same samples.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from erg_jax.errors import ConfigError

__all__ = ["WINDOW", "TrackState", "init", "push", "velocity", "slope_weights"]

#: Samples in the least-squares window (at 100 Hz: 70 ms from first to last).
WINDOW = 8


class TrackState(NamedTuple):
    """The last samples of a track.

    history: a pytree like the sample (e.g. an :class:`~erg_jax.law.params.Obstacles`)
      whose leaves have a leading axis (window, ...): the last samples, newest first
      (rows past ``count`` are placeholders, never used).
    count: () int32, how many rows hold samples (0 … window).
    """

    history: Any
    count: jax.Array


def init(like: Any, window: int = WINDOW) -> TrackState:
    """An empty track for samples shaped like ``like`` (a pytree of arrays)."""
    if not isinstance(window, int) or window < 2:
        raise ConfigError("tracking window", window, "must be an int >= 2 (a slope needs two samples)")
    history = jax.tree.map(lambda x: jnp.zeros((window,) + jnp.shape(x), jnp.result_type(x)), like)
    return TrackState(history, jnp.zeros((), jnp.int32))


def push(state: TrackState, sample: Any) -> TrackState:
    """The track with ``sample`` (the newest) added and the oldest dropped."""
    history = jax.tree.map(
        lambda h, x: jnp.concatenate([jnp.asarray(x, h.dtype)[None], h[:-1]], axis=0), state.history, sample
    )
    window = jax.tree.leaves(state.history)[0].shape[0]
    return TrackState(history, jnp.minimum(state.count + 1, window).astype(jnp.int32))


def slope_weights(count: jax.Array, window: int, dt: float, dtype) -> jax.Array:
    """(window,) 1/s: w with slope = Σ_i w_i x_i for samples x_i taken i·dt ago (newest first).

    The least-squares slope over the first ``count`` samples (weights past them
    are 0); all zero for fewer than two. The weights sum to zero, so a constant
    track has zero slope.
    """
    i = jnp.arange(window)
    valid = i < count
    t = -i.astype(dtype) * jnp.asarray(dt, dtype)
    n = jnp.maximum(count, 1).astype(dtype)
    t_mean = jnp.sum(jnp.where(valid, t, 0.0)) / n
    dev = jnp.where(valid, t - t_mean, 0.0)
    s = jnp.sum(dev * dev)
    return jnp.where(s > 0.0, dev / jnp.where(s > 0.0, s, 1.0), 0.0)


def velocity(state: TrackState, dt: float) -> Any:
    """The tracked rate of every leaf (units of the sample per second; zero before two samples).

    ``dt``: s between samples (the ERG period). Computed on differences from the
    newest sample, so leaves that do not move (radii, walls) get exactly zero.
    """
    def rate(h):
        w = slope_weights(state.count, h.shape[0], dt, h.dtype)
        return jnp.tensordot(w, h - h[:1], axes=1)

    return jax.tree.map(rate, state.history)
