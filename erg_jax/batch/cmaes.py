"""CMA-ES on the unit cube for the tuner and the falsifiers: the ``cmaes`` library's ``CMA``.

``cmaes`` (Nomura and Shibata, the engine of Optuna's CmaEsSampler) implements Hansen's
update (The CMA Evolution Strategy: A Tutorial, 2016) with box bounds: a candidate outside
[0, 1]^d is sampled again (up to 100 times, then clipped), so every candidate evaluated is
one the search drew inside the cube. This module asks it for a whole population at once,
so that each generation is one batched :func:`erg_jax.batch.evaluate.evaluate` call, and
tells it a ranking (best first) rather than values: CMA-ES uses only the order of a
generation, and a ranking is what Deb's feasibility rules give (:func:`erg_jax.batch.ranking.rank`).

It replaces the project's own jit-compiled update (until 2026-12-21): the library's weights
include negative ones for the worse half (active CMA) and its defaults differ in small
ways, so a search with the same seed draws other candidates than before.
"""

from __future__ import annotations

import numpy as np

from erg_jax.errors import InputError

__all__ = ["Search", "default_population", "ENGINE"]


def _engine() -> str:
    from importlib.metadata import version

    return f"cmaes {version('cmaes')} CMA (box bounds [0, 1]^d: out-of-bounds candidates resampled, then clipped)"


#: what a results manifest records as the search engine
ENGINE = _engine()


def default_population(dim: int) -> int:
    """Hansen's default population 4 + ⌊3 ln d⌋."""
    import math

    return 4 + int(math.floor(3 * math.log(dim)))


class Search:
    """CMA-ES over [0, 1]^dim from ``mean`` with step size ``sigma`` (in cube units),
    ``population`` candidates a generation, seeded by ``seed`` (the same seed draws the
    same candidates given the same rankings)."""

    def __init__(self, dim: int, mean, sigma: float, population: int, seed: int):
        from cmaes import CMA

        if isinstance(population, bool) or not isinstance(population, int) or population < 4:
            raise InputError("population", population, "must be an integer >= 4 (the cmaes library's weights need at least 4)")
        mean = np.clip(np.asarray(mean, np.float64).reshape(dim), 0.0, 1.0)
        self.dim, self.population = int(dim), int(population)
        self._cma = CMA(mean=mean, sigma=float(sigma), bounds=np.tile([0.0, 1.0], (self.dim, 1)),
                        seed=int(seed), population_size=self.population)

    @property
    def generation(self) -> int:
        """Generations told so far."""
        return self._cma.generation

    @property
    def mean(self) -> np.ndarray:
        return np.asarray(self._cma.mean)

    def ask(self) -> np.ndarray:
        """The next generation: (population, dim) points inside the cube."""
        return np.stack([self._cma.ask() for _ in range(self.population)])

    def tell(self, x: np.ndarray, order) -> None:
        """Update from the generation ``x`` (population, dim) ranked best first by ``order``
        (indices into ``x``)."""
        order = np.asarray(order)
        if x.shape != (self.population, self.dim) or sorted(order.tolist()) != list(range(self.population)):
            raise InputError("order", order.tolist(), f"must rank all {self.population} candidates of x "
                             f"({self.population}, {self.dim}), best first")
        rank = np.empty(self.population, np.float64)
        rank[order] = np.arange(self.population)
        self._cma.tell([(x[i], float(rank[i])) for i in range(self.population)])
