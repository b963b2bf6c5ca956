"""Moving pose references: the paper's reference plate, turned into joint targets by IK.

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

from erg_jax import dynamics, ik

__all__ = ["plate_track", "ik_track"]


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
