"""``erg-jax bench --workload controller`` and ``--workload certification``: the single-instance controller (issue 5).

``Controller.update`` (Exp 6 constraint set, 100-step prediction) and ``Controller.torque``
latency, called as a robot loop calls them (numpy in, numpy out), beside the yardstick of
MuJoCo C stepping the same arm as many steps (:func:`mujoco_reference`) and what XLA
launches per predicted step (:func:`prediction_kernels`); and the certification study's
variants side by side. Writes ``<date>-<device>-controller.json`` and
``<date>-<device>-certification.json``.
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

from erg_jax import files
from erg_jax.app.bench import harness as bench, workloads
from erg_jax.app.bench.hlo import hlo_loops

__all__ = ["controller_latency", "mujoco_reference", "prediction_kernels", "main", "certification_main"]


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
    rng = np.random.default_rng(0)
    ctl.reset(q0)
    t0 = time.perf_counter()
    ctl.update(q0, np.zeros(7), q_r, obstacles)
    ctl.torque(q0, np.zeros(7))
    compile_s = time.perf_counter() - t0
    upd, tor = [], []
    q = q0.copy()
    for i in range(repeats + 50):
        dq = 0.1 * rng.standard_normal(7)
        t = time.perf_counter()
        ctl.update(q, dq, q_r, obstacles)
        t1 = time.perf_counter()
        ticks = []
        for _ in range(10):  # the 1 kHz pattern: ten torque calls per update
            t2 = time.perf_counter()
            ctl.torque(q, dq)
            ticks.append(time.perf_counter() - t2)
        if i >= 50:
            upd.append(t1 - t)
            tor.extend(ticks)
    upd, tor = np.asarray(upd), np.asarray(tor)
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


def mujoco_reference(repeats: int = 2000, n_steps: int = 100) -> dict:
    """MuJoCo C stepping the controller's arm (the Exp 6 robot's MuJoCo model) ``n_steps``
    times at the prediction's step (2 ms), contacts and constraints off as in the
    prediction, under constant motor torques: ``mujoco.rollout`` (the loop in C) and a
    Python loop of ``mj_step``. The yardstick of issue 15 for ``Controller.update``'s
    100-step prediction (the same arm, the same number of steps)."""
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
    """The controller's latency in each array form of the prediction and through MuJoCo C
    (interleaved, each beside MuJoCo C's 100 steps) and its prediction loop's kernels, per dtype;
    writes ``<date>-<device>-controller.json`` at the end."""
    result = {**bench.header(), "rows": [], "mujoco_reference": [], "prediction_loop": {}}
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
