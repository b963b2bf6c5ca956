"""The results store of a sweep: its manifest, fingerprint and chunk files, and the one
runner that writes such folders chunk by chunk (:class:`ChunkedRun`).

A falsifier's folder (``erg-jax falsify``, :mod:`erg_jax.batch.adversary.falsify`) is laid out the
same way (one parameter set, the config's own, against its drawn worlds), so the
readers of results (:data:`RESULTS`: reports, recordings, :func:`erg_jax.batch.replay.replay`) take both.

A sweep folder holds ``manifest.json`` (the sweep, the resolved base config,
the plan, versions, device, chunk timings and the :func:`fingerprint`) and
``chunks/chunk-NNNNN.npz``, each written atomically (:mod:`erg_jax.files`)
as its chunk finishes, so an interrupted sweep leaves only whole chunks.

One rule for every command that writes a results folder (:func:`check_folder`): a folder
holding a complete run is refused unless ``--force`` (compute it again); one holding an
interrupted run is refused unless ``--resume`` (continue it) or ``--force`` (start again);
``--resume`` where there is nothing to resume, or with ``--force``, is refused. A run is
complete once its results are written (the manifest's ``complete``, :meth:`ChunkedRun.finish`).

Resuming is allowed only where every input that changes a result is the
same as when the chunks were written (:func:`check_resume`): otherwise old and
new chunks would be mixed in one table. A refusal names each key that changed
with its stored and its new value.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import shutil

import numpy as np

from erg_jax import files
from erg_jax.output import printer
from erg_jax.batch.results.progress import Progress
from erg_jax.errors import ErgJaxError, InputError

__all__ = ["MANIFEST", "manifest", "write_manifest", "fingerprint", "check_resume", "changed_keys", "check_folder",
           "folder_state",
           "chunk_path", "write_chunk", "read_chunk", "ChunkedRun", "SWEEP", "FALSIFY", "ESTIMATE", "RESULTS",
           "COMPLETE", "INTERRUPTED", "FOREIGN"]

MANIFEST = "manifest.json"
SWEEP = "erg-jax sweep"
FALSIFY = "erg-jax falsify"
ESTIMATE = "erg-jax estimate"
#: The commands whose folders hold a sweep's tables (metrics.parquet, summary.json, chunks)
RESULTS = (SWEEP, FALSIFY)
_VERSIONED = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "erg_jax")
#: what a results folder holds (:func:`folder_state`; None: nothing)
COMPLETE, INTERRUPTED, FOREIGN = "complete", "interrupted", "foreign"


def check_folder(out, state: str | None, *, resume: bool = False, force: bool = False, detail: str = "") -> None:
    """The one rule of results folders (module docstring), for a folder ``out`` whose
    ``state`` is None (absent or empty), :data:`COMPLETE`, :data:`INTERRUPTED` or
    :data:`FOREIGN` (files of something else); ``detail`` says what it holds. Raises
    :class:`~erg_jax.errors.ErgJaxError` naming the folder, what it holds and the option to
    pass; returns where the run may go on (resume: continue; force: start again)."""
    if resume and force:
        raise InputError("--resume", True, "not with --force: --resume continues an interrupted run, --force starts "
                         "again; give one of them")
    what = f" ({detail})" if detail else ""
    if state is None:
        if resume:
            raise ErgJaxError(f"{out}: cannot --resume: no interrupted run there; run without --resume to start it")
        return
    if state == COMPLETE:
        if force:
            return
        if resume:
            raise ErgJaxError(f"{out}: cannot --resume: the run there is complete{what}, nothing is left to compute; "
                              f"pass --force to compute it again")
        raise ErgJaxError(f"{out}: results folder exists and holds a complete run{what}; pass --force to compute it "
                          f"again, or give another --out")
    if state == INTERRUPTED:
        if resume or force:
            return
        raise ErgJaxError(f"{out}: results folder exists and holds an interrupted run{what}; pass --resume to "
                          f"continue it or --force to start again")
    if not force:
        raise ErgJaxError(f"{out}: exists and is not a results folder of this command{what}; pass --force to "
                          f"replace it, or give another --out")


def folder_state(out, command: str) -> tuple[str | None, str]:
    """(state, detail) of a chunked results folder of ``command`` for :func:`check_folder`:
    complete once its manifest says so (a folder written before that mark: once its
    summary.json is there), interrupted otherwise (detail: its chunks on disk)."""
    out = pathlib.Path(out)
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return None, ""
    path = out / MANIFEST
    if not path.is_file():
        return FOREIGN, f"no {MANIFEST}"
    man = json.loads(path.read_text())
    if man.get("command") != command:
        return FOREIGN, f"a results folder of {man.get('command')!r}"
    chunks = len(list((out / "chunks").glob("chunk-*.npz")))
    total = (man.get("plan") or {}).get("chunks")
    detail = f"{chunks} of {total} chunks on disk" if total is not None else f"{chunks} chunk(s) on disk"
    if man.get("complete", (out / "summary.json").is_file() and "complete" not in man):
        return COMPLETE, detail
    return INTERRUPTED, detail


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


def _versions() -> dict:
    from erg_jax import provenance

    v = provenance.versions(_VERSIONED)
    return {k: v[k] for k in _VERSIONED}


def fingerprint(sweep_text: str | dict, cfg, plan, backend: str, dtype: str, device_kind: str,
                mismatch: dict | None = None, *, source: str = "sweep file", extra: dict | None = None) -> dict:
    """Every input that changes a stored result: the sweep file's values (its TOML text
    parsed, so a refused resume names the key that changed; or a dict of the run's own
    spec), the resolved base config (its file and overrides applied), the chunk plan, plant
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
    values = files.parse_toml(sweep_text, source) if isinstance(sweep_text, str) else sweep_text
    return files.jsonable({
        source: values,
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


def changed_keys(old: dict, new: dict) -> list[tuple[str, object, object]]:
    """(dotted key, old value, new value) of every leaf that differs between two nested
    tables, sorted by key ("absent" where a table lacks it)."""
    fa, fb = _flat(old), _flat(new)
    return [(k, fa.get(k, "absent"), fb.get(k, "absent")) for k in sorted(fa.keys() | fb.keys())
            if fa.get(k, "absent") != fb.get(k, "absent")]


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
            keys = changed_keys(a, b)
            shown = "; ".join(f"{k} {x!r} -> {y!r}" for k, x, y in keys[:4])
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


class ChunkedRun:
    """A results folder written chunk by chunk, that an interrupted run resumes: the one
    runner of ``erg-jax sweep``, ``falsify`` and ``estimate``.

    1. ``ChunkedRun(out, command, resume=, force=, process=)``: applies the rule of
       :func:`check_folder` (a process of several shares the folder with the others, so it
       joins one that exists); reads the stored manifest where there is one to resume or
       join (:attr:`old`, of ``command`` or a named error).
    2. :meth:`start` with the run's fingerprint (:func:`fingerprint`) and manifest: checks
       the fingerprint against the stored one before any chunk is touched
       (:func:`check_resume`), or clears the folder (``force``); loads the finished chunks;
       writes the manifest (a process of several never rewrites another's).
    3. :meth:`keep` each chunk as it finishes (written atomically; its seconds in the manifest,
       or in ``process-<i>-of-<n>.json``); :meth:`merged` concatenates them, in order.
    4. :meth:`finish` once the results are written: the manifest marks the run complete.
    """

    def __init__(self, out, command: str, *, resume: bool = False, force: bool = False,
                 process: tuple[int, int] | None = None, coordinator: str | None = None):
        out = pathlib.Path(out)
        if process is None:
            state, detail = folder_state(out, command)
            if state == FOREIGN and resume:
                manifest(out, command)  # another command's folder, or files without a manifest: named
            check_folder(out, state, resume=resume, force=force, detail=detail)
        self.out, self.command, self.force, self.process, self.coordinator = out, command, force, process, coordinator
        self.old = None
        if (resume or process) and (out / MANIFEST).exists():
            self.old = manifest(out, command)  # a folder of this command, or a named error
        elif out.exists() and any(out.iterdir()) and (resume or process):
            manifest(out, command)  # files but no manifest: named, not written into
        self.done: dict[int, dict] = {}

    def start(self, fp: dict, man: dict, n_chunks: int, rows: int, total: int, *, quiet: bool = False,
              after_chunk=None, sizes: list[int] | None = None) -> None:
        """Check or clear the folder, load the finished chunks and write the manifest ``man``
        (with ``fingerprint``, ``chunk_seconds`` and ``resumed_with`` added): chunk i holds
        rows i·rows .. min(total, (i + 1)·rows) − 1, or, with ``sizes`` (one row count per
        chunk, chunks of different kinds), sizes[i] rows after those of the chunks before it.
        ``after_chunk(i)`` is called after each :meth:`keep` (tests interrupt a run there)."""
        out, old, process = self.out, self.old, self.process
        if old is not None:
            if process is None:
                check_resume(out, old.get("fingerprint"), fp)
            else:  # --force is refused with --process: another folder is the way out
                check_resume(out, old.get("fingerprint"), fp, f"join it as --process {process[0]}/{process[1]}",
                             "give this run another --out (every process of a folder runs the same experiment)")
        elif out.exists() and self.force:
            shutil.rmtree(out)
        self.n_chunks, self.rows, self.total = int(n_chunks), int(rows), int(total)
        self.sizes = None if sizes is None else [int(k) for k in sizes]
        if self.sizes is not None and (len(self.sizes) != self.n_chunks or sum(self.sizes) != self.total):
            raise ErgJaxError(f"{out}: {len(self.sizes)} chunk sizes summing to {sum(self.sizes)} for {self.n_chunks} "
                              f"chunks of {self.total} rows")
        for i in range(self.n_chunks):
            path = chunk_path(out, i)
            if path.exists():
                self.done[i] = read_chunk(path, self.rows_of(i))
        new = {**man, "complete": False, "fingerprint": fp, "chunk_seconds": {} if old is None else old.get("chunk_seconds", {}),
               "resumed_with": sorted(self.done)}
        if process is not None and old is not None:
            self.manifest = old  # another process wrote it: never rewritten by a process of several
        else:
            self.manifest = new
            if process is not None:
                self.manifest["processes"] = process[1]
            write_manifest(out, self.manifest)
        self.mine = [i for i in range(self.n_chunks) if process is None or i % process[1] == process[0]]
        self._proc_path = None if process is None else out / f"process-{process[0]}-of-{process[1]}.json"
        if self._proc_path is not None:
            from erg_jax import provenance

            self._proc_log = {"process": process[0], "processes": process[1], "coordinator": self.coordinator,
                              "device": provenance.device_info(), "date": provenance.now_utc(), "chunks": self.mine,
                              "chunk_seconds": {}}
            files.write_json(self._proc_path, self._proc_log, default=str)
        self._bar = None if quiet else Progress(len(self.mine), len([i for i in self.mine if i in self.done]))
        self._after = after_chunk

    def rows_of(self, i: int) -> int:
        """Rows of chunk ``i`` (the last may be short)."""
        if self.sizes is not None:
            return self.sizes[i]
        return min(self.rows, self.total - i * self.rows)

    def first_row(self, i: int) -> int:
        """The row index of chunk ``i``'s first row."""
        return sum(self.sizes[:i]) if self.sizes is not None else i * self.rows

    @property
    def todo(self) -> list[int]:
        """This process's chunks not yet on disk, in order."""
        return [i for i in self.mine if i not in self.done]

    def keep(self, i: int, data: dict, seconds: float) -> None:
        """Chunk ``i``'s arrays (each with :meth:`rows_of` rows; ``pair`` added: their row
        indices), written atomically, and its seconds recorded."""
        start = self.first_row(i)
        data = {"pair": np.arange(start, start + self.rows_of(i)), **data}
        write_chunk(self.out, i, data)
        self.done[i] = data
        if self._proc_path is None:
            self.manifest["chunk_seconds"][str(i)] = seconds
            write_manifest(self.out, self.manifest)
        else:
            self._proc_log["chunk_seconds"][str(i)] = seconds
            files.write_json(self._proc_path, self._proc_log, default=str)
        if self._bar is not None:
            self._bar.step(seconds)
        if self._after is not None:
            self._after(i)

    def load_others(self) -> list[int]:
        """Read the other processes' chunks as far as they are on disk; the chunk numbers
        still missing."""
        for i in range(self.n_chunks):
            if i not in self.done and chunk_path(self.out, i).exists():
                self.done[i] = read_chunk(chunk_path(self.out, i), self.rows_of(i))
        return [i for i in range(self.n_chunks) if i not in self.done]

    def merged(self) -> dict:
        """Every chunk's arrays concatenated in chunk order (all chunks must be there)."""
        return {k: np.concatenate([self.done[i][k] for i in range(self.n_chunks)]) for k in self.done[0]}

    def finish(self, man: dict | None = None) -> None:
        """Mark the run complete once its results are written: ``man`` (default: the
        manifest as started) is written with ``complete = true``."""
        self.manifest = self.manifest if man is None else man
        self.manifest["complete"] = True
        write_manifest(self.out, self.manifest)

    def interrupted(self, hint: str, say=None) -> None:
        """Say what an interrupt kept and how to go on (``hint``: the command to resume)."""
        say = say or printer()
        say(f"\ninterrupted: {len(self.done)} of {self.n_chunks} chunks are kept in {self.out}; {hint} completes it")
