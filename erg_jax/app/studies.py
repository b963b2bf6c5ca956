"""Small comparative studies that answer one question each with seeded data.

``obstacle_motion``: does predicting each obstacle's motion from its tracked
velocity (erg.obstacle_motion = "velocity") give fewer or softer contacts
than holding obstacles still over the horizon (the paper), on the same
seeded fast intrusions?
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["wilson", "obstacle_motion"]


def wilson(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval (95 % by default) for a rate of successes / n."""
    if n <= 0:
        raise ValueError(f"n = {n}: the number of trials must be positive")
    p = successes / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if successes == 0 else max(0.0, mid - half)  # exact at the ends, not 1 − 1e-16
    hi = 1.0 if successes == n else min(1.0, mid + half)
    return lo, hi


def obstacle_motion(n: int = 32, seed: int = 0, duration: float = 5.0) -> dict:
    """Run the same ``n`` seeded intrusions under both DSM variants; return the table."""
    from erg_jax import config as config_lib
    from erg_jax.law import dynamics
    from erg_jax.sim import human, metrics, rollout as simulate

    rows = {}
    keys = jax.random.split(jax.random.key(seed), n)
    for motion in ("static", "velocity"):
        raw = {
            "name": f"intrusions-{motion}",
            "scenario": {"duration": duration},
            "erg": {
                "dsm": ["torque", "joint", "joint_speed", "ee_speed", "sphere", "cylinder", "energy"],
                "nf": ["joint", "sphere", "cylinder"],
                "obstacle_motion": motion,
            },
            "plant": {"backend": "jax"},
        }
        ex = config_lib.build(config_lib.validate(raw), backend="jax")
        pts = dynamics.points(ex.params.model, ex.world.q0)
        hp = human.default_human(np.asarray(pts), ex.dtype)
        hp = dataclasses.replace(
            hp,
            shoulder_center=jnp.asarray([0.72, 0.0, 0.50], ex.dtype),
            shoulder_half=jnp.asarray([0.05, 0.25, 0.05], ex.dtype),
            weights=jnp.asarray([0.0, 1.0, 0.0, 0.0], ex.dtype),  # intrusions only
            peak_speed_min=jnp.asarray(1.5, ex.dtype),
        )
        n_up = ex.shape.n_updates
        motions = jax.vmap(lambda k: human.sample(k, hp, n_up, ex.t_erg))(keys)
        tracks = jax.vmap(lambda m: human.to_obstacles(m, hp))(motions)
        setup = dataclasses.replace(ex.shape, moving_obstacles=True)
        batch = dataclasses.replace(ex.world, obstacles=tracks)
        axes = dataclasses.replace(
            jax.tree.map(lambda _: None, ex.world), obstacles=jax.tree.map(lambda _: 0, tracks)
        )
        rec = jax.jit(jax.vmap(simulate.rollout, in_axes=(None, axes, None, None)), static_argnums=3)(
            ex.params, batch, jax.random.key(0), setup
        )
        dist = np.minimum(np.asarray(rec.sphere_dist).min(axis=2), np.asarray(rec.capsule_dist).min(axis=2))  # (n, T)
        cm = jax.vmap(lambda r: metrics.contact_metrics(
            r, jnp.asarray(human.REGION_MASS, ex.dtype), jnp.asarray(human.REGION_ENERGY_LIMIT, ex.dtype),
            ex.t_erg, 0.02))(rec)
        any_contact = np.asarray(cm["contact_count"]) > 0
        k = int(any_contact.sum())
        moving = np.asarray(cm["contact_robot_moving"]) > 0
        over = np.asarray(cm["contact_energy_ratio_max"]) > 1.0
        rows[motion] = {
            "rollouts": n,
            "contact_rollouts": k,
            "contact_rate": k / n,
            "contact_rate_wilson95": wilson(k, n),
            "robot_moving_contact_rollouts": int(moving.sum()),
            "robot_moving_contact_rate_wilson95": wilson(int(moving.sum()), n),
            "energy_over_limit_rollouts": int(over.sum()),
            "energy_over_limit_rate_wilson95": wilson(int(over.sum()), n),
            "energy_ratio_max": float(np.asarray(cm["contact_energy_ratio_max"]).max()),
            "min_distance_mean_m": float(dist.min(axis=1).mean()),
            "contact_time_mean_s": float(np.asarray(cm["contact_time"]).mean()),
            "speed_towards_person_at_onset_max_mps": float(np.asarray(cm["contact_speed_max"]).max()),
            "nonfinite": bool(np.asarray(rec.nonfinite).any()),
        }
    return {"seed": seed, "duration_s": duration, "variants": rows}
