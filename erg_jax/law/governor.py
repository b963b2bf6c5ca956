"""The two layers of the controller: PD+g (1 kHz) and the ERG update (100 Hz).

``pd_torque`` is eq. (9) with the controller's internal gravity model;
``update`` is the discrete ERG step of errata 17,
``q_v ← q_v + h · ρ(q_v, q_r) · Δ(q, q̇, q_v)``, once per ERG period T_erg,
with the integration step h = ``Params.update_dt`` (see its docstring).

The continuous-time argument (Δ ≥ 0 along the way keeps the state admissible)
does not survive a step that is too long: the torque margin moves with q_v at
gain K_P, so a step with h·κ^τ·K_P,i·|ρ_i| > 1 can carry Δ below zero (errata
17). With ``structure.step_check`` the step is accepted only where the raw
margin at the new q_v stays ≥ 0 — tried at the full step and at half of it
(one batched prediction of both), else q_v is held: holding is safe, since the
current q_v's own prediction was accepted when it was applied.

A step that is not finite (a prediction that diverged, e.g. sampled too coarsely for the
closed loop's fastest pole) holds q_v (:func:`finite_step`): a NaN must never reach the
applied reference and through it the torque; the rollout's record still flags the update
(``nonfinite``: Δ is not finite).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from erg_jax.law import dsm, dynamics, navigation
from erg_jax.law.params import Obstacles, Params, LawStructure

__all__ = ["pd_torque", "update", "accepted_fraction", "finite_step", "ErgStep", "STEP_FRACTIONS"]

#: The fractions of the step the step check tries, largest first.
STEP_FRACTIONS = (1.0, 0.5)


def pd_torque(params: Params, q: jax.Array, qd: jax.Array, q_v: jax.Array) -> jax.Array:
    """(7,) N·m: τ = K_P (q_v − q) − K_D q̇ + g(q), before actuator saturation."""
    return params.kp * (q_v - q) - params.kd * qd + dynamics.gravity(params.model, q)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ErgStep:
    """One ERG update: the new applied reference and why it moved as it did."""

    q_v: jax.Array
    nf: navigation.NavigationField
    margin: dsm.Margin
    step: jax.Array  # the fraction of h·ρ·Δ taken: 1, 0.5 or 0 (step check), else 1


def update(
    params: Params,
    structure: LawStructure,
    q: jax.Array,
    qd: jax.Array,
    q_v: jax.Array,
    q_r: jax.Array,
    obstacles: Obstacles,
    velocities: Obstacles | None = None,
) -> ErgStep:
    """One trajectory-based ERG step for one arm (``velocities``: see :func:`erg_jax.law.predict.predict`)."""
    nf = navigation.field(params, structure, q_v, q_r, obstacles)
    m = dsm.margin(params, structure, q, qd, q_v, obstacles, velocities)
    step = finite_step(params.update_dt * nf.rho * m.delta)
    if not structure.step_check:
        return ErgStep(q_v=q_v + step, nf=nf, margin=m, step=jnp.ones((), q.dtype))
    fractions = jnp.asarray(STEP_FRACTIONS, q.dtype)
    raw = jax.vmap(lambda a: dsm.margin(params, structure, q, qd, q_v + a * step, obstacles, velocities).raw)(fractions)
    taken = accepted_fraction(raw)
    return ErgStep(q_v=q_v + taken * step, nf=nf, margin=m, step=taken)


def finite_step(step: jax.Array) -> jax.Array:
    """``step`` where every entry is finite, else zeros: hold q_v rather than apply a NaN."""
    return jnp.where(jnp.all(jnp.isfinite(step)), step, jnp.zeros_like(step))


def accepted_fraction(raw: jax.Array) -> jax.Array:
    """The step check's choice: the largest of :data:`STEP_FRACTIONS` whose raw margin
    (``raw``, one per fraction, in that order) is ≥ 0, else 0 (hold q_v)."""
    fractions = jnp.asarray(STEP_FRACTIONS, raw.dtype)
    ok = raw >= 0.0
    return jnp.where(jnp.any(ok), fractions[jnp.argmax(ok)], 0.0)
