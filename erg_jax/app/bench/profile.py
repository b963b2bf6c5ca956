"""Where the evaluator's time goes: kernels, flops and bytes per predicted step, top kernels.

``python -m erg_jax.app.bench.profile --out DIR [--batches 1024,16384,65536] [--trace-batch 16384]``
measures the sweep workload of :func:`erg_jax.app.bench.workloads.sweep_experiment` (Exp 6 with
sampled people, one wall, link capsules, float32 on an accelerator) and writes
``DIR/<date>-<device>-profile.json`` after every figure:

- ``hlo``: the compiled chunk function's loops (XLA's optimized HLO read by
  :func:`erg_jax.app.bench.hlo.hlo_loops`), per layout of ``bench --workload layout``
  (:data:`erg_jax.app.bench.workloads.LAYOUTS`): for each ``while`` its trip count and what its body
  launches per iteration (fusions, library calls by target, other kernels). The loop of 100 iterations is the
  prediction, the one of 10 the plant's substeps.
- ``step_cost``: XLA's ``cost_analysis()`` of one predicted step (closed-loop
  dynamics, the solve, every constraint margin) vmapped over a batch, per arm:
  flops and bytes accessed, so the achieved fraction of the card's rates can be
  read off the measured throughput.
- ``device``: a measured copy bandwidth (device to device, bytes read + written).
- ``throughput``: ``evaluate`` at each batch (median of 2 after a first call):
  rollouts/s, predicted steps/s, µs per sequential step.
- ``kernels``: the top kernels by total time in a ``jax.profiler`` trace of one
  chunk (Perfetto JSON written by JAX), with their share.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import pathlib
import time

import numpy as np

__all__ = ["main"]


def _top_kernels(trace_dir: pathlib.Path, top: int = 15) -> dict:
    """Device kernels by total duration from the Perfetto trace JAX writes."""
    files = sorted(trace_dir.rglob("*.trace.json.gz")) + sorted(trace_dir.rglob("perfetto_trace.json.gz"))
    if not files:
        return {"error": f"no trace file under {trace_dir}"}
    with gzip.open(files[-1], "rt") as fh:
        data = json.load(fh)
    events = data["traceEvents"] if isinstance(data, dict) else data
    pids = {e["pid"]: e.get("args", {}).get("name", "") for e in events
            if e.get("ph") == "M" and e.get("name") == "process_name"}
    dev = {p for p, n in pids.items() if "/device:" in n or "GPU" in n or "gpu" in n}
    total = collections.Counter()
    count = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e.get("pid") in dev and "dur" in e:
            total[e["name"]] += float(e["dur"])
            count[e["name"]] += 1
    all_us = sum(total.values())
    return {"file": files[-1].name, "device_processes": sorted(pids[p] for p in dev), "kernel_time_us": all_us,
            "launches": int(sum(count.values())),
            "top": [{"name": k[:120], "total_us": v, "share": v / all_us if all_us else None, "launches": count[k]}
                    for k, v in total.most_common(top)]}


def main(argv=None) -> dict:
    from erg_jax.law.params import PREDICTION_FORMS

    ap = argparse.ArgumentParser(prog="python -m erg_jax.app.bench.profile", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="results/bench")
    ap.add_argument("--batches", default="1024,16384,65536")
    ap.add_argument("--trace-batch", type=int, default=16384)
    ap.add_argument("--duration", type=float, default=1.0, help="rollout length (s) of the throughput rows")
    ap.add_argument("--dtype", default=None, help="float32 (default on an accelerator) or float64")
    ap.add_argument("--form", default="array", choices=list(PREDICTION_FORMS),
                    help="plant.prediction_form of the trace and the throughput rows (the loops list every layout)")
    args = ap.parse_args(argv)

    import dataclasses

    import jax
    import jax.numpy as jnp

    from erg_jax import config, files
    from erg_jax.app.bench import harness as bench, workloads
    from erg_jax.app.bench.hlo import hlo_loops
    from erg_jax.batch import evaluate
    from erg_jax.law.predict import elementwise
    from erg_jax.law.predict.array import closed_loop
    from erg_jax.law.predict.margins import constraint_margins

    dtype = args.dtype or ("float64" if jax.default_backend() == "cpu" else "float32")
    result = {"command": "python -m erg_jax.app.bench.profile", **bench.header(), "dtype": dtype,
              "workload": "workloads.sweep_experiment: Exp 6 plate, sampled people (head sphere, 2 arm capsules), one "
                          "wall, link capsules, 100-step prediction, jax plant"}
    out_dir = pathlib.Path(args.out)
    path = bench.result_path(out_dir, result, "-profile")

    def save():
        files.write_json(path, result, default=str)
        print(f"saved {path}", flush=True)

    base = workloads.sweep_experiment(dtype, "jax", args.duration, [f"plant.prediction_form='{args.form}'"])
    result["form"] = args.form
    n_upd, n_pred = base.shape.n_updates, base.shape.structure.n_pred

    # 1. the chunk function's loops, from the optimized HLO, per layout (bench --workload layout's set)
    keys = jax.random.split(jax.random.key(0), 16)
    idx = jnp.zeros(64, jnp.int32)
    result["hlo"] = {}
    for name, layout in workloads.LAYOUTS.items():
        ex, tracks = config.with_people(
            workloads.sweep_experiment(dtype, "jax", args.duration, layout.overrides, layout.solver), keys)
        params = evaluate.stack_params(ex.params, {"kappa_s": np.linspace(100.0, 200.0, 4)})
        fn = evaluate.make_chunk_fn(ex, tracks, None, 0.05, 0.02, tuple(jax.local_devices()[:1]))
        t0 = time.perf_counter()
        compiled = fn.lower(params, tracks, keys, {}, None, idx, idx).compile()  # no model error, no own worlds
        result["hlo"][name] = {"compile_s_batch64": time.perf_counter() - t0, "loops": hlo_loops(compiled.as_text())}
        save()
    ex, tracks = config.with_people(base, keys)
    params = evaluate.stack_params(ex.params, {"kappa_s": np.linspace(100.0, 200.0, 4)})

    # 2. one predicted step's cost per arm
    p0 = jax.tree.map(lambda x: x[0], params)
    obs0 = jax.tree.map(lambda x: x[0, 0], tracks)
    structure = ex.shape.structure

    def step(q, qd, q_v):
        tau, qdd, _, kin = closed_loop(p0, q, qd, q_v, structure.solver)
        return constraint_margins(p0, structure, q, qd, tau, obs0, kin), qdd

    def step_elementwise(q, qd, q_v):  # the same step in erg_jax.law.predict.elementwise's scalar form
        _, qdd, m = elementwise.closed_loop_margins(p0, structure, q, qd, q_v, obs0)
        return m, qdd

    b = 4096
    q = jnp.broadcast_to(ex.world.q0, (b, 7)) + 0.01

    def cost_of(fn):
        cost = jax.jit(fn).lower(q, q * 0.1, q).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        return {"batch": b, "flops_per_arm": float(cost.get("flops", np.nan)) / b,
                "bytes_accessed_per_arm": float(cost.get("bytes accessed", np.nan)) / b,
                "transcendentals_per_arm": float(cost.get("transcendentals", np.nan)) / b}

    result["step_cost"] = cost_of(jax.vmap(step))
    save()
    try:
        result["step_cost_elementwise"] = cost_of(jax.vmap(step_elementwise))
    except Exception as e:  # noqa: BLE001 - the array form's figure stands without it
        result["step_cost_elementwise"] = {"error": f"{type(e).__name__}: {e}"}
    save()

    # 3. the card's copy bandwidth, measured
    if jax.default_backend() != "cpu":
        x = jnp.ones((1 << 28,), jnp.float32)  # 1 GiB
        cp = jax.jit(lambda a: a * 1.0000001)
        ts = bench.timeit(cp, x, repeats=5, warmup=1)
        result["device_bandwidth_GBps"] = 2 * x.nbytes / float(np.median(ts)) / 1e9
        del x
        save()

    # 4. a trace of one short chunk (before the long rows: a run cut short keeps it)
    if args.trace_batch:
        bsz = args.trace_batch
        s = min(bsz, 16)
        keys = jax.random.split(jax.random.key(7), s)
        short = dataclasses.replace(base, shape=dataclasses.replace(base.shape, n_updates=min(20, n_upd)))
        exb, tr = config.with_people(short, keys)
        pb = evaluate.stack_params(exb.params, {"kappa_s": np.linspace(100.0, 200.0, bsz // s)})
        evaluate.evaluate(exb, pb, tr, keys, chunk=bsz)  # compile outside the trace
        trace_dir = out_dir / "trace"
        try:
            with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
                evaluate.evaluate(exb, pb, tr, keys, chunk=bsz)
            result["kernels"] = {"batch": bsz, "updates": short.shape.n_updates, **_top_kernels(trace_dir)}
        except Exception as e:  # noqa: BLE001 - a profiler that cannot run must not cost the other figures
            result["kernels"] = {"error": f"{type(e).__name__}: {e}"}
        save()
    # 5. throughput by batch
    result["throughput"] = []
    for bsz in [int(v) for v in args.batches.split(",") if v]:
        s = min(bsz, 16)
        pcount = bsz // s
        keys = jax.random.split(jax.random.key(bsz), s)
        exb, tr = config.with_people(base, keys)
        pb = evaluate.stack_params(exb.params, {"kappa_s": np.linspace(100.0, 200.0, pcount)})
        times = []
        t0 = time.perf_counter()
        evaluate.evaluate(exb, pb, tr, keys, chunk=pcount * s, on_chunk=lambda i, r, sec: times.append(sec))
        first = time.perf_counter() - t0
        runs = []
        for _ in range(2):
            times.clear()
            evaluate.evaluate(exb, pb, tr, keys, chunk=pcount * s, on_chunk=lambda i, r, sec: times.append(sec))
            runs.append(times[0])
        med = float(np.median(runs))
        steps = pcount * s * n_upd * n_pred
        row = {"batch": pcount * s, "duration_s": args.duration, "compile_plus_first_s": first, "median_s": med,
               "rollouts_per_s": pcount * s / med, "predicted_steps_per_s": steps / med,
               "us_per_sequential_step": med / (n_upd * (n_pred + ex.shape.substeps)) * 1e6}
        fl = result["step_cost"]["flops_per_arm"]
        row["achieved_tflops_prediction_only"] = steps * fl / med / 1e12
        result["throughput"].append(row)
        print(json.dumps(row), flush=True)
        save()

    return result


if __name__ == "__main__":
    main()
