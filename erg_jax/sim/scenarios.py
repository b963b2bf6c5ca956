"""Moving pose references turned into joint targets by IK: the paper's reference
plate, and sampled pick-and-place sequences.

The design's data flow: pose reference → IK → q_r schedule. A flange pose
track (one pose per ERG update) is solved by warm-started IK in one scan,
each step starting from the previous solution; a step that does not reach
the tolerance keeps the previous joint target and is counted, so a failure
is visible in the results rather than silently commanded.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.law import dynamics, ik

__all__ = ["EXP1_STEPS", "plate_track", "ik_track", "pick_and_place", "ik_sequence", "WAYPOINTS_PER_CYCLE"]

#: the paper's Exp 1 step targets (rad, joints 1-7): its first two joint references, at 0.5 s and
#: 3.5 s (Sec. 5.3, Fig. 4-5; also configs/exp1.toml), before the step back to the start q0
EXP1_STEPS = ([0.72, 0.21, 0.05, -2.47, -0.07, 2.69, 0.75], [0.18, 0.24, -0.85, -1.64, 0.14, 1.81, 0.85])


def plate_track(n_steps: int, dt: float, center, amplitude, period: float, offset: float, rot0, yaw_amplitude: float,
                start: float = 0.0):
    """Flange pose track following the paper's reference plate (Exp 4 and 6).

    The plate moves on a Lissajous figure ``center + amplitude ⊙ (sin ωt, sin 2ωt, sin ωt)``
    (ω = 2π/period, held still before ``start``) and yaws by ``yaw_amplitude`` (rad);
    the flange reference is ``offset`` (m) above the plate (the paper's 25 cm),
    oriented as ``rot0`` yawed with the plate.
    Returns positions (T, 3) and rotations (T, 3, 3).
    """
    t = np.maximum(np.arange(n_steps) * dt - start, 0.0)
    w = 2.0 * np.pi / period
    phase = np.stack([np.sin(w * t), np.sin(2 * w * t), np.sin(w * t)], axis=-1)
    plate = np.asarray(center)[None] + np.asarray(amplitude)[None] * phase
    pos = plate + np.array([0.0, 0.0, offset])[None]
    yaw = yaw_amplitude * np.sin(w * t)
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.zeros((n_steps, 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    return pos, rz @ np.asarray(rot0)[None]


def ik_track(model: dynamics.ArmModel, positions, rotations, q_start, q_min, q_max, iterations: int = 30):
    """Joint targets for a pose track: (q_r (T, 7), solved (T,) bool).

    Warm-started from the previous target; a failed step holds the previous target."""

    def step(q_prev, pose):
        p, r = pose
        res = ik.solve(model, p, r, q_prev, q_min, q_max, iterations=iterations)
        q_next = jnp.where(res.success, res.q, q_prev)
        return q_next, (q_next, res.success)

    first = ik.solve_multi(model, positions[0], rotations[0], ik.starts(q_start, q_min, q_max, jax.random.key(0)),
                           q_min, q_max)
    q0 = jnp.where(first.success, first.q, q_start)
    _, (qs, ok) = jax.lax.scan(step, q0, (positions, rotations))
    return qs, ok


#: above the pick, at the pick, above the pick, above the place, at the place, above the place
WAYPOINTS_PER_CYCLE = 6


def pick_and_place(key, n_cycles: int, pick_center, pick_half, place_center, place_half, hover, rot0, yaw_max):
    """A seeded pick-and-place sequence of flange poses (pure JAX, vmappable over keys).

    Each cycle draws a pick point uniformly in the box ``pick_center ± pick_half``
    and a place point in ``place_center ± place_half`` (m), each with its own yaw
    (uniform in ±``yaw_max`` rad about the vertical, applied to ``rot0``) and
    visits: ``hover`` (m) above the pick, the pick, above it, above the place,
    the place, above it. Returns positions (6·n_cycles, 3), rotations (…, 3, 3).
    """
    dtype = jnp.asarray(pick_center).dtype
    kp, kq, ky = jax.random.split(key, 3)
    u = lambda k, shape: 2.0 * jax.random.uniform(k, shape, dtype) - 1.0  # noqa: E731
    pick = jnp.asarray(pick_center)[None] + jnp.asarray(pick_half)[None] * u(kp, (n_cycles, 3))
    place = jnp.asarray(place_center)[None] + jnp.asarray(place_half)[None] * u(kq, (n_cycles, 3))
    yaw = yaw_max * u(ky, (n_cycles, 2))
    up = jnp.asarray([0.0, 0.0, 1.0], dtype)[None] * hover
    pos = jnp.stack([pick + up, pick, pick + up, place + up, place, place + up], axis=1).reshape(-1, 3)
    yaws = jnp.repeat(yaw, 3, axis=1).reshape(-1)
    c, s_ = jnp.cos(yaws), jnp.sin(yaws)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    rz = jnp.stack([jnp.stack([c, -s_, zero], -1), jnp.stack([s_, c, zero], -1), jnp.stack([zero, zero, one], -1)], 1)
    return pos, rz @ jnp.asarray(rot0)[None]


def ik_sequence(model: dynamics.ArmModel, positions, rotations, q_start, q_min, q_max, key=None):
    """Joint targets for a sequence of step poses: (q (K, 7), solved (K,) bool).

    Each pose is solved warm-started from the previous solution (so consecutive
    targets stay on one IK branch); where that fails, from 16 seeded starts
    around it. A pose that is not solved holds the previous target and is
    reported in ``solved``."""
    key = jax.random.key(0) if key is None else key

    def step(q_prev, pose_k):
        p, r, k = pose_k
        warm = ik.solve(model, p, r, q_prev, q_min, q_max)
        multi = ik.solve_multi(model, p, r, ik.starts(q_prev, q_min, q_max, k), q_min, q_max)
        ok = warm.success | multi.success
        q = jnp.where(warm.success, warm.q, jnp.where(multi.success, multi.q, q_prev))
        return q, (q, ok)

    keys = jax.random.split(key, positions.shape[0])
    _, (qs, ok) = jax.lax.scan(step, q_start, (positions, rotations, keys))
    return qs, ok
