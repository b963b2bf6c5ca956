"""The falsifier: its worlds (admissible starts, reproducible from (seed, i)), random mode
against a loop of single rollouts, the signed plant margin against brute force, resume,
CMA-ES batching one population per evaluation, named errors, and the readers of its folder.

One small config and one compiled shape (chunks of 4 rollouts of 0.3 s) serve every run."""

import dataclasses
import json
import pathlib
import shutil

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pyarrow.parquet as pq
import pytest

from erg_jax import config
from erg_jax.app import cli, viz
from erg_jax.batch import cube, evaluate, replay
from erg_jax.batch.adversary import falsify, worlds
from erg_jax.batch.results import report, store
from erg_jax.errors import ConfigError, ErgJaxError, InputError
from erg_jax.law import dynamics, robot, settings
from erg_jax.sim import metrics, rollout as simulate

from mj_reference import gravity, separate_payload_model
from paths import REPO as ROOT

CONFIG = ROOT / "configs" / "exp3.toml"
#: every obstacle class guarded, so every kind of obstacle is drawn
OVERRIDES = ["scenario.duration=0.3", "erg.dsm=['torque','joint','joint_speed','wall','sphere','cylinder','energy']"]
#: one step, one obstacle of each class, centres drawn in a box around the arm (so many are pushed out)
RANGES = """
references = 1
step_start = 0.1
step_end = 0.5
walls = 1
spheres = 1
capsules = 1
center_min = [-0.3, -0.3, 0.2]
center_max = [0.6, 0.3, 0.9]
"""
N, CHUNK, SEED = 6, 4, 3


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """(ranges file, a finished random run's folder, its result)."""
    tmp = tmp_path_factory.mktemp("falsify")
    rng = tmp / "ranges.toml"
    rng.write_text(RANGES)
    out = tmp / "random"
    res = falsify.run(CONFIG, OVERRIDES, n=N, method="random", seed=SEED, ranges=rng, chunk=CHUNK, out=out, quiet=True)
    return rng, out, res


def _setup(rng):
    """What the falsifier builds (the nominal robot: the plant is the controller's model)."""
    cfg = config.load(CONFIG, list(falsify.CLEARED) + OVERRIDES)
    cfg = config.load(CONFIG, list(falsify.CLEARED) + OVERRIDES + falsify.nominal_overrides(cfg))
    ranges, _ = worlds.load_ranges(rng)
    layout = worlds.check_config(cfg, ranges)
    return cfg, ranges, layout, config.experiment(cfg, None)


def _world(ex, w, s):
    """Scenario s of generated worlds ``w`` as a World, by hand (not through world_of; indexed in
    numpy: eagerly, each jnp index is a small program to compile)."""
    at = lambda x: np.asarray(x)[s]  # noqa: E731
    return dataclasses.replace(ex.world, q0=at(w["q0"]), ref_q=at(w["ref_q"]), ref_start=at(w["ref_start"]),
                               obstacles=jax.tree.map(at, w["obstacles"]))


def _mujoco(robot_section):
    """MuJoCo C's model of a [robot] section (a point payload gets a tiny inertia, which
    MuJoCo requires and gravity does not see)."""
    rc = settings.robot_config(robot_section)
    rc = dataclasses.replace(rc, payload_inertia=np.where(np.arange(6) < 3, 1e-6, 0.0) + np.asarray(rc.payload_inertia))
    m = separate_payload_model(rc)
    return m, mujoco.MjData(m)


def _point_segment(p, a, b):
    ab = b - a
    ab2 = np.sum(ab * ab, -1)
    s = np.clip(np.sum((p - a) * ab, -1) / np.where(ab2 > 0.0, ab2, 1.0), 0.0, 1.0)
    return np.linalg.norm(a + s[..., None] * ab - p, axis=-1)


def test_worlds_are_admissible_reproducible_and_independent_of_n(small):
    rng, _, _ = small
    cfg, ranges, layout, ex = _setup(rng)
    assert (layout.references, layout.walls, layout.spheres, layout.capsules) == (1, 1, 1, 1)
    assert layout.dim == len(layout.coordinates) == 7 + 8 + 3 + 5 + 8
    u = cube.streams(SEED, range(37), layout.dim)
    np.testing.assert_array_equal(cube.streams(SEED, [17, 3], layout.dim), u[[17, 3]])  # (seed, i) only
    assert not np.array_equal(cube.streams(SEED + 1, [3], layout.dim), u[[3]])
    corners = np.stack([np.zeros(layout.dim), np.ones(layout.dim), np.full(layout.dim, 0.5)])
    u = np.concatenate([u, corners])  # 40 points, generated in batches of CHUNK (the runs' compiled shape)
    gen = worlds.generator(ex, ranges, layout)
    parts = [gen(u[i:i + CHUNK]) for i in range(0, len(u), CHUNK)]
    w = jax.tree.map(lambda *x: np.concatenate(x), *parts)
    again = gen(u[[5, 39, 0, 17]])
    for k in ("q0", "ref_q", "ref_start"):  # the same world, whatever batch it is drawn in
        np.testing.assert_allclose(np.asarray(again[k]), np.asarray(w[k])[[5, 39, 0, 17]], rtol=0, atol=1e-12,
                                   err_msg=k)
    assert np.asarray(w["admissible"]).all()

    # brute force, independent of the generator: each start at rest is inside every limit
    q0 = np.asarray(w["q0"])
    lo, hi = worlds.joint_range(cfg)
    assert (q0 > lo).all() and (q0 < hi).all()
    steps = np.asarray(w["ref_start"])
    n_up = ex.shape.n_updates
    assert (steps >= int(0.1 * n_up)).all() and (steps <= int(0.5 * n_up)).all()
    for which, rcfg in (("controller", cfg.robot), ("true robot", cfg.plant["robot"])):
        m, d = _mujoco(rcfg)
        g = np.stack([gravity(m, d, q) for q in q0])  # MuJoCo C
        assert (np.abs(g) <= ranges["hold_torque"] * robot.TAU_MAX + 1e-9).all(), which
    radii = np.asarray(cfg.plant["robot"]["link_radii"])
    pts = np.asarray(jax.vmap(lambda q: dynamics.points(ex.world.plant.arm, q))(jnp.asarray(q0)))  # (S, 8, 3)
    r_pt = np.concatenate([radii[:1], np.maximum(radii[:-1], radii[1:]), radii[-1:]])
    obs = jax.tree.map(np.asarray, w["obstacles"])
    wall = obs.wall_offset[:, 0, None] - np.einsum("spa,sa->sp", pts, obs.wall_normal[:, 0]) - r_pt[None]
    np.testing.assert_allclose(wall.min(axis=1), np.asarray(w["columns"]["world.wall1.gap"]), atol=1e-12)
    a, b = pts[:, :-1], pts[:, 1:]
    sph = (_point_segment(obs.sphere_center[:, None, 0], a, b) - radii[None]).min(axis=1) - obs.sphere_radius[:, 0]
    assert (sph >= np.asarray(w["columns"]["world.sphere1.gap"]) - 1e-9).all()
    lam = np.linspace(0.0, 1.0, 2001)[None, :, None]  # the capsule's axis sampled: a lower bound within h/2
    s0, s1 = obs.capsule_start[:, 0], obs.capsule_end[:, 0]
    along = s0[:, None] + lam * (s1 - s0)[:, None]  # (S, 2001, 3)
    cap = np.stack([(_point_segment(along, a[:, j][:, None], b[:, j][:, None]) - radii[j]).min(axis=1)
                    for j in range(7)], axis=1).min(axis=1) - obs.capsule_radius[:, 0]
    slack = 0.5 * np.linalg.norm(s1 - s0, axis=-1) / 2000
    assert (cap + slack >= np.asarray(w["columns"]["world.capsule1.gap"]) - 1e-9).all()
    pushed = np.asarray(w["columns"]["world.sphere1.push"]) > 0
    assert pushed.any() and (~pushed).any(), "the box around the arm makes some spheres start inside it"
    np.testing.assert_allclose(sph[pushed], np.asarray(w["columns"]["world.sphere1.gap"])[pushed], atol=1e-4)

    # a low holding-torque cap pulls starts towards the config's q0, still admissible
    low = {**ranges, "hold_torque": 0.4}  # the config's q0 needs 0.35 x tau_max on joint 4 (payload 2.5 kg)
    worlds.check_home(ex, low)
    with pytest.raises(ConfigError, match=r"scenario.q0\[3\] = .*holding torque there is 30.1 N·m, over"):
        worlds.check_home(ex, {**ranges, "hold_torque": 0.3})
    w2 = worlds.generator(ex, low, layout)(u[:CHUNK])
    pull = np.asarray(w2["columns"]["world.q0_pull"])
    assert np.asarray(w2["admissible"]).all() and pull.max() > 0
    m, d = _mujoco(cfg.robot)
    g = np.stack([gravity(m, d, q) for q in np.asarray(w2["q0"])])
    assert (np.abs(g) <= 0.4 * robot.TAU_MAX + 1e-9).all()


def test_random_mode_equals_a_loop_of_single_rollouts(small):
    rng, out, res = small
    cfg, ranges, layout, ex = _setup(rng)
    table = pq.read_table(out / "metrics.parquet").to_pydict()
    assert table["scenario"] == list(range(N)) and set(table["param_set"]) == {0}
    u = cube.streams(SEED, range(N), layout.dim)
    w = worlds.generator(ex, ranges, layout)(u)
    single = jax.jit(simulate.rollout, static_argnums=3)
    guarded = [simulate.VIOLATIONS.index(k) for k in res["guarded"]]
    for s in range(N):
        world = _world(ex, w, s)
        rec = single(ex.params, world, jax.random.key(s), ex.shape)
        want = metrics.summarize(rec, world.ref_start, cfg.metrics["target_tolerance"], ex.t_erg, None, None,
                                 cfg.metrics["moving_threshold"])  # inanimate obstacles
        for name, v in want.items():
            if np.ndim(v) == 0:
                np.testing.assert_allclose(table[name][s], float(v), rtol=1e-9, atol=1e-12, err_msg=f"{name}, world {s}")
        np.testing.assert_allclose(table["world.q0[2]"][s], float(world.q0[2]), rtol=0, atol=0)
        g = float(np.min(np.asarray(want["plant_margins"])[guarded]))
        np.testing.assert_allclose(table["guarded_margin"][s], g, rtol=1e-9, atol=1e-12)
        # the signed margin is the violation's sign-flipped twin, exactly, period by period
        np.testing.assert_array_equal(np.asarray(rec.violation), np.maximum(0.0, -np.asarray(rec.margin)))
    assert np.ptp(table["plant_margin"]) > 1e-3, "the worlds must differ"

    # evaluate(worlds=) itself, on the same compiled shape: each scenario's own ref_start times its steps
    own = {k: w[k][:CHUNK] for k in ("q0", "ref_q", "ref_start")}
    own["obstacles"] = jax.tree.map(lambda x: x[:CHUNK], w["obstacles"])
    keys = jax.vmap(jax.random.key)(jnp.arange(CHUNK))
    got = evaluate.evaluate(ex, jax.tree.map(lambda x: x[None], ex.params), keys=keys, worlds=own, chunk=CHUNK)
    for s in range(CHUNK):
        world = _world(ex, w, s)
        rec = single(ex.params, world, keys[s], ex.shape)
        ttt = metrics.time_to_target(rec, world.ref_start, cfg.metrics["target_tolerance"], ex.t_erg)
        mean, unsettled = metrics.time_to_target_statistics(ttt)
        np.testing.assert_allclose(got["time_to_target_mean"][0, s], np.asarray(mean), rtol=1e-12, equal_nan=True)
        assert got["time_to_target_unsettled"][0, s] == int(unsettled)
        assert got["plant_margins"].shape == (1, CHUNK, 7)
    with pytest.raises(ErgJaxError, match=r"worlds: 'plant' is not a World field a scenario may carry"):
        evaluate.evaluate(ex, jax.tree.map(lambda x: x[None], ex.params), worlds={"plant": 1})
    two = np.concatenate([np.asarray(w["ref_q"][:3])] * 2, axis=1)  # two references per world
    with pytest.raises(ErgJaxError, match=r"worlds\['ref_start'\]\[1\] = \[5, 2\]: the starts must not decrease"):
        evaluate.evaluate(ex, jax.tree.map(lambda x: x[None], ex.params),
                          worlds={"q0": w["q0"][:3], "ref_q": two, "ref_start": np.array([[0, 5], [5, 2], [1, 1]])})
    with pytest.raises(ErgJaxError, match=r"every field needs the same leading axis S"):
        evaluate.evaluate(ex, jax.tree.map(lambda x: x[None], ex.params),
                          worlds={"q0": w["q0"][:2], "ref_q": w["ref_q"][:3], "ref_start": w["ref_start"][:3]})


def test_plant_margin_against_brute_force_on_a_recorded_rollout():
    """With one plant step per ERG update (plant.dt = t_erg) the record holds every state
    the margins are taken over: recompute them from it in numpy and the published limits."""
    cfg = config.load(CONFIG, ["scenario.duration=0.6", "plant.dt=0.01", "scenario.walls=[]",
                               "scenario.references=[{time=0.05,q=[0.9,0.5,-0.3,-1.5,0.6,2.6,-0.5]}]",
                               "scenario.spheres=[{center=[0.35,0.25,0.45],radius=0.05}]",
                               "scenario.capsules=[{start=[0.5,-0.4,0.2],end=[0.5,0.1,0.2],radius=0.04}]"])
    ex = config.build(cfg, backend="jax")
    assert ex.shape.substeps == 1
    rec = jax.jit(simulate.rollout, static_argnums=3)(ex.params, ex.world, jax.random.key(0), ex.shape)
    r = jax.tree.map(np.asarray, rec)
    m = metrics.summarize(rec, ex.ref_start, 0.05, ex.t_erg)
    tw = r.ee_twist
    dist = np.concatenate([r.sphere_dist, r.capsule_dist], axis=1)
    raw = {  # limit − value, per element, class units
        "violation_torque": robot.TAU_MAX - np.abs(r.tau_cmd),
        "violation_joint": np.minimum(r.q - robot.Q_MIN, robot.Q_MAX - r.q),
        "violation_joint_speed": robot.QD_MAX - np.abs(r.qd),
        "violation_ee_linear_speed": robot.V_MAX - np.linalg.norm(tw[:, :3], axis=1, keepdims=True),
        "violation_ee_angular_speed": robot.W_MAX - np.linalg.norm(tw[:, 3:], axis=1, keepdims=True),
        "violation_wall": np.full((r.q.shape[0], 1), np.inf),  # no walls: nothing to violate
        "violation_obstacle": dist,
    }
    scale = {"violation_torque": robot.TAU_MAX, "violation_joint": 0.1, "violation_joint_speed": robot.QD_MAX,
             "violation_ee_linear_speed": 1.7, "violation_ee_angular_speed": 2.5, "violation_wall": 0.1,
             "violation_obstacle": 0.1}
    for j, k in enumerate(simulate.VIOLATIONS):
        np.testing.assert_allclose(r.margin[:, j], raw[k].min(axis=1), rtol=1e-12, atol=1e-12, err_msg=k)
        np.testing.assert_allclose(r.margin_scaled[:, j], (raw[k] / scale[k]).min(axis=1), rtol=1e-12, atol=1e-12,
                                   err_msg=k)
    brute = np.stack([(raw[k] / scale[k]).min() for k in simulate.VIOLATIONS])
    assert np.isinf(brute[5]) and int(m["plant_margin_class"]) != 5, "no walls: the wall class never binds"
    np.testing.assert_allclose(float(m["plant_margin"]), brute.min(), rtol=1e-12)
    assert int(m["plant_margin_class"]) == int(np.argmin(brute))
    np.testing.assert_allclose(np.asarray(m["plant_margins"]), brute, rtol=1e-12)
    worst = np.asarray(r.violation).max(axis=0)
    assert ((brute < 0) == (worst > 0)).all() and worst.max() > 0 and brute.min() < 0.5, (brute, worst)
    assert metrics.METRIC_UNITS["plant_margin"].startswith("1") and "plant_margin_class" in metrics.METRIC_UNITS


def test_resume_after_an_interruption_gives_the_same_table(small, tmp_path, monkeypatch):
    rng, whole, _ = small
    cut = tmp_path / "cut"

    def stop(i):
        raise KeyboardInterrupt

    monkeypatch.setattr(falsify, "_after_chunk", stop)
    with pytest.raises(KeyboardInterrupt):
        falsify.run(CONFIG, OVERRIDES, n=N, seed=SEED, ranges=rng, chunk=CHUNK, out=cut, quiet=True)
    assert [p.name for p in (cut / "chunks").glob("*.npz")] == ["chunk-00000.npz"]
    with pytest.raises(ErgJaxError, match=rf"cannot --resume: .*falsify spec changed: seed {SEED} -> {SEED + 1}.*world "
                                          r"draws changed"):  # the key that changed, with both values
        falsify.run(CONFIG, OVERRIDES, n=N, seed=SEED + 1, ranges=rng, chunk=CHUNK, out=cut, resume=True, quiet=True)
    calls = []
    monkeypatch.setattr(falsify, "_after_chunk", calls.append)
    falsify.run(CONFIG, OVERRIDES, n=N, seed=SEED, ranges=rng, chunk=CHUNK, out=cut, resume=True, quiet=True)
    assert calls == [1], "only the missing chunk is computed"
    a, b = pq.read_table(whole / "metrics.parquet").to_pydict(), pq.read_table(cut / "metrics.parquet").to_pydict()
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k], float), np.asarray(b[k], float), err_msg=k)
    assert json.loads((cut / "manifest.json").read_text())["resumed_with"] == [0]
    with pytest.raises(ErgJaxError, match="results folder exists and holds a complete run .*; pass --force"):
        falsify.run(CONFIG, OVERRIDES, n=N, seed=SEED, ranges=rng, chunk=CHUNK, out=cut, quiet=True)
    with pytest.raises(ErgJaxError, match="a results folder of 'erg-jax falsify', not of 'erg-jax sweep'"):
        store.manifest(cut)  # a sweep's resume refuses it


def test_cmaes_evaluates_each_population_in_one_call_and_resumes(small, tmp_path, monkeypatch):
    rng, _, _ = small
    sizes = []
    real = evaluate.evaluate

    def spy(ex, params, tracks=None, keys=None, **kw):
        sizes.append(int(kw["worlds"]["q0"].shape[0]))
        return real(ex, params, tracks, keys, **kw)

    monkeypatch.setattr(evaluate, "evaluate", spy)
    kw = {"n": 10, "method": "cmaes", "seed": 1, "ranges": rng, "chunk": CHUNK, "population": 4, "quiet": True}
    res = falsify.run(CONFIG, OVERRIDES, out=tmp_path / "whole", **kw)
    assert sizes == [4, 4, 4], "one evaluate call per population; the last evaluated whole"
    t = pq.read_table(tmp_path / "whole" / "metrics.parquet").to_pydict()
    assert t["search.generation"] == [0] * 4 + [1] * 4 + [2] * 2 and t["scenario"] == list(range(10))
    viol = np.asarray(t["violation"], bool)
    assert res["violation"]["count"] == int(viol.sum()) and res["violation"]["n"] == 10
    assert res["first_violation_after"] == (int(np.argmax(viol)) + 1 if viol.any() else None)
    assert res["worst"]["guarded_margin"] == pytest.approx(min(t["guarded_margin"]))
    assert all(0.0 <= x <= 1.0 for x in t["world.q0_pull"])
    # a searched world replays without its chunk (results folders drop them): from metrics.parquet's u.* columns
    shutil.copytree(tmp_path / "whole", tmp_path / "kept", ignore=shutil.ignore_patterns("chunks"))
    for s in (5, 9):  # generation 1, and the last (partial) population's
        _, _, _, _, m = replay.replay(tmp_path / "kept", 0, s)
        for name in ("guarded_margin", "plant_margin", "tracking_error_integral"):
            assert m[name] == pytest.approx(t[name][s], rel=1e-9, abs=1e-12), (name, s)
    old = pq.read_table(tmp_path / "kept" / "metrics.parquet")  # a folder written before the u.* columns
    pq.write_table(old.select([c for c in old.column_names if not c.startswith("u.")]), tmp_path / "kept" / "metrics.parquet")
    with pytest.raises(ErgJaxError, match=r"chunk-00001.npz: missing: .*has no u.\* columns.*--resume the run"):
        replay.replay(tmp_path / "kept", 0, 5)

    monkeypatch.setattr(falsify, "_after_chunk", lambda i: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        falsify.run(CONFIG, OVERRIDES, out=tmp_path / "cut", **kw)
    monkeypatch.setattr(falsify, "_after_chunk", lambda i: None)
    falsify.run(CONFIG, OVERRIDES, out=tmp_path / "cut", resume=True, **kw)
    b = pq.read_table(tmp_path / "cut" / "metrics.parquet").to_pydict()
    for k in t:
        np.testing.assert_array_equal(np.asarray(t[k], float), np.asarray(b[k], float), err_msg=k)
    assert sizes == [4, 4, 4, 4, 4, 4], "the resume re-ranks generation 0 from its chunk, evaluates 1 and 2"


def test_bad_inputs_are_named_before_compiling(tmp_path, capsys):
    cfg = config.load(CONFIG, list(falsify.CLEARED) + OVERRIDES)
    cases = [
        ("wall_gap_min = -0.1", r"ranges.wall_gap_min = -0.1: must be > 0.0"),
        ("wall_gaps_max = 0.1", r"ranges.wall_gaps_max = 0.1: unknown key; did you mean 'wall_gap_max'\?"),
        ("sphere_radius_min = 0.2\nsphere_radius_max = 0.1",
         r"ranges.sphere_radius_max = 0.1: must be >= ranges.sphere_radius_min = 0.2"),
        ("references = 9", r"ranges.references = 9: must be an integer <= 8"),
    ]
    for text, message in cases:
        path = tmp_path / "bad.toml"
        path.write_text(text)
        with pytest.raises(ConfigError, match=message):
            worlds.load_ranges(path)
    ranges, _ = worlds.load_ranges(None)
    with pytest.raises(ConfigError, match=r"ranges.q0_margin = 1.6: must leave room in joint 3's range"):
        worlds.check_config(cfg, {**ranges, "q0_margin": 1.6})
    with pytest.raises(ConfigError, match=r"ranges.references = 8: must be at most 7: the ERG updates"):
        worlds.check_config(config.load(CONFIG, list(falsify.CLEARED) + ["scenario.duration=0.12"]),
                             {**ranges, "references": 8})
    exp3 = config.load(CONFIG, list(falsify.CLEARED))  # its DSM guards walls, not spheres
    assert dataclasses.astuple(worlds.check_config(exp3, ranges)) == (2, 1, 0, 0)
    with pytest.raises(ConfigError, match=r"ranges.spheres = 1: must be 0: the config's DSM does not guard them"):
        worlds.check_config(exp3, {**ranges, "spheres": 1})
    with pytest.raises(ConfigError, match=r"human = 'reach': falsify searches static worlds"):
        worlds.check_config(config.load(ROOT / "configs" / "exp5.toml"), ranges)
    with pytest.raises(InputError, match=r"--n = 0: must be a positive number of rollouts"):
        falsify.run(CONFIG, OVERRIDES, n=0, out=tmp_path / "x")
    shipped, _ = worlds.load_ranges(ROOT / "configs" / "falsify" / "ranges.toml")  # the example file
    assert shipped["step_max"] == 1.5 and worlds.check_config(exp3, shipped).walls == 1
    # through the CLI: status 2, the message, no folder
    bad = tmp_path / "bad.toml"
    bad.write_text("walls = -1")
    assert cli.main(["falsify", str(CONFIG), "--ranges", str(bad), "--out", str(tmp_path / "cli")]) == 2
    assert "ranges.walls = -1: must be an integer >= 0" in capsys.readouterr().err
    assert not (tmp_path / "cli").exists()


def test_report_replay_and_viz_read_the_folder(small, tmp_path, capsys):
    _, out, res = small
    text = report.markdown(out)
    assert "# Falsification report" in text and "## Falsification" in text and "Clopper–Pearson" in text
    assert f"Violation rate: {res['violation']['count']}/{N}" in text and "**guarded_margin** (lowest)" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["falsify"]["violation"]["n"] == N and len(summary["parameter_sets"]) == 1
    assert (out / "falsify.png").stat().st_size > 0 and (out / "distributions.png").stat().st_size > 0
    entries = viz.viz(out, "plant_margin", 1, out=tmp_path / "viz", quiet=True)
    assert entries[0]["match"], entries[0]["mismatch"]  # the replay reproduces the stored metrics
    worst = int(np.argmin(pq.read_table(out / "metrics.parquet").to_pydict()["plant_margin"]))
    assert entries[0]["scenario"] == worst
    assert cli.main(["replay", str(out), "--param-set", "0", "--scenario", "1", "--out", str(tmp_path / "one")]) == 0
    m = json.loads((tmp_path / "one" / "metrics.json").read_text())
    want = pq.read_table(out / "metrics.parquet").to_pydict()
    for k in ("plant_margin", "guarded_margin", "min_wall_distance", "tracking_error_integral"):
        assert m[k] == pytest.approx(want[k][1], rel=1e-9, abs=1e-12), k
    assert cli.main(["replay", str(out), "--param-set", "1", "--scenario", "0"]) == 2
    assert "param_set = 1: must be in 0..0" in capsys.readouterr().err
    with pytest.raises(ErgJaxError, match=r"--by = 'plant_margn': .*allowed: .*guarded_margin"):
        viz.worst_rollouts(out, "plant_margn", 1)
    assert not any(c.startswith(("world.", "u.")) for c in viz._metric_columns(want))


def test_the_nominal_robot_is_the_controllers_model_and_true_keeps_the_plant():
    cfg = config.load(CONFIG, list(falsify.CLEARED) + OVERRIDES + ["erg.link_radii=[0.01,0.02,0.03,0.04,0.05,0.06,0.07]",
                                                                  "plant.latency=1", "plant.erg_delay=1"])
    nominal = config.load(CONFIG, list(falsify.CLEARED) + OVERRIDES + ["erg.link_radii=[0.01,0.02,0.03,0.04,0.05,0.06,0.07]",
                                                                      "plant.latency=1", "plant.erg_delay=1"]
                          + falsify.nominal_overrides(cfg))
    assert nominal.plant["robot"] == {**cfg.robot, "link_radii": [0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07]}
    assert cfg.plant["erg_delay"] == 1 and nominal.plant["erg_delay"] == 0
    assert nominal.plant["latency"] == 0 and nominal.erg == cfg.erg and nominal.robot == cfg.robot
    assert cfg.plant["robot"]["link_radii"] == [0.135, 0.110, 0.110, 0.086, 0.086, 0.085, 0.112]  # true: physical
    with pytest.raises(ErgJaxError, match=r"robot = 'ideal': must be one of \['nominal', 'true'\]"):
        falsify.run(CONFIG, OVERRIDES, n=4, robot="ideal")


def test_true_robot_worlds_with_drawn_model_error_equal_a_loop_of_single_rollouts(small, tmp_path):
    """--robot true --mismatch realistic: world i carries the preset's draw i (the same values
    mismatch.draw gives scenario i), and each world's metrics are a single rollout of that world
    with its draw applied by mismatch.apply; model error on the nominal robot is refused."""
    from erg_jax.batch.adversary import people
    from erg_jax.sim import mismatch

    rng, _, _ = small
    n = 2
    res = falsify.run(CONFIG, OVERRIDES, n=n, method="random", seed=SEED, ranges=rng, chunk=n, out=tmp_path / "true",
                      quiet=True, robot="true", mismatch="realistic", mismatch_seed=5)
    spec = people.mismatch_spec("realistic", 5)
    assert res["robot"] == "true" and res["mismatch"] == spec
    cfg = config.load(CONFIG, list(falsify.CLEARED) + OVERRIDES)
    ex = config.experiment(cfg, None)
    values = mismatch.draw(spec, n, 0, ex.t_erg)
    table = pq.read_table(tmp_path / "true" / "metrics.parquet").to_pydict()
    for k, v in values.items():
        np.testing.assert_array_equal(table[f"mismatch.{k}"], v)
    ranges, _ = worlds.load_ranges(rng)
    layout = worlds.check_config(cfg, ranges)
    w = worlds.generator(ex, ranges, layout)(cube.streams(SEED, range(n), layout.dim))
    robot_cfg = settings.robot_config(cfg.plant["robot"])
    single = jax.jit(simulate.rollout, static_argnums=3)
    apply = jax.jit(lambda world, v: mismatch.apply(world, v, robot_cfg, t_erg=ex.t_erg))  # one program, not ~100
    changed = []
    for s in range(n):
        world = apply(_world(ex, w, s), {k: jnp.asarray(v[s]) for k, v in values.items()})
        rec = single(ex.params, world, jax.random.key(s), ex.shape)
        want = metrics.summarize(rec, world.ref_start, cfg.metrics["target_tolerance"], ex.t_erg, None, None,
                                 cfg.metrics["moving_threshold"])
        for name in ("plant_margin", "tracking_error_integral", "min_wall_distance", "violation_torque"):
            np.testing.assert_allclose(table[name][s], float(want[name]), rtol=1e-9, atol=1e-12, err_msg=f"{name}, {s}")
        plain = single(ex.params, _world(ex, w, s), jax.random.key(s), ex.shape)
        changed.append(abs(float(np.asarray(plain.q)[-1, 1]) - float(np.asarray(rec.q)[-1, 1])))
    assert max(changed) > 1e-6, f"the drawn model error must change the rollouts: {changed}"
    # replay as results folders are kept, without their chunks: world 1 rebuilt from its stream, its draw applied
    shutil.rmtree(tmp_path / "true" / "chunks")
    _, _, _, _, m = replay.replay(tmp_path / "true", 0, 1)
    for name in ("plant_margin", "tracking_error_integral", "min_wall_distance"):
        assert m[name] == pytest.approx(table[name][1], rel=1e-9, abs=1e-12), name
    # the same world under another setting (a softer K_D): equal to that setting's own run of these worlds
    kd = ["pd.kd=[4.0, 4.0, 4.0, 3.0, 1.0, 1.0, 0.5]"]
    other = falsify.run(CONFIG, OVERRIDES + kd, n=n, method="random", seed=SEED, ranges=rng, chunk=n,
                        out=tmp_path / "kd", quiet=True, robot="true", mismatch="realistic", mismatch_seed=5)
    assert other["robot"] == "true"
    want = pq.read_table(tmp_path / "kd" / "metrics.parquet").to_pydict()
    _, _, _, _, m = replay.replay(tmp_path / "true", 0, 1, overrides=kd)
    for name in ("plant_margin", "tracking_error_integral", "min_wall_distance"):
        assert m[name] == pytest.approx(want[name][1], rel=1e-9, abs=1e-12), name
    assert m["tracking_error_integral"] != pytest.approx(table["tracking_error_integral"][1], rel=1e-6)
    with pytest.raises(ConfigError, match=r"erg.kappa_xx = 1.0: unknown key"):  # a bad key is named before anything is built
        replay.replay(tmp_path / "true", 0, 1, overrides=["erg.kappa_xx=1.0"])
    with pytest.raises(InputError, match=r"--mismatch = 'realistic': needs --robot true"):
        falsify.run(CONFIG, OVERRIDES, n=2, out=tmp_path / "x", mismatch="realistic")
