"""People and model error as one unit cube: its points reproduce the sampled sets; the people
falsifier (random mode against a loop of single rollouts, CMA-ES, resume, replay) and the
estimator (plain Monte Carlo against the same loop; importance sampling's folder and resume)."""

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest

from erg_jax import config
from erg_jax.batch import evaluate, limits, replay, sections
from erg_jax.batch.adversary import estimate, falsify, people
from erg_jax.errors import InputError
from erg_jax.sim import metrics, rollout as simulate

from problems import EXP5, EXP5_TINY

N = 8


@pytest.fixture(scope="module")
def cfg():
    return config.load(EXP5, EXP5_TINY)


@pytest.fixture(scope="module")
def space(cfg):
    return people.space(cfg, mismatch="realistic", mismatch_seed=7)


def test_a_sampled_sets_points_give_its_people_and_its_model_error(cfg, space):
    """Space.points(count, seed) → the tracks config.sample_people makes for {count, seed} and the
    draws a sweep makes for them (mismatch stream = the people's seed), exactly."""
    ex0 = config.experiment(cfg)
    w = [sections.DEFAULT_WEIGHTS[k] for k in sections.FAMILY_NAMES]
    _, tracks, _ = config.sample_people(ex0, {"count": 5, "seed": 4, "weights": w})
    u = space.points(5, 4)
    assert u.shape == (5, space.dim) and space.dim == 13 + len(space.varying) and len(space.coordinates) == space.dim
    for a, b in zip(jax.tree.leaves(tracks), jax.tree.leaves(space.tracks(u))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12)
    want = sections.mismatch_draws({**space.mismatch, "count": None}, {"count": 5, "seed": 4}, ex0.t_erg)
    got = space.values(u)
    assert set(got) == set(want) and all(np.array_equal(got[k], want[k]) for k in want)
    assert "control_latency" not in space.varying and np.all(got["control_latency"] == 1.0)  # fixed: no coordinate


@pytest.fixture(scope="module")
def random_run(cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("people") / "random"
    f = falsify.run_people(EXP5, EXP5_TINY, n=N, seed=3, mismatch="realistic", mismatch_seed=7, chunk=4, out=out,
                           quiet=True)
    return out, f


def test_random_mode_equals_a_loop_of_single_rollouts(cfg, space, random_run):
    """Each stored rollout against its person and model error rebuilt from its point and simulated
    alone: every scalar metric, the harm score and the harm."""
    out, f = random_run
    table = pq.read_table(out / "metrics.parquet").to_pydict()
    assert table["scenario"] == list(range(N)) and f["n"] == N and f["people"]
    from erg_jax.batch import cube

    u = cube.streams(3, range(N), space.dim)
    np.testing.assert_array_equal(np.stack([table[f"u.{c}"] for c in space.coordinates], axis=1), u)
    ex = space.ex
    tracks, values = space.tracks(u), space.values(u)
    single = jax.jit(simulate.rollout, static_argnums=3)
    drawn = {k: jnp.asarray(v) for k, v in values.items()}
    robot_cfg = evaluate.true_robot(ex)
    world_of = jax.jit(lambda s: evaluate.world_of(ex, tracks, drawn, robot_cfg, s))  # one program, not ~150
    for s in range(N):
        world = world_of(s)
        rec = single(ex.params, world, jax.random.key(s), ex.shape)
        want = metrics.summarize(rec, ex.ref_start, cfg.metrics["target_tolerance"], ex.t_erg, ex.body_mass,
                                 ex.energy_limit, cfg.metrics["moving_threshold"])
        for name, v in want.items():
            if np.ndim(v) == 0:
                np.testing.assert_allclose(table[name][s], float(v), rtol=1e-9, atol=1e-12, err_msg=f"{name}, {s}")
        arrays = {k: np.asarray(v) for k, v in want.items()}
        assert table["harm_margin"][s] == pytest.approx(float(people.scores(arrays, "robot_moving_contact", f["guarded"])))
        assert table["violation"][s] == bool(people.harmed(arrays, "robot_moving_contact", f["guarded"]))
        assert (table["harm_margin"][s] < 0) == table["violation"][s]
    # the replay of a stored rollout gives its metrics
    _, _, _, _, m = replay.replay(out, 0, 5)
    assert m["min_distance"] == pytest.approx(table["min_distance"][5], rel=1e-9)
    assert m["harm_margin"] == pytest.approx(table["harm_margin"][5], rel=1e-9)
    with pytest.raises(InputError, match=r"^--set = \['pd.kd=1'\]: .*not a falsifier's run of static worlds"):
        replay.replay(out, 0, 5, overrides=["pd.kd=1"])


def test_cmaes_people_search_stores_its_generations_and_resumes(tmp_path, monkeypatch):
    out = tmp_path / "cmaes"
    kw = dict(n=10, method="cmaes", seed=1, population=5, mismatch="none", out=out, quiet=True)

    def stop(i):
        if i == 0:
            raise KeyboardInterrupt

    monkeypatch.setattr(falsify, "_after_chunk", stop)
    with pytest.raises(KeyboardInterrupt):
        falsify.run_people(EXP5, EXP5_TINY, **kw)
    monkeypatch.setattr(falsify, "_after_chunk", lambda i: None)
    f = falsify.run_people(EXP5, EXP5_TINY, **kw, resume=True)
    table = pq.read_table(out / "metrics.parquet").to_pydict()
    assert table["search.generation"] == [0] * 5 + [1] * 5 and f["search"]["population"] == 5
    assert len(table["u.person.shoulder[0]"]) == 10 and "mismatch.payload_mass" not in table
    falsify.run_people(EXP5, EXP5_TINY, **{**kw, "out": tmp_path / "whole"})
    again = pq.read_table(tmp_path / "whole" / "metrics.parquet").to_pydict()
    np.testing.assert_array_equal(again["harm_margin"], table["harm_margin"])
    assert f["worst"]["harm_margin"] == min(table["harm_margin"])


def test_plain_monte_carlo_estimate_is_the_falsifiers_random_rate(random_run, tmp_path):
    """estimate --method mc on the same points (seed, N) as the random falsifier: the same harms,
    and the rate with its exact interval; every harm's count as the table's own columns give it
    (here 0 of 8: these people do not reach the robot in 0.6 s). Fails on a robot-moving harm
    read off its score rather than its count (``moving_contact_margin < 0.3`` in people.harmed:
    1 of 8), which the falsifier shares and ``first <= every`` passed."""
    out, f = random_run
    r = estimate.run(EXP5, EXP5_TINY, event="robot_moving_contact", method="mc", n=N, seed=3, mismatch="realistic",
                     mismatch_seed=7, chunk=4, out=tmp_path / "mc", quiet=True)
    assert r["rate"]["count"] == f["violation"]["count"] and r["rate"]["n"] == N
    a = pq.read_table(tmp_path / "mc" / "metrics.parquet").to_pydict()
    b = pq.read_table(out / "metrics.parquet").to_pydict()
    np.testing.assert_array_equal(a["harm_margin"], b["harm_margin"])
    assert set(a["weight"]) == {1.0}
    # the same rollouts validate the setting: every harm's rate and the tracking error, as the table has them
    rm = r["events"]["robot_moving_contact"]
    assert {k: rm[k] for k in r["rate"]} == r["rate"]
    from scipy import stats as sp  # the tuner's bound, from scipy's beta directly (k = 0: 1 − 0.05^(1/n))
    k = rm["count"]
    assert rm["upper95_one_sided"] == pytest.approx(sp.beta.ppf(0.95, k + 1, N - k) if k else 1 - 0.05 ** (1 / N))
    assert r["events"]["static"]["count"] == int(np.sum(people.harmed(
        {k: np.asarray(v) for k, v in a.items()}, "static", limits.guarded(config.load(EXP5, EXP5_TINY).erg["dsm"]))))
    first = r["events"]["robot_moving_first_contact"]  # the plant-independent count, from the table's own column
    assert first["count"] == int(np.sum(np.asarray(a["first_contact_robot_moving"]) > 0))
    every = (np.asarray(a["contact_robot_moving"]) > 0) | np.asarray(a["nonfinite"], bool)  # its own column
    assert rm["count"] == int(every.sum())
    assert r["plant"] == "jax"
    x = np.asarray(a["tracking_error_integral"])
    assert r["performance"]["tracking_error_integral"]["mean"] == pytest.approx(x.mean(), rel=1e-12)
    # what the command prints, also where a metric has no finite value (a mean of None is a dash, not a crash)
    r["performance"]["time_to_target_mean"] = {"mean": None, "ci95": [None, None], "n": N, "excluded": N}
    lines = estimate.summary_lines(dict(r, out=tmp_path / "mc"))
    assert any(line.startswith("  time_to_target_mean: — (n = 8, 8 not finite)") for line in lines), lines
    assert any(line.startswith(f"  tracking_error_integral: {x.mean():.4f} [") for line in lines), lines
    # the importance-sampling ceiling of the run, in its summary and read back from its folder alike
    c = estimate.ceiling_of(tmp_path / "mc")
    assert c["ratio_cross_validated"] == r["ceiling"]["ratio_cross_validated"]
    assert (c["ratio_cross_validated"] is None) == (r["rate"]["count"] < estimate.CEILING_FOLDS)


def test_importance_sampling_estimate_writes_its_stages_and_resumes(tmp_path, monkeypatch):
    kw = dict(event="static", method="ce", n=20, stages=1, seed=2, mismatch="none", chunk=10, quiet=True)

    def stop(i):
        if i == 0:
            raise KeyboardInterrupt

    monkeypatch.setattr(estimate, "_after_chunk", stop)
    with pytest.raises(KeyboardInterrupt):
        estimate.run(EXP5, EXP5_TINY, out=tmp_path / "ce", **kw)
    monkeypatch.setattr(estimate, "_after_chunk", lambda i: None)
    r = estimate.run(EXP5, EXP5_TINY, out=tmp_path / "ce", resume=True, **kw)
    whole = estimate.run(EXP5, EXP5_TINY, out=tmp_path / "whole", **kw)
    for k in ("estimate", "standard_error", "ess", "rollouts"):
        assert r[k] == whole[k], k
    with pytest.raises(InputError, match="method mc"):  # its points are not the base's: no ceiling from them
        estimate.ceiling_of(tmp_path / "ce")
    table = pq.read_table(tmp_path / "ce" / "metrics.parquet").to_pydict()
    assert len(table["stage"]) == r["rollouts"] == 40 and set(table["stage"]) == {0, 1}
    assert all(w == 1.0 for w, s in zip(table["weight"], table["stage"]) if s == 0)  # stage 0 is the uniform
    final = [(w, h) for w, h, s in zip(table["weight"], table["harm"], table["stage"]) if s == 1]
    assert r["estimate"] == pytest.approx(np.mean([w * h for w, h in final]))


@pytest.mark.parametrize("kw,match", [({"event": "bruise"}, "--event = 'bruise'"), ({"method": "mcmc"}, "--method"),
                                      ({"n": 1}, "--n = 1"), ({"mismatch": "wild"}, "--mismatch = 'wild'")])
def test_bad_estimate_inputs_are_named_before_anything_compiles(kw, match, tmp_path):
    args = {"event": "static", **kw}
    with pytest.raises(InputError, match=match):
        estimate.run(EXP5, EXP5_TINY, out=tmp_path / "x", quiet=True, **args)
    assert not (tmp_path / "x").exists()


def test_a_pools_pairs_equal_the_full_grid(space):
    """evaluate_pairs through people.pool: chosen (set, scenario) pairs against evaluate's grid."""
    import jax

    from erg_jax.batch import knobs

    u = space.points(4, 9)
    keys = jax.vmap(jax.random.key)(jnp.arange(4))
    params = evaluate.stack_params(space.ex.params, {knobs.knob_field("erg.kappa_s"): np.asarray([60.0, 150.0, 300.0])})
    grid = space.evaluate(params, u, keys=keys, chunk=4)  # 12 pairs in 3 chunks: the falsifier's program (random_run)
    p, s = np.asarray([2, 0, 1, 2, 0]), np.asarray([3, 1, 0, 0, 3])
    got = people.pool(space, u, keys)(params, p, s, chunk=4)  # 2 chunks, the last padded
    for name, v in grid.items():  # the same program on the same pairs: equal bit for bit
        np.testing.assert_array_equal(got[name], np.asarray(v)[p, s], err_msg=name)
