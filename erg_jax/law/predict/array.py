"""The prediction in the array form, margins in the scan (``prediction_form = "array"``): small
matrix operations, each predicted sample's margins computed in the step that makes it.

The default for a batch (:data:`erg_jax.law.params.BATCH_PREDICTION`: the evaluator's vmapped
rollouts): under ``vmap`` the scan's carry holds only the state and the running minimum.
"""

from __future__ import annotations

from erg_jax.law import dynamics
from erg_jax.law.params import LawStructure, Obstacles, Params
from erg_jax.law.predict.margins import constraint_margins, scan_margins

__all__ = ["closed_loop", "predict"]


def closed_loop(params, q, qd, q_v, solver: str = "auto"):
    """τ̂, q̈, M and the kinematics of the PD+g closed loop at (q, q̇), internal model
    (``solver``: :data:`erg_jax.law.dynamics.SOLVERS`, for M q̈ = τ̂ − C q̇ − g)."""
    mass, coriolis, grav, kin = dynamics.dynamics_terms(params.model, q, qd)
    tau = params.kp * (q_v - q) - params.kd * qd + grav
    qdd = dynamics.spd_solve(mass, tau - coriolis - grav, solver)
    return tau, qdd, mass, kin


def predict(params: Params, structure: LawStructure, q, qd, q_v, obstacles: Obstacles, velocities=None):
    """:func:`erg_jax.law.predict.predict` in this form."""

    def step(q_h, qd_h, obs_j):
        tau, qdd, _, kin = closed_loop(params, q_h, qd_h, q_v, structure.solver)
        return tau, qdd, constraint_margins(params, structure, q_h, qd_h, tau, obs_j, kin)

    return scan_margins(params, structure, q, qd, q_v, obstacles, velocities, step)
