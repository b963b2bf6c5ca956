"""``erg-jax bench --workload peers``: the internal model's dynamics beside other JAX rigid-body codes.

Measured in docs/speed.md (where the time goes). One evaluation is what a predicted step needs of
the arm's dynamics: M(q), C(q, q̇) q̇, g(q) and the solve q̈ = M⁻¹(τ − C q̇ − g), for a batch of random
states (q uniform in 90 % of the joint range, q̇ ~ N(0, 0.5 rad/s), τ ~ N(0, 5 N·m)),
vmapped and jit-compiled, the model an argument (traced, as the evaluator's parameters are):

- ``erg_jax``: :func:`erg_jax.law.dynamics.dynamics_terms` and :func:`~erg_jax.law.dynamics.spd_solve`
  (the evaluator's default array form);
- ``erg_jax_constant``: the same with the model closed over (compile-time constants, as frax's
  model is): what XLA's constant folding is worth;
- ``erg_jax_elementwise``: :func:`erg_jax.law.predict.elementwise.terms` and the unrolled Cholesky solve
  (``plant.prediction_form = "elementwise"``);
- ``mjx``: ``mjx.forward`` on MuJoCo's model of the same arm (the Exp 6 robot, contacts,
  constraints and joint damping off, τ as ``qfrc_applied``): MJX computes more than these
  terms (actuation, sensors, energy off), which is what a user of it pays per step;
- ``frax`` (if installed, ``pip install frax``): ``mass_matrix``, ``nonlinear_bias`` and a
  Cholesky solve on frax's own Panda (its URDF: other inertias, so its q̈ is not compared).

Before timing, every implementation but frax is checked against MuJoCo C (``mj_forward``'s
``qacc`` on the same states, a loop of single calls): the largest difference is in the row.
Rows: per implementation and batch, the median of ``repeats`` timed calls after a compile and
warm-up, evaluations per second and the ratio to ``erg_jax`` at that batch. Writes
``<date>-<device>-peers.json`` after every row.
"""

from __future__ import annotations

import pathlib
import time

import numpy as np

from erg_jax import files, provenance
from erg_jax.app.bench import workloads
from erg_jax.errors import InputError

__all__ = ["IMPLEMENTATIONS", "inputs", "implementations", "mujoco_qacc", "main"]

IMPLEMENTATIONS = ("erg_jax", "erg_jax_constant", "erg_jax_elementwise", "mjx", "frax")


def _robot_config():
    from erg_jax import config as config_lib
    from erg_jax.law import settings as settings_lib

    return settings_lib.robot_config(config_lib.load(workloads.EXP6_CONFIG, []).controller.robot)


def inputs(batch: int, dtype: str, seed: int = 0):
    """(q, q̇, τ), each (batch, 7) numpy arrays of ``dtype``."""
    from erg_jax.law import robot

    rng = np.random.default_rng(seed)
    mid, half = 0.5 * (robot.Q_MAX + robot.Q_MIN), 0.45 * (robot.Q_MAX - robot.Q_MIN)
    q = mid + half * rng.uniform(-1.0, 1.0, (batch, 7))
    qd = rng.normal(0.0, 0.5, (batch, 7))
    tau = rng.normal(0.0, 5.0, (batch, 7))
    return tuple(np.asarray(x, dtype) for x in (q, qd, tau))


def _mjmodel(cfg):
    """MuJoCo's model of the arm with only M, C q̇ and g left in its forward dynamics."""
    import mujoco

    from erg_jax.law import robot

    model = robot.load_mjmodel(cfg, timestep=0.002)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    model.dof_damping[:] = 0.0
    model.dof_frictionloss[:] = 0.0
    return model


def mujoco_qacc(q, qd, tau, cfg=None) -> np.ndarray:
    """MuJoCo C's q̈ at each state: a loop of ``mj_forward`` (the reference)."""
    import mujoco

    model = _mjmodel(cfg or _robot_config())
    data = mujoco.MjData(model)
    out = np.empty((len(q), model.nv))
    for i in range(len(q)):
        data.qpos[:], data.qvel[:], data.qfrc_applied[:] = q[i], qd[i], tau[i]
        mujoco.mj_forward(model, data)
        out[i] = data.qacc
    return out


def implementations(dtype: str, names=IMPLEMENTATIONS) -> dict:
    """name → (jitted fn(model, q, q̇, τ) → q̈ (batch, 7), model argument, how); an implementation
    that cannot be loaded here maps to its reason (a str)."""
    import jax
    import jax.numpy as jnp

    from erg_jax.law import dynamics
    from erg_jax.law.predict import elementwise

    cfg = _robot_config()
    out = {}
    for name in names:
        if name in ("erg_jax", "erg_jax_constant", "erg_jax_elementwise"):
            model = dynamics.arm_model(cfg, dtype=jnp.dtype(dtype))
            if name in ("erg_jax", "erg_jax_constant"):
                def one(m, q, qd, tau):
                    mass, cq, g, _ = dynamics.dynamics_terms(m, q, qd)
                    return dynamics.spd_solve(mass, tau - cq - g)
                how = "dynamics.dynamics_terms + dynamics.spd_solve (array form)"
            else:
                def one(m, q, qd, tau):
                    mass, cq, g, _, _ = elementwise.terms(m, q, qd)
                    rhs = [tau[i] - cq[i] - g[i] for i in range(7)]
                    return jnp.stack(dynamics.cholesky_solve_entries(lambda i, j: mass[i][j], rhs))
                how = "elementwise.terms + dynamics.cholesky_solve_entries (element-wise form)"
            if name == "erg_jax_constant":
                batched = jax.vmap(lambda q, qd, tau, one=one, model=model: one(model, q, qd, tau))
                out[name] = (jax.jit(lambda _, q, qd, tau, batched=batched: batched(q, qd, tau)), None,
                             how + ", the model closed over (constants)")
            else:
                out[name] = (jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0))), model, how)
        elif name == "mjx":
            try:
                from mujoco import mjx
            except ImportError as e:
                out[name] = f"mujoco-mjx not importable: {e}"
                continue
            mx = mjx.put_model(_mjmodel(cfg))
            d0 = mjx.make_data(mx)

            def one(m, q, qd, tau, d0=d0):
                with jax.numpy_rank_promotion("allow"):  # the peer's code as written (tests raise on it)
                    return mjx.forward(m, d0.replace(qpos=q, qvel=qd, qfrc_applied=tau)).qacc
            out[name] = (jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0))), mx,
                         "mjx.forward (impl 'jax'), contacts/constraints/damping off, tau as qfrc_applied")
        elif name == "frax":
            try:
                import warnings

                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # frax's advice on XLA flags: measured as installed
                    from frax.robots.franka_panda import load_panda
                    robot = load_panda()
            except Exception as e:  # noqa: BLE001 - an optional peer: its absence is a row, not a failure
                out[name] = f"frax not importable: {type(e).__name__}: {e}"
                continue

            def one(_, q, qd, tau, robot=robot):
                with jax.numpy_rank_promotion("allow"):
                    factor = jax.scipy.linalg.cho_factor(robot.mass_matrix(q))
                    return jax.scipy.linalg.cho_solve(factor, tau - robot.nonlinear_bias(q, qd))
            out[name] = (jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0))), None,
                         "frax.Manipulator.mass_matrix + nonlinear_bias + a Cholesky solve (frax's Panda URDF)")
        else:
            raise InputError("implementation", name, f"must be among {list(IMPLEMENTATIONS)}")
    return out


def main(out_dir: pathlib.Path = pathlib.Path("results/bench"), batches=None, repeats: int = 20,
         names=IMPLEMENTATIONS, check: int = 32) -> dict:
    """Time each implementation at each batch (see the module docstring); returns the result dict."""
    import jax

    from erg_jax.app.bench import harness as bench

    on_accel = jax.default_backend() != "cpu"
    dtype = "float32" if on_accel else "float64"
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    batches = list(batches or ([1024, 16384, 65536, 262144] if on_accel else [1, 64, 1024]))
    result = {"command": "erg-jax bench --workload peers", **bench.header(provenance.PACKAGES + ("frax",)),
              "dtype": dtype, "what": __doc__.split("\n\n")[1].replace("\n", " "), "repeats": repeats,
              "implementations": {}, "agreement": {}, "rows": []}
    path = bench.result_path(out_dir, result, "-peers")
    impls = implementations(dtype, names)
    q, qd, tau = inputs(check, "float64", seed=1)
    ref = mujoco_qacc(q, qd, tau)
    for name, impl in impls.items():
        if isinstance(impl, str):
            result["implementations"][name] = {"unavailable": impl}
            print(f"{name:20s} not measured: {impl}", flush=True)
            continue
        fn, model, how = impl
        result["implementations"][name] = {"how": how}
        if name != "frax":
            got = np.asarray(fn(model, *(np.asarray(x, dtype) for x in (q, qd, tau))), np.float64)
            result["agreement"][name] = {"against": "MuJoCo C mj_forward qacc", "states": check, "dtype": dtype,
                                         "max_abs_diff_qacc": float(np.max(np.abs(got - ref))),
                                         "max_abs_qacc": float(np.max(np.abs(ref)))}
    files.write_json(path, result)
    for batch in batches:
        args = inputs(batch, dtype)
        ours = None
        for name, impl in impls.items():
            if isinstance(impl, str):
                continue
            fn, model, _ = impl
            t0 = time.perf_counter()
            jax.block_until_ready(fn(model, *args))
            compile_s = time.perf_counter() - t0
            times = bench.timeit(fn, model, *args, repeats=repeats, warmup=2)
            med = float(np.median(times))
            row = {"implementation": name, "batch": batch, "compile_plus_first_s": compile_s, "median_s": med,
                   "p90_s": float(np.percentile(times, 90)), "evaluations_per_s": batch / med}
            if name == "erg_jax":
                ours = med
            row["time_ratio_to_erg_jax"] = None if ours is None else med / ours  # > 1: erg_jax is faster
            result["rows"].append(row)
            print(f"{name:20s} batch {batch:7d}: {med * 1e3:9.3f} ms  {batch / med:10.3e} /s"
                  + ("" if ours is None else f"  {med / ours:.2f}x erg_jax's time"), flush=True)
            files.write_json(path, result)
    return result
