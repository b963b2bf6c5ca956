"""Gradient refinement of a tuning result: Adam (optax) on the mean training objective,
differentiated through the rollouts, from the best feasible candidate of the search.

Every step is re-evaluated by the batched evaluator and kept only if it is feasible and
better (feasibility first, as in the search). The Pallas kernels pass no derivatives: the
gradient runs the element-wise forms of the same law and plant step (:func:`differentiable`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from erg_jax.batch import knobs

__all__ = ["smooth_objective", "differentiable", "gradient_of", "refine", "PIECEWISE_CONSTANT"]

#: objectives without an informative gradient
PIECEWISE_CONSTANT = ("time_to_target", "time_to_target_mean", "contact_count", "contact_robot_moving",
                      "first_contact_robot_moving")


def smooth_objective(pb, ex, tracks, keys, names, draws=None):
    """Mean training objective as a differentiable function of the unit-cube point, over
    the training scenarios: each with its motion (``tracks``), key and drawn model error
    (``draws``: name → (S,) values, or None), as the batched evaluator runs them."""
    import jax
    import jax.numpy as jnp

    from erg_jax.batch import evaluate
    from erg_jax.sim import metrics, rollout as simulate

    setup = ex.shape if tracks is None else dataclasses.replace(ex.shape, moving_obstacles=True)
    lo = jnp.asarray([float(pb.free[n]["min"]) for n in names])
    hi = jnp.asarray([float(pb.free[n]["max"]) for n in names])
    log = jnp.asarray([pb.free[n].get("scale") == "log" for n in names])
    bm, el = jnp.asarray(ex.body_mass, ex.dtype), jnp.asarray(ex.energy_limit, ex.dtype)
    values = {k: jnp.asarray(np.asarray(v, np.float64)) for k, v in (draws or {}).items()}
    robot_cfg = evaluate.true_robot(ex) if values else None

    def f(u):
        u = jnp.clip(u, 0.0, 1.0)
        v = jnp.where(log, jnp.exp(jnp.log(lo) + u * (jnp.log(hi) - jnp.log(lo))), lo + u * (hi - lo))
        p = evaluate.set_params(ex.params, {knobs.knob_field(n): v[j] for j, n in enumerate(names)})

        def one(s, key):
            sc = evaluate.world_of(ex, tracks, values, robot_cfg, s)
            rec = simulate.rollout(p, sc, key, setup)
            return metrics.summarize(rec, jnp.asarray(ex.ref_start), ex.config.metrics["target_tolerance"], ex.t_erg,
                                     bm, el, ex.config.metrics["moving_threshold"])[pb.objective]

        if keys is None:  # the base scenario alone
            return one(0, jax.random.key(0))
        return jnp.mean(jax.vmap(one)(jnp.arange(keys.shape[0]), keys))

    return f


def differentiable(ex):
    """The experiment with its Pallas kernels (no derivatives pass through them) replaced by
    the element-wise forms they run: the same law and plant step, the same values."""
    shape = ex.shape
    if shape.structure.prediction_form == "kernel":
        shape = dataclasses.replace(shape, structure=dataclasses.replace(shape.structure, prediction_form="elementwise"))
    if shape.physics_form == "kernel":
        shape = dataclasses.replace(shape, physics_form="elementwise")
    return dataclasses.replace(ex, shape=shape)


def gradient_of(f):
    """The compiled value and gradient of ``f`` (one program for both: a test that checks
    the gradient by finite differences evaluates the values with it too)."""
    import jax

    return jax.jit(jax.value_and_grad(f))


def refine(pb, ex, tracks, keys, names, best, evaluate_population, say, draws=None) -> dict:
    """Adam (optax) on the mean training objective from the best feasible candidate;
    every step is re-evaluated by the batched evaluator and only a feasible, better
    point replaces the best (feasibility first, as in the search)."""
    import jax.numpy as jnp
    import optax

    if pb.maximize:
        return {"skipped": f"the objective is the free parameter {pb.maximize} itself: nothing to follow"}
    if pb.objective in PIECEWISE_CONSTANT:
        return {"skipped": f"{pb.objective} is piecewise constant: no informative gradient"}
    ex = differentiable(ex)
    f = smooth_objective(pb, ex, tracks, keys, names, draws)
    grad = gradient_of(f)
    u = jnp.asarray(knobs.to_unit(pb.free, {n: np.asarray([best[n]]) for n in names})[0])
    opt = optax.adam(pb.refine_lr)
    state = opt.init(u)
    start = dict(best)
    steps = []
    current = best["objective"]
    for i in range(pb.refine_steps):
        value, g = grad(u)
        if not np.all(np.isfinite(np.asarray(g))):
            steps.append({"step": i, "gradient": "non-finite"})
            break
        upd, state = opt.update(g, state)
        u = jnp.clip(optax.apply_updates(u, upd), 0.0, 1.0)
        obj, excess = evaluate_population(np.asarray(u)[None, :], pb.generations + i)
        steps.append({"step": i, "objective_before": float(value), "gradient_norm": float(jnp.linalg.norm(g)),
                      "objective": float(obj[0]), "feasible": bool(excess[0] <= 0)})
        if excess[0] <= 0 and obj[0] < current:
            current = float(obj[0])
    helped = current < start["objective"]
    say(f"  gradient refinement: {pb.refine_steps} Adam steps, objective {start['objective']:.4f} -> "
        f"{current:.4f} ({'helped' if helped else 'did not help'})")
    return {"start_objective": start["objective"], "final_best_objective": current, "helped": helped, "steps": steps}
