"""Rare rates estimated on the unit cube: adaptive importance sampling by the cross-entropy method.

The base distribution is uniform on [0, 1]^d (every scenario is a point of its cube:
:mod:`erg_jax.batch.adversary.people`). A harm is ``score(u) < 0``; its probability p under the
base is estimated by sampling from a proposal q that puts more points where the score is
low, and weighting each by its likelihood ratio w(u) = 1 / q(u) (the base density is 1).

The proposal (a defensive mixture, Hesterberg 1995): with probability ``alpha`` a
uniform point, else a product over the coordinates of piecewise-constant densities on
``BINS`` equal bins (the adaptive grid of VEGAS, Lepage 1978):

    q(u) = alpha + (1 − alpha) ∏_i BINS · p_i[bin(u_i)],    w(u) = 1 / q(u) ≤ 1 / alpha,

exact (no normalising constant is estimated) and bounded, so no single point can dominate
the estimate. The cross-entropy method (Rubinstein 1999; for an autonomous vehicle's
accident rate, O'Kelly et al., NeurIPS 2018) adapts the bins: at stage t, n points from
q_t; the level γ_t = max(ρ-quantile of the score under the base, 0), estimated from every
point drawn so far with its weight; each coordinate's bin probabilities from the weighted
points with score ≤ γ_t (:func:`adapt`: smoothed, floored), except where a
Kolmogorov–Smirnov test cannot tell that coordinate's weighted elite from the base's
uniform: those keep their bins, so
the many coordinates a harm does not depend on stay uniform and cost the weights nothing.
Adaptation stops at the first stage whose level is 0 (the harm itself is then the elite
set) or after ``stages`` stages. Bins rather than Beta marginals: a harm that lives near a
face of the cube (u < 0.05) or in a band of it is a bin's shape, not a Beta's (on three
closed-form cases, tests/batch/adversary/test_importance.py, the bins reached a 3–11 % relative error
where Beta marginals reached 10–100 %).

The estimate pools every stage, each point with its own stage's likelihood ratio (population
Monte Carlo, Cappé, Guillin, Marin and Robert 2004): stage t's proposal is fixed before its
points are drawn, so each stage mean p̂_t = mean(w · harm) is unbiased given the stages
before it, their average weighted by the stages' sizes (fixed in advance) is unbiased, and
as martingale increments their variances add: SE² = Σ_t (n_t / N)² V_t / n_t, V_t the variance
of stage t's w · harm. V_t = E_qt[w_t² harm] − p², and E_qt[w_t² harm] = E_base[w_t harm] is
estimated from every stage's points, each with its own weight (Σ_s (n_s / N) mean(w_s w_t
harm)), p by p̂: a stage with few harms (the uniform first ones) gets its variance from the
stages that found many. (Each stage's own sample variance was used first: a uniform stage with
no harm, or one, then said its mean was exact, or far too precise, and on two of the three
closed-form cases of tests/batch/adversary/test_importance.py the 95 % interval covered the
truth 86 % of the time, 200 to 300 seeds each; with the pooled second moment, 93–96 % on all
three.) The 95 % interval is p̂ ± 1.96 SE (normal, clipped at 0). (First used: the final
stage alone. On Exp 6 with zero radii its proposal had moved to near-misses the harm does not
share: 3 harms in 256 with weights ~0.2 gave 0.22 % [0, 0.48 %] where 2,048 plain rollouts give
1.32 % [0.87, 1.91]; the uniform first stages, whose points are plain Monte Carlo, were thrown
away.) The final stage's own estimate
is reported beside it. The effective sample size of the weights (Σw)² / Σw² says how many
uniform points the run was worth, and the rollouts plain Monte Carlo would need for the same
relative error, (1 − p̂) / (p̂ · RE²), say what the proposals saved.

Why not subset simulation (Au & Beck 2001): its levels are also built from a score, but
each level is explored by Markov chains whose steps follow one another; here every stage
is one batched evaluation of independent points, which is what the evaluator and an
accelerator do best, and the weights are exact.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from erg_jax.batch import stats
from erg_jax.errors import InputError

__all__ = ["Proposal", "Stage", "adapt", "estimate", "summary", "efficiency", "ceiling", "check_inputs", "ALPHA", "RHO", "SMOOTHING", "BINS", "PRIOR", "FLOOR", "KEEP"]

#: the uniform share of the defensive mixture: every weight is at most 1 / ALPHA
ALPHA = 0.1
#: the quantile of a stage's scores that sets its level
RHO = 0.1
#: the new bin probabilities' share in the smoothed update (the rest the previous ones)
SMOOTHING = 0.7
#: bins of each coordinate's piecewise-constant density
BINS = 20
#: pseudo-count per bin of a fitted coordinate
PRIOR = 0.5
#: the least probability a bin keeps, as a fraction of the uniform's 1/BINS
FLOOR = 0.05
#: a coordinate whose elite differs from its proposal's draws with a χ² p-value above this is kept
KEEP = 0.01


@dataclasses.dataclass(frozen=True)
class Proposal:
    """q(u) = alpha + (1 − alpha) ∏_i f_i(u_i) on [0, 1]^d, each f_i piecewise constant on
    ``BINS`` equal bins: f_i = BINS · p[i, bin of u_i] (p[i] sums to 1; uniform: p = 1/BINS)."""

    p: np.ndarray  # (d, BINS) bin probabilities per coordinate
    alpha: float = ALPHA

    @staticmethod
    def uniform(dim: int, alpha: float = ALPHA) -> "Proposal":
        return Proposal(np.full((dim, BINS), 1.0 / BINS), alpha)

    @property
    def dim(self) -> int:
        return self.p.shape[0]

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, d) points: each uniform with probability alpha, else coordinate by coordinate a
        bin drawn with its probability and a uniform point inside it."""
        cdf = np.cumsum(self.p, axis=1)
        cdf[:, -1] = 1.0
        pick = rng.random((n, self.dim))
        bins = np.stack([np.searchsorted(cdf[i], pick[:, i], side="right") for i in range(self.dim)], axis=1)
        inside = (np.minimum(bins, BINS - 1) + rng.random((n, self.dim))) / BINS
        flat = rng.random((n, self.dim))
        mix = rng.random(n) < self.alpha
        return np.where(mix[:, None], flat, inside)

    def log_density(self, u: np.ndarray) -> np.ndarray:
        """(n,) log q(u)."""
        u = np.asarray(u, np.float64)
        bins = np.clip(np.floor(u * BINS).astype(int), 0, BINS - 1)
        log_f = np.sum(np.log(BINS * self.p[np.arange(self.dim)[None, :], bins]), axis=1)
        return np.logaddexp(math.log(self.alpha), math.log1p(-self.alpha) + log_f)

    def weights(self, u: np.ndarray) -> np.ndarray:
        """(n,) likelihood ratios 1 / q(u) of the uniform base (≤ 1 / alpha)."""
        return np.exp(-self.log_density(u))

    def marginal_cdf(self, i: int, x) -> np.ndarray:
        """The cumulative distribution of coordinate ``i`` of a point drawn from q, at ``x``."""
        x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
        edges = np.concatenate([[0.0], np.cumsum(self.p[i])])
        k = np.clip(np.floor(x * BINS).astype(int), 0, BINS - 1)
        hist = edges[k] + (x * BINS - k) * self.p[i][k]
        return self.alpha * x + (1.0 - self.alpha) * hist

    def record(self) -> dict:
        """The bin probabilities of the coordinates that are not uniform (the others: 1/BINS)."""
        moved = [i for i in range(self.dim) if not np.allclose(self.p[i], 1.0 / BINS)]
        return {"alpha": self.alpha, "bins": BINS, "adapted": {str(i): self.p[i].round(5).tolist() for i in moved}}


@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage: its proposal, its points, their scores, harms and weights, and its level."""

    proposal: Proposal
    u: np.ndarray
    score: np.ndarray
    harm: np.ndarray
    weight: np.ndarray
    level: float


def check_inputs(n: int, stages: int, rho: float, dim: int) -> None:
    """Raise an InputError naming --n, --stages or --rho unless they make a cross-entropy run."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise InputError("--n", n, "must be an integer >= 2 (points per stage)")
    if isinstance(stages, bool) or not isinstance(stages, int) or stages < 0:
        raise InputError("--stages", stages, "must be an integer >= 0 (adaptation stages before the final one)")
    if not 0.0 < rho < 1.0:
        raise InputError("--rho", rho, "must be in (0, 1): the quantile of a stage's scores that sets its level")
    if dim < 1:
        raise InputError("dim", dim, "must be >= 1")
    if math.ceil(rho * n) < 2:
        raise InputError("--n", n, f"too few points per stage for rho = {rho}: the elite set needs at least 2 (n >= "
                                   f"{math.ceil(2 / rho)})")


def adapt(prev: Proposal, u: np.ndarray, score: np.ndarray, weight: np.ndarray, last: np.ndarray,
          rho: float = RHO) -> tuple[Proposal, float]:
    """The next proposal and this stage's level, from every point drawn so far (``u``, ``score``,
    ``weight``: the stages pooled, each point with its likelihood ratio to the uniform base;
    ``last``: the scores of the stage just drawn).

    The level is max(0, the ρ-quantile of the last stage's scores), so it falls stage by stage
    as the proposal moves; the elite, every point so far with score ≤ level, weighted,
    estimates the base's points given a score that low, whose marginals are the
    cross-entropy method's target. Each
    coordinate's bins are fitted to the elite's weighted histogram (a pseudo-count of
    ``PRIOR`` per bin, smoothed with the previous ones by ``SMOOTHING``, floored at ``FLOOR`` /
    BINS), unless its weighted marginal is not distinguishable from uniform, the base's
    (Kolmogorov–Smirnov, the weights' effective sample size as n, p > ``KEEP``): then it keeps
    its bins, so the coordinates the harm does not depend on stay as they were. (First tried:
    the last stage's elite alone, unweighted, gated by χ² on the bins; on Exp 6, with 26
    elite points per stage of which 2 or 3 harms, it adapted 1 to 5 coordinates of 22 and its
    levels fell by 15 % a stage.)"""
    from scipy import stats

    score = np.where(np.isnan(score), -np.inf, score)
    last = np.where(np.isnan(last), -np.inf, last)
    level = max(float(np.quantile(last, rho, method="inverted_cdf")), 0.0)
    elite = score <= level
    w = weight[elite]
    ess = float(w.sum() ** 2 / np.sum(w**2))
    bins = np.clip(np.floor(u[elite] * BINS).astype(int), 0, BINS - 1)
    p = prev.p.copy()
    for i in range(prev.dim):
        x = u[elite, i]
        order = np.argsort(x)
        cdf = np.cumsum(w[order]) / w.sum()
        d = max(np.max(np.abs(cdf - x[order])), np.max(np.abs(cdf - w[order] / w.sum() - x[order])))
        if stats.kstwo.sf(d, max(int(round(ess)), 1)) > KEEP:
            continue  # the elite's marginal is the base's: nothing to learn here
        counts = np.bincount(bins[:, i], weights=w, minlength=BINS)
        fit = (counts / counts.sum() * ess + PRIOR) / (ess + PRIOR * BINS)
        new = np.maximum(SMOOTHING * fit + (1.0 - SMOOTHING) * prev.p[i], FLOOR / BINS)
        p[i] = new / new.sum()
    return Proposal(p, prev.alpha), level


def estimate(evaluate, dim: int, n: int, stages: int, seed: int, rho: float = RHO, alpha: float = ALPHA,
             done=None) -> list[Stage]:
    """The cross-entropy stages and the final one (the module docstring). ``evaluate(t, u, w)`` →
    (score (n,), harm (n,) bool) of stage t's points u (n, d), w their likelihood ratios: one
    batched call per stage.
    Stage t's points are drawn from numpy's PCG64 seeded with [seed, t]. ``done``: stage →
    (score, harm) already computed (a resumed run: its points are drawn again and must be the
    same). Returns the stages, the last the final one."""
    check_inputs(n, stages, rho, dim)
    done = done or {}
    q, out, t, last = Proposal.uniform(dim, alpha), [], 0, False
    while True:
        u = q.sample(n, np.random.default_rng([int(seed), t]))
        w = q.weights(u)
        score, harm = done[t] if t in done else evaluate(t, u, w)
        score, harm = np.asarray(score, np.float64), np.asarray(harm, bool)
        if last or t == stages:
            out.append(Stage(q, u, score, harm, w, float("nan")))
            return out
        pooled = [np.concatenate(x) for x in zip(*[(s.u, s.score, s.weight) for s in out] + [(u, score, w)])]
        nxt, level = adapt(q, *pooled, score, rho)
        out.append(Stage(q, u, score, harm, w, level))
        last = level <= 0.0  # the harm itself is the elite set: the next stage is the final one
        q, t = nxt, t + 1


def summary(stages: list[Stage], rho: float = RHO) -> dict:
    """The estimate pooled over every stage (the module docstring): p̂, its standard error, the
    95 % interval, the weights' effective sample size, the relative error and the plain Monte
    Carlo rollouts that would reach it; the final stage's own estimate; each stage's level and
    harms."""
    last = stages[-1]
    n = last.u.shape[0]
    sizes = np.asarray([s.u.shape[0] for s in stages], np.float64)
    total = int(sizes.sum())
    terms = [s.weight * s.harm for s in stages]
    means = np.asarray([t.mean() for t in terms])
    own = np.asarray([t.var(ddof=1) / t.size if t.size > 1 else np.nan for t in terms])  # each stage's own
    share = sizes / sizes.sum()
    p = float(np.sum(share * means))
    # stage t's variance E_qt[(w_t h)²] − p², its second moment E_qt[w_t² h] = E_base[w_t h] estimated from
    # every stage's points (each with its own weight) and p by the pooled estimate (the module docstring)
    second = np.asarray([np.sum([sh * np.mean(o.weight * s.proposal.weights(o.u) * o.harm)
                                 for sh, o in zip(share, stages)]) for s in stages])
    var = np.maximum(second - p * p, 0.0) / sizes
    se = float(math.sqrt(np.sum(share**2 * var)))
    w_all = np.concatenate([s.weight for s in stages])
    ess = float(w_all.sum() ** 2 / np.sum(w_all ** 2))
    hits = int(sum(int(s.harm.sum()) for s in stages))
    final_hits = int(last.harm.sum())
    rel = se / p if p > 0 else float("inf")
    mc = (1.0 - p) / (p * rel**2) if p > 0 and rel > 0 else float("inf")
    # every weight is ≤ 1/alpha, so p = E_q[w·harm] ≤ (1/alpha) P_q(harm): a conservative bound from the hits' exact one
    bound = min(1.0, stats.rate(final_hits, n)["ci95"][1] / last.proposal.alpha)
    ci = [max(0.0, p - 1.96 * se), p + 1.96 * se] if hits else [0.0, bound]
    final = float(terms[-1].mean())
    final_se = float(math.sqrt(own[-1])) if np.isfinite(own[-1]) else float("nan")
    return {
        "estimate": p, "standard_error": se, "ci95": ci,
        "interval": ("normal: estimate ± 1.96 standard errors, clipped at 0 (every stage's weighted harms; the "
                     "stages' variances added)" if hits
                     else "no harm in any stage: [0, (1/alpha) × the Clopper–Pearson upper bound of 0 of n "
                          "under the final proposal], every weight being ≤ 1/alpha"),
        "upper95_bound": bound,
        "upper95_rule": "(1/alpha) × the Clopper–Pearson 95 % upper limit of the final stage's harms under its proposal "
                        "(valid whatever the proposal; conservative)",
        "relative_error": rel, "ess": ess, "ess_rule": "(Σ w)² / Σ w² over every stage's points",
        "harms": hits, "harms_in_final_stage": final_hits, "n_final": n, "rollouts": total,
        "final_stage": {"estimate": final, "standard_error": final_se,
                        "ci95": [max(0.0, final - 1.96 * final_se), final + 1.96 * final_se] if final_hits else None,
                        "ess": float(last.weight.sum() ** 2 / np.sum(last.weight ** 2)), "harms": final_hits},
        "mc_rollouts_for_the_same_relative_error": mc,
        "mc_rule": "(1 − p̂) / (p̂ · RE²): plain Monte Carlo's rollouts for the relative error RE reached here",
        "speedup": mc / total if math.isfinite(mc) else None,
        "method": (f"adaptive importance sampling, cross-entropy method (rho = {rho}, smoothing {SMOOTHING}), defensive "
                   f"mixture of piecewise-constant marginals on {BINS} bins (alpha = {last.proposal.alpha}); unbiased: "
                   "every stage's points with their own proposal's weights, pooled by the stages' sizes (population "
                   "Monte Carlo)"),
        "stages": [{"stage": t, "level": None if math.isnan(s.level) else s.level, "harms": int(s.harm.sum()),
                    "n": int(s.u.shape[0]), "estimate": float(means[t]), "weight_max": float(s.weight.max()),
                    "proposal": s.proposal.record()}
                   for t, s in enumerate(stages)],
    }


def efficiency(proposal: Proposal, u: np.ndarray, harm: np.ndarray) -> dict:
    """What ``proposal`` would buy, read off plain Monte Carlo points: u (n, d) uniform on the cube,
    ``harm`` (n,) their outcomes. Importance sampling from q has per-point variance
    E_p[harm / q] − p² (E_q[(w·harm)²] with w = 1/q), plain Monte Carlo p(1 − p); the ratio is
    how many plain rollouts one rollout drawn from q is worth. E_p[harm / q] is estimated without
    bias by the mean of harm / q(u) over the plain points, p by their rate."""
    harm = np.asarray(harm, bool)
    p = float(harm.mean())
    second = float(np.mean(harm * proposal.weights(u)))
    var_is = second - p * p
    return {"p": p, "second_moment": second, "variance_plain": p * (1.0 - p), "variance_proposal": var_is,
            "ratio": p * (1.0 - p) / var_is if var_is > 0 else float("inf") if p > 0 else None,
            "harms": int(harm.sum()), "n": int(harm.size)}


def ceiling(u: np.ndarray, harm: np.ndarray, folds: int = 5, seed: int = 0, rounds=(1, 4)) -> dict:
    """How much this module's proposal family could save on a case at all, measured on plain Monte
    Carlo points (``u`` uniform, ``harm`` their outcomes) instead of new rollouts.

    The cross-entropy method aims its proposal at the base's points given the harm; the best it
    can reach is a proposal fitted to the harms themselves. Here that proposal is built by
    :func:`adapt` from the harms of ``folds − 1`` folds (level 0: the elite is the harm; applied
    ``r`` times for each r of ``rounds``, so the smoothing has converged at the larger), and its
    :func:`efficiency` is measured on the held-out fold: cross-validated, so a proposal that
    only memorises the harms it was fitted to gains nothing. Also reported, in-sample (fitted and
    measured on every point: optimistic). A ratio near 1 says no proposal of this family — product
    marginals on bins, fitted by a KS-gated cross-entropy step — can make this harm cheaper to
    estimate: the harm is spread over the cube, not in a corner of a few coordinates."""
    u = np.asarray(u, np.float64)
    harm = np.asarray(harm, bool)
    n, dim = u.shape
    if harm.shape != (n,):
        raise InputError("harm", harm.shape, f"must hold one outcome per point ({n})")
    if not (isinstance(folds, int) and 2 <= folds <= n):
        raise InputError("folds", folds, f"must be an integer in [2, {n}]")
    fold = np.random.default_rng(seed).permutation(n) % folds
    score = np.where(harm, -1.0, 1.0)

    def fitted(mask, r):
        q = Proposal.uniform(dim)
        if not harm[mask].any():
            return q
        one = np.ones(int(mask.sum()))
        for _ in range(r):
            q, _ = adapt(q, u[mask], score[mask], one, score[mask], rho=min(RHO, 0.5 * float(harm[mask].mean())))
        return q

    out = {"rule": ("Var_plain / Var_q per rollout: p(1 − p) / (E_p[harm / q] − p²), E_p[harm / q] the mean of harm / q "
                    "over held-out plain points; q fitted by importance.adapt to the other folds' harms (level 0)"),
           "folds": folds, "seed": seed, "n": n, "harms": int(harm.sum()), "p": float(harm.mean()), "by_rounds": {}}
    for r in rounds:
        second = np.zeros(n)
        adapted = []
        for k in range(folds):
            q = fitted(fold != k, r)
            held = fold == k
            second[held] = harm[held] * q.weights(u[held])
            adapted.append(sorted(int(i) for i in q.record()["adapted"]))
        p = float(harm.mean())
        var_cv = float(second.mean()) - p * p
        inside = efficiency(fitted(np.ones(n, bool), r), u, harm)
        out["by_rounds"][str(r)] = {
            "ratio_cross_validated": p * (1.0 - p) / var_cv if var_cv > 0 else None,
            "ratio_in_sample": inside["ratio"], "adapted_coordinates_per_fold": adapted}
    return out
