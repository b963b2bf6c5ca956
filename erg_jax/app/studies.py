"""Small comparative studies that answer one question each with seeded data.

Rates carry exact Clopper–Pearson 95 % intervals and n (:mod:`erg_jax.batch.stats`).

``obstacle_motion``: does predicting each obstacle's motion from its tracked
velocity (erg.obstacle_motion = "velocity") give fewer or softer contacts
than holding obstacles still over the horizon (the paper), on the same
seeded fast intrusions?
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["obstacle_motion"]


def obstacle_motion(n: int = 32, seed: int = 0, duration: float = 5.0) -> dict:
    """Run the same ``n`` seeded intrusions under both DSM variants; return the table."""
    from erg_jax import config as config_lib
    from erg_jax.batch import stats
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
            "contact": stats.rate(k, n),
            "robot_moving_contact": stats.rate_of(moving),
            "energy_over_limit": stats.rate_of(over),
            "energy_ratio_max": float(np.asarray(cm["contact_energy_ratio_max"]).max()),
            "min_distance_mean_m": float(dist.min(axis=1).mean()),
            "contact_time_mean_s": float(np.asarray(cm["contact_time"]).mean()),
            "speed_towards_person_at_onset_max_mps": float(np.asarray(cm["contact_speed_max"]).max()),
            "nonfinite": bool(np.asarray(rec.nonfinite).any()),
        }
    return {"seed": seed, "duration_s": duration, "variants": rows}
