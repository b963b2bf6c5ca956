"""The prediction in the array form, margins after the scan (``prediction_form = "window"``):
the scan integrates the closed loop and keeps its samples, and the margins of all of them
are computed in one vectorised pass (:func:`erg_jax.law.predict.margins.window_margins`),
leaving only the integration sequential.

The default for one arm (:data:`erg_jax.law.params.ONE_ARM_PREDICTION`: the single-instance
controller): there the vectorised pass is ~1.5x faster than margins in the scan on a 2-core
CPU (docs/speed.md); under the evaluator's ``vmap`` the stored window costs more than it saves.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from erg_jax.law import dynamics
from erg_jax.law.params import LawStructure, Obstacles, Params
from erg_jax.law.predict.array import closed_loop
from erg_jax.law.predict.margins import Window, terminal_energy, window_margins

__all__ = ["predict"]


def predict(params: Params, structure: LawStructure, q, qd, q_v, obstacles: Obstacles, velocities=None):
    """:func:`erg_jax.law.predict.predict` in this form."""
    dt = params.dt_pred

    def body(carry, _):
        q_h, qd_h = carry
        tau, qdd, _, kin = closed_loop(params, q_h, qd_h, q_v, structure.solver)
        qd_n = qd_h + dt * qdd
        return (q_h + dt * qd_n, qd_n), (q_h, qd_h, tau, kin, qdd)

    (q_e, qd_e), (qs, qds, taus, kins, qdds) = jax.lax.scan(body, (q, qd), None, length=structure.n_pred,
                                                            unroll=structure.unroll)
    # the last sample t' = t + T
    mass, _, grav, kin = dynamics.dynamics_terms(params.model, q_e, qd_e)
    tau_e = params.kp * (q_v - q_e) - params.kd * qd_e + grav
    cat = lambda a, b: jnp.concatenate([a, b[None]], axis=0)  # noqa: E731
    qs, qds, kins = cat(qs, q_e), cat(qds, qd_e), jax.tree.map(cat, kins, kin)
    if structure.has("ee_speed"):
        twist = jax.vmap(lambda q_h, qd_h, k: dynamics.ee_jacobian(params.model, q_h, k) @ qd_h)(qs, qds, kins)
    else:
        twist = jnp.zeros((structure.n_pred + 1, 6), q.dtype)
    window = Window(q=qs, qd=qds, tau=cat(taus, tau_e), qdd=cat(qdds, jnp.zeros_like(qd_e)), points=kins.points,
                    twist=twist)
    worst = window_margins(params, structure, window, obstacles, velocities)
    return worst, terminal_energy(params, q_v, q_e, qd_e, mass, structure.tilted), (q_e, qd_e)
