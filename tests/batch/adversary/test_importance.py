"""Adaptive importance sampling on the unit cube, against closed-form probabilities."""

import math

import numpy as np
import pytest
from scipy import stats

from erg_jax.batch.adversary import importance as imp
from erg_jax.errors import InputError

DIM = 8
#: harm = score < 0, with its probability under the uniform base, by hand
CASES = {
    "corner": (lambda u: np.maximum(u[:, 0], u[:, 1]) - 0.05, 0.05**2),  # both of two coordinates below 0.05
    "simplex": (lambda u: u[:, 0] + u[:, 1] + u[:, 2] - 0.3, 0.3**3 / 6),  # under a plane: the simplex's volume
    "band": (lambda u: np.abs(u[:, 3] - 0.7) - 0.01, 0.02),  # one coordinate in a band
}


def _run(case, seed, n=400, stages=5):
    f, _ = CASES[case]
    return imp.estimate(lambda t, u, w: (f(u), f(u) < 0), DIM, n, stages, seed)


def test_the_weights_are_exact_likelihood_ratios():
    """Under an adapted proposal, E_q[w] = 1 and E_q[w f] = E_uniform[f] (f = u_0², 1/3; f = the
    corner's indicator, 1/400), by Monte Carlo with many points; and w = 1 / q with q integrating
    to 1 (a grid over a 2-d proposal)."""
    stages = _run("corner", 0)
    q = stages[-1].proposal
    assert not np.allclose(q.p[0], 1.0 / imp.BINS), "the proposal must have moved"
    u = q.sample(400_000, np.random.default_rng(1))
    w = q.weights(u)
    assert w.max() <= 1.0 / q.alpha + 1e-9
    assert np.mean(w) == pytest.approx(1.0, abs=0.01)
    assert np.mean(w * u[:, 0] ** 2) == pytest.approx(1 / 3, rel=0.02)
    assert np.mean(w * (np.maximum(u[:, 0], u[:, 1]) < 0.05)) == pytest.approx(0.0025, rel=0.03)
    two = imp.Proposal(q.p[:2], q.alpha)
    g = (np.arange(400) + 0.5) / 400
    grid = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    assert np.mean(np.exp(two.log_density(grid))) == pytest.approx(1.0, abs=1e-9)


#: seeds of the coverage test, and the false-alarm rate of its binomial test: a method whose intervals
#: cover 95 % fails it with probability ≤ 1 % (seen: k ≤ 52 of 60), one that covers 80 % passes it with
#: probability 7 %, 86 % with 39 %
COVERAGE_SEEDS, FALSE_ALARM = 60, 0.01
COVERAGE_DIM = 4  # the cases use coordinates 0-3; each run costs a third less than at DIM = 8


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_estimate_is_unbiased_and_its_interval_covers_the_truth(case):
    """Over 60 seeds: the mean estimate within 3 standard errors of the closed-form probability,
    the 95 % intervals' coverage not below 95 % by a one-sided exact binomial test at a 1 %
    false-alarm rate, and the error below plain Monte Carlo's with the same number of rollouts.
    Covered here: 57, 57, 56 of 60 (band, corner, simplex). Fails on the stages' own sample
    variances in the pooled standard error (the summary before its pooled second moment: 50 and
    48 of 60 on the corner and the simplex), on an 80 % interval given as a 95 % one (1.28 for
    1.96: 49, 49, 45) and, on the simplex, on a 90 % one (1.645: 55, 54, 51)."""
    f, truth = CASES[case]
    est, covered, total = [], 0, []
    for seed in range(COVERAGE_SEEDS):
        r = imp.summary(imp.estimate(lambda t, u, w: (f(u), f(u) < 0), COVERAGE_DIM, 400, 5, seed))
        est.append(r["estimate"])
        covered += r["ci95"][0] <= truth <= r["ci95"][1]
        total.append(r["rollouts"])
        assert r["ess"] > 0 and r["n_final"] == 400
    est = np.asarray(est)
    assert abs(est.mean() - truth) < 3 * est.std(ddof=1) / math.sqrt(est.size) + 1e-12, (est.mean(), truth)
    p = stats.binomtest(covered, COVERAGE_SEEDS, 0.95, alternative="less").pvalue
    assert p >= FALSE_ALARM, f"{covered} of {COVERAGE_SEEDS} 95 % intervals cover the truth (binomial p = {p:.2g})"
    rmse = math.sqrt(np.mean((est - truth) ** 2))
    mc = math.sqrt(truth * (1 - truth) / np.mean(total))  # plain Monte Carlo's error with these rollouts
    assert rmse < mc, (rmse, mc)


def test_stages_stop_at_level_zero_and_a_resume_draws_the_same_points():
    stages = _run("corner", 3)
    levels = [s.level for s in stages[:-1]]
    assert all(a > b for a, b in zip(levels, levels[1:])) and levels[-1] == 0.0 and math.isnan(stages[-1].level)
    assert len(stages) < 7
    done = {t: (s.score, s.harm) for t, s in enumerate(stages[:2])}
    calls = []
    f, _ = CASES["corner"]
    again = imp.estimate(lambda t, u, w: (calls.append(t), (f(u), f(u) < 0))[1], DIM, 400, 5, 3, done=done)
    assert calls == list(range(2, len(stages)))
    for a, b in zip(stages, again):
        np.testing.assert_array_equal(a.u, b.u)
    assert imp.summary(again)["estimate"] == imp.summary(stages)["estimate"]
    # coordinates the harm does not depend on stay uniform
    assert all(np.allclose(stages[-1].proposal.p[i], 1.0 / imp.BINS) for i in range(2, DIM))


def test_the_summary_says_how_it_was_obtained():
    r = imp.summary(_run("band", 0))
    for key in ("estimate", "standard_error", "ci95", "ess", "relative_error", "rollouts", "speedup", "method",
                "stages", "mc_rollouts_for_the_same_relative_error"):
        assert key in r
    assert r["rollouts"] == sum(s["n"] for s in r["stages"])
    # the plain Monte Carlo equivalent is (1 - p) / (p RE²)
    p, re = r["estimate"], r["relative_error"]
    assert r["mc_rollouts_for_the_same_relative_error"] == pytest.approx((1 - p) / (p * re**2))
    # the proposal's marginal distribution is its points' (the gate of adapt tests the elite against it)
    q = _run("band", 1)[-1].proposal
    x = q.sample(20000, np.random.default_rng(3))
    for i in (3, 0):
        assert stats.kstest(x[:, i], lambda v, i=i: q.marginal_cdf(i, v)).pvalue > 1e-3


@pytest.mark.parametrize("kw,match", [({"n": 1}, "--n = 1"), ({"stages": -1}, "--stages = -1"),
                                      ({"rho": 1.5}, "--rho = 1.5"), ({"n": 10, "rho": 0.1}, "too few points")])
def test_bad_inputs_are_named_before_anything_runs(kw, match):
    args = {"n": 400, "stages": 3, "rho": 0.1, **kw}
    with pytest.raises(InputError, match=match):
        imp.estimate(lambda t, u, w: pytest.fail("evaluated"), DIM, args["n"], args["stages"], 0, rho=args["rho"])


def test_efficiency_read_off_plain_points_matches_the_exact_variance_of_a_proposal():
    # harm = u0 < 0.1; a proposal putting 0.4 on each of coordinate 0's first two bins. Exact:
    # E_p[harm / q] = sum over those bins of (1/BINS) / (alpha + (1 - alpha) BINS 0.4).
    B, a = imp.BINS, imp.ALPHA
    p = np.full((3, B), 1.0 / B)
    p[0] = np.r_[0.4, 0.4, np.full(B - 2, 0.2 / (B - 2))]
    q = imp.Proposal(p, a)
    second = 2 * (1.0 / B) / (a + (1 - a) * B * 0.4)
    exact = 0.1 * 0.9 / (second - 0.01)
    u = np.random.default_rng(3).random((200_000, 3))
    harm = u[:, 0] < 0.1
    e = imp.efficiency(q, u, harm)
    se = np.std(harm * q.weights(u)) / math.sqrt(u.shape[0])
    assert abs(e["second_moment"] - second) < 3 * se
    assert e["ratio"] == pytest.approx(exact, rel=0.1)
    assert exact > 5  # the case is one importance sampling pays on


def test_the_ceiling_sees_a_harm_in_a_corner_and_none_in_a_harm_the_point_does_not_decide():
    rng = np.random.default_rng(4)
    u = rng.random((4000, 6))
    corner = imp.ceiling(u, u[:, 2] < 0.05)
    for r in corner["by_rounds"].values():
        assert r["ratio_cross_validated"] > 5
        assert all(2 in fold for fold in r["adapted_coordinates_per_fold"])
    coin = imp.ceiling(u, rng.random(4000) < 0.05)  # independent of the point: nothing to aim at
    for r in coin["by_rounds"].values():
        assert r["ratio_cross_validated"] < 1.1
        assert r["ratio_in_sample"] >= r["ratio_cross_validated"]  # in-sample is the optimistic one
    # a harm that does not generalise: each fold's harms in a bin of their own (the folds as ceiling draws
    # them, seed 0). Fitted on every point the proposal covers them all; fitted on the other folds it misses
    # the held-out fold's bin, and the cross-validated figure must say so
    fold = np.random.default_rng(0).permutation(4000) % 5
    own_bin = np.floor(u[:, 0] * imp.BINS).astype(int) == 3 * fold
    memorised = imp.ceiling(u, own_bin)["by_rounds"]["4"]
    assert memorised["ratio_in_sample"] > 2 and memorised["ratio_cross_validated"] < 1
    with pytest.raises(InputError, match="folds"):
        imp.ceiling(u, u[:, 2] < 0.05, folds=1)
    with pytest.raises(InputError, match="harm"):
        imp.ceiling(u, np.zeros(3, bool))
