"""The person sampler as it was before its unit cube (erg_jax 2026-12-21, ``human.sample``):
the reference the cube map is tested against (tests/sim/test_human.py). Draws from nine subkeys;
the motion's geometry is the module's own (its helpers are unchanged)."""

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.sim.human import Body, HumanParams, Motion, _arm_duration, _assemble, _duration_for_cap, _phase, _rest


def sample_before_the_cube(key: jax.Array, hp: HumanParams, n_steps: int, dt: float, body: Body = Body()) -> Motion:
    """One random motion, ``n_steps`` samples ``dt`` apart. With ``body.hand`` the
    hand sphere is held to the arm's speed cap too."""
    dtype = hp.shoulder_center.dtype
    k = jax.random.split(key, 9)
    u = lambda kk, shape=(): jax.random.uniform(kk, shape, dtype)  # noqa: E731
    horizon = n_steps * dt
    t = jnp.arange(n_steps, dtype=dtype) * dt

    shoulder = hp.shoulder_center + hp.shoulder_half * (2.0 * u(k[0], (3,)) - 1.0)
    rest = _rest(shoulder)
    family = jax.random.categorical(k[1], jnp.log(hp.weights))

    reach_target = hp.target_center + hp.target_half * (2.0 * u(k[2], (3,)) - 1.0)
    idx = jax.random.randint(k[3], (), 0, hp.robot_points.shape[0] - 1)
    lam = u(k[4])
    aim = (1.0 - lam) * hp.robot_points[idx] + lam * hp.robot_points[idx + 1]
    aim = aim + 0.1 * (aim - rest) / jnp.maximum(jnp.linalg.norm(aim - rest), 1e-9)  # go through it
    target = jnp.where(family == 1, aim, reach_target)
    peak = hp.peak_speed_min + (hp.peak_speed_max - hp.peak_speed_min) * u(k[5])
    peak = jnp.where(family == 1, jnp.maximum(peak, 1.0), peak)
    dur_arm = _arm_duration(hp, shoulder, rest, target, peak, body)

    lean_to = jnp.asarray([-0.25, 0.0, 0.0], dtype) * (0.5 + u(k[6]))  # towards the robot (−x)
    dur_head = _duration_for_cap(lambda s: s * lean_to, 1.875 * jnp.linalg.norm(lean_to) / hp.body_speed_cap,
                                 hp.body_speed_cap)

    t0 = u(k[7]) * 0.5 * horizon
    dwell = 0.2 + 1.3 * u(k[8])
    s_arm = jnp.where((family == 0) | (family == 1), _phase(t, t0, dur_arm, dwell), 0.0)
    s_head = jnp.where(family == 2, _phase(t, t0, dur_head, dwell), 0.0)

    # idle: a slow 2 cm wobble of the wrist (peak speed 2π·0.02·0.5 ≈ 0.06 m/s)
    wobble = 0.02 * jnp.stack([jnp.sin(np.pi * t + 3.0 * t0), jnp.cos(0.8 * np.pi * t), 0.0 * t], axis=-1)
    wobble = jnp.where(family == 3, 1.0, 0.0) * wobble
    wrist_target = rest[None] + s_arm[:, None] * (target - rest)[None] + wobble
    return _assemble(hp, t, shoulder, wrist_target, s_head, lean_to, family)


def draws_before_the_cube(key, hp: HumanParams, n_steps: int, dt: float) -> dict:
    """What :func:`sample_before_the_cube` drew from ``key``, as ``human.draws`` names it
    (its draws line for line)."""
    dtype = hp.shoulder_center.dtype
    k = jax.random.split(key, 9)
    u = lambda kk, shape=(): jax.random.uniform(kk, shape, dtype)  # noqa: E731
    horizon = n_steps * dt
    shoulder = hp.shoulder_center + hp.shoulder_half * (2.0 * u(k[0], (3,)) - 1.0)
    rest = _rest(shoulder)
    family = jax.random.categorical(k[1], jnp.log(hp.weights))
    reach_target = hp.target_center + hp.target_half * (2.0 * u(k[2], (3,)) - 1.0)
    idx = jax.random.randint(k[3], (), 0, hp.robot_points.shape[0] - 1)
    lam = u(k[4])
    aim = (1.0 - lam) * hp.robot_points[idx] + lam * hp.robot_points[idx + 1]
    aim = aim + 0.1 * (aim - rest) / jnp.maximum(jnp.linalg.norm(aim - rest), 1e-9)
    target = jnp.where(family == 1, aim, reach_target)
    peak = hp.peak_speed_min + (hp.peak_speed_max - hp.peak_speed_min) * u(k[5])
    peak = jnp.where(family == 1, jnp.maximum(peak, 1.0), peak)
    lean_to = jnp.asarray([-0.25, 0.0, 0.0], dtype) * (0.5 + u(k[6]))
    return {"shoulder": shoulder, "family": family, "target": target, "peak": peak, "lean": lean_to,
            "start": u(k[7]) * 0.5 * horizon, "dwell": 0.2 + 1.3 * u(k[8])}
