"""The adversary's searches of the cube and their comparison: budgets and first harms against a loop
of brute force, CMA-ES with restarts and the cross-entropy method finding a planted harm, random
sampling's exact law against simulation, resumed searches, the paired validation and the
importance-against-plain ratio against hand counts (numpy only: no rollout)."""

import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy import stats

from erg_jax.batch.adversary import compare, falsify, searchers
from erg_jax.batch.results import store
from erg_jax.errors import InputError

A = searchers.Adversary


def test_hunt_spends_whole_generations_and_counts_rollouts_to_the_first_harm():
    """The budget in whole generations; the first harm's index in evaluation order, against the
    points it evaluated (brute force); stopping at the first harm's generation; every index once."""
    evaluate = compare.planted("graded")
    for adv in (A("random", 16), A("cmaes"), A("cmaes", sigma0=0.5, restarts=1), A("ce", 32)):
        r = searchers.hunt(evaluate, 22, 100, adv, seed=3)
        lam = adv.lam(22)
        assert r["u"].shape == ((100 // lam) * lam, 22) and np.array_equal(r["index"], np.arange(r["u"].shape[0]))
        s, h = evaluate(r["u"], r["index"])
        np.testing.assert_array_equal(r["score"], s)
        hits = np.flatnonzero(h)
        assert r["first_harm_after"] == (int(hits[0]) + 1 if hits.size else None)
        stopped = searchers.hunt(evaluate, 22, 512, adv, seed=3, stop_at_harm=True)
        if stopped["first_harm_after"] is not None:
            assert stopped["u"].shape[0] == -(-stopped["first_harm_after"] // lam) * lam
            assert not stopped["harm"][:stopped["first_harm_after"] - 1].any() and stopped["harm"].any()
    with pytest.raises(InputError, match="adversary.sigma0 = 0.0: must be in"):
        A("cmaes", sigma0=0.0)
    with pytest.raises(InputError, match="adversary.method = 'annealing'"):
        A("annealing")
    with pytest.raises(InputError, match="adversary.population = 8: too small for rho = 0.1"):
        A("ce", 8)


def test_the_searches_find_a_planted_harm_that_random_points_rarely_find():
    """On the graded planted case (base mass 0.3 %), CMA-ES and the cross-entropy method find the harm
    within 512 rollouts in every one of 8 seeds, well before random points' median (231); the restart
    runs really start again (run 1 from another mean). Planted bug it catches: a search that is told
    nothing (tell a no-op) is random points from a narrower cloud and misses in most seeds."""
    evaluate = compare.planted("graded")
    for adv in (A("cmaes", sigma0=0.5, restarts=1), A("ce", 32)):
        r = compare.first_harms(evaluate, 22, {"a": adv}, range(8), 512)["a"]
        assert r["found"] == 8 and r["median"] < compare.random_law(compare.PLANTED_MASS, 512)["median"] / 1.5, r
    s = A("cmaes", sigma0=0.5, restarts=1).search(22, 4, seed=1)  # two runs of two generations
    run0 = s.cma
    for _ in range(2):
        s.tell(s.ask(), np.zeros(13))
    assert s.run == 0 and s.cma is run0
    s.ask()
    assert s.run == 1 and s.cma is not run0 and s.cma.generation == 0
    np.testing.assert_array_equal(s.cma.mean, np.random.default_rng([1, 1]).random(22))


def test_random_points_follow_the_geometric_law():
    """random_law against 400 simulated seeds of random points on the planted case: the share found
    within the budget inside its exact 99.9 % binomial interval, and the median near the law's."""
    law = compare.random_law(compare.PLANTED_MASS, 200)
    u_seeds = range(400)
    found = [searchers.hunt(compare.planted("graded"), 22, 200, A("random", 50), seed=1000 + s,
                            stop_at_harm=True)["first_harm_after"] for s in u_seeds]
    k = sum(f is not None for f in found)
    lo, hi = stats.binomtest(k, len(found)).proportion_ci(0.999)
    assert lo <= law["found_within_budget"] <= hi, (k, law)
    assert law["median"] == math.ceil(math.log(2) / -math.log1p(-compare.PLANTED_MASS))
    assert law["mean"] == pytest.approx(1 / compare.PLANTED_MASS)


@pytest.mark.parametrize("method", ["cmaes", "ce"])
def test_a_resumed_people_search_replays_its_stored_generations(tmp_path, method):
    """falsify.search with an analytic harm, interrupted after generation 2 of 4 and resumed: the
    same points and scores as an uninterrupted run (CMA-ES with a restart; the cross-entropy
    method's proposal rebuilt from the stored scores)."""
    adv = A(method, 16, sigma0=0.5, restarts=1) if method == "cmaes" else A("ce", 20)
    lam, n, evaluate = adv.lam(22), 4 * adv.lam(22), compare.planted("plateau")

    def evaluate_at(u, idx):
        s, h = evaluate(u, idx)
        return {"x0": u[:, 0]}, {"u": u, "score": s, "violation": h}

    def run(out, stop=None, resume=False):
        folder = store.ChunkedRun(out, store.FALSIFY, resume=resume)
        folder.start({"spec": method}, {"command": store.FALSIFY}, 4, lam, n, quiet=True, after_chunk=stop)
        falsify.search(folder, method, n, lam, lam, 22, 5, evaluate_at, "score", lambda *a: None, adv)
        return folder.merged()

    whole = run(tmp_path / "whole")

    def stop(i):
        if i == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "cut", stop)
    resumed = run(tmp_path / "cut", resume=True)
    for k in ("u", "score", "x"):
        np.testing.assert_array_equal(whole[k], resumed[k], err_msg=k)


def _folder(path, columns: dict):
    path.mkdir(parents=True)
    pq.write_table(pa.table(columns), path / "metrics.parquet")
    return path


def test_a_paired_validation_counts_the_people_only_one_setting_harmed(tmp_path):
    """paired() on hand-made folders of the same people: counts, bounds, the discordant pairs and the
    exact one-sided binomial p against scipy's binomtest, the tracking difference's mean; folders of
    other people are refused."""
    rng = np.random.default_rng(0)
    n = 200
    u = rng.random(n)
    first_a, first_b = rng.random(n) < 0.05, rng.random(n) < 0.03
    every_a, every_b = first_a | (rng.random(n) < 0.05), first_b | (rng.random(n) < 0.05)
    ta, tb = 1.3 + 0.1 * rng.normal(size=n), 1.5 + 0.1 * rng.normal(size=n)
    a = _folder(tmp_path / "a", {"u.x": u, "harm": first_a, "first_contact_robot_moving": first_a.astype(int),
                                 "contact_robot_moving": every_a.astype(int), "tracking_error_integral": ta})
    b = _folder(tmp_path / "b", {"u.x": u, "harm": first_b, "first_contact_robot_moving": first_b.astype(int),
                                 "contact_robot_moving": every_b.astype(int), "tracking_error_integral": tb})
    p = compare.paired(a, b)
    for e, (ha, hb) in {"first_contact_robot_moving": (first_a, first_b),
                        "contact_robot_moving": (every_a, every_b)}.items():
        v = p["events"][e]
        assert (v["a"]["count"], v["b"]["count"]) == (ha.sum(), hb.sum())
        only_a, only_b = int((ha & ~hb).sum()), int((hb & ~ha).sum())
        assert (v["only_a"], v["only_b"]) == (only_a, only_b)
        assert v["p_a_harms_more"] == pytest.approx(stats.binomtest(only_a, only_a + only_b, 0.5,
                                                                    alternative="greater").pvalue)
        assert v["a"]["upper95_one_sided"] == pytest.approx(stats.beta.ppf(0.95, ha.sum() + 1, n - ha.sum()))
    assert p["tracking_difference"]["mean"] == pytest.approx(np.mean(ta - tb))
    assert "paired on 200 people" in compare.paired_lines(a, b)
    c = _folder(tmp_path / "c", {"u.x": u[::-1].copy(), "harm": first_b, "first_contact_robot_moving": first_b,
                                 "contact_robot_moving": every_b, "tracking_error_integral": tb})
    with pytest.raises(ValueError, match="do not hold the same people"):
        compare.paired(a, c)


def test_importance_against_plain_is_the_rollouts_ratio_at_equal_relative_error(tmp_path):
    """is_vs_mc() on hand-made summaries: plain Monte Carlo's relative error sqrt((1 − p)/(n p)) and
    the ratio (1 − p)/(p RE²) / rollouts."""
    for name, est in (("mc", {"event": "e", "rate": {"count": 40, "n": 16384, "rate": 40 / 16384,
                                                    "ci95": [0.0017, 0.0033]}, "rollouts": 16384}),
                      ("ce", {"event": "e", "estimate": 0.0025, "ci95": [0.0015, 0.0035], "rollouts": 8192,
                              "relative_error": 0.2, "ess": 5000, "harms": 60})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps({"estimate": est}))
    r = compare.is_vs_mc(tmp_path / "mc", tmp_path / "ce")
    p = 40 / 16384
    assert r["mc"]["relative_error"] == pytest.approx(math.sqrt((1 - p) / (16384 * p)))
    assert r["ratio_at_mc_rate"] == pytest.approx((1 - p) / (p * 0.04) / 8192)
    assert r["ratio_at_ce_estimate"] == pytest.approx((1 - 0.0025) / (0.0025 * 0.04) / 8192)
    assert r["ce_inside_mc_interval"]
    assert "relative error" in compare.is_vs_mc_lines(tmp_path / "mc", tmp_path / "ce")
