"""The tuner's rounds against the people adversary, its refusal to hand over a setting it cannot
stand behind, and its runs resumed through the results store."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from erg_jax.app import cli
from erg_jax.batch.adversary import people, searchers
from erg_jax.batch.results import store
from erg_jax.batch.search import tune
from erg_jax.errors import ErgJaxError

from problems import EXP5_TINY_TOML
from paths import REPO as ROOT

#: the planted harm: people who start early (coordinate "start" < 0.3) and fast (peak speed > 0.7),
#: 9 % of the person cube, harmed by every setting of κ_s above KAPPA_HARMFUL (their first contact
#: robot-moving); everyone else unharmed by the plant. The score is the cube distance into the
#: region (< 0 inside), so an adversary can follow it.
START, PEAK = 11, 9
KAPPA_HARMFUL = 200.0

ROUNDS = """
name = "tiny-rounds"
base = "{base}"
overrides = """ + EXP5_TINY_TOML + """
validation = "train"
[free]
"erg.kappa_s" = {{ min = 40.0, max = 400.0, scale = "log" }}
"erg.zeta_s" = {{ min = 0.2, max = 0.6 }}
[objective]
metric = "tracking_error_integral"
[constraints]
max_robot_moving_rate = 0.5
max_static_rate = 0.5
[train]
count = 8
seed = 3
[search]
method = "cmaes"
population = 4
generations = 1
racing = true
race_start = 4
rounds = 3
adversary = 22
"""


def _planted_margin(u):
    return np.maximum(u[..., START] - 0.3, 0.7 - u[..., PEAK])


def _plant(m: dict, kappa_s: np.ndarray, u: np.ndarray) -> dict:
    """The metrics ``m`` (leading shape of ``kappa_s`` and ``u[..., 0]`` broadcast) with the
    planted first-contact harm in place of the simulated one."""
    s = _planted_margin(u)
    harmful = (kappa_s > KAPPA_HARMFUL) & (s < 0)
    margin = np.where(kappa_s > KAPPA_HARMFUL, s, 0.1 + np.abs(s))
    shape = np.asarray(m["first_contact_robot_moving"]).shape
    return {**m, "first_contact_robot_moving": np.broadcast_to(harmful, shape).astype(np.int32),
            "first_contact_moving_margin": np.broadcast_to(margin, shape).astype(np.float64)}


@pytest.fixture(scope="module", autouse=True)
def planted():
    """The race's pool and the adversary's evaluations of the people cube, with the plant, for this
    file's tests (the plain tuner of the refusal test evaluates neither)."""
    real_pool, real_evaluate = people.pool, people.Space.evaluate

    def pool(space, u, keys):
        pairs = real_pool(space, u, keys)
        u = np.asarray(u)

        def planted_pairs(params, p_idx, s_idx, chunk=None):
            m = {k: np.asarray(v) for k, v in pairs(params, p_idx, s_idx, chunk).items()}
            return _plant(m, np.asarray(params.kappa_s)[np.asarray(p_idx)], u[np.asarray(s_idx)])

        return planted_pairs

    def evaluate(self, params, u, idx=None, chunk=None, keys=None):
        m = {k: np.asarray(v) for k, v in real_evaluate(self, params, u, idx, chunk, keys).items()}
        return _plant(m, np.asarray(params.kappa_s)[:, None], np.asarray(u)[None])

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(people, "pool", pool)
        mp.setattr(people.Space, "evaluate", evaluate)
        yield


@pytest.fixture(scope="module")
def rounds_run(tmp_path_factory):
    """The planted problem run once: (problem, result, folder)."""
    tmp = tmp_path_factory.mktemp("rounds")
    path = tmp / "p.toml"
    path.write_text(ROUNDS.format(base=ROOT / "configs" / "exp5.toml"))
    pb = tune.load(path)
    return pb, tune.run(pb, tmp / "whole", quiet=True), tmp / "whole"


def test_the_adversary_finds_a_planted_harm_and_the_next_round_avoids_it(rounds_run):
    """Round 1's best tracker has κ_s above the planted threshold and no training person lies in the
    planted region, so the race certifies it; the adversary (22 rollouts) finds people in the region
    and every harmful one joins the hard people; round 2's best harms none of them (κ_s below the
    threshold) and its adversary finds nothing: the rounds end, passed. That best does not beat the base
    setting, which the plant leaves harmless, so nothing is exported. The rounds' table says so, row by row. Planted bug it catches: the adversary's harmful people not
    joining the race (``_Race.restore_adversary`` adding none) leaves round 2 on the same harmful
    region: its best is harmed again and the round limit ends the run, refused."""
    pb, res, out = rounds_run
    assert pb.rounds == 3 and pb.adversary_event == "robot_moving_first_contact" and pb.robot_moving == "first_contact"
    from erg_jax import config

    cfg = config.load(pb.base, list(pb.overrides))
    train = people.space(cfg, weights=pb.train["weights"], mismatch=None).points(8, 3)
    assert (_planted_margin(train) > 0).all(), "no training person may lie in the planted region"
    rounds = json.loads((out / "rounds.json").read_text())["rounds"]
    assert [r["round"] for r in rounds] == [0, 1] and res["rounds"]["ended"] == "passed: the adversary found no harm"
    first, second = rounds
    assert first["best"]["erg.kappa_s"] > KAPPA_HARMFUL and first["hard_people"] == 0
    found = first["adversary"]
    assert found["rollouts"] == 22 and found["harmed"] > 0 and found["added"] == found["harmed"]
    added = np.asarray(found["added_points"])
    assert (_planted_margin(added) < 0).all(), "every added person lies in the planted region"
    assert found["best_margin"] < 0 and found["first_harm_after"] is not None
    assert second["hard_people"] == found["harmed"] and second["best"]["race_hard"] == found["harmed"]
    assert second["best"]["erg.kappa_s"] <= KAPPA_HARMFUL, "round 2's best must harm no hard person"
    assert second["adversary"]["harmed"] == 0 and second["passed"]
    cands = pq.read_table(out / "candidates.parquet").to_pydict()
    harmful_in_round_2 = [s for k, r, s in zip(cands["erg.kappa_s"], cands["round"], cands["race_status"])
                          if r == 1 and k > KAPPA_HARMFUL]
    assert all(s == "out: infeasible" for s in harmful_in_round_2)
    assert res["best_on_training"]["erg.kappa_s"] == second["best"]["erg.kappa_s"]
    # the race's objective is the training people's alone (the hard ones constrain): the validation on the same
    # training motions measures the same mean
    assert res["validation"]["tuned"]["objective_mean"] == pytest.approx(second["best"]["objective"], rel=1e-6)
    # below the threshold, the search has not beaten the base setting (κ_s 150) on the training motions: nothing is
    # handed over, and the refusal says why (the rounds passed)
    assert res["exported"] is None and "not better than the base setting" in res["refused"]
    assert not (out / "tuned.toml").exists()
    bound = first["scenario_bound"]
    assert bound["applies"] and bound["n"] == 8 and bound["d"] == 2
    assert bound["epsilon_closed_form"] == pytest.approx(min(1.0, 2 / 8 * (np.log(20) + 2)))
    csv = (out / "rounds.csv").read_text().splitlines()
    assert len(csv) == 3 and csv[1].split(",")[6] == str(found["harmed"])


def test_scenario_bound_against_its_closed_form_and_the_binomial_tail():
    """ε solves Σ_{i<d} C(n,i) ε^i (1−ε)^(n−i) = β (scipy's binomial CDF, independent of the Beta
    quantile used), and lies under the closed form (2/n)(ln(1/β) + d); at d = 1 it is Clopper–Pearson's
    one-sided bound of 0 of n, 1 − β^(1/n)."""
    from scipy import stats

    for n, d in ((300, 6), (1000, 6), (50, 2), (3598, 6)):
        b = tune.scenario_bound(n, d)
        assert stats.binom.cdf(d - 1, n, b["epsilon_exact"]) == pytest.approx(0.05, rel=1e-6)
        assert b["epsilon_exact"] < b["epsilon_closed_form"] == pytest.approx(2 / n * (np.log(20) + d))
    assert tune.scenario_bound(3598, 6)["epsilon_closed_form"] == pytest.approx(0.005, rel=1e-3)
    assert tune.scenario_bound(299, 1)["epsilon_exact"] == pytest.approx(1 - 0.05 ** (1 / 299), rel=1e-9)


BASE_IS_BEST = """
name = "tiny-base-best"
base = "{base}"
overrides = """ + EXP5_TINY_TOML + """
[free]
"erg.kappa_s" = {{ min = 40.0, max = 100.0, scale = "log" }}
[objective]
maximize = "erg.kappa_s"
[constraints]
static = "fail_safe"
[train]
count = 2
seed = 3
[validation]
count = 3
seed = 1003
[search]
method = "sobol"
population = 4
generations = 1
"""


def test_tune_refuses_a_setting_no_better_than_its_base(tmp_path, capsys):
    """Maximising κ_s in [40, 100] when the base config has κ_s = 150: whatever the search finds,
    the base is better on the validation motions. The command says so on its first line, exits 1
    and writes no tuned.toml; the candidates, the validation and the verdict stay. Planted bug it
    catches: exporting regardless of the verdict (as before) leaves a tuned.toml and exits 0."""
    path = tmp_path / "p.toml"
    path.write_text(BASE_IS_BEST.format(base=ROOT / "configs" / "exp5.toml"))
    out = tmp_path / "out"
    assert cli.main(["tune", str(path), "--out", str(out)]) == 1
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith("erg-jax tune: not exported: the chosen setting is not better than the base "
                                 "setting on the validation motions: erg.kappa_s (maximised) ")
    assert "against the base's 150" in printed[0]
    assert not (out / "tuned.toml").exists() and (out / "candidates.parquet").is_file()
    best = json.loads((out / "best.json").read_text())
    assert best["exported"] is None and best["refused"] == printed[0].split(" (every candidate")[0]
    assert best["validation"]["verdict"]["better"] is False and best["validation"]["tuned"]["feasible"]
    assert best["validation"]["base"]["parameters"]["erg.kappa_s"] == 150.0


def test_the_verdict_is_debs_order_of_the_chosen_and_the_base_setting():
    """The verdict against hand-made validations: feasible and better, feasible where the base is
    not (better whatever the objective), infeasible, tied, no value."""
    pb = tune.loads(BASE_IS_BEST.format(base=ROOT / "configs" / "exp5.toml").replace(
        'maximize = "erg.kappa_s"', 'metric = "tracking_error_integral"'), "p.toml")

    def v(t_obj, t_ok, b_obj, b_ok):
        return {"tuned": {"objective_mean": t_obj, "feasible": t_ok, **({} if t_ok else {"infeasible_by": "x"})},
                "base": {"objective_mean": b_obj, "feasible": b_ok}}

    verdict = tune._verdict
    assert verdict(pb, v(1.0, True, 2.0, True))["better"]
    assert verdict(pb, v(3.0, True, 2.0, False))["better"]
    assert not verdict(pb, v(1.0, False, 2.0, True))["better"]
    assert "fails the constraints" in verdict(pb, v(1.0, False, 2.0, False))["why"]
    assert not verdict(pb, v(2.0, True, 2.0, True))["better"]
    assert "has no value" in verdict(pb, v(float("nan"), True, 2.0, True))["why"]


def test_an_interrupted_run_resumes_from_its_chunks_round_and_adversary_included(tmp_path, monkeypatch, rounds_run):
    """The planted problem interrupted after round 1's adversary (its chunk written):
    the folder is the results store's (manifest with a fingerprint, one chunk per generation and one
    per adversary); a plain rerun is refused, a changed problem is refused naming what changed, and
    --resume evaluates only round 2 (no generation and no adversary of round 1 again) and writes the
    uninterrupted run's candidates, rounds and choice. Planted bug it catches: replaying round 1
    without its adversary's hard people (the chunk's people not restored) makes round 2 race
    without them, and the candidates differ."""
    from erg_jax.batch import evaluate

    pb, whole, whole_out = rounds_run
    assert whole["rounds"]["run"] == 2
    man = json.loads((whole_out / "manifest.json").read_text())
    assert man["command"] == "erg-jax tune" and "tuning problem" in man["fingerprint"]
    assert sorted(p.name for p in (whole_out / "chunks").iterdir()) == [f"chunk-{i:05d}.npz" for i in range(4)]

    def stop(i):
        if i == 1:  # round 1's adversary is on disk
            raise KeyboardInterrupt

    monkeypatch.setattr(tune, "_after_chunk", stop)
    with pytest.raises(KeyboardInterrupt):
        tune.run(pb, tmp_path / "cut", quiet=True)
    monkeypatch.setattr(tune, "_after_chunk", lambda i: None)
    with pytest.raises(ErgJaxError, match=r"cut: results folder exists and holds an interrupted run .*; pass --resume to continue it or --force"):
        tune.run(pb, tmp_path / "cut", quiet=True)
    other = tune.loads(pb.text.replace("seed = 3", "seed = 4"), pb.source)
    with pytest.raises(ErgJaxError, match="cannot --resume: the stored chunks were made with other inputs: tuning "
                                          "problem changed"):
        tune.run(other, tmp_path / "cut", resume=True, quiet=True)
    calls, real = [], evaluate.evaluate_pairs
    monkeypatch.setattr(evaluate, "evaluate_pairs", lambda *a, **k: calls.append(1) or real(*a, **k))
    searched, hunt = [], searchers.hunt
    monkeypatch.setattr(searchers, "hunt", lambda *a, **k: searched.append(1) or hunt(*a, **k))
    resumed = tune.run(pb, tmp_path / "cut", resume=True, quiet=True)
    assert len(searched) == 1, "only round 2's adversary runs"
    assert calls, "round 2 is raced"
    for f in ("candidates.parquet",):
        assert pq.read_table(whole_out / f).to_pydict() == pq.read_table(tmp_path / "cut" / f).to_pydict()
    strip = lambda r: json.loads(json.dumps(r, default=float))  # noqa: E731
    assert strip(resumed["rounds"]) == strip(whole["rounds"])
    assert strip(resumed["racing"]) == strip(whole["racing"])
    assert resumed["best_on_training"] == whole["best_on_training"]
    assert json.loads((tmp_path / "cut" / "rounds.json").read_text()) == \
        json.loads((whole_out / "rounds.json").read_text())
    assert json.loads((tmp_path / "cut" / "manifest.json").read_text())["resumed_with"] == [0, 1]
    assert store.manifest(tmp_path / "cut", tune.COMMAND)["fingerprint"] == man["fingerprint"]
