"""``erg-jax bench --workload compile``: what a first call costs before it runs.

The sweep workload's rollout (:func:`erg_jax.app.bench.workloads.sweep_experiment`, 0.3 s, float64,
the JAX plant) vmapped over two sampled people, traced, lowered, compiled and run once, each
stage timed, in a fresh process per row so that nothing is cached in memory (the persistent
compilation cache is off). Side by side, in interleaved rounds: XLA's default optimisation
level and level 0 (what the test suite compiles with). Writes ``<date>-<device>-compile.json``
after every row.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np

from erg_jax import files
from erg_jax.app.bench import harness as bench

__all__ = ["VARIANTS", "main", "child", "summarize"]

#: name → the XLA_FLAGS added: the rows measured side by side
VARIANTS = {
    "default": "",
    "level 0": "--xla_backend_optimization_level=0",
}


def child(duration: float) -> dict:
    """One row, in this process: seconds of each stage of the workload's first call."""
    import dataclasses
    import time

    import jax

    jax.config.update("jax_enable_x64", True)
    from erg_jax import config as config_lib
    from erg_jax.app.bench import workloads
    from erg_jax.sim import rollout as simulate

    t0 = time.perf_counter()
    ex = workloads.sweep_experiment("float64", "jax", duration=duration)
    keys = jax.random.split(jax.random.key(3), 2)
    ex, tracks = config_lib.with_people(ex, keys)
    built = time.perf_counter()
    fn = jax.jit(jax.vmap(lambda obs, key: simulate.rollout(
        ex.params, dataclasses.replace(ex.world, obstacles=obs), key, ex.shape)))
    t1 = time.perf_counter()
    traced = fn.trace(tracks, keys)
    t2 = time.perf_counter()
    lowered = traced.lower()
    t3 = time.perf_counter()
    compiled = lowered.compile()
    t4 = time.perf_counter()
    rec = jax.block_until_ready(compiled(tracks, keys))
    t5 = time.perf_counter()
    return {"build_s": built - t0, "trace_s": t2 - t1, "lower_s": t3 - t2, "compile_s": t4 - t3, "run_s": t5 - t4,
            "first_call_s": t5 - t1, "q_end": float(np.asarray(rec.q)[0, -1, 1])}


def main(out_dir: pathlib.Path = pathlib.Path("results/bench"), rounds: int = 3, duration: float = 0.3) -> dict:
    """``rounds`` interleaved rounds of every variant, each row a fresh process. A bad ``rounds`` or
    ``duration`` is named before any process starts."""
    from erg_jax.app.bench import workloads
    from erg_jax.errors import InputError

    if not (isinstance(rounds, int) and rounds >= 1):
        raise InputError("rounds", rounds, "must be a whole number of rounds, at least 1")
    if not duration > 0:
        raise InputError("--duration", duration, "must be a positive rollout length in seconds")
    workloads.sweep_config("float64", duration)  # the workload's config checked here, before any process starts
    result = {**bench.header(),
              "workload": f"the sweep workload's rollout ({duration:g} s, float64, JAX plant, 8 DSM terms, a wall, the "
                          f"head sphere, two arm capsules, link capsules) vmapped over 2 sampled people: its first "
                          f"call's stages, a fresh process per row, the persistent compilation cache off",
              "variants": {k: {"XLA_FLAGS": f} for k, f in VARIANTS.items()}, "rounds": rounds, "rows": []}
    path = bench.result_path(out_dir, result, "-compile")
    for r in range(rounds):
        for name, flags in VARIANTS.items():
            env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
            env.update(XLA_FLAGS=" ".join(x for x in (env.get("XLA_FLAGS", "").replace(
                "--xla_backend_optimization_level=0", ""), flags) if x.strip()), JAX_ENABLE_COMPILATION_CACHE="false")
            done = subprocess.run([sys.executable, "-m", "erg_jax.app.bench.compile", "--child", str(duration)],
                                  env=env, capture_output=True, text=True, timeout=1800)
            if done.returncode != 0:
                row = {"variant": name, "round": r, "error": done.stderr[-2000:]}
            else:
                row = {"variant": name, "round": r, **json.loads(done.stdout.strip().splitlines()[-1])}
            result["rows"].append(row)
            print(json.dumps(row), flush=True)
            files.write_json(path, result)
    result["median"] = summarize(result["rows"])
    files.write_json(path, result)
    summary = result["median"]
    for name, s in summary.items():
        print(f"{name:26s} " + ("error" if s is None else "  ".join(f"{k} {v:.2f}" for k, v in s.items()
                                                                        if k.endswith("_s"))))
    print(f"wrote {path}")
    return result


def summarize(rows) -> dict:
    """Per variant: the median of each stage over its rounds (None where every round failed)."""
    out = {}
    for name in VARIANTS:
        ok = [x for x in rows if x["variant"] == name and "error" not in x]
        if not ok:
            out[name] = None
            continue
        out[name] = {**{k: float(np.median([x[k] for x in ok])) for k in ("trace_s", "lower_s", "compile_s", "run_s",
                                                                           "first_call_s")}, "rounds": len(ok)}
    return out


if __name__ == "__main__" and sys.argv[1:2] == ["--child"]:
    print(json.dumps(child(float(sys.argv[2]))))
