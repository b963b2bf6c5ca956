"""A Franka Panda through libfranka's Python bindings, the ERG beside the torque loop.

    pip install -e '.[franka]'            # pylibfranka, the official bindings
    erg-jax franka --tuned results/.../tuned.toml --robot-ip 172.16.0.2 --duration 10
    erg-jax franka --tuned results/.../tuned.toml --dry-run --duration 5   # no robot

:func:`run` connects (``pylibfranka.Robot``), sets the robot's collision
thresholds (:data:`COLLISION`), tells it the payload the controller models
(``set_load``), reads the start configuration, compiles the ERG *before* torque
control starts (a compile inside the loop would stop the robot), then runs
pylibfranka's torque loop: ``readOnce`` → :meth:`TwoRate.torque
<erg_jax.deploy.realtime.TwoRate.torque>` → ``writeOnce(Torques)``, with the
ERG of :mod:`erg_jax.deploy.realtime` beside it, in a child process by default
(:mod:`erg_jax.deploy.erg_process`; its result applied one ERG period after the state it read, as
``RolloutShape.erg_delay = 1`` models).

libfranka's torques are "without gravity": the robot compensates gravity (of
the arm and the load it was told) itself, so the loop sends K_P (q_v − q) − K_D q̇.

Stopping: the first Ctrl-C (SIGINT) finishes the motion cleanly
(``motion_finished`` on the next command); any error, or a second Ctrl-C,
calls ``Robot.stop()``. The ERG thread or process is stopped and joined in every case.

pylibfranka's ``readOnce`` blocks *holding the GIL* (its binding has no
``gil_scoped_release``: ``pylibfranka/src/pylibfranka.cpp``), so while it waits for
the next robot state an ERG *thread* cannot run Python: one more reason for the
process. With ``mode="thread"`` the loop sleeps after each ``writeOnce`` (GIL
released) until ``gil_yield`` of the tick has passed since its read, so that the
ERG's Python runs then (its XLA computation needs no GIL).

``dry_run`` runs the same loop against :class:`SimulatedPanda`: the subset of
pylibfranka's API used here on a MuJoCo C model of the arm, paced at 1 kHz in
wall-clock time, waiting for the next state holding the GIL as pylibfranka does.
Nothing is sent to a robot then, and the output says so.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import pathlib
import signal
import threading
import time
from collections.abc import Sequence

import numpy as np

from erg_jax import files
from erg_jax.deploy import realtime, scheduling, timing
from erg_jax.errors import InputError

__all__ = ["run", "SimulatedPanda", "MujocoArm", "ArmState", "COLLISION", "load_arguments", "pylibfranka_or_none", "TICK_S"]

TICK_S = 0.001  # libfranka's control period

#: The collision thresholds set before torque control, as ``set_collision_behavior(lower_torque,
#: upper_torque, lower_force, upper_force)`` takes them: the values of libfranka's own examples'
#: ``setDefaultBehavior`` (examples/examples_common.cpp), far below pylibfranka's
#: joint_impedance_example (100 everywhere). An estimated external torque (N·m, joints 1-7) or
#: Cartesian force (N, N·m: x, y, z, then about x, y, z) above the upper value is a collision:
#: the robot stops in a reflex. Lower values stop it sooner (safer, more false stops).
COLLISION = {
    "lower_torque": (20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0),
    "upper_torque": (20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0),
    "lower_force": (20.0, 20.0, 20.0, 25.0, 25.0, 25.0),
    "upper_force": (20.0, 20.0, 20.0, 25.0, 25.0, 25.0),
}


def pylibfranka_or_none():
    """The pylibfranka module, or None where the ``franka`` extra is not installed."""
    try:
        import pylibfranka
    except ImportError:
        return None
    return pylibfranka


def _collision(thresholds) -> dict:
    out = dict(COLLISION)
    for key, value in (thresholds or {}).items():
        if key not in COLLISION:
            raise InputError(f"collision[{key!r}]", value, f"unknown key; allowed: {', '.join(COLLISION)}")
        n = len(COLLISION[key])
        try:
            v = tuple(float(x) for x in value)
        except (TypeError, ValueError):
            v = ()
        if len(v) != n or not all(np.isfinite(v)) or min(v) <= 0:
            raise InputError(f"collision[{key!r}]", value, f"must be {n} positive finite numbers")
        out[key] = v
    for kind in ("torque", "force"):
        lo, hi = out[f"lower_{kind}"], out[f"upper_{kind}"]
        if any(a > b for a, b in zip(lo, hi)):
            raise InputError(f"collision['lower_{kind}']", list(lo), f"must be ≤ upper_{kind} = {list(hi)}")
    return out


def load_arguments(robot_settings: dict):
    """``set_load`` arguments for the payload the controller models: (mass kg, centre of
    mass (3,) m in the flange frame, inertia (9,) kg·m² column-major about the CoM), or None
    without a payload. ``robot_settings`` is a controller's ``robot`` section."""
    mass = float(robot_settings["payload_mass"])
    if mass <= 0.0:
        return None
    xx, yy, zz, xy, xz, yz = (float(x) for x in robot_settings["payload_inertia"])
    inertia = [xx, xy, xz, xy, yy, yz, xz, yz, zz]  # symmetric: column-major = row-major
    return mass, [float(x) for x in robot_settings["payload_com"]], inertia


# --------------------------------------------------------------------------- the simulated Panda
class _Duration:
    def __init__(self, s: float):
        self._s = s

    def to_sec(self) -> float:
        return self._s


@dataclasses.dataclass
class _State:
    q: list
    dq: list


class _Torques:
    """pylibfranka.Torques' interface: ``Torques(tau_J)``, ``.tau_J``, ``.motion_finished``."""

    def __init__(self, tau_j):
        self.tau_J = [float(x) for x in tau_j]
        if len(self.tau_J) != 7:
            raise ValueError(f"Torques: 7 joint torques, got {len(self.tau_J)}")
        self.motion_finished = False


# usleep through ctypes.PyDLL keeps the GIL, as pylibfranka's readOnce does while it waits
_libc = ctypes.PyDLL(None)
_usleep = _libc.usleep
_usleep.argtypes = [ctypes.c_uint]


def _wait_holding_gil(deadline: float) -> None:
    rest = deadline - time.perf_counter()
    if rest > 5e-5:
        _usleep(int((rest - 5e-5) * 1e6))
    while time.perf_counter() < deadline:
        pass


@dataclasses.dataclass(frozen=True)
class ArmState:
    """q (7,) rad, qd (7,) rad/s: a :class:`MujocoArm`'s state (copies, never changed)."""

    q: np.ndarray
    qd: np.ndarray


class MujocoArm:
    """The arm on MuJoCo C physics, one ``mj_step`` per call (~15 µs, no JAX): MuJoCo's
    Euler step that the JAX plant reproduces, with the actuators saturated at the Panda's
    limits and Gaz friction as ``qfrc_applied`` (``erg_jax.sim.plant``).

    robot: a :class:`erg_jax.law.robot.RobotConfig`; q0 (7,) rad at rest; dt s.
    """

    def __init__(self, robot, q0, dt: float = TICK_S):
        import mujoco

        from erg_jax.law import robot as robot_lib

        self._mujoco = mujoco
        self.model = robot_lib.load_mjmodel(robot, dt)
        self.data = mujoco.MjData(self.model)
        self.data.qpos[:] = np.asarray(q0, np.float64)
        mujoco.mj_forward(self.model, self.data)
        self._phi = np.asarray(robot_lib.FRICTION_PHI, np.float64)
        self._friction_scale = float(robot.friction_scale)
        self.dt = dt

    @property
    def state(self) -> ArmState:
        return ArmState(self.data.qpos.copy(), self.data.qvel.copy())

    def step(self, tau) -> ArmState:
        """Apply ``tau`` (7,) N·m (saturated by the actuators) for one step; the new state."""
        d = self.data
        d.ctrl[:] = tau
        if self._friction_scale:
            d.qfrc_applied[:] = _gaz_friction_np(d.qvel, self._phi, self._friction_scale)
        self._mujoco.mj_step(self.model, d)
        return self.state

    def drive_step(self, state, tau, obstacles=None) -> ArmState:
        """``step(state, tau, obstacles) -> state`` as :func:`erg_jax.deploy.drive.drive`
        calls it: from ``state`` (q, qd), a pure function of its arguments like a JAX plant's."""
        self.data.qpos[:] = state.q
        self.data.qvel[:] = state.qd
        return self.step(tau)


class SimulatedPanda:
    """The part of ``pylibfranka.Robot`` that :func:`run` uses, on MuJoCo C physics.

    robot: a :class:`erg_jax.law.robot.RobotConfig`, the simulated arm (its payload,
      armature, damping; Gaz friction is applied as ``qfrc_applied`` like the plants do).
    q0: (7,) rad, the start configuration (at rest).
    gravity_model: the RobotConfig whose gravity the simulated robot compensates
      (as a Panda does with its own model and the load it was told; default ``robot``).

    paced: False steps the arm once per ``readOnce`` without waiting (lock-step, for
      comparisons that must not depend on the machine's timing).

    Like the robot: ``readOnce`` waits for the next 1 ms slot (holding the GIL) and
    returns the state and the time since the last read; a command not written within
    its slot is counted (``missed``) and the last command is held, as the arm keeps
    moving under it; the torque is saturated at the Panda's limits.
    """

    sim = True  # what the command line prints: nothing here is a robot

    def __init__(self, robot, q0, gravity_model=None, dt: float = TICK_S, paced: bool = True):
        import mujoco

        from erg_jax.law import robot as robot_lib

        self._mujoco = mujoco
        self.arm = MujocoArm(robot, q0, dt)
        self.data = self.arm.data
        g = gravity_model if gravity_model is not None else robot
        self._g_model = robot_lib.load_mjmodel(g, dt)
        self._g_data = mujoco.MjData(self._g_model)
        self._g = np.zeros(7)
        self.dt, self.paced = dt, paced
        self._clock = time.perf_counter
        self.collision = None
        self.load = None
        self.stopped = False
        self.missed = 0  # slots whose command came late or never
        self.ticks = 0  # plant steps
        self._tau = None  # the last command (without gravity)
        self._slot_end = None
        self._control = False
        self._last_read = None

    # pylibfranka.Robot's methods
    def set_collision_behavior(self, lower_torque_thresholds, upper_torque_thresholds, lower_force_thresholds,
                               upper_force_thresholds) -> None:
        self.collision = (list(lower_torque_thresholds), list(upper_torque_thresholds),
                          list(lower_force_thresholds), list(upper_force_thresholds))

    def set_load(self, load_mass, F_x_Cload, load_inertia) -> None:  # noqa: N803 (pylibfranka's names)
        self.load = (float(load_mass), list(F_x_Cload), list(load_inertia))

    def read_once(self) -> _State:
        return _State(self.data.qpos.tolist(), self.data.qvel.tolist())

    def start_torque_control(self):
        if self._control:
            raise RuntimeError("SimulatedPanda: torque control already running")
        self._control = True
        self._slot_end = None
        return self

    def stop(self) -> None:
        self.stopped = True
        self._control = False

    # pylibfranka.ActiveControlBase's methods
    def readOnce(self):  # noqa: N802 (pylibfranka's name)
        now = self._clock()
        if self._slot_end is None:  # the first read: the current state at once
            self._slot_end = now + self.dt
            self._last_read = now
            return self.read_once(), _Duration(0.0)
        if not self.paced:
            self._step()
            return self.read_once(), _Duration(self.dt)
        _wait_holding_gil(self._slot_end)
        slots = 1
        now = self._clock()
        if now > self._slot_end + self.dt:  # the loop missed whole slots: the arm moved on meanwhile
            slots += int((now - self._slot_end) / self.dt)
            self.missed += slots - 1
        for _ in range(slots):
            self._step()
        self._slot_end += slots * self.dt
        elapsed = slots * self.dt
        self._last_read = now
        return self.read_once(), _Duration(elapsed)

    def writeOnce(self, command) -> None:  # noqa: N802 (pylibfranka's name)
        if not self._control:
            raise RuntimeError("SimulatedPanda: writeOnce without torque control (or after motion_finished)")
        if self.paced and self._slot_end is not None and self._clock() > self._slot_end:
            self.missed += 1
        self._tau = np.asarray(command.tau_J, np.float64)
        if command.motion_finished:
            self._control = False

    # physics
    def _gravity(self, q) -> np.ndarray:
        m, d = self._g_model, self._g_data
        d.qpos[:] = q
        self._mujoco.mj_kinematics(m, d)
        self._mujoco.mj_comPos(m, d)
        self._mujoco.mj_rne(m, d, 0, self._g)
        return self._g

    def _step(self) -> None:
        tau = np.zeros(7) if self._tau is None else self._tau
        self.arm.step(tau + self._gravity(self.data.qpos))
        self.ticks += 1


def _gaz_friction_np(qd, phi, scale):
    """Gaz et al.'s friction on the joints (7,) N·m, as the plants apply it
    (``erg_jax.sim.plant.gaz_friction``); phi (3, 7)."""
    phi1, phi2, phi3 = phi
    sig = lambda x: 1.0 / (1.0 + np.exp(-x))  # noqa: E731
    return -scale * (phi1 * sig(phi2 * (qd + phi3)) - phi1 * sig(phi2 * phi3))


# --------------------------------------------------------------------------- the loop
def run(ctl, robot_ip: str | None = None, dry_run: bool = False, duration: float = 5.0,
        references: Sequence | None = None, obstacles: Sequence | None = None, target=None,
        simulated: SimulatedPanda | None = None,
        mode: str = "process", priority: int | str | None = "auto", gil_yield: float = 0.6,
        collision: dict | None = None, log_dir: pathlib.Path | None = None, say=print) -> dict:
    """Torque control of a Panda (or, ``dry_run``, of ``simulated``) for ``duration`` s.

    ctl: a :class:`~erg_jax.deploy.controller.Controller`, or the path of a tuned file.
    robot_ip: the robot's address (not with ``dry_run``).
    references: per ERG update, what ``ctl.update`` gets (joint vectors (7,) rad or poses);
      None: hold the configuration measured at the start, or with ``target``, hold it
      for 0.5 s, then go to ``target`` (7,) rad (within the controller's joint limits).
    obstacles: per ERG update (a single entry: static), as ``ctl.update`` takes them;
      None: none. (No perception here: a person must be given as obstacles by the caller.)
    simulated: the :class:`SimulatedPanda` of a dry run (default: the controller's own
      robot model, starting at the Panda's default configuration).
    mode: "process" (default), "thread", "inline" or "deterministic" (tests against a
      reference only: it waits for late updates) (:mod:`erg_jax.deploy.realtime`).
    priority: SCHED_FIFO priority of the torque loop (the ERG thread one below it);
      "auto": 80 if the OS allows it, else the normal scheduler (said so); None: normal.
    gil_yield: fraction of a tick, after the last read, before which the loop does not call
      ``readOnce`` again (the GIL is free for the ERG thread meanwhile); 0 turns it off.
    collision: overrides of :data:`COLLISION` (same keys).

    Returns the summary (also ``log_dir``/franka.json). Raises what stopped the robot,
    after stopping it.
    """
    from erg_jax.deploy.controller import Controller

    if not isinstance(ctl, Controller):
        ctl = Controller.from_file(ctl)
    if mode not in realtime.MODES:
        raise InputError("mode", mode, f"allowed: {', '.join(realtime.MODES)}")
    if not (duration > 0):
        raise InputError("duration", duration, "must be > 0 s")
    if not (0.0 <= gil_yield < 1.0):
        raise InputError("gil_yield", gil_yield, "must be in [0, 1) (a fraction of the 1 ms tick)")
    thresholds = _collision(collision)
    if target is not None:
        if references is not None:
            raise InputError("target", target, "not with references (give one or the other)")
        q_t = np.asarray(target, np.float64)
        lo, hi = np.asarray(ctl.settings.erg["q_min"]), np.asarray(ctl.settings.erg["q_max"])
        if q_t.shape != (7,) or not np.all(np.isfinite(q_t)) or np.any(q_t < lo) or np.any(q_t > hi):
            raise InputError("target", target, f"must be 7 joint angles (rad) within q_min = {lo.tolist()}, "
                             f"q_max = {hi.tolist()}")
    if dry_run:
        if robot_ip is not None:
            raise InputError("robot_ip", robot_ip, "not with a dry run (nothing is connected then)")
        if simulated is None:
            from erg_jax.law import robot as robot_lib
            from erg_jax.law import settings as settings_lib

            simulated = SimulatedPanda(settings_lib.robot_config(ctl.settings.robot), robot_lib.Q0)
        robot, api = simulated, None
        make_torques = _Torques
    else:
        if not robot_ip:
            raise InputError("robot_ip", robot_ip, "the robot's address is needed (or a dry run)")
        api = pylibfranka_or_none()
        if api is None:
            raise InputError("robot_ip", robot_ip, "needs pylibfranka: pip install -e '.[franka]' (or a dry run)")
        robot = api.Robot(robot_ip)
        make_torques = api.Torques
    where = "SIMULATED Panda (dry run, no robot)" if dry_run else f"Panda at {robot_ip}"

    robot.set_collision_behavior(list(thresholds["lower_torque"]), list(thresholds["upper_torque"]),
                                 list(thresholds["lower_force"]), list(thresholds["upper_force"]))
    load = load_arguments(ctl.settings.robot)
    if load is not None:
        robot.set_load(*load)
    start_state = robot.read_once()
    q0, dq0 = np.asarray(start_state.q, np.float64), np.asarray(start_state.dq, np.float64)
    if references is not None:
        refs = list(references)
    elif target is not None:
        refs = [q0.copy()] * int(round(0.5 / ctl.t_erg)) + [q_t]
    else:
        refs = [q0.copy()]
    obs = list(obstacles) if obstacles is not None else [None]
    substeps = int(round(ctl.t_erg / TICK_S))
    n_ticks = int(round(duration / TICK_S))
    old_priority, note = _priority(priority)
    erg_priority = None if old_priority is None else max(old_priority[2] - 1, 0)  # just below the torque loop
    loop = realtime.TwoRate(ctl, refs, obs, substeps, mode, gravity=False, erg_priority=erg_priority)
    say(f"erg-jax franka: {where}, {duration:g} s, ERG {mode} ({1 / ctl.t_erg:g} Hz) beside the 1 kHz torque loop"
        f"{note}")
    loop.warm_up(q0, dq0)  # compile now: a pause inside torque control would stop the robot
    stop_asked = threading.Event()
    old_handler = _on_sigint(stop_asked)
    reads, budget, tick_times, late_cmd = [], gil_yield * TICK_S, [], 0
    status, error = "completed", None
    i = 0
    loop.start(q0, dq0)
    control = None
    try:
        control = robot.start_torque_control()
        while True:
            state, period = control.readOnce()
            t_read = time.perf_counter()
            i += int(round(period.to_sec() / TICK_S))  # robot time: a missed packet advances it by 2
            tau = loop.torque(i, np.asarray(state.q, np.float64), np.asarray(state.dq, np.float64))
            cmd = make_torques(tau.tolist())
            done = i + 1 >= n_ticks or stop_asked.is_set()
            cmd.motion_finished = done
            control.writeOnce(cmd)
            t_sent = time.perf_counter()
            tick_times.append(t_sent - t_read)
            reads.append(t_read)
            if t_sent - t_read > TICK_S:
                late_cmd += 1
            if done:
                status = "stopped by Ctrl-C (motion finished)" if stop_asked.is_set() else "completed"
                break
            if budget:
                rest = t_read + budget - time.perf_counter()
                if rest > 0:
                    time.sleep(rest)  # releases the GIL: the ERG thread's Python runs now
    except KeyboardInterrupt:  # a second Ctrl-C
        status = "stopped by Ctrl-C (robot.stop)"
        robot.stop()
    except BaseException as e:  # noqa: BLE001 (stop the robot first, then raise)
        status, error = f"stopped by an error: {e!r}", e
        robot.stop()
    finally:
        signal_restore(old_handler)
        try:
            loop.stop()
        except BaseException as e:  # noqa: BLE001
            if error is None:
                status, error = f"stopped by an ERG error: {e!r}", e
        finally:
            if old_priority is not None:
                scheduling.restore_priority(old_priority)
    s = loop.summary()
    tt = np.asarray(tick_times) * 1e3
    out = {
        "robot": "simulated (dry run: no robot was driven)" if dry_run else f"Panda at {robot_ip}",
        "status": status, "ticks": i + 1, "duration_s": (i + 1) * TICK_S,
        "commands_late": late_cmd, "callback_ms": timing.percentiles(tt), **{k: s[k] for k in (
            "mode", "updates", "late_updates", "skipped_updates", "stale_reads", "update_ms", "update_latency_ms",
            "reference_age_ms", "reference_age_histogram")},
        "collision_thresholds": {k: list(v) for k, v in thresholds.items()}, "load": load,
        "torque_thread_priority": None if old_priority is None else old_priority[2], "gil_yield": gil_yield,
    }
    if dry_run:
        out.update(simulated_missed_slots=simulated.missed, simulated_steps=simulated.ticks,
                   final_q=simulated.data.qpos.tolist())
    say(f"  {out['robot']}: {status}; {out['ticks']} ticks, {out['updates']} ERG updates (late {out['late_updates']}, "
        f"skipped {out['skipped_updates']}); callback median {_f(out['callback_ms'])} ms, p99 "
        f"{_f(out['callback_ms'], 'p99')} ms, max {_f(out['callback_ms'], 'max')} ms; commands later than 1 ms: "
        f"{late_cmd}" + (f"; simulated slots missed: {simulated.missed}" if dry_run else ""))
    say(f"  reference age median {_f(out['reference_age_ms'])} ms, p99 {_f(out['reference_age_ms'], 'p99')} ms; "
        f"update median {_f(out['update_ms'])} ms, p99 {_f(out['update_ms'], 'p99')} ms")
    if log_dir is not None:
        log_dir = pathlib.Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        files.write_text(log_dir / "franka.json", json.dumps(out, indent=2) + "\n")
    if error is not None:
        raise error
    return out


def _f(d, k="median"):
    return "–" if d[k] is None else f"{d[k]:.3f}"


def _priority(priority):
    """(what to restore (:func:`~erg_jax.deploy.scheduling.restore_priority` takes it) + the
    priority set, a note) for the torque loop's thread."""
    import os

    if priority is None:
        return None, ""
    want = 80 if priority == "auto" else priority
    if not (isinstance(want, int) and not isinstance(want, bool) and 1 <= want <= 99):
        raise InputError("priority", priority, "must be 'auto', None or a SCHED_FIFO priority 1..99")
    old = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(want))
    except (PermissionError, AttributeError):
        if priority == "auto":
            return None, "; SCHED_FIFO refused by the OS: normal scheduling (other programs can delay the loop)"
        raise InputError("priority", priority, "refused by the OS: SCHED_FIFO needs CAP_SYS_NICE or an rtprio "
                         "limit (ulimit -r)") from None
    return (old[0], old[1], want), f"; torque loop SCHED_FIFO {want}, ERG {max(want - 1, 0)}"


def _on_sigint(event: threading.Event):
    """First Ctrl-C: set ``event`` (finish the motion); the second raises KeyboardInterrupt."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        if event.is_set():
            raise KeyboardInterrupt
        event.set()

    return signal.signal(signal.SIGINT, handler)


def signal_restore(old) -> None:
    if old is not None:
        signal.signal(signal.SIGINT, old)
