"""What a user of the deployment path does: export a controller, drive the simulated arm
with it, feed it a changing scene, and mistype a command (named errors, exit status 2)."""

import json
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax.app import cli
from erg_jax.app.bench import harness as bench, controller as bench_controller, erg as bench_erg, sweep as bench_sweep
from erg_jax.deploy import controller as controller_lib, export
from erg_jax.errors import InputError
from erg_jax.law import governor, robot, settings, tracking
from erg_jax.law.params import Obstacles
from paths import REPO as ROOT

EXP1 = str(ROOT / "configs" / "exp1.toml")
FAST = ["--set", "erg.n_pred=10"]  # a short prediction: the same code, compiled in a fraction of the time
THREAD = ["--erg-mode", "thread", "--priority", "none"]  # no child process to start and compile (~10 s here)


def test_export_then_drive_with_the_tuned_file(tmp_path, capsys, monkeypatch):
    tuned = tmp_path / "tuned.toml"
    assert cli.main(["export", EXP1, "--out", str(tuned), *FAST, "--set", "pd.kp=[100,100,100,90,40,40,10]"]) == 0
    assert capsys.readouterr().out == f"wrote {tuned}\n"
    want = export.load(tuned)
    assert want.erg["n_pred"] == 10 and want.pd["kp"] == [100.0, 100.0, 100.0, 90.0, 40.0, 40.0, 10.0]

    built = []  # the settings every Controller is built from
    init = controller_lib.Controller.__init__
    monkeypatch.setattr(controller_lib.Controller, "__init__",
                        lambda self, s, *a, **kw: (built.append(s), init(self, s, *a, **kw))[1])
    log = tmp_path / "log"
    assert cli.main(["drive", EXP1, "--tuned", str(tuned), "--duration", "0.05", "--log", str(log), *THREAD]) == 0
    out = capsys.readouterr().out
    assert f"controller from {tuned}" in out and f"wrote {log}/timing.json, loop.npz" in out
    assert built == [want], "drive --tuned must control with the tuned file's settings"
    timing = json.loads((log / "timing.json").read_text())
    assert timing["ticks"] == 50 and timing["updates"] == 5 and len(timing["final_q"]) == 7
    assert np.load(log / "loop.npz")["period_s"].shape == (50,)

    # without --tuned: the config's own controller (with its overrides)
    assert cli.main(["drive", EXP1, *FAST, "--duration", "0.02", *THREAD]) == 0
    assert built[-1].erg["n_pred"] == 10 and built[-1].pd["kp"] != want.pd["kp"]
    assert "20 ticks of 1 ms" in capsys.readouterr().out


def test_drive_with_the_prediction_in_mujoco(tmp_path, capsys, monkeypatch):
    """--prediction mujoco reaches the Controller, in the loop's thread and in the ERG process."""
    built = []
    init = controller_lib.Controller.__init__
    monkeypatch.setattr(controller_lib.Controller, "__init__",
                        lambda self, s, *a, **kw: (built.append(kw.get("prediction")), init(self, s, *a, **kw))[1])
    assert cli.main(["drive", EXP1, *FAST, "--duration", "0.05", "--prediction", "mujoco", *THREAD]) == 0
    assert built == ["mujoco"] and "50 ticks of 1 ms" in capsys.readouterr().out
    log = tmp_path / "process"
    assert cli.main(["drive", EXP1, *FAST, "--duration", "0.1", "--prediction", "mujoco", "--erg-mode", "process",
                     "--priority", "none", "--log", str(log)]) == 0
    timing = json.loads((log / "timing.json").read_text())
    assert timing["mode"] == "process" and timing["prediction"] == "mujoco" and timing["updates"] >= 5


def test_drive_inline_and_the_franka_dry_run(tmp_path, capsys, monkeypatch):
    """drive --erg-mode inline: the update inside the tick, applied at once (thread: above);
    franka --dry-run says it simulated and moves the simulated arm."""
    import test_realtime

    tuned = tmp_path / "tuned.toml"
    assert cli.main(["export", EXP1, "--out", str(tuned), *FAST]) == 0
    ctl = test_realtime.controller()  # compiled once for several test files: the tuned file's law
    assert export.load(tuned) == ctl.settings
    monkeypatch.setattr(controller_lib.Controller, "from_file", classmethod(lambda cls, path, *a, **kw: ctl))
    for mode in ("inline",):
        log = tmp_path / mode
        assert cli.main(["drive", EXP1, "--tuned", str(tuned), "--duration", "0.1", "--log", str(log),
                         "--erg-mode", mode, "--priority", "none"]) == 0
        timing = json.loads((log / "timing.json").read_text())
        assert timing["mode"] == mode and timing["updates"] == 10 and timing["ticks"] == 100
        assert sum(timing["reference_age_histogram"]["counts"]) == 100
        applied = np.load(log / "loop.npz")["applied_update"]
        assert applied[15] == 1 and applied[9] == 0, "inline: update k applied from tick 10 k"
    assert "ERG inline" in capsys.readouterr().out
    target = "0.1,-0.6,0.1,-2.2,0.1,1.7,0.7"
    assert cli.main(["franka", "--tuned", str(tuned), "--dry-run", "--duration", "0.6", "--target", target,
                     "--erg-mode", "thread", "--priority", "none", "--log", str(tmp_path / "fr")]) == 0
    out = capsys.readouterr().out
    assert "SIMULATED Panda (dry run, no robot)" in out and "simulated (dry run: no robot was driven): completed" in out
    rec = json.loads((tmp_path / "fr" / "franka.json").read_text())
    # robot time: a slot the loaded machine missed advances it by two, so the last read can overshoot 600
    assert rec["robot"].startswith("simulated") and 600 <= rec["ticks"] <= 600 + rec["simulated_missed_slots"], rec
    assert np.abs(np.asarray(rec["final_q"]) - robot.Q0).max() > 1e-3, "the simulated arm moved towards the target"


def test_franka_mistakes_exit_2_with_a_named_error(tmp_path, capsys):
    missing = tmp_path / "nope.toml"
    assert cli.main(["franka", "--tuned", str(missing), "--dry-run"]) == 2
    assert capsys.readouterr().err == f"erg-jax: {missing}: no such tuned-controller file\n"
    tuned = tmp_path / "tuned.toml"
    assert cli.main(["export", EXP1, "--out", str(tuned), *FAST]) == 0
    capsys.readouterr()
    assert cli.main(["franka", "--tuned", str(tuned), "--dry-run", "--target", "0.1,0.2"]) == 2
    assert capsys.readouterr().err == "erg-jax: --target = [0.1, 0.2]: must be 7 joint angles (rad), comma-separated\n"
    assert cli.main(["franka", "--tuned", str(tuned), "--dry-run", "--duration", "-1"]) == 2
    assert capsys.readouterr().err == "erg-jax: --duration = -1.0: must be > 0 s\n"
    with pytest.raises(SystemExit):  # argparse: one of --robot-ip and --dry-run is required
        cli.main(["franka", "--tuned", str(tuned)])
    assert "one of the arguments --robot-ip --dry-run is required" in capsys.readouterr().err


def test_drive_and_export_mistakes_exit_2_with_a_named_error(tmp_path, capsys):
    missing = tmp_path / "nope.toml"
    assert cli.main(["drive", EXP1, "--tuned", str(missing), "--duration", "0.05"]) == 2
    assert capsys.readouterr().err == f"erg-jax: {missing}: no such tuned-controller file\n"
    assert cli.main(["drive", EXP1, "--duration", "0"]) == 2
    assert capsys.readouterr().err == "erg-jax: --duration = 0.0: must be > 0 s\n"
    assert cli.main(["export", EXP1, "--out", str(tmp_path / "t.toml"), "--set", "erg.kappa_s=-1.0"]) == 2
    assert "erg.kappa_s = -1.0: must be > 0.0" in capsys.readouterr().err
    assert not (tmp_path / "t.toml").exists()


@pytest.mark.parametrize("workload", ["erg", "sweep", "controller"])
def test_bench_with_an_unknown_backend_exits_2_before_compiling(workload, capsys, monkeypatch):
    def compiled(*a, **kw):
        raise AssertionError("the bench started although --backends is wrong")

    for module, name in ((bench_erg, "erg_update_latency"), (bench_erg, "erg_update_batched"),
                         (bench_erg, "rollout_batched"), (bench_sweep, "sweep_workload"),
                         (bench_controller, "controller_latency")):
        monkeypatch.setattr(module, name, compiled)
    assert cli.main(["bench", "--workload", workload, "--backends", "jax,foo"]) == 2
    assert capsys.readouterr().err == "erg-jax: --backends = 'foo': not a plant backend; allowed: jax, mjx\n"
    assert bench.plant_backends("jax, mjx") == ("jax", "mjx")
    with pytest.raises(InputError, match="^" + re.escape("--backends = '': not a plant backend; allowed: jax, mjx") + "$"):
        bench.plant_backends("")


def _spheres(k):
    """Two spheres near the forearm, drifting 1 cm per update (m)."""
    c = np.asarray([[0.45, 0.15, 0.55], [0.40, -0.20, 0.45]]) + 0.01 * k * np.asarray([1.0, 0.5, 0.0])
    return c, np.asarray([0.10, 0.08])


def _capsule(k):
    a = np.asarray([0.55, 0.10 + 0.01 * k, 0.40])
    return a, a + np.asarray([0.0, 0.25, 0.1]), 0.05


def _scene(kind, k):
    """The same obstacles as the dict a user passes and as the law's Obstacles."""
    z3, z = np.zeros((0, 3)), np.zeros((0,))
    if kind == "none":
        return {}, Obstacles(z3, z, z3, z, z3, z3, z)
    if kind == "spheres":
        c, r = _spheres(k)
        return ({"spheres": [(c[0], r[0]), (c[1], r[1])]}, Obstacles(z3, z, c, r, z3, z3, z))
    a, b, r = _capsule(k)
    return {"capsules": [(a, b, r)]}, Obstacles(z3, z, z3, z, a[None], b[None], np.asarray([r]))


def test_a_changing_number_of_obstacles_compiles_each_count_once(monkeypatch):
    """0, then 2 spheres, then 1 capsule, then 2 spheres again, with tracked obstacle
    velocities: every update equals the law's governor.update on the same inputs (the
    velocities from law.tracking, whose history starts again with each new set), each
    count is traced once, and a fresh controller fed the same inputs after a reset gives
    the same references."""
    s = settings.validate({"erg": {"n_pred": 10, "obstacle_motion": "velocity"}})
    params, structure = settings.law(s, jnp.float64)
    law_update = governor.update

    @jax.jit
    def reference(q, qd, qv, qr, obs, track):
        track = tracking.push(track, obs)
        vel = tracking.velocity(track, s.erg["t_erg"])
        return law_update(params, structure, q, qd, qv, qr, obs, vel).q_v, track

    traced = {}

    def counting(p, st, q, qd, qv, qr, obs, vel=None):
        traced[obs.counts] = traced.get(obs.counts, 0) + 1
        return law_update(p, st, q, qd, qv, qr, obs, vel)

    monkeypatch.setattr(governor, "update", counting)
    ctl = controller_lib.Controller(s)
    rng = np.random.default_rng(4)
    q0 = np.asarray(robot.Q0)
    q_r = q0 + np.asarray([0.4, 0.3, -0.2, 0.3, 0.1, -0.2, 0.2])
    plan = [("none", 2), ("spheres", 3), ("capsules", 3), ("spheres", 2)]
    inputs = [(kind, k, q0 + 0.05 * rng.standard_normal(7), 0.2 * rng.standard_normal(7))
              for kind, n in plan for k in range(n)]

    ctl.reset(q0)
    q_v, track, got = q0, None, []
    for i, (kind, k, q, qd) in enumerate(inputs):
        given, obs = _scene(kind, k)
        got.append(ctl.update(q, qd, q_r, given))
        if i == 0 or inputs[i - 1][0] != kind:
            track = tracking.init(obs)
        q_v, track = reference(q, qd, q_v, q_r, obs, track)
        np.testing.assert_allclose(got[-1], q_v, rtol=0, atol=1e-12, err_msg=f"update with {kind} (k = {k})")
    assert traced == {(0, 0, 0): 1, (0, 2, 0): 1, (0, 0, 1): 1}, traced
    assert np.abs(np.asarray(got[2]) - np.asarray(got[1])).max() > 0, "the reference must move"

    # a reset forgets the obstacle history: the last segment again, against a fresh controller
    fresh = controller_lib.Controller(s)
    for c in (ctl, fresh):
        c.reset(q0)
    for kind, k, q, qd in inputs[-2:]:
        np.testing.assert_array_equal(ctl.update(q, qd, q_r, _scene(kind, k)[0]),
                                      fresh.update(q, qd, q_r, _scene(kind, k)[0]))
    assert traced[(0, 2, 0)] == 2, "the fresh controller compiles for itself; the first one did not again"


def test_the_compile_benchmarks_summary_is_each_variants_median():
    """``bench --workload compile``'s summary of hand-made rows: each variant's medians by numpy,
    its failed rounds left out, and None for a variant whose every round failed (a summary that
    took the first round, or counted an error row, fails)."""
    from erg_jax.app.bench import compile as bench_compile

    names = list(bench_compile.VARIANTS)
    assert len(names) >= 2
    rows = []
    for r, t in enumerate([1.0, 3.0, 2.0]):
        for i, name in enumerate(names[:-1]):
            rows.append({"variant": name, "round": r, "trace_s": t + i, "lower_s": 0.5 * t, "compile_s": 10 * t,
                         "run_s": t, "first_call_s": 12 * t, "q_end": 0.25})
        rows.append({"variant": names[-1], "round": r, "error": "killed"})
    rows.append({"variant": names[0], "round": 3, "error": "killed"})
    got = bench_compile.summarize(rows)
    for i, name in enumerate(names[:-1]):
        assert got[name]["trace_s"] == 2.0 + i and got[name]["first_call_s"] == 24.0 and got[name]["rounds"] == 3
    assert got[names[-1]] is None


def test_the_compile_benchmark_names_a_bad_duration_before_it_starts_a_process(capsys, monkeypatch):
    import subprocess

    monkeypatch.setattr(subprocess, "run", lambda *a, **k: pytest.fail("a process was started"))
    assert cli.main(["bench", "--workload", "compile", "--duration", "-1"]) == 2
    assert "--duration = -1.0: must be a positive rollout length in seconds" in capsys.readouterr().err
