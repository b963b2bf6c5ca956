"""erg-jax franka: the torque loop of a Panda through pylibfranka's API, run against the
simulated Panda (same callback code), and every pylibfranka call of the code checked against a
stub of the library's signatures kept as test data (tests/deploy/data/pylibfranka.pyi), with or
without pylibfranka installed."""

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


#: pylibfranka's API as its bindings define it (the file's header says which version and where from)
STUB = pathlib.Path(__file__).parent / "data" / "pylibfranka.pyi"
#: a controller's robot section with a payload, for the length of ``set_load(*load_arguments(...))``
PAYLOAD = {"payload_mass": 2.5, "payload_com": [0.0, 0.0, 0.04], "payload_inertia": [0.01, 0.01, 0.01, 0.0, 0.0, 0.0]}


def _stub() -> dict:
    """{class: {"methods": {name: (ast.arguments, return annotation)}, "fields": {name: annotation},
    "properties": {name}}} of the stub."""
    out = {}
    for node in ast.parse(STUB.read_text()).body:
        if not isinstance(node, ast.ClassDef):
            continue
        cls = {"methods": {}, "fields": {}, "properties": set()}
        for item in node.body:
            if isinstance(item, ast.FunctionDef):
                if any(isinstance(d, ast.Name) and d.id == "property" for d in item.decorator_list):
                    cls["properties"].add(item.name)
                else:
                    cls["methods"][item.name] = (item.args, item.returns)
            elif isinstance(item, ast.AnnAssign):
                cls["fields"][item.target.id] = item.annotation
        out[node.name] = cls
    return out


def _params(args: ast.arguments):
    """(names after self, how many of them are positional only, how many have no default)."""
    names = [a.arg for a in args.posonlyargs + args.args][1:]
    n_posonly = max(len(args.posonlyargs) - 1, 0)
    return names, n_posonly, len(names) - len(args.defaults)


def _call_problem(args: ast.arguments, n_pos: int, keywords: list[str]) -> str | None:
    """Why a call with ``n_pos`` positional arguments and these keywords does not fit, or None."""
    names, n_posonly, n_required = _params(args)
    if n_pos > len(names):
        return f"{n_pos} positional arguments, the signature takes {len(names)} ({', '.join(names)})"
    for k in keywords:
        if k not in names[n_posonly:]:
            return f"keyword {k!r} is not one of its keyword parameters {names[n_posonly:]}"
        if names.index(k) < n_pos:
            return f"{k!r} given twice"
    missing = [n for n in names[n_pos:n_required] if n not in keywords]
    return f"missing {missing}" if missing else None


def _size(annotation) -> int | None:
    """N of ``Annotated[list[float], "FixedSize(N)"]``, else None."""
    if isinstance(annotation, ast.Subscript) and isinstance(annotation.slice, ast.Tuple):
        for e in annotation.slice.elts[1:]:
            m = re.fullmatch(r"FixedSize\((\d+)\)", getattr(e, "value", "") or "")
            if m:
                return int(m.group(1))
    return None


def _pylibfranka_uses(source: str, stub: dict, starred: dict[str, int]):
    """Every use of pylibfranka in ``source`` (a module's text), by a small type inference over each
    function: the module (``pylibfranka_or_none()``, ``import pylibfranka``), its classes
    (``api.Robot``), their instances (``api.Robot(ip)``) and what the stub says their methods
    return (``robot.start_torque_control()``: ActiveControlBase; ``control.readOnce()``: a tuple,
    unpacked). Returns ({(class, member)} used, [problems]): a class, method or attribute the stub
    lacks, a call whose arguments do not fit the signature, an assignment to what is no
    settable attribute. ``starred``: name → length of the sequences passed as ``*name``."""
    used, problems = set(), []

    def typeof(e, types):
        if isinstance(e, ast.Call) and isinstance(e.func, ast.Name) and e.func.id == "pylibfranka_or_none":
            return ("module",)
        if isinstance(e, ast.Name):
            return types.get(e.id)
        if isinstance(e, ast.Attribute):
            t = typeof(e.value, types)
            if t == ("module",):
                return ("class", e.attr)
            return None
        if isinstance(e, ast.Call):
            t = typeof(e.func, types)
            if t is not None and t[0] == "class":
                return ("instance", t[1])
            if isinstance(e.func, ast.Attribute):
                owner = typeof(e.func.value, types)
                if owner is not None and owner[0] == "instance":
                    method = stub.get(owner[1], {}).get("methods", {}).get(e.func.attr)
                    return None if method is None else annotation_type(method[1])
        return None

    def annotation_type(a):
        if isinstance(a, ast.Name) and a.id in stub:
            return ("instance", a.id)
        if isinstance(a, ast.Subscript) and getattr(a.value, "id", None) == "tuple":
            return ("tuple", [annotation_type(x) for x in a.slice.elts])
        return None

    def bind(target, t, types):
        if isinstance(target, ast.Name) and t is not None:
            types.setdefault(target.id, t)  # the first pylibfranka type a name gets stays (a dry run's stand-in beside)
        elif isinstance(target, ast.Tuple) and t is not None and t[0] == "tuple":
            for x, tx in zip(target.elts, t[1]):
                bind(x, tx, types)

    for fn in (n for n in ast.walk(ast.parse(source)) if isinstance(n, ast.FunctionDef)):
        types = {}
        for node in ast.walk(fn):
            if isinstance(node, ast.Import) and any(a.name == "pylibfranka" for a in node.names):
                types["pylibfranka"] = ("module",)
        assigns = sorted((n for n in ast.walk(fn) if isinstance(n, ast.Assign)), key=lambda n: (n.lineno, n.col_offset))
        for _ in range(2):  # twice: a name typed after its first use in a loop
            for a in assigns:
                for target in a.targets:
                    bind(target, typeof(a.value, types), types)
        for node in ast.walk(fn):
            where = f"line {getattr(node, 'lineno', '?')}"
            if isinstance(node, ast.Attribute):
                owner = typeof(node.value, types)
                if owner == ("module",):
                    used.add(("pylibfranka", node.attr))
                    if node.attr not in stub:
                        problems.append(f"{where}: pylibfranka.{node.attr}: no such class")
                elif owner is not None and owner[0] == "instance" and owner[1] in stub:  # (a missing class: said)
                    cls = stub[owner[1]]
                    used.add((owner[1], node.attr))
                    if node.attr not in cls["methods"] and node.attr not in cls["fields"] and node.attr not in cls["properties"]:
                        problems.append(f"{where}: {owner[1]}.{node.attr}: no such method or attribute")
                    if isinstance(node.ctx, ast.Store) and node.attr not in cls["fields"]:
                        problems.append(f"{where}: {owner[1]}.{node.attr} is set, but it is no settable attribute")
            if isinstance(node, ast.Call):
                n_pos = 0
                for a in node.args:
                    if isinstance(a, ast.Starred):
                        name = getattr(a.value, "id", None)
                        if name not in starred:
                            problems.append(f"{where}: *{ast.unparse(a.value)}: its length is unknown to the test")
                            continue
                        n_pos += starred[name]
                    else:
                        n_pos += 1
                keywords = [k.arg for k in node.keywords]
                t = typeof(node.func, types)
                sig, what = None, None
                if t is not None and t[0] == "class" and t[1] in stub:
                    sig, what = stub[t[1]]["methods"].get("__init__"), f"pylibfranka.{t[1]}(...)"
                elif isinstance(node.func, ast.Attribute):
                    owner = typeof(node.func.value, types)
                    if owner is not None and owner[0] == "instance" and owner[1] in stub:
                        sig = stub[owner[1]]["methods"].get(node.func.attr)
                        what = f"{owner[1]}.{node.func.attr}(...)"
                if sig is not None:
                    why = _call_problem(sig[0], n_pos, keywords)
                    if why:
                        problems.append(f"{where}: {what}: {why}")
    return used, problems


def test_every_pylibfranka_call_in_franka_py_exists_in_its_stub_with_that_signature():
    """Without pylibfranka: erg_jax/deploy/franka.py's source, read for every pylibfranka class,
    method and attribute it uses (the robot's path, which a dry run does not take, included),
    against tests/deploy/data/pylibfranka.pyi. Fails on a misspelt name (``api.Torque`` for
    ``api.Torques``, ``control.writeonce``), a keyword the binding does not have
    (``api.Robot(robot_ip, realtime=...)``), a wrong number of arguments, and on setting a
    read-only or missing attribute."""
    stub = _stub()
    used, problems = _pylibfranka_uses(pathlib.Path(franka.__file__).read_text(), stub,
                                       {"load": len(franka.load_arguments(PAYLOAD))})
    assert not problems, "\n".join(problems)
    # what it uses, found: the inference must reach every call of the torque loop
    assert used == {("pylibfranka", "Robot"), ("pylibfranka", "Torques"), ("Robot", "set_collision_behavior"),
                    ("Robot", "set_load"), ("Robot", "read_once"), ("Robot", "start_torque_control"),
                    ("Robot", "stop"), ("ActiveControlBase", "readOnce"), ("ActiveControlBase", "writeOnce"),
                    ("RobotState", "q"), ("RobotState", "dq"), ("Duration", "to_sec"),
                    ("Torques", "motion_finished")}, used
    # the checker itself: what it must refuse
    bad = {"api.Torque(tau)": "pylibfranka.Torque: no such class",
           "api.Robot(ip, realtime=1)": "keyword 'realtime' is not one of its keyword parameters",
           "api.Robot()": "missing ['robot_ip_address']",
           "api.Robot(ip).set_load(1.0, c)": "missing ['arg2']",
           "api.Torques(t, 1)": "2 positional arguments, the signature takes 1",
           "api.Robot(ip).start_torque_control().writeonce(cmd)": "ActiveControlBase.writeonce: no such method",
           "api.Robot(ip).read_once().q_measured": "RobotState.q_measured: no such method or attribute"}
    for code, message in bad.items():
        src = f"def f(ip, tau, t, c, cmd):\n    api = pylibfranka_or_none()\n    {code}\n"
        _, found = _pylibfranka_uses(src, stub, {})
        assert any(message in p for p in found), (code, found)
    src = "def f():\n    api = pylibfranka_or_none()\n    s = api.Robot('x').read_once()\n    s.current_errors.joint_reflex\n    api.Errors().joint_reflex = True\n"
    _, found = _pylibfranka_uses(src, stub, {})
    assert found == ["line 5: Errors.joint_reflex is set, but it is no settable attribute"], found


class _Recorder:
    """Wraps the simulated robot and its control object; records every call run() makes."""

    def __init__(self, inner, calls, cls):
        self._inner, self._calls, self._cls = inner, calls, cls

    def __getattr__(self, name):
        attr = getattr(self._inner, name)
        if not callable(attr):
            return attr

        def call(*args, **kwargs):
            self._calls.append((self._cls, name, args, kwargs))
            out = attr(*args, **kwargs)
            return _Recorder(out, self._calls, "ActiveControlBase") if name == "start_torque_control" else out
        return call


def test_the_loop_calls_pylibfranka_with_the_arguments_its_stub_defines(ctl):
    """Every call run() makes on the robot and its torque control in a dry run, with the values it
    passes: the stub's method, a fitting signature, and each fixed-size array argument of its
    length (7 joint torques, 6 Cartesian force thresholds, the load's 3 and 9) and floats where a
    number is due. Fails on the force and torque thresholds swapped in set_collision_behavior."""
    stub = _stub()
    calls = []
    sim = franka.SimulatedPanda(settings.robot_config(ctl.settings.robot), robot.Q0, paced=False)
    franka.run(ctl, dry_run=True, duration=0.05, simulated=_Recorder(sim, calls, "Robot"), mode="thread",
               priority=None, say=lambda *a: None)
    assert {(c, m) for c, m, _, _ in calls} == {("Robot", "set_collision_behavior"), ("Robot", "set_load"),
                                                ("Robot", "read_once"), ("Robot", "start_torque_control"),
                                                ("ActiveControlBase", "readOnce"), ("ActiveControlBase", "writeOnce")}
    for cls, method, args, kwargs in calls:
        sig, _ = stub[cls]["methods"][method]
        why = _call_problem(sig, len(args), list(kwargs))
        assert why is None, (cls, method, why)
        params = (sig.posonlyargs + sig.args)[1:]
        for value, param in zip(args, params):
            n = _size(param.annotation)
            if n is not None:
                assert len(value) == n and all(isinstance(x, float) for x in value), (cls, method, param.arg, value)
            elif getattr(param.annotation, "id", None) == "float":
                assert isinstance(value, float), (cls, method, param.arg, value)
    # the command the loop writes has what Torques has: 7 floats and the motion_finished flag
    written = [args[0] for c, m, args, _ in calls if m == "writeOnce"]
    assert written and all(len(w.tau_J) == 7 and isinstance(w.motion_finished, bool) for w in written)
    assert written[-1].motion_finished and not any(w.motion_finished for w in written[:-1])
    assert set(vars(written[0])) == set(stub["Torques"]["fields"]), "the stand-in's fields are Torques'"


def test_the_stub_is_the_installed_pylibfranka():
    """Where the franka extra is installed: every class, method and attribute of the stub exists in
    pylibfranka (so the stub the tests above check against is the library's)."""
    pylibfranka = pytest.importorskip(
        "pylibfranka", reason="the franka extra is not installed (pip install -e '.[franka]')")
    for name, cls in _stub().items():
        real = getattr(pylibfranka, name)
        for member in [*cls["methods"], *cls["fields"], *cls["properties"]]:
            if member != "__init__":
                assert hasattr(real, member), f"pylibfranka.{name}.{member}"
    cmd = pylibfranka.Torques([0.0] * 7)
    cmd.motion_finished = True
    assert list(cmd.tau_J) == [0.0] * 7 and cmd.motion_finished
