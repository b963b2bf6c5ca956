"""The law's pure helpers, traced once.

A rollout's trace calls a few pure helpers many times (:func:`erg_jax.law.dynamics.kinematics`
eight times, the segment distances for every link and obstacle, ...). :func:`once` jits them, so
each is traced once per input shapes and its jaxpr reused wherever it is called again inside a
trace, and an eager call is one program rather than many small ones; XLA inlines the calls, and
the rollouts come out the same bits as with the helpers left plain (measured on a CPU at both
XLA optimisation levels: results/bench/2026-12-24-cpu-compile.json). The helpers:
``dynamics.kinematics``, ``dynamics._body_terms``, ``dynamics._velocity_product``,
``geometry.closest_segment_segment``, ``predict.margins.obstacle_distances``,
``navigation.damped_pinv_apply``; none reads a setting other than its arguments.
"""

from __future__ import annotations

import jax

__all__ = ["once"]


def once(fn):
    """``jax.jit(fn)``: a pure helper traced once per input shapes (module docstring)."""
    return jax.jit(fn)
