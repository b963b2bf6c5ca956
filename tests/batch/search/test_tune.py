"""The tuner: CMA-ES on a known function, feasibility-first ranking, a tiny tuning run."""

import json
import pathlib

import numpy as np
import pyarrow.parquet as pq
import pytest

from erg_jax.deploy import export
from erg_jax.batch import cmaes, ranking
from erg_jax.batch.search import refine, tune
from erg_jax.errors import ErgJaxError, InputError

from problems import EXP5_TINY, EXP5_TINY_TOML
from paths import REPO as ROOT



def test_cmaes_finds_the_minimum_of_a_rotated_ellipsoid():
    rng = np.random.default_rng(0)
    rot, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    target = np.array([0.3, 0.7, 0.2, 0.55])
    scale = np.diag([1.0, 10.0, 100.0, 3.0])

    def f(x):
        d = (x - target) @ rot
        return np.einsum("ni,ij,nj->n", d, scale, d)

    search = cmaes.Search(4, np.full(4, 0.5), 0.3, 12, seed=1)
    for _ in range(80):
        x = search.ask()
        assert ((0.0 <= x) & (x <= 1.0)).all()  # every candidate inside the cube
        search.tell(x, np.argsort(f(x)))
    np.testing.assert_allclose(search.mean, target, atol=1e-4)
    # the same seed and rankings draw the same candidates; a ranking that is no permutation is refused
    a, b = cmaes.Search(4, np.full(4, 0.5), 0.3, 12, seed=7), cmaes.Search(4, np.full(4, 0.5), 0.3, 12, seed=7)
    np.testing.assert_array_equal(a.ask(), b.ask())
    with pytest.raises(InputError, match="must rank all 12 candidates"):
        a.tell(a.ask(), [0, 0, 1])


def test_ranking_is_debs_order_by_brute_force():
    """Many random candidates (ties, NaN objectives, infinite excess of refused ones)
    against Deb's rules written out: feasible first by objective (NaN last), then
    infeasible by excess; ``rank`` breaks remaining ties by the objective, then index."""
    rng = np.random.default_rng(0)
    for trial in range(50):
        n = int(rng.integers(1, 40))
        obj = rng.choice([0.5, 1.0, 2.0, np.nan], n) if trial % 2 else rng.normal(size=n)
        obj = np.where(rng.random(n) < 0.1, np.nan, obj)
        excess = np.where(rng.random(n) < 0.5, 0.0, rng.choice([0.25, 1.0, 3.0, np.inf], n))

        def deb(i):
            o = np.inf if np.isnan(obj[i]) else obj[i]
            return (0, o, 0.0, i) if excess[i] == 0 else (1, excess[i], o, i)

        assert ranking.rank(obj, excess).tolist() == sorted(range(n), key=deb), trial


PROBLEM = """
name = "tiny"
base = "{base}"
overrides = """ + EXP5_TINY_TOML + """
[free]
"erg.kappa_s" = {{ min = 40.0, max = 400.0, scale = "log" }}
"erg.zeta_s" = {{ min = 0.2, max = 0.6 }}
[objective]
metric = "tracking_error_integral"
[train]
count = 2
seed = 3
[validation]
count = 3
seed = 1005  # three people who come near the arm: the settings' tracking differs there (tune refuses a tie)
[search]
method = "{method}"
population = 4
generations = 2
"""
VALIDATION = PROBLEM[PROBLEM.index("[validation]"):PROBLEM.index("[search]")]


def _clopper_pearson(k, n):
    """The exact two-sided 95 % interval of k events in n, from scipy's beta quantiles."""
    from scipy import stats as sp

    return [0.0 if k == 0 else float(sp.beta.ppf(0.025, k, n - k + 1)),
            1.0 if k == n else float(sp.beta.ppf(0.975, k + 1, n - k))]


@pytest.mark.parametrize("method", ["cmaes"])  # sobol: tests/app/test_cli_batch.py, through the CLI
def test_a_tiny_tuning_run_writes_everything_and_validates_on_unseen_motions(tmp_path, method, monkeypatch):
    """Everything written, the search stopped by its time limit and resumed; the validation's
    statistics are those of its rollouts: every rate's count, n and
    exact interval recomputed by hand from the validation's per-scenario metrics (scipy's beta
    quantiles), the means too, for the base setting (row 0) and the tuned one (row 1). The tiny
    problem's people never reach the robot in 0.6 s, so harms are planted in the validation's
    metrics (a different pattern per row and per harm) before tune reads them. Fails on the base's
    row counted for the tuned setting (``m[k][0]`` for ``m[k][i]`` in tune._validate) and on a rate
    of another metric (first_contact_robot_moving for contact_robot_moving)."""
    from erg_jax import config
    from erg_jax.batch import evaluate
    from erg_jax.batch.limits import guarded

    static = guarded(config.load(ROOT / "configs" / "exp5.toml", EXP5_TINY).erg["dsm"])
    # the constrained harms (first contacts, static violations, energy over the limit) only on the base's row, so
    # that the tuned setting stays feasible and is exported; its row carries the unconstrained ones (every onset)
    planted = {"contact_robot_moving": [[1, 0, 0], [1, 1, 0]], "first_contact_robot_moving": [[1, 0, 0], [0, 0, 0]],
               "contact_energy_ratio_max": [[0.0, 0.0, 2.0], [0.0, 1.0, 0.0]], "contact_count": [[1, 0, 1], [1, 1, 1]],
               static[0]: [[0.0, 0.1, 0.0], [0.0, 0.0, 0.0]], static[-1]: [[0.3, 0.0, 0.2], [0.0, 0.0, 0.0]]}
    path = tmp_path / "p.toml"
    path.write_text(PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method=method))
    calls, real = [], evaluate.evaluate

    def spy(*a, **k):
        m = {key: np.array(v) for key, v in real(*a, **k).items()}
        if len(calls) == 2:  # after the two generations: the validation (base, tuned) x 3 people
            for key, v in planted.items():
                m[key] = m[key] + np.asarray(v, m[key].dtype)
        calls.append(m)
        return m

    with monkeypatch.context() as mp:
        mp.setattr(evaluate, "evaluate", spy)
        res = tune.run(tune.load(path), tmp_path / "out", quiet=True)
    assert len(calls) == 2 + 1, "two generations, then the validation"
    m = calls[-1]
    harms = {"robot_moving_contact": m["contact_robot_moving"] > 0,
             "robot_moving_first_contact": m["first_contact_robot_moving"] > 0,
             "energy_over_limit": m["contact_energy_ratio_max"] > 1.0, "contact": m["contact_count"] > 0,
             "static_violation": np.any([m[key] > 0 for key in static], axis=0)}
    for i, label in enumerate(("base", "tuned")):
        got = res["validation"][label]
        for name, h in harms.items():
            k, n = int(h[i].sum()), h.shape[1]
            assert (got[name]["count"], got[name]["n"], got[name]["rate"]) == (k, 3, k / 3), (label, name, got[name])
            np.testing.assert_allclose(got[name]["ci95"], _clopper_pearson(k, n), rtol=0, atol=1e-12,
                                       err_msg=f"{label} {name}")
        assert got["objective_mean"] == pytest.approx(np.mean(m["tracking_error_integral"][i]), rel=1e-12, abs=1e-15)
        assert got["min_distance_mean"] == pytest.approx(np.mean(m["min_distance"][i]), rel=1e-12)
    assert [int(harms[k][0].sum()) for k in harms] != [int(harms[k][1].sum()) for k in harms]
    cands = pq.read_table(tmp_path / "out" / "candidates.parquet").to_pydict()
    assert len(cands["candidate"]) == 8 and set(cands["generation"]) == {0, 1}
    best = res["best_on_training"]
    assert best["feasible"]
    feas = [o for o, f in zip(cands["objective"], cands["feasible"]) if f]
    assert best["objective"] == min(feas)
    val = res["validation"]
    assert set(val) == {"validated_on", "plant", "base", "tuned", "improvement", "feasible_rule", "verdict"} and val["plant"] == "jax" and val["tuned"]["parameters"]["erg.kappa_s"] == best["erg.kappa_s"]
    # measured on the 3 validation motions, not on the 2 it was chosen on
    assert val["tuned"]["contact"]["n"] == 3 and val["tuned"]["objective_n"] == 3
    assert val["tuned"]["objective_mean"] != pytest.approx(best["objective"], rel=1e-9)
    tuned = export.load(tmp_path / "out" / "tuned.toml")
    assert tuned.erg["kappa_s"] == pytest.approx(best["erg.kappa_s"])
    stored = json.loads(export.provenance_of(tmp_path / "out" / "tuned.toml")["validation"])
    assert stored["tuned"] == json.loads(json.dumps(val["tuned"])), "the export carries the validation statistics"
    for f in ("pareto.csv", "pareto.png", "best.json", "manifest.json"):
        assert (tmp_path / "out" / f).stat().st_size > 0
    assert res["generations"] == {"run": 2, "planned": 2, "stopped": "completed"}
    chunks = lambda: sorted(p.name for p in (tmp_path / "out" / "chunks").iterdir())  # noqa: E731
    assert chunks() == ["chunk-00000.npz", "chunk-00001.npz"], "the results store keeps a chunk per generation"
    uninterrupted = pq.read_table(tmp_path / "out" / "candidates.parquet").to_pydict()
    # a time limit already passed after generation 1: the search stops there, validated and exported all the same,
    # and its chunks stay, so --resume searches on (the limit counts each call's search) to the same candidates
    path.write_text(PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method=method).replace(
        "generations = 2", "generations = 2\nmax_seconds = 1e-9"))
    limited = tune.load(path)
    res = tune.run(limited, tmp_path / "out", force=True, quiet=True)
    assert res["generations"] == {"run": 1, "planned": 2, "stopped": "max_seconds"}
    assert set(pq.read_table(tmp_path / "out" / "candidates.parquet").to_pydict()["generation"]) == {0}
    assert (tmp_path / "out" / "tuned.toml").is_file() and "validation" in res
    assert chunks() == ["chunk-00000.npz"]
    res = tune.run(limited, tmp_path / "out", resume=True, quiet=True)
    assert res["generations"] == {"run": 2, "planned": 2, "stopped": "completed"}
    assert pq.read_table(tmp_path / "out" / "candidates.parquet").to_pydict() == uninterrupted
    assert chunks() == ["chunk-00000.npz", "chunk-00001.npz"]


def test_bad_problems_are_named(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method="cmaes").replace(
        '"erg.zeta_s" = { min = 0.2, max = 0.6 }', '"erg.zeta_s" = { min = 0.001, max = 0.6 }'))
    with pytest.raises(ErgJaxError, match=r"free.'erg.zeta_s'.*the end 0.001 is not allowed"):
        tune.load(path)
    path.write_text(PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method="annealing"))
    with pytest.raises(ErgJaxError, match="search.method = 'annealing': must be 'cmaes' or 'sobol'"):
        tune.load(path)
    text = PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method="cmaes")
    path.write_text(text.replace(VALIDATION, ""))
    with pytest.raises(ErgJaxError, match="validation = None: missing: give \\[validation\\].*validation = 'train'"):
        tune.load(path)
    path.write_text(text.replace(VALIDATION, "").replace(
        "[free]", 'validation = "train"\n[free]'))
    pb = tune.load(path)
    assert pb.validation == "train" and pb.validation_people == pb.train
    path.write_text(text.replace(VALIDATION, "").replace(
        "[free]", 'validation = "unseen"\n[free]'))
    with pytest.raises(ErgJaxError, match="validation = 'unseen': must be a table of sampled people"):
        tune.load(path)
    path.write_text(text.replace("count = 3", "count = 0"))
    with pytest.raises(ErgJaxError, match="validation.count = 0: must be a positive integer"):
        tune.load(path)
    path.write_text(text.replace("[search]", '[constraints]\nrobot_moving = "first_onset"\n[search]'))
    with pytest.raises(ErgJaxError, match=r"constraints.robot_moving = 'first_onset': must be one of "
                                          r"\['every_onset', 'first_contact'\]"):
        tune.load(path)


def test_the_robot_moving_constraint_counts_the_onsets_it_names(tmp_path):
    """[constraints] robot_moving: every_onset bounds the rate of scenarios with any robot-moving
    onset, first_contact that of scenarios whose first onset was one, in ranking (the plain tuner)
    and in racing's per-scenario harms alike; counted by hand on metrics where the two differ."""
    from erg_jax.batch.search import racing

    text = PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method="cmaes")
    every = np.array([[0, 2, 1, 0], [3, 0, 0, 0]])  # (P = 2 candidates, S = 4 scenarios)
    first = np.array([[0, 1, 0, 0], [0, 0, 0, 0]])  # candidate 1's onset is a re-contact only
    zeros = np.zeros((2, 4))
    m = {"contact_count": every + 1, "contact_robot_moving": every, "first_contact_robot_moving": first,
         "contact_energy_ratio_max": zeros, "nonfinite": zeros.astype(bool)}
    for mode, want in (("every_onset", [[0.5, 0.25], [0.25, 0.0]]), ("first_contact", [[0.25, 0.0], [0.0, 0.0]])):
        path = tmp_path / f"{mode}.toml"
        path.write_text(text.replace("[search]", f'[constraints]\nrobot_moving = "{mode}"\nmax_robot_moving_rate = '
                                                 f'0.25\n[search]'))
        pb = tune.load(path)
        assert pb.robot_moving == mode
        total, parts = ranking.excess(m, pb.constraints([]))
        rate, over = want
        np.testing.assert_allclose(parts["robot_moving_rate"], rate)
        np.testing.assert_allclose(total, over)
        harmed = racing.rates_of(m, pb.rates([]))["robot_moving"]
        np.testing.assert_array_equal(harmed, (every if mode == "every_onset" else first) > 0)


def test_gradient_refinement_follows_a_finite_difference_checked_gradient(tmp_path, monkeypatch):
    """With model error drawn (one compiled value-and-gradient for every check): the gradient
    through the whole closed loop is finite (zero vectors, q_v = q_r and an arm at rest, must not
    make it NaN: geometry.safe_norm; nor a switched-off DSM term's +inf, nor a torque margin
    recomputed with other rounding: both made it NaN with the suite's unoptimised backend, see
    conftest, until dsm._margin's inner where and scalar.min_of) and agrees with central
    differences of the same program's values; the gradient path runs the same scenarios, people and draws as the batch (its value
    at the start is the search's best training objective); a step is kept only if it helps."""
    path = tmp_path / "p.toml"
    text = PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method="cmaes").replace("[search]", MISMATCH).replace(
        "generations = 2", "generations = 1\nrefine_steps = 2\nrefine_lr = 0.05")
    path.write_text(text)
    compiled, starts = [], []

    def spied(f, _orig=refine.gradient_of):
        compiled.append(_orig(f))
        return lambda u: starts.append(u) or compiled[-1](u)

    monkeypatch.setattr(refine, "gradient_of", spied)
    pb = tune.load(path)
    res = tune.run(pb, tmp_path / "out", quiet=True)
    ref = res["refinement"]

    (vg,), u = compiled, starts[0]  # one compiled program; the refinement's start point
    value, grad = vg(u)
    grad = np.asarray(grad)
    h = 1e-3
    fd = np.array([(float(vg(u.at[i].add(h))[0]) - float(vg(u.at[i].add(-h))[0])) / (2 * h) for i in range(u.shape[0])])
    assert np.all(np.isfinite(grad)), grad
    assert float(value) == pytest.approx(ref["start_objective"], rel=1e-9)
    assert np.abs(fd).max() > 1e-3, f"the knobs must matter here: {fd}"
    # piecewise smooth (max, clip in the law): central differences agree to ~1e-3 of |∇|
    np.testing.assert_allclose(grad, fd, rtol=0.02, atol=1e-3 * np.abs(fd).max())
    assert len(ref["steps"]) == 2 and all(np.isfinite(s["gradient_norm"]) for s in ref["steps"])
    assert ref["steps"][0]["objective_before"] == pytest.approx(ref["start_objective"], rel=1e-9), \
        "the gradient path must evaluate the same scenarios (people and draws) as the search"
    # a step is kept only if feasible and better: the best never gets worse, and it is the best kept step
    assert ref["final_best_objective"] <= ref["start_objective"]
    kept = [s["objective"] for s in ref["steps"] if s["feasible"]] + [ref["start_objective"]]
    assert ref["final_best_objective"] == min(kept)
    assert ref["helped"] == (ref["final_best_objective"] < ref["start_objective"])
    cands = pq.read_table(tmp_path / "out" / "candidates.parquet").to_pydict()
    assert len(cands["candidate"]) == 4 + 2, "each refinement step is evaluated and recorded"
    assert res["best_on_training"]["objective"] == ref["final_best_objective"]


def test_maximising_a_free_parameter_picks_the_largest_feasible_value(tmp_path):
    """Guideline 6's form: the objective is a knob itself (E_term there; κ_s here, on the
    tiny problem's compiled shapes), the constraints the robot's fail-safe limits."""
    text = PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method="sobol").replace(
        'metric = "tracking_error_integral"', 'maximize = "erg.kappa_s"').replace(
        "[train]", '[constraints]\nstatic = "fail_safe"\n[train]')
    path = tmp_path / "p.toml"
    path.write_text(text)
    pb = tune.load(path)
    assert pb.maximize == "erg.kappa_s" and pb.static == "fail_safe"
    res = tune.run(pb, tmp_path / "out", quiet=True)
    cands = pq.read_table(tmp_path / "out" / "candidates.parquet").to_pydict()
    feas = [k for k, f in zip(cands["erg.kappa_s"], cands["feasible"]) if f]
    assert feas and res["best_on_training"]["erg.kappa_s"] == max(feas)
    assert res["validation"]["tuned"]["objective_mean"] == pytest.approx(-max(feas))
    # nothing to follow by gradient when the objective is the knob itself
    assert "nothing to follow" in refine.refine(pb, None, None, None, [], None, None, print)["skipped"]

    for bad, match in (('maximize = "erg.kappa_c"', r"objective.maximize = 'erg.kappa_c': must be one of the free"),
                       ('maximize = "erg.kappa_s"\nmetric = "min_dsm"', "either metric = METRIC .* or maximize")):
        path.write_text(text.replace('maximize = "erg.kappa_s"', bad))
        with pytest.raises(ErgJaxError, match=match):
            tune.load(path)
    path.write_text(text.replace('static = "fail_safe"', 'static = "reflex"'))
    with pytest.raises(ErgJaxError, match="constraints.static = 'reflex': must be 'guarded'.*'fail_safe'"):
        tune.load(path)


def test_pd_gains_are_knobs_per_joint(tmp_path):
    """K_P and K_D as free parameters, one joint at a time (indexed from 0 like the config's
    arrays, so a range error names the same element): the batch carries the value in that
    element only, the exported controller has it, every other gain is the base one."""
    from erg_jax import config
    from erg_jax.batch import evaluate, knobs

    cfg = config.load(ROOT / "configs" / "exp5.toml")
    ex = config.build(cfg, backend="jax")
    batch = evaluate.stack_params(ex.params, {"kp[1]": [80.0, 200.0], "kd[1]": [4.0, 12.0], "kappa_s": [10.0, 20.0]})
    kp, kd = np.asarray(batch.kp), np.asarray(batch.kd)
    want = np.tile(np.asarray(cfg.pd["kp"]), (2, 1))
    want[:, 1] = [80.0, 200.0]
    np.testing.assert_array_equal(kp, want)
    assert kd[:, 1].tolist() == [4.0, 12.0] and np.all(kd[:, [0, 2, 3, 4, 5, 6]] == np.asarray(cfg.pd["kd"])[[0, 2, 3, 4, 5, 6]])
    one = evaluate.set_params(ex.params, {"kp[1]": 80.0, "kappa_s": 10.0})
    assert np.asarray(one.kp).tolist() == want[0].tolist() and float(one.kappa_s) == 10.0
    assert "pd.kd[6]" in knobs.sweepable() and "pd.kp[7]" not in knobs.sweepable() and knobs.knob_value(cfg, "pd.kp[3]") == cfg.pd["kp"][3]

    text = PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method="sobol").replace(
        '"erg.zeta_s" = { min = 0.2, max = 0.6 }', '"pd.kp[1]" = { min = 60.0, max = 240.0, scale = "log" }')
    path = tmp_path / "p.toml"
    path.write_text(text)
    res = tune.run(tune.load(path), tmp_path / "out", quiet=True)
    best = res["best_on_training"]
    tuned = export.load(tmp_path / "out" / "tuned.toml")
    assert tuned.pd["kp"][1] == pytest.approx(best["pd.kp[1]"])
    assert [k for i, k in enumerate(tuned.pd["kp"]) if i != 1] == [k for i, k in enumerate(cfg.pd["kp"]) if i != 1]
    assert res["validation"]["base"]["parameters"]["pd.kp[1]"] == cfg.pd["kp"][1]
    path.write_text(text.replace('min = 60.0, max = 240.0, scale = "log"', 'min = -5.0, max = 240.0'))
    with pytest.raises(ErgJaxError, match=r"free.'pd.kp\[1\]'.*the end -5.0 is not allowed.*pd.kp\[1\] = -5.0: must be > 0"):
        tune.load(path)


MISMATCH = """[mismatch]
seed = 2
payload_mass = { min = 0.0, max = 6.0 }
friction_scale = { min = 0.5, max = 1.5 }
control_latency = { min = 0, max = 1 }
[run]
chunk = 2  # generations (8 pairs), validation (6) and a refinement step (2) in one compiled program
[search]"""


def test_tuning_with_mismatch_validates_on_draws_it_never_saw(tmp_path, monkeypatch):
    """Training scenarios draw with the training seed as stream, validation ones with the
    validation seed; revalidate uses the validation draws; best.json and the manifest record
    the spec. (The gradient path's scenarios: test_gradient_refinement_follows_a_finite_difference_checked_gradient.)"""
    from erg_jax.batch import evaluate
    from erg_jax.sim import mismatch

    text = PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method="cmaes").replace("[search]", MISMATCH).replace(
        "generations = 2", "generations = 1")
    path = tmp_path / "p.toml"
    path.write_text(text)
    pb = tune.load(path)
    train, val = mismatch.draw(pb.mismatch, 2, 3, 0.01), mismatch.draw(pb.mismatch, 3, 1005, 0.01)
    assert not np.allclose(train["payload_mass"], val["payload_mass"][:2])
    seen = []
    real = evaluate.evaluate

    def spy(ex, params, tracks, keys, **kw):
        seen.append(kw.get("mismatch"))
        return real(ex, params, tracks, keys, **kw)

    monkeypatch.setattr(evaluate, "evaluate", spy)
    res = tune.run(pb, tmp_path / "out", quiet=True)
    assert len(seen) == 1 + 1, "one generation, one validation"
    for got, want in zip(seen, (train, val)):
        assert list(got) == list(want)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    record = {"spec": pb.mismatch, "train_stream": 3, "validation_stream": 1005}
    assert json.loads(json.dumps(res["mismatch"])) == json.loads(json.dumps(record))
    assert json.loads((tmp_path / "out" / "best.json").read_text())["mismatch"] == json.loads(json.dumps(record))
    assert json.loads((tmp_path / "out" / "manifest.json").read_text())["mismatch"] == json.loads(json.dumps(record))
    assert res["validation"]["mismatch"] == {"stream": 1005, "drawn": list(val), "scenarios": 3}

    def cut(ex, params, tracks, keys, **kw):  # revalidate: capture its evaluation, compile nothing
        seen.append(kw.get("mismatch"))
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "evaluate", cut)
    with pytest.raises(KeyboardInterrupt):
        tune.revalidate(tmp_path / "out", quiet=True)
    np.testing.assert_array_equal(seen[-1]["payload_mass"], val["payload_mass"])


def test_bad_mismatch_in_a_tuning_problem_is_named(tmp_path):
    text = PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method="cmaes")
    path = tmp_path / "p.toml"
    path.write_text(text.replace("[search]", "[mismatch]\ncount = 2\ndamping = 0.1\n[search]"))
    with pytest.raises(ErgJaxError, match=r"mismatch.count = 2: must equal validation.count = 3 \(one draw per person\)"):
        tune.load(path)
    no_train = text.replace("[train]\ncount = 2\nseed = 3\n", "")
    path.write_text(no_train.replace("[search]", "[mismatch]\ndamping = 0.1\n[search]"))
    with pytest.raises(ErgJaxError, match=r"mismatch.count = None: required without \[train\]"):
        tune.load(path)
    path.write_text(text.replace("[search]", "[mismatch]\nsensing_delay = { min = 0.0, max = 0.025 }\n[search]"))
    with pytest.raises(ErgJaxError, match=r"mismatch.sensing_delay.max = 0.025: must be a whole multiple"):
        tune.load(path)


RACING = """
name = "tiny-race"
base = "{base}"
overrides = """ + EXP5_TINY_TOML + """
[free]
"erg.kappa_s" = {{ min = 40.0, max = 400.0, scale = "log" }}
"erg.zeta_s" = {{ min = 0.2, max = 0.6 }}
[objective]
metric = "tracking_error_integral"
[constraints]
max_robot_moving_rate = 0.5
robot_moving = "every_onset"  # what the planted harms below are counted as
max_static_rate = 0.5
[train]
count = 8
seed = 3
[validation]
count = 8  # the tuned and the base setting on 8 people: 16 pairs, the race rounds' chunk (one compiled program)
seed = 1005
[search]
method = "cmaes"
population = 4
generations = 1
racing = true
race_start = 4
"""


def test_a_racing_tuner_bounds_its_rates_and_counts_its_rollouts(tmp_path, monkeypatch):
    """The race's record against candidates.parquet: each candidate's scenarios and exact upper
    bounds (Clopper–Pearson one-sided 95 %) recomputed by hand from the per-scenario metrics the
    race was given (its harms counted here, the bounds from scipy's beta), the winner certified
    (every bound within its maximum), the rollouts spent at most the exhaustive ones. The tiny
    problem's people never reach the robot in 0.6 s, so harms of each kind are planted in the
    metrics the race is given. Fails on a non-finite rollout not counted as a static harm
    (racing.rates_of) and on the robot-moving harm read from first_contact_robot_moving where the
    problem counts every onset."""
    from scipy import stats as sp

    from erg_jax import config
    from erg_jax.batch.limits import guarded
    from erg_jax.batch.search import racing

    path = tmp_path / "p.toml"
    path.write_text(RACING.format(base=ROOT / "configs" / "exp5.toml"))
    pb = tune.load(path)
    assert pb.racing and pb.rates(["violation_torque"]).max_robot_moving == 0.5
    blocks, real_race = [], racing.race

    static = guarded(config.load(ROOT / "configs" / "exp5.toml", EXP5_TINY).erg["dsm"])
    # (race candidate, scenario) → the harm planted there: the people never reach the robot in 0.6 s
    planted = {(0, 1): ("contact_robot_moving", 1), (1, 2): ("contact_energy_ratio_max", 2.0),
               (1, 5): (static[0], 0.1), (2, 0): ("contact_robot_moving", 1), (2, 3): ("contact_robot_moving", 2),
               (3, 6): ("nonfinite", True)}

    def spied(n, scenarios, evaluate, *a, **k):  # what each candidate's scenarios gave, block by block
        def recorded(cands, lo, hi):
            m = {key: np.array(v) for key, v in evaluate(cands, lo, hi).items()}
            for (c, sc), (key, value) in planted.items():
                if c in cands and lo <= sc < hi:
                    m[key][list(cands).index(c), sc - lo] = value
            blocks.append((list(cands), lo, hi, m))
            return m
        return real_race(n, scenarios, recorded, *a, **k)

    monkeypatch.setattr(racing, "race", spied)
    res = tune.run(pb, tmp_path / "out", quiet=True)
    race = res["racing"]
    cands = pq.read_table(tmp_path / "out" / "candidates.parquet").to_pydict()
    assert race["rollouts"] == sum(int(s) for s in cands["scenarios_seen"]) <= race["exhaustive_rollouts"] == 4 * 8
    allowed = [i for i in range(4) if not cands["rejected"][i]]
    counted = 0
    for j, i in enumerate(allowed):
        rows = sorted(((lo, hi, {key: v[c.index(j)] for key, v in m.items()}) for c, lo, hi, m in blocks if j in c),
                      key=lambda r: r[0])
        assert [lo for lo, _, _ in rows] == [0] + [hi for _, hi, _ in rows[:-1]], "contiguous from scenario 0"
        n = rows[-1][1]
        assert int(cands["scenarios_seen"][i]) == n
        m = {key: np.concatenate([r[2][key] for r in rows]) for key in rows[0][2]}
        harms = {"robot_moving": m["contact_robot_moving"] > 0, "energy": m["contact_energy_ratio_max"] > 1.0,
                 "static": m["nonfinite"].astype(bool) | np.any([m[key] > 0 for key in static], axis=0)}
        for name, h in harms.items():
            k = int(h.sum())
            counted += k
            want = 1.0 if k == n else float(sp.beta.ppf(0.95, k + 1, n - k))
            assert cands[f"{name}_upper95"][i] == pytest.approx(want, abs=1e-12), (i, name, k, n)
        assert cands["min_distance_mean"][i] == pytest.approx(np.mean(m["min_distance"]), rel=1e-12)
    assert counted >= 4, "the bounds must be checked where the counts are not 0"
    best = res["best_on_training"]
    assert best["feasible"] and best["scenarios_seen"] == 8
    assert best["robot_moving_upper95"] <= 0.5 and best["static_upper95"] <= 0.5
    text = RACING.format(base=ROOT / "configs" / "exp5.toml")
    with pytest.raises(ErgJaxError, match=r"search.race_start = 40: must be at most train.count = 8"):
        tune.loads(text.replace("race_start = 4", "race_start = 40"), str(path))
    with pytest.raises(ErgJaxError, match=r"search.adversary = 5: needs racing = true"):
        tune.loads(text.replace("racing = true", "adversary = 5"), str(path))


def test_an_interrupted_tuning_run_resumes_without_evaluating_its_finished_generations(tmp_path, monkeypatch):
    """Generation 3 of 3 interrupted: the folder's chunks hold generations 1-2 (the results store's),
    a plain rerun is refused (the folder is named), and --resume evaluates only what was left and
    writes the candidates, best and validation of an uninterrupted run, bit for bit."""
    from erg_jax.batch import evaluate

    path = tmp_path / "p.toml"
    path.write_text(PROBLEM.format(base=ROOT / "configs" / "exp5.toml", method="cmaes").replace(
        "generations = 2", "generations = 3"))
    pb = tune.load(path)
    calls, real = [], evaluate.evaluate

    def counted(*a, **k):
        calls.append(1)
        if stop_at and len(calls) == stop_at:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(evaluate, "evaluate", counted)
    stop_at = 0
    whole = tune.run(pb, tmp_path / "whole", quiet=True)
    n_whole = len(calls)
    calls.clear()
    stop_at = 3  # one batched evaluation a generation: the third is generation 3's
    with pytest.raises(KeyboardInterrupt):
        tune.run(pb, tmp_path / "cut", quiet=True)
    assert sorted(p.name for p in (tmp_path / "cut" / "chunks").iterdir()) == ["chunk-00000.npz", "chunk-00001.npz"]
    assert not (tmp_path / "cut" / "best.json").exists()
    with pytest.raises(ErgJaxError, match=r"cut: results folder exists and holds an interrupted run .*; pass --resume"):
        tune.run(pb, tmp_path / "cut", quiet=True)
    other = tune.loads(pb.text.replace("seed = 3", "seed = 4"), pb.source)
    with pytest.raises(ErgJaxError, match="the stored chunks were made with other inputs: tuning problem changed"):
        tune.run(other, tmp_path / "cut", resume=True, quiet=True)
    calls.clear()
    stop_at = 0
    resumed = tune.run(pb, tmp_path / "cut", resume=True, quiet=True)
    assert len(calls) == n_whole - 2, "generations 1-2 must not be evaluated again"
    a = pq.read_table(tmp_path / "whole" / "candidates.parquet").to_pydict()
    b = pq.read_table(tmp_path / "cut" / "candidates.parquet").to_pydict()
    assert a == b
    assert resumed["best_on_training"] == whole["best_on_training"]
    assert resumed["validation"] == whole["validation"]
    assert resumed["generations"] == whole["generations"] == {"run": 3, "planned": 3, "stopped": "completed"}
