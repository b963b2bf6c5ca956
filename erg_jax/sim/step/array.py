"""The rollout's 1 kHz plant step in the array form (``physics_form = "array"``): the plant's own
step (the JAX plant or MJX) and what the metrics judge there, in small matrix operations.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from erg_jax.law import dynamics, geometry, governor
from erg_jax.law.navigation import link_point_jacobian
from erg_jax.law.params import Obstacles
from erg_jax.law.predict.margins import obstacle_distances

__all__ = ["step", "contact_kinematics"]


def step(plant, params, structure, state, q_v, tau_prev, lagged, truth):
    """:func:`erg_jax.sim.step.step` in this form (any plant; ``structure.solver`` for the JAX
    plant's and the effective mass's 7×7 solves)."""
    tau_cmd = governor.pd_torque(params, state.q, state.qd, q_v)
    tau_in = jnp.where(lagged, tau_prev, tau_cmd)  # what reaches the joints this step
    st_next, tau_app, kin = plant.step(state, tau_in, truth, structure.solver)
    wall = obstacle_distances(plant.link_radii, kin.points, truth)[0]
    dist, speed, mass = contact_kinematics(plant.arm, plant.link_radii, state.q, state.qd, kin, truth, structure.solver)
    twist = dynamics.ee_jacobian(plant.arm, state.q, kin) @ state.qd
    return st_next, tau_cmd, tau_in, tau_app, twist, wall, dist, speed, mass


def contact_kinematics(arm: dynamics.ArmModel, link_radii, q, qd, kin, obstacles: Obstacles, solver: str = "auto"):
    """Per sphere then capsule (K,): the signed surface distance (m, link capsules of
    ``link_radii``), the robot's speed towards it (m/s, > 0 approaching) at its
    closest robot point, and the robot's effective mass there (kg; M⁻¹ by
    ``dynamics.spd_solve`` with ``solver``)."""
    pts = kin.points
    jacs = dynamics.point_jacobians(arm, q, kin)
    mass = dynamics.mass_matrix(arm, q)

    def at(link_lam_p_t):
        i, lam, p, t = link_lam_p_t
        jac = link_point_jacobian(jacs, i, lam)
        u = t - p
        u = u / jnp.maximum(geometry.safe_norm(u), 1e-9)
        w = jac.T @ u
        m_r = 1.0 / jnp.maximum(w @ dynamics.spd_solve(mass, w, solver), 1e-12)
        return u @ (jac @ qd), m_r

    def sphere(center, radius):
        lam, p = jax.vmap(lambda a, b: geometry.closest_on_segment(center, a, b))(pts[:-1], pts[1:])
        d = geometry.safe_norm(p - center[None]) - link_radii
        i = jnp.argmin(d)
        return (d[i] - radius,) + at((i, lam[i], p[i], center))

    def capsule(start, end, radius):
        lam, _, p, t = jax.vmap(lambda a, b: geometry.closest_segment_segment(a, b, start, end))(pts[:-1], pts[1:])
        d = geometry.safe_norm(p - t) - link_radii
        i = jnp.argmin(d)
        return (d[i] - radius,) + at((i, lam[i], p[i], t[i]))

    ds, vs, ms = jax.vmap(sphere)(obstacles.sphere_center, obstacles.sphere_radius)
    dc, vc, mc = jax.vmap(capsule)(obstacles.capsule_start, obstacles.capsule_end, obstacles.capsule_radius)
    return jnp.concatenate([ds, dc]), jnp.concatenate([vs, vc]), jnp.concatenate([ms, mc])
