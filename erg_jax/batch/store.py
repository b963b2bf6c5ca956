"""The results store of a sweep: its manifest, fingerprint and chunk files, and the
re-simulation of one stored rollout.

A falsifier's folder (``erg-jax falsify``, :mod:`erg_jax.batch.falsify`) is laid out the
same way (one parameter set, the config's own, against its drawn worlds), so the
readers of results (:data:`RESULTS`: reports, recordings, :func:`replay`) take both.

A sweep folder holds ``manifest.json`` (the sweep, the resolved base config,
the plan, versions, device, chunk timings and the :func:`fingerprint`) and
``chunks/chunk-NNNNN.npz``, each written atomically (:mod:`erg_jax.files`)
as its chunk finishes, so an interrupted sweep leaves only whole chunks.

Resuming is allowed only where every input that changes a result is the
same as when the chunks were written (:func:`check_resume`): otherwise old and
new chunks would be mixed in one table. :func:`replay` re-simulates one
(parameter set, scenario) pair from the manifest alone.
"""

from __future__ import annotations

import hashlib
import json
import pathlib

import numpy as np

from erg_jax import files
from erg_jax.errors import ErgJaxError

__all__ = ["MANIFEST", "manifest", "write_manifest", "fingerprint", "check_resume", "chunk_path", "write_chunk",
           "read_chunk", "replay", "SWEEP", "FALSIFY", "RESULTS"]

MANIFEST = "manifest.json"
SWEEP = "erg-jax sweep"
FALSIFY = "erg-jax falsify"
#: The commands whose folders hold a sweep's tables (metrics.parquet, summary.json, chunks)
RESULTS = (SWEEP, FALSIFY)
_VERSIONED = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "erg_jax")


def manifest(folder, command: str | tuple[str, ...] = SWEEP) -> dict:
    """The manifest of a results folder of ``command`` (or of any of a tuple of commands,
    e.g. :data:`RESULTS`); a folder without one, or of another command (run, tune), is
    named as such."""
    folder = pathlib.Path(folder)
    path = folder / MANIFEST
    commands = (command,) if isinstance(command, str) else tuple(command)
    nor = "".join(f" (nor a {c.removeprefix('erg-jax ')} one)" for c in commands[1:])
    if not path.is_file():
        raise ErgJaxError(f"{folder}: no {MANIFEST}: not a {commands[0].removeprefix('erg-jax ')} results folder{nor}")
    man = json.loads(path.read_text())
    if man.get("command") not in commands:
        raise ErgJaxError(f"{folder}: a results folder of {man.get('command')!r}, not of {commands[0]!r}"
                          + "".join(f" (nor of {c!r})" for c in commands[1:]))
    return man


def write_manifest(folder, man: dict) -> None:
    files.write_json(pathlib.Path(folder) / MANIFEST, man, default=str)


def _jsonable(x):
    return json.loads(json.dumps(x, default=str))


def _versions() -> dict:
    from erg_jax import provenance

    v = provenance.versions(_VERSIONED)
    return {k: v[k] for k in _VERSIONED}


def fingerprint(sweep_text: str, cfg, plan, backend: str, dtype: str, device_kind: str,
                mismatch: dict | None = None, *, source: str = "sweep file", extra: dict | None = None) -> dict:
    """Every input that changes a stored result: the sweep file's text (digest), the
    resolved base config (its file and overrides applied), the chunk plan, plant
    backend and dtype, the versions of jax, jaxlib, mujoco, mujoco-mjx and erg_jax,
    the device kind and, where model error is drawn, a digest of the drawn values
    (``mismatch``: name → (S,) values; a change of how they are drawn is caught
    even where no version number moved). ``source``: what ``sweep_text`` is (named in a
    refused resume); ``extra``: further parts (name → JSON-able value), e.g. a digest of
    the falsifier's drawn worlds."""
    extra = dict(extra or {})
    if mismatch is not None:
        h = hashlib.sha256()
        for k in sorted(mismatch):
            h.update(k.encode())
            h.update(np.ascontiguousarray(np.asarray(mismatch[k], np.float64)).tobytes())
        extra["mismatch draws"] = h.hexdigest()[:16]
    return _jsonable({
        source: hashlib.sha256(sweep_text.encode()).hexdigest()[:16],
        "base config": cfg.as_dict(),
        "chunk plan": {"chunk": plan.chunk, "chunks": plan.n_chunks, "pairs": plan.n_pairs,
                       "parameter_sets": plan.n_params, "scenarios": plan.n_scenarios, "devices": len(plan.devices)},
        "backend": backend,
        "dtype": dtype,
        "versions": _versions(),
        "device kind": device_kind,
        **extra,
    })


def _flat(x, prefix=""):
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: x}


def check_resume(folder, old: dict, new: dict, action: str = "--resume",
                 remedy: str = "--force to start again") -> None:
    """Raise unless the fingerprint ``new`` equals the stored one ``old``; the message
    names each part that changed and, for tables, the keys with old → new values.
    ``action``: what was refused ("--resume", or joining the folder as ``--process I/N``);
    ``remedy``: what to do instead."""
    if old is None:
        raise ErgJaxError(f"{folder}: cannot {action}: its manifest has no fingerprint (written by an older "
                          f"erg_jax), so its chunks cannot be matched to this run; {remedy}")
    changes = []
    for part in new.keys() | old.keys():
        a, b = old.get(part), new.get(part)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            fa, fb = _flat(a), _flat(b)
            keys = sorted(k for k in fa.keys() | fb.keys() if fa.get(k, "absent") != fb.get(k, "absent"))
            shown = "; ".join(f"{k} {fa.get(k, 'absent')!r} -> {fb.get(k, 'absent')!r}" for k in keys[:4])
            changes.append(f"{part} changed: {shown}" + (f" (and {len(keys) - 4} more)" if len(keys) > 4 else ""))
        else:
            changes.append(f"{part} changed: {a!r} -> {b!r}")
    if changes:
        raise ErgJaxError(f"{folder}: cannot {action}: the stored chunks were made with other inputs: "
                          + "; ".join(sorted(changes)) + f". Mixing them would mix two experiments; {remedy}")


def chunk_path(folder, i: int) -> pathlib.Path:
    return pathlib.Path(folder) / "chunks" / f"chunk-{i:05d}.npz"


def write_chunk(folder, i: int, arrays: dict) -> pathlib.Path:
    """Chunk ``i``'s arrays (``pair`` and every metric, flat over its pairs), atomically."""
    return files.write_with(chunk_path(folder, i), lambda fh: np.savez(fh, **arrays))


def read_chunk(path, rows: int) -> dict:
    """A chunk file's arrays, each checked to hold ``rows`` rows; an unreadable or
    short file is named, with what to do."""
    path = pathlib.Path(path)
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any unreadable file is a corrupted chunk
        raise ErgJaxError(f"{path}: corrupted chunk ({type(e).__name__}: {e}); delete it and --resume again") from None
    if "pair" not in data:
        raise ErgJaxError(f"{path}: corrupted chunk: no 'pair'; delete it and --resume again")
    bad = [n for n in data if data[n].shape[:1] != (rows,)]
    if bad:
        raise ErgJaxError(f"{path}: corrupted chunk: {bad[0]!r} has {data[bad[0]].shape[0]} rows, expected "
                          f"{rows}; delete it and --resume again")
    return data


def replay(folder, param_set: int, scenario: int, backend=None):
    """Re-simulate one rollout of a sweep (or of a falsifier's run:
    :func:`erg_jax.batch.falsify.replay`) alone, from its folder's manifest:
    (experiment with this rollout's parameters, world (its drawn model error applied),
    key, record, metrics as JSON). The same setting and seed give the stored metrics (tested)."""
    import dataclasses

    import jax

    from erg_jax.batch import evaluate, sweep
    from erg_jax.sim import metrics, rollout

    folder = pathlib.Path(folder)
    man = manifest(folder, RESULTS)
    if man["command"] == FALSIFY:
        from erg_jax.batch import falsify

        return falsify.replay(folder, param_set, scenario, backend)
    sw = sweep.loads(man["sweep"], man["sweep_file"])
    vals = {k: np.asarray(v) for k, v in man["parameters"].items()}
    n_params = len(next(iter(vals.values())))
    n_scen = man["plan"]["scenarios"]
    if not 0 <= param_set < n_params:
        raise ErgJaxError(f"param_set = {param_set}: must be in 0..{n_params - 1}")
    if not 0 <= scenario < n_scen:
        raise ErgJaxError(f"scenario = {scenario}: must be in 0..{n_scen - 1}")
    one = {k: v[param_set:param_set + 1] for k, v in vals.items()}
    cfg, ex, params, tracks, keys = sweep.build(sw, one, backend or man.get("backend"))
    p = jax.tree.map(lambda x: x[0], params)
    drawn = sweep.mismatch_draws(sw.mismatch, sw.human, ex.t_erg) or {}
    world = evaluate.world_of(ex, tracks, {k: jax.numpy.asarray(v) for k, v in drawn.items()},
                              evaluate.true_robot(ex) if drawn else None, scenario)
    key = jax.random.key(scenario) if keys is None else keys[scenario]
    rec = jax.jit(rollout.rollout, static_argnums=3)(p, world, key, ex.shape)
    m = metrics.to_json(metrics.summarize(rec, ex.ref_start, cfg.metrics["target_tolerance"], ex.t_erg,
                                          ex.body_mass, ex.energy_limit, cfg.metrics["moving_threshold"]))
    return dataclasses.replace(ex, params=p), world, key, rec, m
