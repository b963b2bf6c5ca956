"""The two layers of the controller: PD+g (1 kHz) and the ERG update (100 Hz).

``pd_torque`` is eq. (9) with the controller's internal gravity model;
``update`` is the discrete ERG step of errata 17,
``q_v ← q_v + h · ρ(q_v, q_r) · Δ(q, q̇, q_v)``, once per ERG period T_erg,
with the integration step h = ``Params.update_dt`` (see its docstring).
"""

from __future__ import annotations

import dataclasses

import jax

from erg_jax.law import dsm, dynamics, navigation
from erg_jax.law.params import Obstacles, Params, LawStructure

__all__ = ["pd_torque", "update", "ErgStep"]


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
    """One trajectory-based ERG step for one arm (``velocities``: see :func:`dsm.predict`)."""
    nf = navigation.field(params, structure, q_v, q_r, obstacles)
    m = dsm.margin(params, structure, q, qd, q_v, obstacles, velocities)
    q_v_new = q_v + params.update_dt * nf.rho * m.delta
    return ErgStep(q_v=q_v_new, nf=nf, margin=m)
