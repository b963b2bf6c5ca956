"""The options every command shares, through ``erg_jax.app.cli.main``: ``--set`` on each command
that reads a config, sweep or problem (a bad key refused with exit status 2 and named, a good one
applied), ``describe``, ``export`` of a tuned file or folder, the results-folder rule of
``--resume`` / ``--force``, and a description for every option. Nothing here compiles a
rollout: a good override is checked where the command hands it on, or in the manifest a sweep
writes before its first chunk (its evaluation is cut at once)."""

import argparse
import json

import pytest

from erg_jax import config
from erg_jax.app import cli
from erg_jax.batch.adversary import estimate, falsify
from erg_jax.batch.guide import procedure
from erg_jax.batch.search import tune
from erg_jax.deploy import export

from problems import EXP5_TINY_TOML
from paths import REPO as ROOT

EXP1 = str(ROOT / "configs" / "exp1.toml")
EXP3 = str(ROOT / "configs" / "exp3.toml")
EXP6 = str(ROOT / "configs" / "exp6.toml")
BAD = ["--set", "pd.kpp[0]=500"]
#: what every command says of BAD: the key, the value, the nearest key
NAMED = "pd.kpp = 500: unknown key; did you mean 'kp'?"

SWEEP = """
name = "small"
base = "{base}"
overrides = """ + EXP5_TINY_TOML + """
[parameters]
method = "grid"
[parameters.ranges]
"erg.kappa_s" = {{ values = [50.0, 100.0] }}
[human]
count = 3
seed = 7
[run]
chunk = 2
"""

PROBLEM = """
name = "tiny"
base = "{base}"
overrides = """ + EXP5_TINY_TOML + """
[free]
"erg.kappa_s" = {{ min = 40.0, max = 400.0, scale = "log" }}
[train]
count = 2
[validation]
count = 2
seed = 1001
[search]
method = "sobol"
population = 4
generations = 1
"""


def _file(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text.format(base=ROOT / "configs" / "exp5.toml"))
    return str(path)


def _falsify_folder(tmp_path):
    """A falsifier's folder as far as replay reads it before anything is built (its manifest)."""
    out = tmp_path / "fals"
    out.mkdir()
    cfg = config.load(EXP3, list(falsify.CLEARED))
    (out / "manifest.json").write_text(json.dumps({
        "command": "erg-jax falsify", "n": 4, "config": EXP3, "cleared": list(falsify.CLEARED), "overrides": [],
        "resolved_base": json.loads(json.dumps(cfg.as_dict(), default=str))}))
    return str(out)


def test_a_bad_key_is_refused_by_every_command_with_status_2_and_named_before_anything_is_written(tmp_path, capsys):
    """Each command that reads a config, sweep or problem file takes --set and refuses an
    unknown key naming it (the value and the nearest key), exit status 2, nothing written. A
    command whose --set were ignored (the bug this catches) would go on and fail elsewhere or
    succeed."""
    out = str(tmp_path / "out")
    commands = {
        "run": ["run", EXP1, "--out", out],
        "sweep": ["sweep", _file(tmp_path, "s.toml", SWEEP), "--out", out],
        "tune": ["tune", _file(tmp_path, "p.toml", PROBLEM), "--out", out],
        "falsify": ["falsify", EXP3, "--out", out],
        "falsify --people": ["falsify", EXP6, "--people", "--out", out],
        "estimate": ["estimate", EXP6, "--event", "static", "--out", out],
        "guide": ["guide", EXP6, "--out", out],
        "export": ["export", EXP1, "--out", str(tmp_path / "t.toml")],
        "replay": ["replay", _falsify_folder(tmp_path), "--param-set", "0", "--scenario", "1", "--out", out],
        "drive": ["drive", EXP1, "--duration", "0.1"],
    }
    for name, argv in commands.items():
        assert cli.main([*argv, *BAD]) == 2, name
        err = capsys.readouterr().err
        assert NAMED in err, (name, err)
        assert not (tmp_path / "out").exists() and not (tmp_path / "t.toml").exists(), name


def test_an_index_out_of_range_and_a_scalar_indexed_are_named(tmp_path, capsys):
    for item, message in (("pd.kp[7]=1", "pd.kp[7] = 1: index out of range: pd.kp has 7 entries (indices 0..6)"),
                          ("erg.kappa_q[0]=1", "erg.kappa_q[0] = 1: erg.kappa_q is not a vector, so it has no index"),
                          ("pd.kp[0]=-1", "pd.kp[0] = -1: must be > 0.0")):
        assert cli.main(["export", EXP1, "--out", str(tmp_path / "t.toml"), "--set", item]) == 2
        assert message in capsys.readouterr().err, item


def test_a_good_override_reaches_each_command(tmp_path, capsys, monkeypatch):
    """The same --set syntax, an index included, is applied by every command: captured where
    each command hands its inputs on (a command that dropped --set, or applied it before the
    file's own overrides, fails here)."""
    seen = {}

    def capture(name, value):
        seen[name] = value
        raise KeyboardInterrupt  # the commands answer an interrupt with 130, having written nothing

    monkeypatch.setattr(tune, "run", lambda pb, out, **kw: capture("tune", pb))
    monkeypatch.setattr(falsify, "run", lambda path, overrides, **kw: capture("falsify", overrides))
    monkeypatch.setattr(estimate, "run", lambda path, overrides, **kw: capture("estimate", overrides))
    monkeypatch.setattr(procedure, "run", lambda ctx, out, **kw: capture("guide", ctx))
    sets = ["--set", "pd.kp[0]=500", "--set", "erg.kappa_s=80"]
    assert cli.main(["tune", _file(tmp_path, "p.toml", PROBLEM), *sets]) == 130
    pb = seen["tune"]
    cfg = config.load(pb.base, list(pb.overrides))
    assert pb.overrides[-2:] == ("pd.kp[0]=500", "erg.kappa_s=80") and cfg.pd["kp"][0] == 500.0
    assert cfg.scenario["duration"] == 0.6, "the problem's own overrides first"
    for cmd, argv in (("falsify", ["falsify", EXP3]), ("estimate", ["estimate", EXP6, "--event", "static"])):
        assert cli.main([*argv, *sets]) == 130
        assert seen[cmd] == ["pd.kp[0]=500", "erg.kappa_s=80"]
        assert config.load(argv[1], seen[cmd]).pd["kp"][0] == 500.0
    assert cli.main(["guide", EXP6, *sets, "--out", str(tmp_path / "g")]) == 130
    assert seen["guide"].cfg.pd["kp"][0] == 500.0 and seen["guide"].cfg.erg["kappa_s"] == 80.0

    tuned = tmp_path / "t.toml"
    assert cli.main(["export", EXP1, "--out", str(tuned), *sets]) == 0
    got = export.load(tuned)
    assert got.pd["kp"][0] == 500.0 and got.pd["kp"][1:] == config.load(EXP1).pd["kp"][1:]
    assert got.erg["kappa_s"] == 80.0


def test_a_sweeps_set_people_and_duration_are_applied_and_recorded(tmp_path, monkeypatch, capsys):
    """--set, --people and --duration change the sweep's base config and its people (the
    manifest is written before the first chunk; evaluation is cut there), are recorded for a
    replay, and a resume with another --set is refused naming the key and both values."""
    from erg_jax.batch import evaluate

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "evaluate", interrupt)
    path, out = _file(tmp_path, "s.toml", SWEEP), tmp_path / "res"
    argv = ["sweep", path, "--out", str(out), "--set", "erg.kappa_q=120", "--people", "2", "--duration", "0.4"]
    assert cli.main(argv) == 130
    err = capsys.readouterr().err
    assert "--set 'scenario.duration=0.4' --set 'erg.kappa_q=120' --people 2 --resume" in err, err
    man = json.loads((out / "manifest.json").read_text())
    base = man["resolved_base"]
    assert base["erg"]["kappa_q"] == 120.0 and base["scenario"]["duration"] == 0.4 and man["human"]["count"] == 2
    assert base["erg"]["n_pred"] == 25, "the sweep file's own overrides are applied first"
    assert man["command_line"] == {"overrides": ["scenario.duration=0.4", "erg.kappa_q=120"], "people": 2}
    assert man["complete"] is False and man["plan"]["scenarios"] == 2
    other = ["sweep", path, "--out", str(out), "--set", "erg.kappa_q=130", "--people", "2", "--duration", "0.4",
             "--resume"]
    assert cli.main(other) == 2
    assert "base config changed: erg.kappa_q 120.0 -> 130.0" in capsys.readouterr().err
    assert cli.main(["sweep", path, "--people", "0"]) == 2
    assert "--people = 0: must be an integer >= 1" in capsys.readouterr().err
    assert cli.main(["sweep", path, "--duration", "-1"]) == 2
    assert "--duration = -1.0: must be a number of seconds > 0" in capsys.readouterr().err
    no_people = _file(tmp_path, "n.toml", SWEEP.replace("[human]\ncount = 3\nseed = 7\n", ""))
    assert cli.main(["sweep", no_people, "--people", "4"]) == 2
    assert "human.count = 4: --people: this sweep samples no people" in capsys.readouterr().err


def test_the_results_folder_rule_is_one_for_every_command(tmp_path, capsys):
    """store.check_folder's six cases, each refusal naming the folder, what it holds and the
    option to give; --resume with --force is refused by the parser of each command that
    writes a resumable folder."""
    from erg_jax.batch.results import store
    from erg_jax.errors import ErgJaxError, InputError

    d = tmp_path / "d"
    store.check_folder(d, None)  # nothing there: a run starts
    store.check_folder(d, store.COMPLETE, force=True)
    store.check_folder(d, store.INTERRUPTED, resume=True)
    store.check_folder(d, store.INTERRUPTED, force=True)
    for state, kw, message in (
            (None, {"resume": True}, f"{d}: cannot --resume: no interrupted run there; run without --resume"),
            (store.COMPLETE, {}, f"{d}: results folder exists and holds a complete run (3 of 3 chunks on disk); pass "
                                 "--force to compute it again, or give another --out"),
            (store.COMPLETE, {"resume": True}, f"{d}: cannot --resume: the run there is complete (3 of 3 chunks on "
                                               "disk), nothing is left to compute; pass --force"),
            (store.INTERRUPTED, {}, f"{d}: results folder exists and holds an interrupted run (3 of 3 chunks on "
                                    "disk); pass --resume to continue it or --force to start again"),
            (store.FOREIGN, {}, f"{d}: exists and is not a results folder of this command (3 of 3 chunks on disk)")):
        with pytest.raises(ErgJaxError) as e:
            store.check_folder(d, state, detail="3 of 3 chunks on disk", **kw)
        assert str(e.value).startswith(message), str(e.value)
    with pytest.raises(InputError, match="--resume = True: not with --force"):
        store.check_folder(d, store.INTERRUPTED, resume=True, force=True)
    for argv in (["sweep", "s.toml"], ["falsify", EXP3], ["estimate", EXP6, "--event", "static"], ["guide", EXP6],
                 ["tune", "p.toml"]):
        with pytest.raises(SystemExit):
            cli.main([*argv, "--resume", "--force"])
        assert "not allowed with argument --resume" in capsys.readouterr().err, argv


def test_the_guide_follows_the_rule_on_its_state_and_names_a_changed_argument(tmp_path):
    """An interrupted guide is refused without --resume (a guide that resumed silently fails); a resume
    with another --prefer and an edited config names each changed argument (the config by its
    key) with both values; a complete one is refused unless --force. All before anything is
    measured."""
    from erg_jax.batch.guide import budget, context
    from erg_jax.errors import ErgJaxError, InputError

    ctx = context.Context(EXP6, budget.BUDGETS["small"], quiet=True)
    out = tmp_path / "g"
    out.mkdir()
    args = procedure.args_record(ctx)
    edited = args["config_text"].replace('name = "exp6"', 'name = "exp6-edited"')
    state = {"version": procedure.STATE_VERSION, "args": {**args, "prefer": 0.9, "config_text": edited}, "steps": {},
             "current": "pd"}
    (out / "state.json").write_text(json.dumps(state))
    assert procedure.folder_state(out) == ("interrupted", f"0 of {len(procedure.STEPS)} steps done, interrupted in pd")
    with pytest.raises(ErgJaxError, match="holds an interrupted run .*; pass --resume to continue it"):
        procedure.run(ctx, out)
    with pytest.raises(InputError, match=r"holds a guide run with other arguments: prefer 0.9 -> 0.5; config name "
                                         r"'exp6-edited' -> 'exp6'; pass --force"):
        procedure.run(ctx, out, resume=True)
    (out / "state.json").write_text(json.dumps({**state, "complete": True}))
    with pytest.raises(ErgJaxError, match="holds a complete run"):
        procedure.run(ctx, out, on_step=pytest.fail)
    with pytest.raises(ErgJaxError, match="cannot --resume: the run there is complete"):
        procedure.run(ctx, out, resume=True, on_step=pytest.fail)


def test_describe_a_key_a_section_and_an_unknown_key(capsys):
    """Every key's line names its default, unit, allowed values and meaning (from the one
    table); a vector element is its vector's row; an unknown key names the nearest ones."""
    assert cli.main(["describe", "erg.kappa_q"]) == 0
    assert capsys.readouterr().out == (config.describe("erg.kappa_q") + "\n")
    assert config.describe("erg.kappa_q").startswith("erg.kappa_q = 115.0 [1/s] (> 0): ")
    assert cli.main(["describe", "pd.kp[3]"]) == 0
    assert capsys.readouterr().out.startswith("pd.kp = [120.0, 120.0, 120.0, 100.0, 50.0, 45.0, 15.0] [N·m/rad] "
                                              "(7 numbers, each > 0): ")
    assert cli.main(["describe", "sensing"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [x.split(" = ")[0] for x in lines] == ["sensing.delay", "sensing.noise"]
    assert "(>= 0, <= 0.5)" in lines[1]
    assert cli.main(["describe", "plant.robot"]) == 0
    assert all(x.startswith("plant.robot.") for x in capsys.readouterr().out.splitlines())
    assert cli.main(["describe", "erg.kapa_q"]) == 2
    assert "describe = 'erg.kapa_q': unknown key; nearest: erg.kappa_q" in capsys.readouterr().err
    assert cli.main(["describe"]) == 0
    assert capsys.readouterr().out.count("\n") == len(config.describe().splitlines())


def test_export_takes_a_tuned_file_or_a_folder_holding_one(tmp_path, capsys):
    """A tuned file (or its folder) with no --set is not written again: the command says where
    it is; with --set it is re-exported with the change (the rest kept, its provenance beside
    the new one). An export that read a tuned file as a scenario config fails here with
    "schema = 'erg_jax.tuned/1': unknown key"."""
    folder = tmp_path / "tune"
    tuned = folder / "tuned.toml"
    assert cli.main(["export", EXP1, "--out", str(tuned)]) == 0
    capsys.readouterr()
    before = tuned.read_text()
    for source in (folder, tuned):
        assert cli.main(["export", str(source)]) == 0
        said = capsys.readouterr().out
        assert said.startswith(f"{tuned} is a tuned controller file already (schema 'erg_jax.tuned/1'): nothing to "
                               "export"), said
    assert tuned.read_text() == before
    again = tmp_path / "again.toml"
    assert cli.main(["export", str(folder), "--set", "erg.kappa_s=80", "--set", "pd.kd[6]=2", "--out", str(again)]) == 0
    a, b = export.load(tuned), export.load(again)
    assert b.erg["kappa_s"] == 80.0 and b.pd["kd"][6] == 2.0 and b.pd["kd"][:6] == a.pd["kd"][:6]
    assert {k: v for k, v in b.erg.items() if k != "kappa_s"} == {k: v for k, v in a.erg.items() if k != "kappa_s"}
    prov = export.provenance_of(again)
    assert prov["source"] == str(tuned) and json.loads(prov["source_provenance"])["source"] == EXP1
    assert cli.main(["export", str(tuned), "--set", "erg.kappa_s=80"]) == 2
    assert "--out = None: required" in capsys.readouterr().err
    assert cli.main(["export", str(tuned), "--set", "scenario.duration=2", "--out", str(again)]) == 2
    assert "scenario = 2: unknown key" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli.main(["export", str(tmp_path / "empty")]) == 2
    assert "is a folder without a tuned.toml" in capsys.readouterr().err


def _actions(parser: argparse.ArgumentParser, path="erg-jax"):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _actions(sub, f"{path} {name}")
        elif not isinstance(action, argparse._HelpAction):
            yield path, action


def test_every_option_of_every_command_has_a_description():
    """`erg-jax CMD --help` describes every argument (export's and report's did not)."""
    missing = [f"{path} {a.option_strings or a.dest}" for path, a in _actions(cli.parser()) if not a.help]
    assert not missing, missing
    commands = {p for p, _ in _actions(cli.parser())}
    assert "erg-jax rerun" not in commands and "erg-jax describe" in commands
