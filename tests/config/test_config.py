"""Bad input is rejected before compilation, with the key, the value and what is allowed."""

import json
import pathlib

import numpy as np
import pytest

from erg_jax.app import cli
from erg_jax import config
from erg_jax.errors import ConfigError
from paths import REPO

CONFIGS = REPO / "configs"
EXP1 = CONFIGS / "exp1.toml"


@pytest.mark.parametrize("name", ["exp1", "exp2", "exp3", "exp4", "exp5", "exp6", "pick_place"])
def test_shipped_configs_validate(name):
    cfg = config.load(CONFIGS / f"{name}.toml")
    assert cfg.name == name
    assert cfg.erg["kappa_tau"] == 9.0 and cfg.pd["kp"][0] == 120.0 and cfg.erg["n_pred"] == 100


BAD = [
    (["erg.kappa_qq=1"], "erg.kappa_qq = 1: unknown key; did you mean 'kappa_q'? allowed keys: ["),
    (["pd.kp=[1.0, 2.0]"], "pd.kp = [1.0, 2.0]: must have exactly 7 entries, got 2"),
    (["pd.kd=[8.0, 8.0, 8.0, 5.0, 2.0, 2.0, -1.0]"], "pd.kd[6] = -1.0: must be > 0.0"),
    (["erg.kappa_tau=-9.0"], "erg.kappa_tau = -9.0: must be > 0.0"),
    (["erg.zeta_w=0.005"], "erg.zeta_w = 0.005: must be > erg.delta_w = 0.01"),
    (["erg.delta_q=0.2"], "erg.zeta_q = 0.15: must be > erg.delta_q = 0.2"),
    (["erg.e_term=nan"], "erg.e_term = nan: must be a finite number"),
    (["erg.kappa_x=inf"], "erg.kappa_x = inf: must be a finite number"),
    (["erg.dsm=['torque','walls']"], "erg.dsm = ['torque', 'walls']: unknown constraint name 'walls'; allowed: ["),
    (["erg.dsm=[]"], "erg.dsm = []: must name at least one DSM term"),
    (
        ["erg.q_min=[-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, 4.0, -2.8973]"],
        "erg.q_min[5] = 4.0: must be < erg.q_max[5] = 3.7525",
    ),
    (
        ["scenario.references=[{time=0.5, q=[0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]}]"],
        "scenario.references[0].q[3] = 0.0: must be inside the joint range [-3.0718, -0.0698] rad",
    ),
    (["scenario.q0=[0,0,0,-1,0,1]"], "scenario.q0 = [0, 0, 0, -1, 0, 1]: must have exactly 7 entries, got 6"),
    (["plant.backend='gpu'"], "plant.backend = 'gpu': must be one of ['auto', 'jax', 'mjx']"),
    (["erg.n_pred=1.5"], "erg.n_pred = 1.5: must be an integer"),
    (["erg.t_erg=0.0105"], "erg.t_erg = 0.0105: must be a whole multiple of plant.dt = 0.001"),
    (["robot.payload_mass=-1"], "robot.payload_mass = -1: must be >= 0.0"),
    (["scenario.walls=[{offset=0.5}]"], "needs exactly one of 'normal' (3 floats) or 'azimuth_deg'"),
    (["metrics.target_tolerance=true"], "metrics.target_tolerance = True: must be a number"),
    (["nonsense"], "--set = 'nonsense': must look like section.key=value"),
    (["human.peak_speed=2.5"], "human.peak_speed = 2.5: must be <= 2.0"),
    (["scenario.references=[{time=0.5, q=[0.0, -0.7, 0.0, -2.3, 0.0, 1.5, 0.7]}]", "pose_reference.period=4.0"],
     "must be empty when [pose_reference] gives the target"),
    (["sensing.delay=0.015"], "sensing.delay = 0.015: must be a whole multiple of erg.t_erg = 0.01 s"),
    (["sensing.noise=-0.01"], "sensing.noise = -0.01: must be >= 0.0"),
    (["human.shoulder=[1.0, 0.0]"], "human.shoulder = [1.0, 0.0]: must have exactly 3 entries, got 2"),
    (["human.motion='dance'"], "human.motion = 'dance': must be one of ['reach', 'file']"),
    (["human.hand=1"], "human.hand = 1: must be true or false"),
    (["human.torso_radius=0"], "human.torso_radius = 0: must be > 0.0"),
]


@pytest.mark.parametrize("overrides,message", BAD, ids=[b[1].split(" ")[0] for b in BAD])
def test_bad_values_are_named(overrides, message):
    with pytest.raises(ConfigError) as err:
        config.load(EXP1, overrides)
    assert message in str(err.value)
    assert str(EXP1) in str(err.value) or message.startswith("--set")


def test_unknown_top_level_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[controler]\nkp = 1\n')
    with pytest.raises(ConfigError, match=r"controler = \{'kp': 1\}: unknown key; allowed keys"):
        config.load(bad)
    with pytest.raises(ConfigError, match="must be an existing TOML file"):
        config.load(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[erg\n")
    with pytest.raises(ConfigError, match="is not valid TOML"):
        config.load(broken)


def test_cli_rejects_bad_value_without_writing_anything(tmp_path, capsys):
    out = tmp_path / "run"
    code = cli.main(["run", str(EXP1), "--out", str(out), "--set", "erg.kappa_q=-1"])
    assert code == 2
    assert "erg.kappa_q = -1: must be > 0.0" in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_run_writes_a_complete_results_folder(tmp_path, capsys):
    out = tmp_path / "short"
    overrides = [
        "scenario.duration=1.0",
        "scenario.references=[{time=0.2, q=[0.72, 0.21, 0.05, -2.47, -0.07, 2.69, 0.75]}]",
    ]
    args = ["run", str(EXP1), "--out", str(out)] + [a for o in overrides for a in ("--set", o)]
    assert cli.main(args) == 0
    files = sorted(p.name for p in out.iterdir())
    assert files == ["manifest.json", "metrics.json", "plot.png", "timeseries.csv", "timeseries.npz"]
    m = json.loads((out / "metrics.json").read_text())
    for key in (
        "violation_torque", "violation_joint", "violation_joint_speed", "violation_ee_linear_speed",
        "violation_ee_angular_speed", "violation_wall", "violation_obstacle", "final_error",
        "final_reference_gap", "min_dsm", "time_to_target", "nonfinite",
    ):
        assert key in m, key
    man = json.loads((out / "manifest.json").read_text())
    assert man["config"]["scenario"]["duration"] == 1.0 and man["overrides"] == overrides
    assert man["versions"]["jax"] and man["device"]["backend"] == "cpu" and man["wall_time_s"]["run"] > 0
    assert (out / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert header[:2] == ["t", "q_1"] and "dsm_torque" in header
    assert len((out / "timeseries.csv").read_text().splitlines()) == 1 + 100
    # an existing folder is not overwritten without --force
    assert cli.main(args) == 2
    assert "exists" in capsys.readouterr().err


def test_optional_body_parts_become_obstacles_with_their_regions():
    cfg = config.load(CONFIGS / "exp5.toml", ["human.hand=true", "human.torso=true", "scenario.duration=0.1"])
    ex = config.build(cfg, backend="jax")
    obs = ex.world.obstacles
    assert obs.sphere_center.shape[1:] == (2, 3) and obs.capsule_start.shape[1:] == (3, 3)
    # head, hand; upper arm, forearm, chest (ISO/TS 15066 masses and energies)
    assert ex.body_mass.tolist() == [4.4, 0.6, 3.0, 2.0, 40.0]
    assert ex.energy_limit.tolist() == [0.11, 0.49, 1.5, 1.3, 1.6]


def test_pick_and_place_needs_time_for_every_waypoint():
    with pytest.raises(ConfigError) as err:
        config.load(CONFIGS / "pick_place.toml", ["scenario.duration=10.0"])
    assert str(err.value).endswith(
        "scenario.duration = 10.0: must be >= pose_reference.start + 6 waypoints x cycles x segment = 24.5 s"
    )
    ex = config.build(config.load(CONFIGS / "pick_place.toml"), backend="jax")
    assert ex.ik_failures == 0
    np.testing.assert_array_equal(ex.ref_start, 50 + 200 * np.arange(12))


def test_people_of_two_specs_share_one_experiment_which_equals_an_uncached_one():
    """sample_people: the experiment with people is made once per base experiment and body
    regions, so a tuner's training and validation people (other seeds and counts) share its
    compiled chunk function; it equals the experiment written out by hand, its tracks are each
    spec's own, and another body (a person with a hand: other regions) is another experiment."""
    import dataclasses

    import jax

    from erg_jax.sim import human

    ex = config.experiment(config.load(CONFIGS / "exp5.toml", ["scenario.duration=0.3"]))
    w = [0.5, 0.5, 0.0, 0.0]
    a, ta, _ = config.sample_people(ex, {"count": 2, "seed": 3, "weights": w})
    b, tb, _ = config.sample_people(ex, {"count": 3, "seed": 1003, "weights": w})
    assert a is b, "one experiment with people for both specs"
    assert jax.tree.leaves(ta)[0].shape[0] == 2 and jax.tree.leaves(tb)[0].shape[0] == 3
    assert not np.array_equal(np.asarray(ta.capsule_start[0]), np.asarray(tb.capsule_start[0]))
    body = config.assemble.human_body(ex.config.human) if ex.config.human else human.Body()
    assert not body.hand
    body_mass, energy_limit = config.assemble._regions(ex.config, body)
    by_hand = dataclasses.replace(ex, shape=dataclasses.replace(ex.shape, moving_obstacles=True),
                                  body_mass=body_mass, energy_limit=energy_limit)
    for f in dataclasses.fields(by_hand):
        x, y = getattr(a, f.name), getattr(by_hand, f.name)
        assert jax.tree.structure(x) == jax.tree.structure(y), f.name
        for u, v in zip(jax.tree.leaves(x), jax.tree.leaves(y)):
            np.testing.assert_array_equal(np.asarray(u), np.asarray(v), err_msg=f.name)
    assert a.shape.moving_obstacles
    keys = jax.random.split(jax.random.key(0), 2)
    headed, _ = config.with_people(ex, keys, body=dataclasses.replace(body, hand=True))
    assert headed is not a and len(headed.body_mass) != len(a.body_mass)


def test_a_config_starts_from_its_base_files_in_order(tmp_path):
    """``base`` merges other files under this one: tables key by key, later files over earlier ones,
    this file's keys over all (planted bug it catches: a merge that replaces a whole table, which
    would drop exp1's [erg] keys that the preset leaves alone)."""
    (tmp_path / "gains.toml").write_text("[erg]\nkappa_q = 77.0\nkappa_tau = 5.0\n")
    (tmp_path / "more.toml").write_text("base = 'gains.toml'\n[erg]\nkappa_tau = 6.0\n")
    child = tmp_path / "child.toml"
    child.write_text(f"base = [{str(EXP1)!r}, 'more.toml']\nname = 'child'\n[erg]\nkappa_qd = 3.0\n")
    got, exp1 = config.load(child), config.load(EXP1)
    assert got.name == "child" and got.scenario == exp1.scenario
    assert (got.erg["kappa_q"], got.erg["kappa_tau"], got.erg["kappa_qd"]) == (77.0, 6.0, 3.0)
    assert {k: v for k, v in got.erg.items() if k not in ("kappa_q", "kappa_tau", "kappa_qd")} == \
        {k: v for k, v in exp1.erg.items() if k not in ("kappa_q", "kappa_tau", "kappa_qd")}
    # --set still comes last
    assert config.load(child, ["erg.kappa_tau=4.0"]).erg["kappa_tau"] == 4.0


@pytest.mark.parametrize("text, message", [
    ("base = 'nowhere.toml'\n", "base = 'nowhere.toml': must be an existing TOML file (looked for "),
    ("base = 3\n", "base = 3: must name another config file, or a list of them, relative to this one"),
    ("base = 'loop.toml'\n", "base = 'loop.toml': leads back to a file that includes it: "),
])
def test_a_bad_base_is_named(tmp_path, text, message):
    path = tmp_path / "loop.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        config.load(path)
    assert message in str(e.value)


def test_each_preset_is_a_base_of_a_shipped_config_that_sets_what_it_says():
    """configs/presets/*.toml are partial (controller settings only): each is the base of some shipped
    config, and that config's controller carries the preset's values."""
    import tomllib

    shipped = {p.name: config.load(p) for p in CONFIGS.glob("*.toml")}
    for preset in sorted((CONFIGS / "presets").glob("*.toml")):
        users = [n for n in shipped if preset.name in (CONFIGS / n).read_text()]
        assert users, f"{preset.name} is the base of no shipped config"
        own = tomllib.loads(preset.read_text())
        for n in users:
            cfg = shipped[n]
            for section in ("erg", "pd"):
                for k, v in own.get(section, {}).items():
                    assert getattr(cfg, section)[k] == v, (n, section, k)
