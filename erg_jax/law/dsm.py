"""Trajectory-based dynamic safety margin Δ(q, q̇, q_v) (Sec. 4.2.2, eqs. 31–43).

With the corrections of errata 1–7: the prediction starts at (q, q̇); the
closed loop is integrated with symplectic Euler (velocity first, position
with the new velocity), as MuJoCo's Euler integrator; the terminal energy is
the Lyapunov function (11) at the last sample. The prediction and the margins
it reads are :mod:`erg_jax.law.predict` (in the form ``LawStructure.prediction_form``
names); here they become Δ's κ-scaled terms and Δ. Obstacles are static over the
horizon (the paper's assumption) unless ``LawStructure.obstacle_motion`` is "velocity".
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from erg_jax.law import certificate, dynamics
from erg_jax.law.params import DSM_TERMS, LawStructure, Obstacles, Params
from erg_jax.law.predict import predict
from erg_jax.law.predict.array import closed_loop
from erg_jax.law.predict.margins import Window, terminal_energy, window_margins
from erg_jax.law.predict.scalar import min_of

__all__ = ["Margin", "margin", "window_margin", "predicted_trajectory", "terminal_level"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Margin:
    """Result of one DSM evaluation.

    delta: Δ = max(min(Δ_T, Δ_V), 0) (eq. 43), what scales the update.
    raw: min(Δ_T, Δ_V) before clipping; negative = a predicted violation.
    terms: (8,) κ-scaled terms in the order of :data:`DSM_TERMS`; +inf for a
      term that is switched off or has nothing to act on.
    energy: J, V at the end of the horizon.
    level: J, the terminal level V is held to: E_term (paper) or Γ(q_v) (certified);
      +inf without the energy term.
    """

    delta: jax.Array
    raw: jax.Array
    terms: jax.Array
    energy: jax.Array
    level: jax.Array


def terminal_level(params: Params, structure: LawStructure, q_v, obstacles: Obstacles) -> jax.Array:
    """The energy the terminal term allows: E_term (paper, eq. 41) or Γ(q_v)
    (``structure.terminal`` "certified" or "certified_all", :mod:`erg_jax.law.certificate`)."""
    if structure.terminal != "paper":
        return certificate.level(params, structure, q_v, obstacles)
    return params.e_term


def predicted_trajectory(params: Params, n_pred: int, q, qd, q_v, solver: str = "auto"):
    """The predicted samples k = 0..n_pred: (q̂ (n+1, 7), q̂̇ (n+1, 7), τ̂ (n+1, 7)).

    The same integrator as :func:`erg_jax.law.predict.predict` (``solver``: ``LawStructure.solver``),
    kept for inspection and tests.
    """
    dt = params.dt_pred

    def body(carry, _):
        q_h, qd_h = carry
        tau, qdd, _, _ = closed_loop(params, q_h, qd_h, q_v, solver)
        qd_n = qd_h + dt * qdd
        return (q_h + dt * qd_n, qd_n), (q_h, qd_h, tau)

    (q_e, qd_e), (qs, qds, taus) = jax.lax.scan(body, (q, qd), None, length=n_pred)
    tau_e, _, _, _ = closed_loop(params, q_e, qd_e, q_v, solver)
    cat = lambda a, b: jnp.concatenate([a, b[None]], axis=0)  # noqa: E731
    return cat(qs, q_e), cat(qds, qd_e), cat(taus, tau_e)


def margin(params: Params, structure: LawStructure, q, qd, q_v, obstacles: Obstacles, velocities=None) -> Margin:
    """Δ(q, q̇, q_v) for one arm (eqs. 31–43 with errata 1–7), from the prediction in
    ``structure.prediction_form`` (:func:`erg_jax.law.predict.predict`, ``velocities`` there)."""
    worst, energy, _ = predict(params, structure, q, qd, q_v, obstacles, velocities)
    return _margin(params, structure, q_v, obstacles, worst, energy)


def window_margin(params: Params, structure: LawStructure, q_v, window: Window, obstacles: Obstacles,
                  velocities=None) -> Margin:
    """Δ from a prediction made elsewhere (its samples ``window``, :class:`Window`): the same
    margins, terminal energy and scaling as :func:`margin`."""
    worst = window_margins(params, structure, window, obstacles, velocities)
    q_e, qd_e = window.q[-1], window.qd[-1]
    energy = terminal_energy(params, q_v, q_e, qd_e, dynamics.mass_matrix(params.model, q_e), structure.tilted)
    return _margin(params, structure, q_v, obstacles, worst, energy)


def _margin(params, structure, q_v, obstacles, worst, energy) -> Margin:
    kappas = jnp.stack(
        [
            params.kappa_tau,
            params.kappa_q,
            params.kappa_qd,
            params.kappa_x,
            params.kappa_w,
            params.kappa_s,
            params.kappa_c,
        ]
    )
    inf = jnp.asarray(jnp.inf, q_v.dtype)
    # κ·(+inf) stays +inf for terms that are off; the inner where keeps +inf out of the product,
    # whose derivative in κ (the worst margin) would otherwise be 0·inf = NaN for a tuned κ
    off = jnp.isinf(worst) & (worst > 0)
    scaled = jnp.where(off, inf, kappas * jnp.where(off, 0.0, worst))
    cap = terminal_level(params, structure, q_v, obstacles) if structure.has("energy") else inf
    if structure.has("energy") and structure.terminal != "paper":
        # κ_E E_term (1 − V/Γ): zero at the same V as κ_E (Γ − V), as steep as the paper's term at Γ = E_term
        e_term = params.kappa_e * params.e_term * (1.0 - energy / jnp.maximum(cap, 1e-12))
    else:
        e_term = params.kappa_e * (cap - energy) if structure.has("energy") else inf
    terms = jnp.concatenate([scaled, jnp.reshape(e_term, (1,))])
    raw = min_of(terms)
    assert len(DSM_TERMS) == terms.shape[0]
    return Margin(delta=jnp.maximum(raw, 0.0), raw=raw, terms=terms, energy=energy, level=jnp.asarray(cap, q_v.dtype))
