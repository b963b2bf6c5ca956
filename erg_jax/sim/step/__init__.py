"""The rollout's 1 kHz plant step, one module per computational form (the same values), chosen
by one static value, ``RolloutShape.physics_form`` (:data:`FORMS`; the config's
``plant.physics_form``), and dispatched once, by :func:`step`. Every form has :func:`step`'s
signature and returns. Imports the law and the simulation's lower modules.

  ``array``        the plant's own step and what the metrics judge, small matrix operations
  ``elementwise``  the same in element-wise scalar form, one arm per lane (the JAX plant only)
  ``kernel``       the element-wise step as one Pallas kernel per step (the JAX plant only)
"""

from __future__ import annotations

from erg_jax.sim.step import array, elementwise, kernel

__all__ = ["FORMS", "step"]

#: the forms of the plant step (``RolloutShape.physics_form``, ``plant.physics_form``) → their step:
#: "array" (small matrix operations; any plant, the default), "elementwise" (every quantity a
#: scalar, for accelerators) and "kernel" (that as one Pallas kernel: Triton on a GPU, Pallas'
#: slow interpret mode elsewhere; no derivatives through it)
_STEPS = {"array": array.step, "elementwise": elementwise.step, "kernel": kernel.step}
#: the allowed values of ``RolloutShape.physics_form``
FORMS = tuple(_STEPS)


def step(form: str, plant, params, structure, state, q_v, tau_prev, lagged, truth):
    """One 1 kHz plant step in ``form`` (one of :data:`FORMS`) and what the metrics judge of it.

    plant: :mod:`erg_jax.sim.plant`'s (the element-wise forms: the JAX plant only); params: the
    controller's Params (its PD gains and gravity model); structure: its LawStructure (the
    solver, the kernel's block); state: the plant's PlantState; q_v: (7,) the applied reference;
    tau_prev: (7,) last step's command; lagged: bool, whether the plant applies tau_prev
    (``World.control_latency``); truth: the true Obstacles now.

    Returns (the next PlantState, tau_cmd (7,) the PD+g command, tau_in (7,) what reaches the
    joints, tau_applied (7,) after saturation, twist (6,) the flange's (ṗ, ω), wall (Nw,) the
    walls' signed distances, dist (K,), speed (K,), mass (K,): per sphere then capsule the
    signed distance, the speed of the closest robot point towards it and the effective mass
    there), all of the true robot (``plant.link_radii``, its model).
    """
    return _STEPS[form](plant, params, structure, state, q_v, tau_prev, lagged, truth)
