"""The studies run through ``erg-jax study``: the obstacle-motion DSM comparison (intervals:
tests/batch/test_stats.py) and Exp 2 on a mismatched robot."""

import json
import pathlib

import numpy as np
import pytest

from erg_jax.app import cli
from paths import REPO


@pytest.mark.subprocess
def test_velocity_dsm_gives_fewer_or_softer_contacts_on_fast_intrusions(tmp_path, default_opt_env):
    """The velocity obstacle model gives fewer *or* softer contacts than the static one, on 32 seeded
    intrusions (seed 0 as docs/evidence.md's 64), cut to their first 2 s. Measured 2026-12-24: static
    24/32 contacts, 4 with the robot moving, energy ratio 0.0163; velocity 25/32, none moving, 2.0e-5
    (softer); the same counts as their first 3 s (1.5 s: 1 robot-moving contact left). With 16 of them
    neither variant has a single robot-moving contact: no difference to see. The command runs as a user
    runs it, in its own process at XLA's default optimisation level (its 64 rollouts run long, not
    compile)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "erg_jax", "study", "obstacle-motion", "--n", "32", "--seed", "0",
                           "--duration", "2.0", "--out", str(tmp_path)], env=default_opt_env, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    printed = done.stdout
    table = json.loads((tmp_path / "obstacle-motion-n32-seed0-controller-zero.json").read_text())["variants"]
    static, velocity = table["static"], table["velocity"]
    assert static["contact"]["n"] == 32 and static["contact"]["method"].startswith("Clopper–Pearson")
    assert static["contact"]["count"] > 0, "the intrusions must be fast enough to force contacts"
    fewer = velocity["contact"]["count"] < static["contact"]["count"]
    softer = (
        velocity["robot_moving_contact"]["count"] <= static["robot_moving_contact"]["count"]
        and velocity["energy_ratio_max"] < static["energy_ratio_max"]
    )
    assert fewer or softer, table
    assert not static["nonfinite"] and not velocity["nonfinite"]
    c = static["contact"]
    assert f"| static | {c['count']}/32 [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]" in printed
    assert "Clopper–Pearson" in printed


@pytest.mark.subprocess
def test_exp2_mismatch_plants_carry_the_preset_and_paper_matches_a_plain_run(tmp_path, default_opt_env):
    """The Exp 2 model-error study's plumbing (shortened to 3.6 s, nominal values only): each variant's
    true robot has its factor at the REALISTIC nominal value and nothing else changed (the
    controller is the paper's), and the batched paper variant is a plain ``erg-jax run``. The
    study runs in its own process at XLA's default optimisation level, the plain run in this one
    at the tests' level 0: the same to 1e-9 m across the levels too."""
    import subprocess
    import sys

    import jax
    import numpy as np

    from erg_jax import config
    from erg_jax.app.studies import EXP2_FACTORS
    from erg_jax.law import robot
    from erg_jax.sim.mismatch import REALISTIC

    done = subprocess.run([sys.executable, "-m", "erg_jax", "study", "exp2-mismatch", "--quick", "--duration", "3.6",
                           "--out", str(tmp_path / "s")], env=default_opt_env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    printed = done.stdout
    table = json.loads((tmp_path / "s" / "exp2-mismatch.json").read_text())
    variants = table["variants"]
    assert set(variants) == {"paper", "all nominal", *EXP2_FACTORS}
    assert table["duration_s"] == 3.6 and table["plant"]["backend"] == "jax" and table["plant"]["dtype"] == "float64"
    nominal = {f: REALISTIC[f]["nominal"] for f in EXP2_FACTORS}
    assert variants["all nominal"]["mismatch"] == nominal

    def built(overrides):
        return config.build(config.load("configs/exp2.toml", ["plant.backend=jax", *overrides]), backend="jax")

    paper = built(variants["paper"]["overrides"])
    assert variants["paper"]["overrides"] == [] and float(paper.world.plant.friction_scale) == 0.0
    for name in [*EXP2_FACTORS, "all nominal"]:
        v = variants[name]
        if name != "all nominal":
            assert v["mismatch"] == {name: nominal[name]}, name
        ex = built(v["overrides"])
        plant, want = ex.world.plant, {**{"payload_mass": 2.5, "friction_scale": 0.0, "damping": 0.0,
                                          "armature": 0.0, "control_latency": 0, "payload_com_x": 0.0,
                                          "payload_com_y": 0.0, "payload_com_z": 0.0}, **v["mismatch"]}
        # the published link masses and CoMs plus the payload welded at the flange (frame 7's axes)
        mp = want["payload_mass"]
        com_p = np.array([0.0, 0.0, robot.FLANGE_D]) + [want[f"payload_com_{a}"] for a in "xyz"]
        np.testing.assert_allclose(np.sum(plant.model.mass), np.sum(robot.LINK_MASS) + mp, rtol=1e-12, err_msg=name)
        np.testing.assert_allclose(plant.model.mass[6] * plant.model.com[6],
                                   robot.LINK_MASS[6] * np.asarray(robot.LINK_COM[6]) + mp * com_p, atol=1e-12,
                                   err_msg=name)
        np.testing.assert_allclose(plant.friction_scale, want["friction_scale"], rtol=0, err_msg=name)
        np.testing.assert_allclose(plant.damping, [want["damping"]] * 7, rtol=0, err_msg=name)
        np.testing.assert_allclose(plant.model.armature, [want["armature"]] * 7, rtol=0, err_msg=name)
        assert int(ex.world.control_latency) == want["control_latency"], name
        same = [np.array_equal(a, b, equal_nan=True) for a, b in zip(jax.tree.leaves(ex.params), jax.tree.leaves(paper.params))]
        assert all(same), f"{name}: the controller must stay the paper's"
    # the factors take effect, each in its own rollout of the batch: those whose nominal value
    # is the controller's model give the paper's rollout exactly, the others do not
    d = {k: v["points"]["min_wall_distance_m"] for k, v in variants.items()}
    for name in EXP2_FACTORS:
        changed = name in ("payload_com_z", "friction_scale", "control_latency")
        assert (d[name] != d["paper"]) == changed, (name, d[name], d["paper"])
    # the paper variant is a plain run judged by the joint points and the flange
    assert cli.main(["run", "configs/exp2.toml", "--set", "scenario.duration=3.6", "--set", "plant.backend=jax",
                     "--set", "plant.robot.link_radii=[0,0,0,0,0,0,0]", "--out", str(tmp_path / "run")]) == 0
    plain = json.loads((tmp_path / "run" / "metrics.json").read_text())
    np.testing.assert_allclose(d["paper"], plain["min_wall_distance"], rtol=0, atol=1e-9)
    assert variants["paper"]["points"]["violation_wall"] == plain["violation_wall"]
    # the physical capsules are thicker than points: the wall is nearer by at least the thinnest radius
    for v in variants.values():
        assert v["physical"]["min_wall_distance_m"] <= v["points"]["min_wall_distance_m"] - 0.085 + 1e-12
    assert f"| paper | none | {d['paper'] * 100:.2f} cm |" in printed


def test_horizon_variants_load_on_every_experiment_and_exp1_windows_hold_each_reference(capsys):
    from erg_jax import config
    from erg_jax.app import studies

    base = config.load("configs/exp1.toml")
    over = studies.exp1_windows(base, 10.0)
    long = config.load("configs/exp1.toml", over)
    assert [r["time"] for r in long.scenario["references"]] == [0.5, 10.5, 20.5]
    assert long.scenario["duration"] == 30.5
    for a, b in zip(long.scenario["references"], base.scenario["references"]):
        assert a["q"] == b["q"]
    import warnings

    from erg_jax.errors import ErgJaxWarning

    seen = set()
    for name, over in studies.HORIZON_VARIANTS.items():
        for e in ("exp1", "exp3", "exp6"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ErgJaxWarning)  # certified without the step check: warned, on purpose
                cfg = config.load(f"configs/{e}.toml", over)
            if name != "paper":
                assert cfg.erg["terminal"] == "certified"
                seen.add(round(cfg.erg["n_pred"] * cfg.erg["dt_pred"], 9))
    assert seen == {0.2, 0.4, 0.6}
    gains = studies.gains_variants()  # the K_D of each level on Exp 1's path, beside the paper's K_D
    assert len(gains) == 3 * (1 + len(studies.GAIN_LEVELS))
    paper_kd = np.asarray(base.pd["kd"])
    for name, over in gains.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ErgJaxWarning)
            kd = {e: np.asarray(config.load(f"configs/{e}.toml", over).pd["kd"]) for e in ("exp1", "exp3", "exp6")}
        assert all(np.array_equal(v, kd["exp1"]) for v in kd.values())
        if "paper K_D" in name:
            np.testing.assert_array_equal(kd["exp1"], paper_kd)
        else:
            assert np.all(kd["exp1"] <= paper_kd) and kd["exp1"][5] < paper_kd[5], (name, kd["exp1"])
    assert cli.main(["study", "certification", "--exp1-window", "-1"]) == 2
    assert "--exp1-window = -1.0: must be a positive number of seconds" in capsys.readouterr().err
    assert cli.main(["study", "certification", "--update-repeats", "-2"]) == 2
    assert "--update-repeats = -2: must be a number of calls >= 0" in capsys.readouterr().err


def test_an_interrupted_certification_study_resumes_from_its_file(tmp_path, monkeypatch, capsys):
    """The study saves after every variant; --resume keeps the rows measured (a kept row whose
    overrides are the variant's is not measured again, one whose overrides changed is); an
    unfinished file is not overwritten without --resume. Through the command line and the real
    loop of studies.certification, only the measurement of a variant (studies._certification_row,
    its rollouts) replaced by the published rows. Fails on a study that saves only at its end
    (``on_variant`` after the loop: the interrupted file is empty), on a kept row measured again
    and on a row kept though its overrides changed — none of which a stand-in loop could show."""
    from erg_jax.app import studies

    published = json.loads((REPO / "results" / "studies" /
                            "certification-n16-seed5001.json").read_text())
    rows = published["variants"]
    variants = {name: list(r["overrides"]) for name, r in list(rows.items())[:3]}
    by_overrides = {json.dumps(r["overrides"]): r for r in rows.values()}
    measured, stop = [], {"after": None}

    def measure(over, windows, people, seed, run):  # a variant's rollouts: its published row
        if len(measured) == stop["after"]:
            raise KeyboardInterrupt
        measured.append(list(over))
        return by_overrides.get(json.dumps(list(over)), {"overrides": list(over)})

    monkeypatch.setattr(studies, "_certification_row", measure)
    kept = studies.certification(people=16, variants=variants, done=rows, on_variant=lambda t: None)
    assert kept["variants"] == {n: rows[n] for n in variants} and not measured  # every row kept
    first = next(iter(variants))
    changed = [*variants[first], "erg.eta=0.04"]
    again = studies.certification(people=16, variants={first: changed}, done=rows)
    assert measured == [changed] and again["variants"][first] == {"overrides": changed}  # measured again
    measured.clear()

    stop["after"] = 1
    monkeypatch.setitem(studies.VARIANT_SETS, "default", variants)
    args = ["study", "certification", "--n", "16", "--out", str(tmp_path)]
    with pytest.raises(KeyboardInterrupt):
        cli.main(args)
    path = tmp_path / "certification-n16-seed5001.json"
    partial = json.loads(path.read_text())
    assert partial["complete"] is False and partial["variants"] == {first: rows[first]}
    assert cli.main(args) == 2 and "--resume continues it" in capsys.readouterr().err
    stop["after"] = None
    assert cli.main([*args, "--resume"]) == 0
    assert measured == [variants[n] for n in variants]  # the first once, then the other two
    whole = json.loads(path.read_text())
    assert whole["complete"] is True and whole["variants"] == {n: rows[n] for n in variants}
    assert cli.main(["study", "certification", "--n", "8", "--out", str(tmp_path), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err
