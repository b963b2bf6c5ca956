"""The adversary's searches of the unit cube for a harm: random points, CMA-ES (with restarts) and
the cross-entropy method, one interface for the people falsifier and the tuner's adversary.

A search proposes a generation of points (:meth:`ask`, (λ, d)) and is told their harm scores
(:meth:`tell`; minimised, < 0 a harm; NaN and −inf, a non-finite rollout, are the worst). Each
generation is one batched evaluation. An :class:`Adversary` names a search and its settings:

- ``random``: point i from the stream (seed, i) (:func:`erg_jax.batch.cube.streams`), told nothing;
  the reference every search is measured against.
- ``cmaes``: CMA-ES (:class:`erg_jax.batch.cmaes.Search`) from the cube's centre with step
  ``sigma0`` and population λ (default Hansen's 4 + ⌊3 ln d⌋); with ``restarts`` = k the budget is
  cut into k + 1 runs of equal generations, run j ≥ 1 from a uniform mean of the stream (seed, j)
  with its own seed, so a run that settled on a harmless region is given up for a fresh one.
- ``ce``: the cross-entropy method on the bins of :mod:`erg_jax.batch.adversary.importance`: a
  product of piecewise-constant marginals mixed with a uniform share ``alpha``, each generation's
  elite (its ``rho`` share of lowest scores, or every harm once the share's level is below 0) the
  target of the next marginals (:func:`erg_jax.batch.adversary.importance.adapt`, unweighted: a
  search, not an estimate), a coordinate adapted only where its elite differs from uniform.

:data:`PEOPLE` is the adversary that the people falsifier and the tuner use by default, chosen by
measurement (``erg_jax.app.studies``' adversary study, results/studies/adversaries/): rollouts to the first
harm on a planted case and on a known-harmful setting, over seeds, against random points.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from erg_jax.batch import cmaes, cube, ranking
from erg_jax.errors import InputError

__all__ = ["Adversary", "METHODS", "PEOPLE", "SIGMA0", "NONFINITE_RANK", "hunt"]

METHODS = ("random", "cmaes", "ce")
SIGMA0 = 0.3  # CMA-ES initial step size (unit cube), from its centre
NONFINITE_RANK = -1e9  # a non-finite rollout's score for CMA-ES ranking: the most harmful
CE_POPULATION = 32  # the cross-entropy method's default points per generation


@dataclasses.dataclass(frozen=True)
class Adversary:
    """A search of the cube for a harm (the module docstring): ``method``, its ``population`` λ
    (None: CMA-ES's default, or :data:`CE_POPULATION`), CMA-ES's initial step ``sigma0`` (cube
    units) and ``restarts``, the cross-entropy method's elite share ``rho`` and uniform share
    ``alpha``. Bad values raise an InputError naming the field."""

    method: str = "cmaes"
    population: int | None = None
    sigma0: float = SIGMA0
    restarts: int = 0
    rho: float = 0.1
    alpha: float = 0.1

    def __post_init__(self):
        if self.method not in METHODS:
            raise InputError("adversary.method", self.method, f"must be one of {list(METHODS)}")
        p = self.population
        if p is not None and (isinstance(p, bool) or not isinstance(p, int) or p < 4):
            raise InputError("adversary.population", p, "must be an integer >= 4 (CMA-ES: the cmaes library's "
                                                        "weights need at least 4)")
        if not 0.0 < self.sigma0 <= 1.0:
            raise InputError("adversary.sigma0", self.sigma0, "must be in (0, 1] (a step in unit-cube units)")
        if isinstance(self.restarts, bool) or not isinstance(self.restarts, int) or self.restarts < 0:
            raise InputError("adversary.restarts", self.restarts, "must be an integer >= 0")
        if not 0.0 < self.rho < 1.0:
            raise InputError("adversary.rho", self.rho, "must be in (0, 1): the elite share of a generation")
        if not 0.0 < self.alpha < 1.0:
            raise InputError("adversary.alpha", self.alpha, "must be in (0, 1): the uniform share of the proposal")
        if self.method == "ce" and math.ceil(self.rho * (p or CE_POPULATION)) < 2:
            raise InputError("adversary.population", p, f"too small for rho = {self.rho}: the elite needs 2 points")

    def lam(self, dim: int) -> int:
        """Points per generation in a cube of ``dim`` coordinates."""
        if self.population is not None:
            return self.population
        return CE_POPULATION if self.method == "ce" else cmaes.default_population(dim)

    def search(self, dim: int, generations: int, seed: int) -> "_Search":
        """A fresh search of ``generations`` generations (restarts are spread over them)."""
        if self.method == "cmaes":
            return _Restarting(dim, self.lam(dim), self.sigma0, seed, generations, self.restarts)
        if self.method == "ce":
            return _CrossEntropy(dim, self.lam(dim), seed, self.rho, self.alpha)
        return _Random(dim, self.lam(dim), seed)

    def record(self, dim: int) -> dict:
        """What a results file says of the search."""
        out = {"method": self.method, "population": self.lam(dim)}
        if self.method == "cmaes":
            out.update(sigma0=self.sigma0, mean0=0.5, restarts=self.restarts, engine=cmaes.ENGINE)
        elif self.method == "ce":
            from erg_jax.batch.adversary import importance

            out.update(rho=self.rho, alpha=self.alpha, bins=importance.BINS, smoothing=importance.SMOOTHING)
        return out

    def label(self) -> str:
        """A short name: ``cmaes-l13-s0.3-r0``, ``ce-l32-rho0.1``, ``random``."""
        if self.method == "cmaes":
            return f"cmaes-l{self.population or 'd'}-s{self.sigma0:g}-r{self.restarts}"
        if self.method == "ce":
            return f"ce-l{self.population or CE_POPULATION}-rho{self.rho:g}"
        return "random"


#: the people adversary of the tuner's rounds: CMA-ES with Hansen's population, a wide first step and one
#: restart, the most reliable of the searches measured on the planted cases
#: (results/studies/adversaries/planted.json: 40 of 40 seeds found the harm within 512 rollouts, median 77
#: and 144, where random points' median is 231)
PEOPLE = Adversary("cmaes", sigma0=0.5, restarts=1)


class _Search:
    """ask() → (λ, d) points; tell(x, score) with their scores (minimised)."""

    def ask(self) -> np.ndarray:
        raise NotImplementedError

    def tell(self, x: np.ndarray, score: np.ndarray) -> None:
        raise NotImplementedError


class _Random(_Search):
    def __init__(self, dim: int, lam: int, seed: int):
        self.dim, self.lam, self.seed, self.next = dim, lam, seed, 0

    def ask(self) -> np.ndarray:
        x = cube.streams(self.seed, range(self.next, self.next + self.lam), self.dim)
        self.next += self.lam
        return x

    def tell(self, x, score) -> None:
        pass


class _Restarting(_Search):
    """CMA-ES runs one after the other, each ``per_run`` generations; run 0 from the centre with
    ``seed`` (the plain search's candidates), run j from a uniform mean of (seed, j)."""

    def __init__(self, dim: int, lam: int, sigma0: float, seed: int, generations: int, restarts: int):
        self.dim, self.lam, self.sigma0, self.seed = dim, lam, sigma0, seed
        self.per_run = max(1, -(-generations // (restarts + 1)))
        self.runs = restarts + 1
        self.generation, self.run = 0, 0
        self.cma = cmaes.Search(dim, np.full(dim, 0.5), sigma0, lam, seed)

    def ask(self) -> np.ndarray:
        run = min(self.generation // self.per_run, self.runs - 1)
        if run != self.run:
            self.run = run
            mean = np.random.default_rng([int(self.seed), run]).random(self.dim)
            self.cma = cmaes.Search(self.dim, mean, self.sigma0, self.lam, self.seed * 1000 + run)
        return self.cma.ask()

    def tell(self, x, score) -> None:
        s = np.asarray(score, np.float64)
        s = np.where(np.isnan(s) | (s == -np.inf), NONFINITE_RANK, s)  # +inf: never near
        self.cma.tell(x, ranking.rank(s, np.zeros(s.size)))
        self.generation += 1


class _CrossEntropy(_Search):
    """The cross-entropy method on :class:`erg_jax.batch.adversary.importance.Proposal`'s bins:
    generation g from numpy's PCG64 seeded with [seed, g]."""

    def __init__(self, dim: int, lam: int, seed: int, rho: float, alpha: float):
        from erg_jax.batch.adversary import importance

        self.lam, self.seed, self.rho, self.generation = lam, seed, rho, 0
        self.q = importance.Proposal.uniform(dim, alpha)
        self.u, self.score = np.zeros((0, dim)), np.zeros(0)

    def ask(self) -> np.ndarray:
        return self.q.sample(self.lam, np.random.default_rng([int(self.seed), self.generation]))

    def tell(self, x, score) -> None:
        from erg_jax.batch.adversary import importance

        s = np.asarray(score, np.float64)
        self.u, self.score = np.concatenate([self.u, x]), np.concatenate([self.score, s])
        self.q, _ = importance.adapt(self.q, self.u, self.score, np.ones(self.score.size), s, self.rho)
        self.generation += 1


def hunt(evaluate, dim: int, budget: int, adversary: Adversary, seed: int, *, stop_at_harm: bool = False) -> dict:
    """Search the cube with ``adversary`` for at most ``budget`` rollouts in whole generations
    (λ = the adversary's population, at most ``budget``): ``evaluate(u, i)`` → (score, harm) of
    points u (λ, d), i their indices in evaluation order (one batched call). ``stop_at_harm``: end
    after the first generation with a harm. Returns every point (``u``), its ``index``, ``score``,
    ``harm``, ``generation``, and ``first_harm_after`` (rollouts up to and including the first
    harm, in evaluation order; None without one)."""
    lam = min(adversary.lam(dim), budget)
    if lam < 4 and adversary.method == "cmaes":
        raise InputError("budget", budget, "must be at least 4 rollouts for CMA-ES")
    generations = budget // lam
    a = adversary if lam == adversary.lam(dim) else dataclasses.replace(adversary, population=lam)
    s = a.search(dim, generations, seed)
    us, scores, harms = [], [], []
    for g in range(generations):
        x = s.ask()
        score, harm = evaluate(x, g * lam + np.arange(lam))
        score, harm = np.asarray(score, np.float64), np.asarray(harm, bool)
        us.append(x), scores.append(score), harms.append(harm)
        if stop_at_harm and harm.any():
            break
        if g < generations - 1:
            s.tell(x, score)
    u = np.concatenate(us) if us else np.zeros((0, dim))
    harm = np.concatenate(harms) if harms else np.zeros(0, bool)
    hits = np.flatnonzero(harm)
    return {"u": u, "index": np.arange(u.shape[0]), "score": np.concatenate(scores) if scores else np.zeros(0),
            "harm": harm, "generation": np.repeat(np.arange(len(us)), lam),
            "first_harm_after": int(hits[0]) + 1 if hits.size else None, "population": lam,
            "adversary": a.record(dim)}
