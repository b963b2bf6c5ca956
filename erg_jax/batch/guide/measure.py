"""The measurements ``erg-jax guide``'s steps share, each defined once here.

- :func:`guide_metrics`: q_v's chattering near q_r and near obstacles, and its convergence
  time, per rollout (the ``extra`` reductions of every guide evaluate call; steps 3 and 4).
- :func:`pd_responses`: step responses of the PD+g loop alone, no ERG (step 1).
- :func:`flange_stiffness`: the stiffness a person meets at the flange for given K_P (step 1).
- :func:`update_latency`: the single-instance controller's update time on this machine (step 2).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["guide_metrics", "pd_responses", "flange_stiffness", "update_latency", "SETTLING_BAND", "NEAR_REFERENCE",
           "NEAR_OBSTACLE", "CONVERGED", "CHATTER_EPS"]

#: settling band of the step responses (fraction of the step)
SETTLING_BAND = 0.05
#: rad: "near q_r" (‖q_r − q_v‖ below this) for the attraction field's chattering
NEAR_REFERENCE = 0.1
#: m: "near an obstacle" (robot–person surface distance below this) for the repulsion field's chattering
NEAR_OBSTACLE = 0.3
#: rad: q_v has converged to q_r when within this
CONVERGED = 1e-3
#: rad/s: ε of the high-frequency share (a q_v at rest is not chattering)
CHATTER_EPS = 1e-3


def guide_metrics(rec, world) -> dict:
    """The guide's reductions of one rollout, beside :func:`erg_jax.sim.metrics.summarize`
    (the ``extra`` of :func:`erg_jax.batch.evaluate.evaluate`):

    qv_chatter_reference / qv_chatter_obstacle: 1, the high-frequency share of q̇_v,
    ‖Δq̇_v‖_rms / (2 ‖q̇_v‖_rms + ε), over the updates near q_r (‖q_r − q_v‖ <
    :data:`NEAR_REFERENCE`) / near an obstacle (surface distance < :data:`NEAR_OBSTACLE`);
    0 where there is no such update. qv_converge_time: s, the longest over the reference
    steps of the time after which ‖q_r − q_v‖ stays below :data:`CONVERGED` (NaN if one
    never does)."""
    import jax.numpy as jnp

    from erg_jax.sim import metrics

    t_erg = rec.t[1] - rec.t[0]
    qdv = jnp.diff(rec.q_v, axis=0) / t_erg  # (T-1, 7)
    hf = jnp.diff(qdv, axis=0)  # (T-2, 7): a first-difference high-pass of q̇_v
    mid = qdv[1:]
    gap = jnp.linalg.norm(rec.q_r - rec.q_v, axis=-1)[1:-1]
    dist = jnp.concatenate([rec.sphere_dist, rec.capsule_dist, jnp.full(rec.t.shape + (1,), jnp.inf, rec.t.dtype)],
                           axis=-1).min(axis=-1)[1:-1]

    def share(mask):
        w = mask.astype(hf.dtype)
        n = jnp.maximum(jnp.sum(w), 1.0)
        hf_rms = jnp.sqrt(jnp.sum(w * jnp.sum(hf**2, axis=-1)) / n)
        v_rms = jnp.sqrt(jnp.sum(w * jnp.sum(mid**2, axis=-1)) / n)
        return hf_rms / (2.0 * v_rms + CHATTER_EPS)

    ttc = metrics.time_to_target(dataclasses.replace(rec, q=rec.q_v), world.ref_start, CONVERGED, t_erg)
    return {"qv_chatter_reference": share(gap < NEAR_REFERENCE), "qv_chatter_obstacle": share(dist < NEAR_OBSTACLE),
            "qv_converge_time": jnp.where(jnp.any(jnp.isnan(ttc)), jnp.nan, jnp.max(ttc))}


def pd_responses(plant, params, q0, kp, kd, step: float, n_steps: int):
    """Step responses of the PD+g loop alone (no ERG, no constraint): for every candidate
    c and joint j, the plant from rest at q0 driven by K_P,c (q0 + step·e_j − q) − K_D,c q̇ +
    g(q) (the controller's g), saturated by the plant's actuators, for ``n_steps`` plant steps.

    kp, kd: (C, 7). Returns (overshoot (C, 7) fraction of the step, settling (C, 7) s
    (NaN: outside the band at the end), finite (C,) bool)."""
    import jax.numpy as jnp

    key = (id(plant), int(n_steps), float(step))
    hit = _PD_FNS.get(key)
    if hit is None or hit[0] is not plant:
        hit = _PD_FNS[key] = (plant, _pd_fn(plant, float(step), int(n_steps)))
    over, settle, fin = hit[1](params, q0, jnp.asarray(kp, q0.dtype), jnp.asarray(kd, q0.dtype))
    return np.asarray(over), np.asarray(settle), np.asarray(fin).all(axis=1)


_PD_FNS: dict = {}  # (id(plant), n_steps, step) → (plant, jitted responses): compiled once per plant


def _pd_fn(plant, step: float, n_steps: int):
    import jax
    import jax.numpy as jnp

    from erg_jax.batch import evaluate
    from erg_jax.law import governor

    dt = plant.dt

    def one(params, q0, kp_c, kd_c, j):
        n = q0.shape[0]
        p = evaluate.set_params(params, {"kp": kp_c, "kd": kd_c})
        target = q0 + step * jax.nn.one_hot(j, n, dtype=q0.dtype)

        def body(st, _):
            tau = governor.pd_torque(p, st.q, st.qd, target)
            st2 = plant.step(st, tau)[0]
            return st2, st2.q[j]

        _, qj = jax.lax.scan(body, plant.init(q0), None, length=n_steps)
        err = (qj - target[j]) / step  # fraction of the step, > 0 past the target
        over = jnp.maximum(jnp.max(err), 0.0)
        idx = jnp.arange(n_steps)
        last_out = jnp.max(jnp.where(jnp.abs(err) > SETTLING_BAND, idx, -1))
        settle = jnp.where(last_out < n_steps - 1, (last_out + 1) * dt, jnp.nan)
        return over, settle, jnp.all(jnp.isfinite(qj))

    def all_(params, q0, kp, kd):
        per_joint = jax.vmap(one, in_axes=(None, None, None, None, 0))
        return jax.vmap(per_joint, in_axes=(None, None, 0, 0, None))(params, q0, kp, kd, jnp.arange(q0.shape[0]))

    return jax.jit(all_)


def flange_stiffness(model, q0, kp) -> np.ndarray:
    """(C,) N/m: the largest eigenvalue of the flange's translational stiffness
    (J_v K_P⁻¹ J_vᵀ)⁻¹ at q0 for each row of kp (C, 7): what a person pushing the flange
    meets in its stiffest direction."""
    from erg_jax.law import dynamics

    jv = np.asarray(dynamics.ee_jacobian(model, q0))[:3]
    out = []
    for k in np.asarray(kp, np.float64):
        compliance = jv @ np.diag(1.0 / k) @ jv.T
        out.append(float(np.max(np.linalg.eigvalsh(np.linalg.inv(compliance)))))
    return np.asarray(out)


def update_latency(settings, q0, q_r, obstacles, repeats: int) -> dict:
    """``Controller.update`` on one arm, as a robot loop calls it (numpy in, numpy out):
    p50, p99 and max over ``repeats`` calls after 20 warm-up calls, in s."""
    from erg_jax.deploy import timing
    from erg_jax.deploy.controller import Controller

    timed = timing.controller_latency(Controller(settings), q0, q_r, obstacles, repeats, warmup=20)
    t = timed["update_s"]
    return {"p50": float(np.percentile(t, 50)), "p99": float(np.percentile(t, 99)), "max": float(t.max()),
            "n": int(t.size), "compile_s": timed["compile_s"]}
