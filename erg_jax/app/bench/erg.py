"""``erg-jax bench`` (``--workload erg``): the control law; writes ``results/bench/<date>-<device>.json``.

Figures (all on the Exp 1 constraint set: torque, joint range, joint speed,
Cartesian speed, terminal energy; 100-step prediction at 2 ms):

  (a) one ERG update (navigation field + DSM), single instance, jit-compiled:
      median and p99 latency, float32 and float64, measured side by side;
  (b) the ERG update vmapped over a batch of states, and one full 10 s
      closed-loop rollout (1 kHz plant, 100 Hz ERG) vmapped over a batch of
      parameter sets: predicted steps per second (batch × updates × 100 / s).

The plant backend of (b) is named in every row ("jax": MuJoCo's Euler step
reproduced in JAX; "mjx": mjx.step).
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

from erg_jax import files
from erg_jax.app.bench import harness as bench

__all__ = ["EXP1_DSM", "exp1_experiment", "erg_update_latency", "erg_update_batched", "rollout_batched", "main"]

#: the DSM's constraint terms of Exp 1
EXP1_DSM = ("torque", "joint", "joint_speed", "ee_speed", "energy")


def exp1_experiment(dtype: str, backend: str, duration: float = 10.0):
    """Exp 1 (the paper's values are the config defaults) as an Experiment."""
    from erg_jax import config as config_lib
    from erg_jax.law import robot
    from erg_jax.sim import scenarios

    step1, step2 = scenarios.EXP1_STEPS
    refs = [{"time": 0.5, "q": list(step1)}, {"time": 3.5, "q": list(step2)}, {"time": 6.5, "q": robot.Q0.tolist()}]
    raw = {
        "name": "bench-exp1",
        "scenario": {"duration": duration, "references": [r for r in refs if r["time"] < duration]},
        "erg": {"dsm": list(EXP1_DSM), "nf": ["joint"]},
        "plant": {"dtype": dtype, "backend": backend},
    }
    return config_lib.build(config_lib.validate(raw), backend=backend)


def erg_update_latency(dtype: str, repeats: int) -> dict:
    """(a): one ERG update on one arm, a state mid-motion of Exp 1."""
    import jax
    import jax.numpy as jnp

    from erg_jax.law import governor
    from erg_jax.law.params import LawStructure

    ex = exp1_experiment(dtype, "jax")
    s = LawStructure(dsm=EXP1_DSM, nf=("joint",), n_pred=100, t_erg=0.01)
    q = ex.world.q0
    q_r = ex.world.ref_q[0]
    q_v = q + 0.1 * (q_r - q)
    qd = 0.3 * jnp.ones_like(q)
    fn = jax.jit(lambda p, q, qd, qv, qr, o: governor.update(p, s, q, qd, qv, qr, o))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(ex.params, q, qd, q_v, q_r, ex.world.obstacles))
    compile_s = time.perf_counter() - t0
    t = bench.timeit(fn, ex.params, q, qd, q_v, q_r, ex.world.obstacles, repeats=repeats, warmup=20)
    return {
        "what": "one ERG update (NF + DSM, 100-step prediction), single instance",
        "dtype": dtype,
        "compile_s": compile_s,
        "repeats": repeats,
        "median_ms": float(np.median(t) * 1e3),
        "p99_ms": float(np.percentile(t, 99) * 1e3),
        "mean_ms": float(np.mean(t) * 1e3),
    }


def erg_update_batched(dtype: str, batches, repeats: int) -> list[dict]:
    """(b), first half: the ERG update vmapped over a batch of states near Exp 1's first step."""
    import jax
    import jax.numpy as jnp

    from erg_jax.law import governor
    from erg_jax.law.params import LawStructure

    ex = exp1_experiment(dtype, "jax")
    s = LawStructure(dsm=EXP1_DSM, nf=("joint",), n_pred=100, t_erg=0.01)
    rows = []
    for b in batches:
        key = jax.random.key(b)
        q = ex.world.q0 + 0.05 * jax.random.normal(key, (b, 7), ex.dtype)
        qd = 0.3 * jax.random.normal(jax.random.fold_in(key, 1), (b, 7), ex.dtype)
        q_r = jnp.broadcast_to(ex.world.ref_q[0], (b, 7))
        q_v = q + 0.1 * (q_r - q)
        fn = jax.jit(jax.vmap(lambda q, qd, qv, qr: governor.update(ex.params, s, q, qd, qv, qr, ex.world.obstacles)))
        t0 = time.perf_counter()
        jax.block_until_ready(fn(q, qd, q_v, q_r))
        compile_s = time.perf_counter() - t0
        t = bench.timeit(fn, q, qd, q_v, q_r, repeats=repeats)
        med = float(np.median(t))
        rows.append({
            "what": "ERG update, vmapped over states", "dtype": dtype, "batch": b, "compile_s": compile_s,
            "median_s": med, "updates_per_s": b / med, "predicted_steps_per_s": b * 100 / med,
        })
    return rows


def rollout_batched(dtype: str, backend: str, batches, repeats: int, duration: float = 10.0,
                    unroll: int = 1) -> list[dict]:
    """(b): full closed-loop rollouts, vmapped over parameter sets (κ_τ spread)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from erg_jax.sim import rollout as simulate

    ex = exp1_experiment(dtype, backend, duration)
    if unroll != 1:
        ex = dataclasses.replace(ex, shape=dataclasses.replace(
            ex.shape, structure=dataclasses.replace(ex.shape.structure, unroll=unroll)))
    rows = []
    for b in batches:
        params = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), ex.params)
        params = params.__class__(**{**vars(params), "kappa_tau": jnp.linspace(6.0, 12.0, b, dtype=ex.dtype)})
        axes = jax.tree.map(lambda _: 0, params)
        scenario = ex.world
        # close over the scenario: flattening an mjx.Model per call is slow on a CPU
        fn = jax.jit(jax.vmap(lambda p: simulate.rollout(p, scenario, jax.random.key(0), ex.shape), in_axes=(axes,)))
        t0 = time.perf_counter()
        rec = jax.block_until_ready(fn(params))
        compile_s = time.perf_counter() - t0
        ok = not bool(np.asarray(rec.nonfinite).any())
        t = bench.timeit(fn, params, repeats=repeats, warmup=0)
        med = float(np.median(t))
        n_upd = ex.shape.n_updates
        rows.append({
            "what": f"closed-loop rollout of {duration:g} s (1 kHz plant, 100 Hz ERG), vmapped over parameter sets",
            "plant_backend": backend, "dtype": dtype, "batch": b, "prediction_unroll": unroll, "compile_plus_first_run_s": compile_s,
            "median_s": med, "rollouts_per_s": b / med, "predicted_steps_per_s": b * n_upd * 100 / med,
            "plant_steps_per_s": b * n_upd * ex.shape.substeps / med, "all_finite": ok,
        })
    return rows


def _table(result: dict) -> str:
    dev = result["device"]
    lines = [f"Device: {dev['device_kind']} ({dev['backend']}), CPU {dev['cpu']} × {dev['cpu_count']}; "
             f"jax {result['versions']['jax']}; {result['date']}", ""]
    lines.append("| figure | backend | dtype | batch | median | p99 / throughput | compile |")
    lines.append("|---|---|---|---|---|---|---|")
    for r in result["erg_update_single"]:
        lines.append(f"| ERG update, single | — | {r['dtype']} | 1 | {r['median_ms']:.3f} ms | p99 {r['p99_ms']:.3f} ms "
                     f"| {r['compile_s']:.1f} s |")
    for r in result["erg_update_batched"]:
        lines.append(f"| ERG update, vmapped | — | {r['dtype']} | {r['batch']} | {r['median_s'] * 1e3:.2f} ms "
                     f"| {r['predicted_steps_per_s']:.3g} pred. steps/s | {r['compile_s']:.1f} s |")
    for r in result["rollout_batched"]:
        unroll = f", unroll {r['prediction_unroll']}" if r.get("prediction_unroll", 1) != 1 else ""
        lines.append(f"| {r['what'].split(' (')[0].replace('closed-loop rollout of ', '')} rollout, vmapped{unroll} | {r['plant_backend']} | {r['dtype']} | {r['batch']} | {r['median_s']:.2f} s "
                     f"| {r['predicted_steps_per_s']:.3g} pred. steps/s ({r['rollouts_per_s']:.3g} rollouts/s) "
                     f"| {r['compile_plus_first_run_s']:.1f} s |")
    return "\n".join(lines)


def main(out_dir: pathlib.Path = pathlib.Path("results/bench"), quick: bool = False, batches=None,
         rollout_backends=("jax",), dtypes_batched=None, mjx_duration: float = 1.0) -> dict:
    """Figures (a) and (b) for each dtype and plant backend; writes ``<date>-<device>.json`` after
    every row, with a markdown table of them at the end."""
    import jax

    rollout_backends = bench.plant_backends(rollout_backends)
    on_accel = jax.default_backend() != "cpu"
    if batches is None:
        batches = [64, 512, 4096] if on_accel else ([1, 8] if quick else [1, 8, 32])
    upd_batches = sorted({1, *batches, *( [16384] if on_accel else [128])})
    dtypes_batched = dtypes_batched or (("float32",) if on_accel else ("float32", "float64"))
    repeats = 50 if quick else 500
    result = {
        **bench.header(),
        "workload": "Exp 1 constraint set (torque, joint, joint speed, Cartesian speed, terminal energy), "
                    "n_pred = 100, dt_pred = 2 ms, T_erg = 10 ms, plant dt = 1 ms",
        "erg_update_single": [],
        "erg_update_batched": [],
        "rollout_batched": [],
    }
    path = bench.result_path(out_dir, result)

    def save():
        files.write_json(path, result)

    for dt in ("float32", "float64"):
        result["erg_update_single"].append(erg_update_latency(dt, repeats))
        print(json.dumps(result["erg_update_single"][-1]), flush=True)
        save()
    for dt in dtypes_batched:
        for row in erg_update_batched(dt, upd_batches, max(5, repeats // 25)):
            result["erg_update_batched"].append(row)
            print(json.dumps(row), flush=True)
            save()
    for backend in rollout_backends:
        duration = 10.0 if backend == "jax" else mjx_duration
        for dt in dtypes_batched:
            for row in rollout_batched(dt, backend, batches, 3 if not quick else 1, duration):
                result["rollout_batched"].append(row)
                print(json.dumps(row), flush=True)
                save()
    if on_accel:  # variant side by side: unrolled prediction scan at the largest batch
        for row in rollout_batched("float32", "jax", batches[-1:], 3, 10.0, unroll=5):
            result["rollout_batched"].append(row)
            print(json.dumps(row), flush=True)
            save()
    result["table_markdown"] = _table(result)
    save()
    print(result["table_markdown"])
    print(f"wrote {path}")
    return result
