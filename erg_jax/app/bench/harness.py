"""``erg-jax bench``'s harness: what every benchmark workload shares.

The workloads, one module each (``erg-jax bench --workload NAME``; the ``cli`` module
dispatches): ``erg`` :mod:`~erg_jax.app.bench.erg` (the control law), ``sweep``
:mod:`~erg_jax.app.bench.sweep` (the evaluator), ``controller`` and ``certification``
:mod:`~erg_jax.app.bench.controller` (the single-instance controller), ``layout``
:mod:`~erg_jax.app.bench.layout` (compiled layouts side by side), ``prediction``
:mod:`~erg_jax.app.bench.prediction` (the DSM's prediction alone), ``compile``
:mod:`~erg_jax.app.bench.compile` (a first call's trace, lowering and compile), ``peers``
:mod:`~erg_jax.app.bench.peers` (the dynamics beside other JAX codes); the data they run on is
:mod:`~erg_jax.app.bench.workloads`. Each writes ``results/bench/<date>-<device>[-<workload>].json``
(:func:`result_path`), headed by where it came from (:func:`header`), after every figure.
Nothing here is a test: the numbers are what this machine did when the file was written.
"""

from __future__ import annotations

import pathlib
import time

import numpy as np

from erg_jax import provenance
from erg_jax.errors import InputError
from erg_jax.sim.plant import BACKENDS

__all__ = ["plant_backends", "timeit", "peak_bytes", "header", "result_path"]


def plant_backends(text) -> tuple[str, ...]:
    """The backends of a comma-separated ``--backends`` value (or a sequence of names),
    checked against :data:`erg_jax.sim.plant.BACKENDS` before anything compiles."""
    names = tuple(x.strip() for x in text.split(",")) if isinstance(text, str) else tuple(text)
    for name in names:
        if name not in BACKENDS:
            raise InputError("--backends", name, f"not a plant backend; allowed: {', '.join(BACKENDS)}")
    if not names:
        raise InputError("--backends", text, f"must name at least one plant backend of {', '.join(BACKENDS)}")
    return names


def timeit(fn, *args, repeats: int, warmup: int = 3) -> np.ndarray:
    """Seconds of each of ``repeats`` calls ``fn(*args)``, each waited for
    (``jax.block_until_ready``), after ``warmup`` untimed calls: (repeats,)."""
    import jax

    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return np.asarray(times)


def peak_bytes() -> dict:
    """The most memory used so far: the first device's peak (where it reports one), else this
    process's largest resident set, under a key that says which."""
    import resource

    import jax

    try:
        stats = jax.local_devices()[0].memory_stats() or {}
    except Exception:  # noqa: BLE001
        stats = {}
    if "peak_bytes_in_use" in stats:
        return {"device_peak_bytes": int(stats["peak_bytes_in_use"])}
    return {"process_max_rss_bytes": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)}


def header(packages=provenance.PACKAGES) -> dict:
    """Where a result comes from, its first keys: date (UTC), device, versions of ``packages``, git commit."""
    return {"date": provenance.now_utc(), "device": provenance.device_info(),
            "versions": provenance.versions(packages), "git": provenance.git_commit()}


def result_path(out_dir: pathlib.Path, result: dict, suffix: str = "") -> pathlib.Path:
    """``out_dir/<date>-<device><suffix>.json`` for a result with a :func:`header`
    (``suffix`` e.g. ``"-sweep"``); ``out_dir`` is created."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir / f"{result['date'][:10]}-{provenance.device_tag(result['device'])}{suffix}.json"
