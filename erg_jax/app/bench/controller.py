"""``erg-jax bench --workload controller`` and ``--workload certification``: the single-instance controller.

The paper's setting beside the certified preset (:func:`preset_latency`: each with both
predictions, in interleaved rounds, on the states of a closed loop, with a per-part breakdown
of the MuJoCo update); ``Controller.update`` (Exp 6 constraint set, 100-step prediction) and
``Controller.torque`` latency in each layout, called as a robot loop calls them (numpy in, numpy
out), beside the yardstick of MuJoCo C stepping the same arm as many steps
(:func:`mujoco_reference`) and what XLA launches per predicted step (:func:`prediction_kernels`);
and the certification study's variants side by side. Writes ``<date>-<device>-controller.json``
and ``<date>-<device>-certification.json``.
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

from erg_jax import files
from erg_jax.app.bench import harness as bench, workloads
from erg_jax.app.bench.hlo import hlo_loops
from erg_jax.deploy import timing

__all__ = ["controller_latency", "preset_latency", "PRESET_ROWS", "mujoco_reference", "prediction_kernels", "main",
           "certification_main"]

#: The rows of :func:`preset_latency`: name → (config file in configs/, overrides, prediction,
#: step check's form). "sequential" is ``MujocoUpdate``'s (the full step's candidate first, the
#: half step's only where it is rejected); "batched" the update before it (both candidates
#: rolled in one ``mujoco.rollout`` call after every update), kept as the lever's baseline.
PRESET_ROWS = {
    "paper, jax": ("exp6.toml", (), "jax", None),
    "paper, mujoco": ("exp6.toml", (), "mujoco", "sequential"),
    "certified preset, jax": ("exp6-certified.toml", (), "jax", None),
    "certified preset, mujoco": ("exp6-certified.toml", (), "mujoco", "sequential"),
    "certified preset, mujoco, candidates batched": ("exp6-certified.toml", (), "mujoco", "batched"),
}
#: rad: the joint targets of :func:`preset_latency`'s closed loop, offsets from Exp 6's q0, each held
#: for :data:`TARGET_UPDATES` updates in turn (far enough to move every joint toward the person)
TARGET_OFFSETS = ((0.6, 0.4, -0.3, 0.5, 0.4, -0.5, 0.6), (-0.4, 0.3, 0.3, 0.4, -0.4, 0.3, -0.5), (0.0,) * 7)
TARGET_UPDATES = 70


def controller_latency(repeats: int = 2000, dtype: str = "float64", prediction_form: str | None = None,
                       overrides: tuple[str, ...] = (), prediction: str = "jax", solver: str = "auto") -> dict:
    """``Controller.update`` with the Exp 6 constraint set (head sphere, two arm capsules;
    torque, joint, joint-speed, Cartesian-speed and energy terms; 100-step prediction)
    and ``Controller.torque``, called as a robot loop calls them: numpy in, numpy out.
    ``prediction_form``, ``prediction`` and ``solver``: the Controller's (None: its default)."""
    import warnings

    from erg_jax import config as config_lib
    from erg_jax.deploy.controller import Controller
    from erg_jax.errors import ErgJaxWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ErgJaxWarning)  # measured as given (the warning is for users, not timings)
        settings = config_lib.load(workloads.EXP6_CONFIG, list(overrides)).controller
    ctl = Controller(settings, dtype=dtype, prediction_form=prediction_form, prediction=prediction, solver=solver)
    q0 = np.asarray(workloads.START_Q)
    q_r = q0 + np.asarray([0.3, 0.2, -0.1, 0.2, 0.0, -0.1, 0.1])
    obstacles = {"spheres": [workloads.HEAD], "capsules": list(workloads.ARMS)}
    timed = timing.controller_latency(ctl, q0, q_r, obstacles, repeats, warmup=50, torques_per_update=10)
    upd, tor, compile_s = timed["update_s"], timed["torque_s"], timed["compile_s"]
    return {
        "what": "Controller.update (Exp 6 constraint set, 100-step prediction) and Controller.torque (ten per "
                "update, as at 1 kHz), numpy in/out",
        "dtype": dtype, "prediction_form": ctl.structure.prediction_form, "solver": solver, "prediction": prediction,
        "overrides": list(overrides),
        "repeats": repeats,
        "compile_s": compile_s,
        "update_median_ms": float(np.median(upd) * 1e3), "update_p99_ms": float(np.percentile(upd, 99) * 1e3),
        "update_mean_ms": float(upd.mean() * 1e3),
        "torque_median_us": float(np.median(tor) * 1e6), "torque_p99_us": float(np.percentile(tor, 99) * 1e6),
        "targets": {"update_median_ms": 0.5, "update_p99_ms": 1.0, "torque_median_us": 50.0},
    }


class _BatchedCandidates:
    """The MuJoCo update with both of the step check's candidates rolled in one call after every
    update (the update before :class:`~erg_jax.deploy.mujoco_prediction.MujocoUpdate` tried them
    one at a time): the same q_v, for :data:`PRESET_ROWS`' side by side."""

    def __init__(self, ctl):
        import jax

        from erg_jax.deploy.mujoco_prediction import MujocoPrediction
        from erg_jax.law import dsm, governor
        from erg_jax.law import settings as settings_lib

        upd = ctl._mj_update
        self._upd, self.structure = upd, upd.structure
        p, s = upd.params, upd.structure
        self.prediction = MujocoPrediction(settings_lib.robot_config(ctl.settings.robot), p.kp, p.kd, float(p.dt_pred),
                                           s.n_pred, max_rollouts=len(governor.STEP_FRACTIONS))
        mj = self.prediction

        def accepted(q, qd, qv_candidates, states, sensors, obs, vel):
            raw = jax.vmap(lambda qv, st, se: dsm.window_margin(p, s, qv, mj.window(q, qd, st, se), obs, vel).raw)(
                qv_candidates, states, sensors)
            return governor.accepted_fraction(raw)

        self._accepted = jax.jit(accepted)
        self._fractions = np.asarray(governor.STEP_FRACTIONS)[:, None]
        self.rollouts = 0

    def __call__(self, q, qd, q_v, q_r, obstacles, track=None):
        states, sensors = self.prediction.rollout(q, qd, q_v[None])
        step, track, vel = self._upd._first(q, qd, q_v, q_r, obstacles, states, sensors, track)
        step = np.asarray(step)
        self.rollouts = 1
        if not self.structure.step_check:
            return q_v + step, track
        candidates = q_v + self._fractions * step
        states, sensors = self.prediction.rollout(q, qd, candidates)
        self.rollouts += len(candidates)
        return q_v + float(self._accepted(q, qd, candidates, states, sensors, obstacles, vel)) * step, track


def _timed(fn, into: dict, name: str | None, then: str | None = None):
    """``fn`` that adds the CPU seconds of this thread in each call (its result waited for) to
    ``into[name]`` (name None: to ``into[into["phase"]]``) and then sets ``into["phase"]`` to
    ``then`` (if given)."""
    import jax

    def timed(*args):
        t = time.thread_time()
        out = jax.block_until_ready(fn(*args))
        key = into["phase"] if name is None else name
        into[key] = into.get(key, 0.0) + time.thread_time() - t
        if then is not None:
            into["phase"] = then
        return out

    return timed


def preset_latency(rounds: int = 5, per_round: int = 200, rows: dict | None = None) -> dict:
    """``Controller.update`` of each row of :data:`PRESET_ROWS` (float64), side by side: ``rounds``
    interleaved rounds of ``per_round`` updates each, so that the machine's load falls on every
    row alike (the load average is recorded after each round).

    Each row's controller drives its own MuJoCo arm (:class:`~erg_jax.deploy.franka.MujocoArm`,
    the config's plant robot) in a closed loop, as a robot loop calls it (numpy in, numpy out,
    ten ``torque`` calls per update): Exp 6's constraint set with the person beside the start
    pose (head sphere, two arm capsules, static) and joint targets :data:`TARGET_OFFSETS` taken in
    turn, so the updates see the states, margins and step-check outcomes of real motion. The
    MuJoCo rows also give where the time of one update goes (``parts_ms``, means per update over
    the run, CPU time): the rollout of the applied q_v's prediction, the law's JAX step from it
    (field, margins, certificate level), the candidates' rollouts and their margins, and the rest
    (the controller's input checks and conversions, Python), with the predictions rolled per
    update. JAX dispatches on the calling thread (as in the robot loop); the CPU time leaves out
    the time other programs on a shared machine take from the update (their contention for the
    caches still counts), beside the wall-clock figure that a robot loop sees. XLA:CPU may run
    parts of a computation on its own threads, so the CPU time of a jitted call is a lower
    bound: of the jax rows' 300-step scan, much less than its wall-clock time."""
    import os
    import warnings

    import jax

    from erg_jax import config as config_lib
    from erg_jax.deploy import scheduling
    from erg_jax.deploy.controller import Controller
    from erg_jax.deploy.franka import MujocoArm
    from erg_jax.errors import ErgJaxWarning
    from erg_jax.law import settings as settings_lib

    if scheduling.cpu_dispatch() != "calling thread":
        scheduling.synchronous_cpu_dispatch()  # as the robot loop runs it: the update's work on its own thread
    rows = PRESET_ROWS if rows is None else rows
    configs = workloads.EXP6_CONFIG.parent
    obstacles = {"spheres": [workloads.HEAD], "capsules": list(workloads.ARMS)}
    q0 = np.asarray(workloads.START_Q)
    runs = {}
    for name, (file, overrides, prediction, check) in rows.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ErgJaxWarning)
            cfg = config_lib.load(configs / file, list(overrides))
        ctl = Controller(cfg.controller, prediction=prediction)
        parts = None
        if prediction == "mujoco":
            upd = ctl._mj_update if check == "sequential" else _BatchedCandidates(ctl)
            ctl._mj_update = upd
            parts = {"phase": "rollout"}
            upd.prediction.rollout = _timed(upd.prediction.rollout, parts, None)
            first = "step: field, margins, level"
            if check == "sequential":
                upd._first = _timed(upd._first, parts, first, then="candidate rollouts")
                upd._candidate_raw = _timed(upd._candidate_raw, parts, "candidate margins")
            else:
                upd._upd._first = _timed(upd._upd._first, parts, first, then="candidate rollouts")
                upd._accepted = _timed(upd._accepted, parts, "candidate margins")
        arm = MujocoArm(settings_lib.robot_config(cfg.plant["robot"]), q0, float(cfg.plant["dt"]))
        ctl.reset(q0)
        t0 = time.perf_counter()
        ctl.update(q0, np.zeros(7), q0, obstacles)
        ctl.torque(q0, np.zeros(7))
        runs[name] = dict(ctl=ctl, arm=arm, state=arm.state, k=0, upd=[], cpu=[], tor=[], parts=parts, rollouts=[],
                          compile_s=time.perf_counter() - t0, n_pred=ctl.structure.n_pred,
                          step_check=ctl.structure.step_check, terminal=ctl.structure.terminal)
        ctl.reset(q0)
        if parts is not None:
            parts.clear()
            parts["phase"] = "rollout"
    loads = []
    for _ in range(rounds):
        for run in runs.values():
            ctl, arm, state = run["ctl"], run["arm"], run["state"]
            for _ in range(per_round):
                q_r = q0 + np.asarray(TARGET_OFFSETS[(run["k"] // TARGET_UPDATES) % len(TARGET_OFFSETS)])
                if run["parts"] is not None:
                    run["parts"]["phase"] = "rollout"
                t, c = time.perf_counter(), time.thread_time()
                ctl.update(state.q, state.qd, q_r, obstacles)
                run["upd"].append(time.perf_counter() - t)
                run["cpu"].append(time.thread_time() - c)
                if run["parts"] is not None:
                    run["rollouts"].append(ctl._mj_update.rollouts)
                for _ in range(10):  # the 1 kHz pattern: ten torque calls per update
                    t = time.perf_counter()
                    tau = ctl.torque(state.q, state.qd)
                    run["tor"].append(time.perf_counter() - t)
                    state = arm.drive_step(state, tau)
                run["k"] += 1
            run["state"] = state
        loads.append(list(os.getloadavg()))
    out = {"what": "Controller.update (float64) of the paper's setting and the certified preset, Exp 6's constraint "
                   "set, closed loop on a MuJoCo arm toward joint targets, interleaved rounds; numpy in/out. update_* "
                   "wall-clock; update_cpu_* and parts_ms the updating thread's CPU time (what the update itself "
                   "computed, with JAX's dispatch on the calling thread: preemption by other programs does not count; "
                   "a lower bound where XLA runs parts of a computation on its own threads, as in the jax rows)",
           "cpu_dispatch": "asynchronous" if jax.config.read("jax_cpu_enable_async_dispatch") else "calling thread",
           "rounds": rounds, "per_round": per_round, "load_average_after_each_round": loads,
           "targets": {"update_median_ms": 2.5, "update_p99_ms": 5.0}, "rows": []}
    for name, run in runs.items():
        upd, cpu, tor = np.asarray(run["upd"]), np.asarray(run["cpu"]), np.asarray(run["tor"])
        file, overrides, prediction, check = rows[name]
        row = {"row": name, "config": file, "overrides": list(overrides), "prediction": prediction,
               "step_check_form": check, "n_pred": run["n_pred"], "terminal": run["terminal"],
               "step_check": run["step_check"], "updates": len(upd), "compile_s": run["compile_s"],
               "update_median_ms": float(np.median(upd) * 1e3), "update_p99_ms": float(np.percentile(upd, 99) * 1e3),
               "update_mean_ms": float(upd.mean() * 1e3), "update_max_ms": float(upd.max() * 1e3),
               "update_cpu_median_ms": float(np.median(cpu) * 1e3), "update_cpu_p99_ms": float(np.percentile(cpu, 99) * 1e3),
               "update_cpu_mean_ms": float(cpu.mean() * 1e3),
               "torque_median_us": float(np.median(tor) * 1e6), "torque_p99_us": float(np.percentile(tor, 99) * 1e6)}
        if run["parts"] is not None:
            n = len(upd)
            parts = {k: 1e3 * v / n for k, v in run["parts"].items() if k != "phase"}
            parts["rest"] = float(cpu.mean() * 1e3) - sum(parts.values())
            row["parts_ms"] = parts
            row["predictions_per_update"] = {str(r): int(c) for r, c in
                                             zip(*np.unique(run["rollouts"], return_counts=True))}
        out["rows"].append(row)
    return out


def format_preset_table(result: dict) -> str:
    """:func:`preset_latency`'s rows as a Markdown table (median, p99, where the time goes)."""
    lines = ["| row | horizon | update median ms | p99 ms | max ms | CPU median ms | CPU p99 ms | parts (CPU ms per "
             "update) | predictions per update |", "|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        parts = ", ".join(f"{k} {v:.2f}" for k, v in r.get("parts_ms", {}).items()) or "one jitted call"
        preds = ", ".join(f"{k}: {v}" for k, v in r.get("predictions_per_update", {}).items()) or "–"
        lines.append(f"| {r['row']} | {r['n_pred']} × 2 ms | {r['update_median_ms']:.2f} | {r['update_p99_ms']:.2f} | "
                     f"{r['update_max_ms']:.2f} | {r['update_cpu_median_ms']:.2f} | {r['update_cpu_p99_ms']:.2f} | {parts} | "
                     f"{preds} |")
    return "\n".join(lines)


def mujoco_reference(repeats: int = 2000, n_steps: int = 100) -> dict:
    """MuJoCo C stepping the controller's arm (the Exp 6 robot's MuJoCo model) ``n_steps``
    times at the prediction's step (2 ms), contacts and constraints off as in the
    prediction, under constant motor torques: ``mujoco.rollout`` (the loop in C) and a
    Python loop of ``mj_step``. The yardstick for ``Controller.update``'s 100-step
    prediction (the same arm, the same number of steps; docs/speed.md)."""
    import mujoco
    from mujoco import rollout as mj_rollout

    from erg_jax import config as config_lib
    from erg_jax.law import robot
    from erg_jax.law import settings as settings_lib

    settings = config_lib.load(workloads.EXP6_CONFIG, []).controller
    model = robot.load_mjmodel(settings_lib.robot_config(settings.robot), timestep=0.002)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    data = mujoco.MjData(model)
    data.qpos[:] = workloads.START_Q
    mujoco.mj_forward(model, data)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state0, spec)
    ctrl = np.tile(0.5 * data.qfrc_bias[:model.nu], (1, n_steps, 1))  # half the gravity hold: the arm sags
    # skip_checks: the caller gives every array in its final shape (one rollout of n_steps)
    args = dict(initial_state=state0[None], control=ctrl, skip_checks=True, nstep=n_steps,
                state=np.empty((1, n_steps, state0.size)), sensordata=np.empty((1, n_steps, model.nsensordata)))
    c_loop, py_loop = [], []
    mj_rollout.rollout([model], [data], **args)  # first call allocates
    for _ in range(repeats):
        t = time.perf_counter()
        mj_rollout.rollout([model], [data], **args)
        c_loop.append(time.perf_counter() - t)
        mujoco.mj_setState(model, data, state0, spec)
        data.ctrl[:] = ctrl[0, 0]
        t = time.perf_counter()
        for _ in range(n_steps):
            mujoco.mj_step(model, data)
        py_loop.append(time.perf_counter() - t)
    c_loop, py_loop = np.asarray(c_loop), np.asarray(py_loop)
    # both loops did the same work: the rollout's last state is the mj_step loop's
    last = np.empty_like(state0)
    mujoco.mj_getState(model, data, last, spec)
    same = float(np.max(np.abs(args["state"][0, -1] - last)))
    moved = float(np.max(np.abs(last[1:1 + model.nq] - state0[1:1 + model.nq])))  # state: time, qpos, ...
    return {"what": f"MuJoCo C: {n_steps} steps of the Exp 6 arm at 2 ms, contacts off, constant torques "
                    "(half the gravity hold at q0)",
            "mujoco": mujoco.__version__, "steps": n_steps, "repeats": repeats,
            "rollout_median_ms": float(np.median(c_loop) * 1e3), "rollout_p99_ms": float(np.percentile(c_loop, 99) * 1e3),
            "mj_step_loop_median_ms": float(np.median(py_loop) * 1e3),
            "mj_step_loop_p99_ms": float(np.percentile(py_loop, 99) * 1e3),
            "max_abs_difference_of_the_last_states": same, "max_joint_motion_rad": moved}


def prediction_kernels(dtype: str = "float64", prediction_form: str | None = None) -> dict:
    """What XLA launches per predicted step in ``Controller.update`` (Exp 6 set; ``prediction_form``:
    the Controller's, None its default) on this backend: the n_pred-trip loop of its optimized HLO
    (:func:`erg_jax.app.bench.hlo.hlo_loops`)."""
    from erg_jax import config as config_lib
    from erg_jax.deploy.controller import Controller

    ctl = Controller(config_lib.load(workloads.EXP6_CONFIG, []).controller, dtype, prediction_form=prediction_form)
    q0 = np.asarray(workloads.START_Q, ctl.np_dtype)
    obs = ctl.checked_obstacles({"spheres": [workloads.HEAD]})
    text = ctl.static_update.lower(q0, q0 * 0, q0, q0, obs).compile().as_text()
    loops = [lp for lp in hlo_loops(text) if lp["trip_count"] == ctl.structure.n_pred]
    return loops[0] if loops else {"error": "no loop of n_pred trips in the compiled update"}


def main(out_dir: pathlib.Path = pathlib.Path("results/bench"), repeats: int = 2000) -> dict:
    """The paper's setting beside the certified preset (:func:`preset_latency`), then the
    controller's latency in each array form of the prediction and through MuJoCo C (interleaved, each beside MuJoCo C's
    100 steps) and its prediction loop's kernels, per dtype; writes
    ``<date>-<device>-controller.json`` at the end. JAX dispatches on the calling thread, as in
    the robot loop (:func:`erg_jax.deploy.scheduling.synchronous_cpu_dispatch`, asked before
    anything starts JAX; the result's ``presets.cpu_dispatch`` says whether it was in time)."""
    from erg_jax.deploy import scheduling

    scheduling.synchronous_cpu_dispatch()
    result = {**bench.header(), "rows": [], "mujoco_reference": [], "prediction_loop": {}}
    result["presets"] = preset_latency(rounds=5, per_round=max(40, repeats // 10))
    print(format_preset_table(result["presets"]), flush=True)
    # the two array forms side by side (margins after the scan, in it) and the prediction through
    # MuJoCo C (Controller(prediction="mujoco"), float64 only), interleaved, each followed by MuJoCo
    # C's 100 steps of the same arm (the yardstick, the same minute)
    for dt in ("float64", "float32"):
        for form, prediction in (("window", "jax"), ("array", "jax")) + ((("window", "mujoco"),) if dt == "float64" else ()):
            row = controller_latency(repeats, dt, form, (), prediction)
            ref = mujoco_reference(max(200, repeats // 4))
            row["update_median_over_mujoco_rollout"] = row["update_median_ms"] / ref["rollout_median_ms"]
            result["rows"].append(row)
            result["mujoco_reference"].append(ref)
            print(json.dumps(row), flush=True)
            print(json.dumps(ref), flush=True)
        result["prediction_loop"][dt] = prediction_kernels(dt)
        print(json.dumps({dt: result["prediction_loop"][dt]}), flush=True)
    path = bench.result_path(out_dir, result, "-controller")
    files.write_json(path, result)
    print(f"wrote {path}")
    return result


def certification_main(out_dir: pathlib.Path = pathlib.Path("results/bench"), repeats: int = 1000,
                       rounds: int = 2) -> dict:
    """``Controller.update`` (Exp 6 constraint set, float64) of each variant of the
    certification study (:data:`erg_jax.app.studies.CERTIFICATION_VARIANTS`), side by side:
    ``rounds`` interleaved rounds of ``repeats`` updates each, so the machine's drift
    falls on every variant alike. Writes ``<date>-<device>-certification.json``."""
    from erg_jax.app.studies import CERTIFICATION_VARIANTS

    result = {**bench.header(), "rounds": rounds, "rows": []}
    for r in range(rounds):
        for name, over in CERTIFICATION_VARIANTS.items():
            row = controller_latency(repeats, "float64", overrides=tuple(over))
            row.update(variant=name, round=r)
            result["rows"].append(row)
            print(json.dumps({k: row[k] for k in ("variant", "round", "update_median_ms", "update_p99_ms")}), flush=True)
    path = bench.result_path(out_dir, result, "-certification")
    files.write_json(path, result)
    print(f"wrote {path}")
    return result
