"""Points of the unit cube [0, 1]^d: what every search, sweep and sampler of this layer draws.

A scenario, a static world and a parameter set are each the image of such a point under an
explicit, documented map (:func:`erg_jax.batch.knobs.from_unit` for knobs, the world layout of
:mod:`erg_jax.batch.adversary.worlds`), so random sampling, Sobol sweeps, CMA-ES and importance sampling
share one space.

- :func:`points`: ``count`` points at once, uniform (numpy's PCG64 seeded with ``seed``) or
  scrambled Sobol (``scipy.stats.qmc.Sobol(d, scramble=True, seed=seed)``).
- :func:`streams`: point i from the stream (seed, i) alone, so that it does not depend on how
  many points are drawn or how they are chunked.
"""

from __future__ import annotations

import numpy as np

from erg_jax.errors import InputError

__all__ = ["METHODS", "points", "streams"]

METHODS = ("random", "sobol")


def points(method: str, count: int, dim: int, seed: int) -> np.ndarray:
    """(count, dim) points: numpy PCG64 uniforms (``"random"``) or scrambled Sobol points."""
    if method == "random":
        return np.random.default_rng(seed).random((count, dim))
    if method != "sobol":
        raise InputError("method", method, f"must be one of {list(METHODS)}")
    from scipy.stats import qmc

    return qmc.Sobol(dim, scramble=True, seed=seed).random(count)


def streams(seed: int, indices, dim: int) -> np.ndarray:
    """(len(indices), dim) uniform points, point i from numpy's PCG64 seeded with [seed, i] alone."""
    indices = list(indices)
    if not indices:
        return np.zeros((0, dim))
    return np.stack([np.random.default_rng([int(seed), int(i)]).random(dim) for i in indices])
