"""The rollout's 1 kHz plant step as one Pallas kernel per step (``physics_form = "kernel"``).

:func:`erg_jax.sim.step.elementwise.step_lists`, the element-wise step itself, run by
:func:`erg_jax.law.predict.kernel.lanes` over whatever batch the caller vmaps it over (one arm
per lane, ``LawStructure.kernel_block`` arms per program at most; Triton on a GPU, interpret
mode elsewhere). The plant's and the controller's parameters are packed apart from the state,
so that their packing can be hoisted out of the rollout's loops. Forward only: no derivatives
through it (``erg-jax tune``'s refinement differentiates the element-wise form instead).
"""

from __future__ import annotations

import itertools
import types

import jax.numpy as jnp

from erg_jax.law import robot
from erg_jax.law.predict.kernel import lanes
from erg_jax.sim.plant import PlantState
from erg_jax.sim.step.elementwise import step_lists

__all__ = ["step"]

_N = robot.N_JOINTS


def _kernel_body(static, read, block, dtype):
    """:func:`step_lists` of a block of arms inside the kernel: its outputs as one list."""
    inv, var = read[0](), read[1]()
    params = types.SimpleNamespace(**inv["params"])
    out = step_lists(inv["plant"], params, var["q"], var["qd"], var["q_v"], var["tau_prev"], var["lagged"] > 0.5,
                     var["truth"], dtype)
    return [x for group in out for x in group]


def step(plant, params, structure, state, q_v, tau_prev, lagged, truth):
    """:func:`erg_jax.sim.step.step` in this form (the JAX plant only)."""
    q, qd = state.q, state.qd
    dtype = q.dtype
    invariant = {"plant": plant, "params": {"kp": params.kp, "kd": params.kd, "model": params.model}}
    varying = {"q": q, "qd": qd, "q_v": q_v, "tau_prev": tau_prev, "lagged": jnp.asarray(lagged, dtype), "truth": truth}
    n_wall, n_k = truth.wall_offset.shape[0], truth.sphere_radius.shape[0] + truth.capsule_radius.shape[0]
    sizes = [_N] * 5 + [6, n_wall, n_k, n_k, n_k]
    out = lanes(_kernel_body, None, sum(sizes), "erg_plant_step", invariant, varying, dtype, structure.kernel_block)
    ends = list(itertools.accumulate(sizes))
    q_n, qd_n, *rest = (out[e - n:e] for e, n in zip(ends, sizes))
    return (PlantState(q=q_n, qd=qd_n), *rest)
