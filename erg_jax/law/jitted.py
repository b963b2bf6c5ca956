"""The law's pure helpers, traced once.

A rollout's trace calls a few pure helpers many times (:func:`erg_jax.law.dynamics.kinematics`
eight times, the segment distances for every link and obstacle, ...). :func:`once` jits them, so
each is traced once per input shapes and its jaxpr reused wherever it is called again inside a
trace, and an eager call is one program rather than many small ones; XLA inlines the calls, and
the rollouts come out the same bits (tested by the suite's bit-for-bit comparisons). The helpers:
``dynamics.kinematics``, ``dynamics._body_terms``, ``dynamics._velocity_product``,
``geometry.closest_segment_segment``, ``dsm.obstacle_distances``, ``navigation.damped_pinv_apply``;
none reads a trace-time setting (``dynamics.use_solver``'s solver is read by the functions around them).

``ERG_JAX_INLINE_HELPERS=1`` in the environment when the package is imported leaves them plain
functions: the layout before, for ``erg-jax bench --workload compile``'s side-by-side rows.
"""

from __future__ import annotations

import os

import jax

__all__ = ["INLINE", "once"]

#: the helpers left plain (read once, at import)
INLINE = os.environ.get("ERG_JAX_INLINE_HELPERS", "") not in ("", "0")


def once(fn):
    """``jax.jit(fn)``, or ``fn`` itself where :data:`INLINE`."""
    return fn if INLINE else jax.jit(fn)
