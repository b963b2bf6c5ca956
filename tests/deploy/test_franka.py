"""erg-jax franka: the torque loop of a Panda through pylibfranka's API, run against the
simulated Panda (same callback code), and the calls checked against pylibfranka's stubs."""

import ast
import pathlib
import re
import threading

import mujoco
import numpy as np
import pytest

from erg_jax.deploy import franka
from erg_jax.errors import InputError
from erg_jax.law import robot, settings

import test_realtime

TARGET = [0.3, -0.5, 0.1, -2.0, 0.1, 1.8, 0.6]


@pytest.fixture(scope="module")
def ctl():
    return test_realtime.controller()  # exp1's law, n_pred = 10: compiled once for both files


def _reference(ctl, n_ticks):
    """A plain loop, no threads or clock: update k from the state of tick 10k, applied from
    tick 10(k + 1) on; PD+g with the controller's g(q) on MuJoCo C; the first 50 updates
    hold q0, then the target (as run's ``target``)."""
    rc = settings.robot_config(ctl.settings.robot)
    m = robot.load_mjmodel(rc, 0.001)
    d = mujoco.MjData(m)
    d.qpos[:] = robot.Q0
    mujoco.mj_forward(m, d)
    ctl.reset(robot.Q0)
    applied = pending = np.asarray(robot.Q0, np.float64)
    for i in range(n_ticks - 1):
        q, dq = d.qpos.copy(), d.qvel.copy()
        if i % 10 == 0:
            applied = pending
            k = i // 10
            pending = np.array(ctl.update(q, dq, robot.Q0 if k < 50 else np.asarray(TARGET), None))
        d.ctrl[:] = ctl.torque(q, dq, q_v=applied)
        mujoco.mj_step(m, d)
    return d.qpos.copy()


def test_dry_run_is_the_callback_path_on_the_simulated_panda(ctl, tmp_path):
    """The loop of run() (readOnce → TwoRate.torque without gravity → writeOnce; the simulated
    robot adds its own gravity, as a Panda does) in lock-step against the plain reference
    loop; thresholds and payload were set; the output says it was simulated."""
    sim = franka.SimulatedPanda(settings.robot_config(ctl.settings.robot), robot.Q0, paced=False)
    said = []
    out = franka.run(ctl, dry_run=True, duration=0.8, target=TARGET, simulated=sim, mode="deterministic",
                     priority=None, log_dir=tmp_path, say=said.append)
    assert out["robot"] == "simulated (dry run: no robot was driven)" and "SIMULATED" in said[0]
    assert out["status"] == "completed" and out["ticks"] == 800 and sim.ticks == 799 and out["updates"] >= 79
    want = _reference(ctl, 800)
    np.testing.assert_allclose(out["final_q"], want, rtol=0, atol=1e-9, err_msg="dry run against the plain loop")
    assert np.abs(want - robot.Q0).max() > 0.01, "the arm must move"
    assert sim.collision == tuple(list(v) for v in franka.COLLISION.values())
    assert sim.load == franka.load_arguments(ctl.settings.robot) and sim.load[0] == 2.5
    assert not sim._control, "the last command finished the motion"
    assert (tmp_path / "franka.json").is_file()


class _Failing(franka.SimulatedPanda):
    def writeOnce(self, command):  # noqa: N802
        if self.ticks == 30:
            raise RuntimeError("communication_constraints_violation")
        super().writeOnce(command)


def test_an_error_stops_the_robot_and_the_erg_thread(ctl):
    sim = _Failing(settings.robot_config(ctl.settings.robot), robot.Q0, paced=False)
    with pytest.raises(RuntimeError, match="communication_constraints_violation"):
        franka.run(ctl, dry_run=True, duration=0.5, simulated=sim, mode="thread", priority=None, say=lambda *a: None)
    assert sim.stopped, "robot.stop() after an error"
    assert not [t for t in threading.enumerate() if t.name == "erg-jax ERG"], "the ERG thread was joined"


def test_bad_arguments_are_named(ctl):
    for kw, message in [
        ({"dry_run": False}, "robot_ip = None: the robot's address is needed (or a dry run)"),
        ({"dry_run": True, "robot_ip": "172.16.0.2"}, "robot_ip = '172.16.0.2': not with a dry run (nothing is "
                                                       "connected then)"),
        ({"dry_run": True, "collision": {"upper_torque": [1.0] * 6}},
         "collision['upper_torque'] = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]: must be 7 positive finite numbers"),
        ({"dry_run": True, "collision": {"upper_force": [5.0] * 6}},
         "collision['lower_force'] = [20.0, 20.0, 20.0, 25.0, 25.0, 25.0]: must be ≤ upper_force = "
         "[5.0, 5.0, 5.0, 5.0, 5.0, 5.0]"),
        ({"dry_run": True, "mode": "fast"}, "mode = 'fast': allowed: thread, process, inline, deterministic"),
        ({"dry_run": True, "target": [9.0] * 7}, "target = [9.0, 9.0, 9.0, 9.0, 9.0, 9.0, 9.0]: must be 7 joint "
         f"angles (rad) within q_min = {list(ctl.settings.erg['q_min'])}, q_max = {list(ctl.settings.erg['q_max'])}"),
    ]:
        with pytest.raises(InputError, match="^" + re.escape(message) + "$"):
            franka.run(ctl, **kw, say=lambda *a: None)


def _stub_signatures():
    """{class: {method: [parameter names]}} from the installed pylibfranka's type stubs."""
    pylibfranka = pytest.importorskip(
        "pylibfranka", reason="the franka extra is not installed (pip install -e '.[franka]')")
    stub = pathlib.Path(pylibfranka.__file__).parent / "_pylibfranka.pyi"
    out = {}
    for node in ast.parse(stub.read_text()).body:
        if isinstance(node, ast.ClassDef):
            out[node.name] = {f.name: [a.arg for a in f.args.args] for f in node.body if isinstance(f, ast.FunctionDef)}
    return pylibfranka, out


class _Recorder:
    """Wraps the simulated robot and its control object; records every call run() makes."""

    def __init__(self, inner, calls, cls):
        self._inner, self._calls, self._cls = inner, calls, cls

    def __getattr__(self, name):
        attr = getattr(self._inner, name)
        if not callable(attr):
            return attr

        def call(*args, **kwargs):
            self._calls.add((self._cls, name, len(args), tuple(sorted(kwargs))))
            out = attr(*args, **kwargs)
            return _Recorder(out, self._calls, "ActiveControlBase") if name == "start_torque_control" else out
        return call


def test_the_loop_calls_pylibfranka_as_its_stubs_define_it(ctl):
    """Every call run() makes on the robot and its torque control exists in pylibfranka's
    stubs with that many positional parameters; the command type is pylibfranka.Torques."""
    pylibfranka, stubs = _stub_signatures()
    calls = set()
    sim = franka.SimulatedPanda(settings.robot_config(ctl.settings.robot), robot.Q0, paced=False)
    franka.run(ctl, dry_run=True, duration=0.05, simulated=_Recorder(sim, calls, "Robot"), mode="thread",
               priority=None, say=lambda *a: None)
    used = {(c, m) for c, m, _, _ in calls}
    assert used == {("Robot", "set_collision_behavior"), ("Robot", "set_load"), ("Robot", "read_once"),
                    ("Robot", "start_torque_control"), ("ActiveControlBase", "readOnce"),
                    ("ActiveControlBase", "writeOnce")}, used
    for cls, method, n_args, kwargs in calls:
        params = stubs[cls][method]
        assert params[0] == "self" and len(params) - 1 == n_args and not kwargs, (cls, method, params, n_args)
    assert stubs["Robot"]["set_collision_behavior"][1:] == [
        "lower_torque_thresholds", "upper_torque_thresholds", "lower_force_thresholds", "upper_force_thresholds"]
    assert stubs["Robot"]["__init__"][1:] == ["robot_ip_address", "realtime_config"]
    assert {"tau_J", "motion_finished"} <= set(stubs["Torques"]) and stubs["Torques"]["__init__"] == ["self", "arg0"]
    # the real command type takes what the loop gives it
    cmd = pylibfranka.Torques([0.0] * 7)
    cmd.motion_finished = True
    assert list(cmd.tau_J) == [0.0] * 7 and cmd.motion_finished
    assert pylibfranka.Robot.stop and pylibfranka.Duration.to_sec
