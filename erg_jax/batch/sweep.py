"""Sweeps: parameter sets x sampled people from a TOML file, evaluated in chunks
that survive interruption.

A sweep file (see ``sweeps/README.md``)::

    name = "exp1-kappa"
    base = "../configs/exp1.toml"          # relative to the sweep file
    overrides = ["scenario.duration=4.0"]  # optional, like --set
    [parameters]
    method = "sobol"                       # "grid", "random" or "sobol"
    count = 64                             # random and sobol
    seed = 0
    [parameters.ranges]
    "erg.kappa_q" = { min = 10.0, max = 400.0, scale = "log" }   # random/sobol
    "erg.zeta_s" = { values = [0.2, 0.3, 0.4] }                    # grid
    [human]                                # optional: sampled people
    count = 16
    seed = 1
    weights = { reach = 0.5, intrusion = 0.2, lean = 0.15, idle = 0.15 }
    [mismatch]                             # optional: model error drawn per scenario
    preset = "realistic"                   # erg_jax.sim.mismatch.REALISTIC's ranges
    payload_mass = { min = 2.0, max = 3.5 }  # explicit keys override the preset
    [run]
    chunk = 256                            # rollouts per call (lowered to fit memory)

Every key is a row of the tables below (:mod:`erg_jax.fields`); the header
(name, description, base, overrides) and the sampled-people table are shared
with tuning problems (:mod:`erg_jax.batch.tune`). Every parameter set is
validated by the base config's own checks (ranges, margins ζ > δ, ...) before
anything compiles; an error names the set.

Random sets are uniform on the unit cube (numpy's PCG64 with ``seed``), Sobol
sets scrambled Sobol points (``scipy.stats.qmc.Sobol(d, scramble=True,
seed=seed)``); both are mapped onto the ranges by :func:`erg_jax.batch.knobs.from_unit`.

Model error (``[mismatch]``, :data:`erg_jax.sim.mismatch.MISMATCH`): with
sampled people, one draw per person (the draws' stream is the people's seed;
a ``count`` that differs from ``human.count`` is an error); without them,
``count`` draws of the base scenario (required). The draws are checked against
the base config (:func:`erg_jax.sim.mismatch.check_config`) before anything
compiles, recorded in the manifest, and each rollout's values are columns
``mismatch.<name>`` of metrics.parquet.

The run writes a results folder (:mod:`erg_jax.batch.store`: manifest,
fingerprint, chunks) and, once every chunk is there, the tables and plots of
:mod:`erg_jax.batch.report`. ``resume=True`` keeps the finished chunks of an
interrupted sweep and computes only the rest, provided nothing that changes a
result has changed since (:func:`erg_jax.batch.store.check_resume`).

Several processes, one folder (``process=(i, n)``, ``erg-jax sweep --process i/n``): process
i computes the chunks c with c mod n = i of the same plan into the same folder, e.g. one
process per GPU of a host (``CUDA_VISIBLE_DEVICES=i``) or per host of a cluster (a shared
file system). The first to start writes ``manifest.json``; the others check its fingerprint
as a resume does (the plan must agree: the same chunk size, device count and kind) and never
rewrite it. Each records its chunks and their seconds in ``process-<i>-of-<n>.json``. The merge
is the last step of any run that finds every chunk on disk: the process that finishes last
writes the tables and plots (``--resume`` on the folder does the same later). A chunk's
results do not depend on which process or device computed it, so the merged folder equals a
single process's run (tested bit for bit in float64). With ``coordinator="host:port"`` the
processes first join one JAX job (``jax.distributed.initialize``), as on a cluster; nothing
here needs collectives, so that is optional.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pathlib
import shutil
import sys
import time
import tomllib

import numpy as np

from erg_jax import files
from erg_jax.batch import knobs, store
from erg_jax.errors import ErgJaxError, InputError
from erg_jax.fields import Checker, Field, Section, choice, integer, number, section, strings, table, text
from erg_jax.sim import mismatch as mismatch_lib

__all__ = ["Sweep", "load", "loads", "parameter_sets", "run", "build", "unit_points", "read_header", "people",
           "HEADER", "PEOPLE", "FAMILY_NAMES", "check_mismatch", "mismatch_draws"]

METHODS = ("grid", "random", "sobol")
FAMILY_NAMES = ("reach", "intrusion", "lean", "idle")
DEFAULT_WEIGHTS = {"reach": 0.5, "intrusion": 0.2, "lean": 0.15, "idle": 0.15}


def _positive(c: Checker, key: str, v) -> None:
    if v is None or isinstance(v, bool) or not isinstance(v, int) or v < 1:
        c.fail(key, v, "must be a positive integer")


#: name, description, base, overrides: the header of a sweep file and of a tuning problem
HEADER = [
    text("name", None, "names the results folder (results/sweeps/<name>, results/tune/<name>)"),
    text("description", "", "one line: the question the file asks"),
    text("base", None, "the base scenario config, relative to this file"),
    strings("overrides", [], "'section.key=value' overrides of the base config, as for --set"),
]

WEIGHTS = Section("weights", "relative weights of the motion families (absent: 0.5, 0.2, 0.15, 0.15)", [
    number(f, 0.0, "1", f"weight of {f} motions", ge=0.0) for f in FAMILY_NAMES])


def _check_people(p: dict, c: Checker, prefix: str) -> None:
    _positive(c, f"{prefix}.count", p["count"])
    w = DEFAULT_WEIGHTS if p["weights"] is None else p["weights"]
    if sum(w.values()) <= 0:
        c.fail(f"{prefix}.weights", w, "at least one weight must be > 0")
    p["weights"] = [float(w[k]) for k in FAMILY_NAMES]  # (4,), erg_jax.sim.human's family order


#: sampled people: {count, seed, weights} → {count, seed, weights (4,)} (config.sample_people)
PEOPLE = Section("people", "people sampled from the motion families of erg_jax.sim.human", [
    integer("count", None, "people", "how many (one rollout each per parameter set)"),
    integer("seed", 0, "", "seed of the sampled motions", ge=0),
    section(WEIGHTS),
], check=_check_people)


def people(name: str, doc: str) -> Field:
    """A top-level sampled-people table called ``name`` (absent: None)."""
    return Field(name, None, "section", "", doc, sub=PEOPLE)


def _check_parameters(p: dict, c: Checker, prefix: str) -> None:
    method, ranges = p["method"], p["ranges"]
    if not ranges:
        c.fail(f"{prefix}.ranges", ranges, "must name at least one parameter")
    checked = {}
    for name, spec in ranges.items():
        key = f"{prefix}.ranges.{name!r}"
        knobs.check_parameter(c, key, name)
        if not isinstance(spec, dict):
            c.fail(key, spec, "must be a table {min, max, scale} or {values}")
        if method == "grid":
            vals = spec.get("values")
            if set(spec) != {"values"} or not isinstance(vals, list) or not vals:
                c.fail(key, spec, "grid sweeps need { values = [numbers, ...] } (non-empty)")
            for v in vals:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    c.fail(key, spec, f"values must be finite numbers, got {v!r}")
            checked[name] = {"values": [float(v) for v in vals]}
        else:
            checked[name] = knobs.check_range(c, key, spec, f"{method} sweeps")
    p["ranges"] = checked
    if method == "grid":
        p["count"] = int(np.prod([len(s["values"]) for s in checked.values()]))
    else:
        _positive(c, f"{prefix}.count", p["count"])


PARAMETERS = Section("parameters", "the parameter sets: a grid, or random / Sobol points in ranges", [
    choice("method", "grid", METHODS, "grid: every combination of the listed values; random / sobol: count "
           "points in the ranges"),
    integer("count", None, "sets", "how many points (random and sobol)"),
    integer("seed", 0, "", "seed of the random / Sobol points", ge=0),
    table("ranges", None, "knob → { values = [...] } (grid) or { min, max, scale = 'linear'|'log' }"),
], check=_check_parameters)

RUN = Section("run", "how the rollouts are cut", [
    integer("chunk", None, "rollouts", "rollouts per compiled call (lowered to fit the memory budget)"),
], check=lambda r, c, prefix: r["chunk"] is None or _positive(c, f"{prefix}.chunk", r["chunk"]))

TOP = Section("", "a sweep file", HEADER + [
    Field("parameters", None, "section", "", PARAMETERS.doc, sub=PARAMETERS),
    people("human", "sampled people (absent: the base config's own scenario, one rollout per set)"),
    section(mismatch_lib.MISMATCH, "model error drawn per scenario (absent: the base config's plant and sensing)"),
    section(RUN, required=True),
])


@dataclasses.dataclass(frozen=True)
class Sweep:
    name: str
    description: str
    source: str
    text: str
    base: pathlib.Path
    overrides: tuple[str, ...]
    method: str
    count: int
    seed: int
    ranges: dict
    human: dict | None
    chunk: int | None
    mismatch: dict | None = None  # checked [mismatch] spec (mismatch.MISMATCH), or None

    @property
    def n_scenarios(self) -> int:
        """Scenarios per parameter set: the people, else the mismatch draws, else 1."""
        if self.human is not None:
            return self.human["count"]
        return 1 if self.mismatch is None else self.mismatch["count"]

    @property
    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]


def read_header(text_: str, source: str, top: Section) -> tuple[dict, pathlib.Path, list]:
    """Parse and validate a sweep or tuning-problem file against ``top``: (validated
    table, base config path, overrides); the base config must be valid on its own."""
    from erg_jax import config

    try:
        raw = tomllib.loads(text_)
    except tomllib.TOMLDecodeError as e:
        raise ErgJaxError(f"{source}: not valid TOML: {e}") from None
    c = Checker(source)
    v = top.validate(raw, c)
    for k in ("name", "base"):
        if not v[k]:
            c.fail(k, v[k], "must be a non-empty string")
    base = pathlib.Path(v["base"])
    if not base.is_absolute():
        base = pathlib.Path(source).parent / base
    if not base.is_file():
        c.fail("base", v["base"], f"must name an existing config file (looked for {base})")
    config.load(base, v["overrides"])
    return v, base, v["overrides"]


def check_mismatch(spec: dict | None, people: dict[str, dict | None], cfg, c: Checker) -> None:
    """Cross-check a ``[mismatch]`` spec before compiling: against the base config
    (:func:`erg_jax.sim.mismatch.check_config`), and its ``count`` against each
    sampled-people table it is drawn for (``people``: table name → spec or None):
    with people there is one draw per person, so a given count must equal theirs;
    without people the count is required."""
    if spec is None:
        return
    mismatch_lib.check_config(spec, cfg, c)
    for name, p in people.items():
        if p is None and spec["count"] is None:
            c.fail("mismatch.count", None, f"required without [{name}] (sampled people): how many draws of the base "
                   f"scenario; with people there is one draw per person")
        if p is not None and spec["count"] is not None and spec["count"] != p["count"]:
            c.fail("mismatch.count", spec["count"], f"must equal {name}.count = {p['count']} (one draw per person) "
                   f"or be left out")


def mismatch_draws(spec: dict | None, people: dict | None, t_erg: float) -> dict | None:
    """``{name: (S,) values}`` of a checked spec: one draw per person of ``people``
    (stream: their seed), else ``spec["count"]`` draws (stream 0); None without a spec."""
    if spec is None:
        return None
    if people is None:
        return mismatch_lib.draw(spec, spec["count"], 0, t_erg)
    return mismatch_lib.draw(spec, people["count"], people["seed"], t_erg)


def loads(text_: str, source: str = "<sweep>") -> Sweep:
    """Validate a sweep file's text (paths relative to ``source``)."""
    from erg_jax import config

    v, base, overrides = read_header(text_, source, TOP)
    par = v["parameters"]
    if par is None:
        Checker(source).fail("parameters", None, "must be a table with method, ranges (and count, seed)")
    check_mismatch(v["mismatch"], {"human": v["human"]}, config.load(base, overrides), Checker(source))
    sw = Sweep(name=v["name"], description=v["description"], source=source, text=text_, base=base,
               overrides=tuple(overrides), method=par["method"], count=par["count"], seed=par["seed"],
               ranges=par["ranges"], human=v["human"], chunk=v["run"]["chunk"], mismatch=v["mismatch"])
    parameter_sets(sw)  # every set is validated here, before anything compiles
    return sw


def load(path) -> Sweep:
    path = pathlib.Path(path)
    if not path.is_file():
        raise ErgJaxError(f"{path}: no such sweep file")
    return loads(path.read_text(), str(path))


def unit_points(method: str, count: int, dim: int, seed: int) -> np.ndarray:
    """(count, dim) points in the unit cube: numpy PCG64 uniforms or scrambled Sobol points."""
    if method == "random":
        return np.random.default_rng(seed).random((count, dim))
    from scipy.stats import qmc

    return qmc.Sobol(dim, scramble=True, seed=seed).random(count)


def _values(sw: Sweep) -> dict[str, np.ndarray]:
    names = list(sw.ranges)
    if sw.method == "grid":
        grids = np.meshgrid(*[np.asarray(sw.ranges[n]["values"], np.float64) for n in names], indexing="ij")
        return {n: g.ravel() for n, g in zip(names, grids)}
    return knobs.from_unit(sw.ranges, unit_points(sw.method, sw.count, len(names), sw.seed))


def parameter_sets(sw: Sweep) -> dict[str, np.ndarray]:
    """{'erg.kappa_q': (P,) values, ...}, each set checked by the base config's validation."""
    from erg_jax import config

    vals = _values(sw)
    raw = config.apply_overrides(tomllib.loads(sw.base.read_text()), list(sw.overrides), str(sw.base))
    for i, why in enumerate(knobs.disallowed(raw, vals, str(sw.base))):
        if why is not None:
            setting = ", ".join(f"{k}={vals[k][i]:.6g}" for k in vals)
            raise ErgJaxError(f"{sw.source}: parameter set {i} ({setting}) is not allowed: {why}")
    return vals


def build(sw: Sweep, vals: dict, backend=None):
    """(config, experiment, params batch, people tracks or None, keys or None) of a sweep."""
    from erg_jax import config
    from erg_jax.batch import evaluate

    cfg = config.load(sw.base, list(sw.overrides))
    ex = config.build(cfg, backend=backend)
    params = evaluate.stack_params(ex.params, {knobs.knob_field(n): v for n, v in vals.items()})
    ex, tracks, keys = config.sample_people(ex, sw.human)
    return cfg, ex, params, tracks, keys


# --------------------------------------------------------------------------- running


class _Progress:
    def __init__(self, total: int, done: int, stream=sys.stderr):
        self.total, self.done, self.stream, self.t0, self.times = total, done, stream, time.perf_counter(), []

    def step(self, seconds: float):
        self.done += 1
        self.times.append(seconds)
        per = float(np.median(self.times[1:] if len(self.times) > 1 else self.times))
        left = (self.total - self.done) * per
        bar = "#" * int(30 * self.done / self.total)
        print(f"\r  [{bar:<30}] chunk {self.done}/{self.total}  {per:.2f} s/chunk  ETA {left:6.0f} s",
              end="" if self.done < self.total else "\n", file=self.stream, flush=True)


def parse_process(text: str) -> tuple[int, int]:
    """``"i/n"`` → (i, n) with 0 ≤ i < n; a named error otherwise."""
    try:
        i, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise InputError("--process", text, "must be I/N: this process's index I of N processes, e.g. 0/4") from None
    if not (n >= 1 and 0 <= i < n):
        raise InputError("--process", text, "must be I/N with N >= 1 and 0 <= I < N")
    return i, n


def run(sw: Sweep, out: pathlib.Path, *, resume: bool = False, force: bool = False, quiet: bool = False,
        backend: str | None = None, process: tuple[int, int] | None = None,
        coordinator: str | None = None) -> list[dict] | None:
    """Evaluate the sweep into ``out`` (see the module docstring). Returns the summary
    (:func:`erg_jax.batch.report.summarize`), or None for a process of several whose
    folder still misses other processes' chunks."""
    from erg_jax import provenance
    from erg_jax.batch import evaluate, report

    out = pathlib.Path(out)
    if process is not None:
        process = parse_process(f"{process[0]}/{process[1]}")
        if force:
            raise InputError("--force", True, "not with --process: one process would delete the others' chunks")
    elif coordinator is not None:
        raise InputError("--coordinator", coordinator, "needs --process I/N")
    if coordinator is not None:
        import jax

        jax.distributed.initialize(coordinator_address=coordinator, num_processes=process[1], process_id=process[0])
    if out.exists() and not (resume or force or process):
        raise ErgJaxError(f"{out}: results folder exists; pass --resume to complete it or --force to replace it")
    old = None
    if (resume or process) and (out / store.MANIFEST).exists():
        old = store.manifest(out)  # a sweep's folder, or a named error
    elif process and out.exists() and any(out.iterdir()):
        store.manifest(out)  # a folder with files but no manifest: named, not written into
    vals = parameter_sets(sw)
    cfg, ex, params, tracks, keys = build(sw, vals, backend)
    drawn = mismatch_draws(sw.mismatch, sw.human, ex.t_erg)
    n_params = len(next(iter(vals.values())))
    n_scen = sw.n_scenarios
    pl = evaluate.plan(ex, n_params, n_scen, tracks, sw.chunk)
    dtype = str(np.dtype(ex.dtype))
    device = provenance.device_info()
    fp = store.fingerprint(sw.text, cfg, pl, ex.backend, dtype, device["device_kind"], drawn)
    if old is not None:
        if process is None:
            store.check_resume(out, old.get("fingerprint"), fp)  # before any chunk is touched
        else:  # --force is refused with --process: another folder is the way out
            store.check_resume(out, old.get("fingerprint"), fp, f"join it as --process {process[0]}/{process[1]}",
                               "give this run another --out (every process of a folder runs the same sweep)")
    elif out.exists() and force:
        shutil.rmtree(out)
    moving_target = cfg.pose_reference is not None and cfg.pose_reference["kind"] == "plate"
    done = {}
    for i in range(pl.n_chunks):
        path = store.chunk_path(out, i)
        if path.exists():
            done[i] = store.read_chunk(path, min(pl.chunk, pl.n_pairs - i * pl.chunk))
    if process is not None and old is not None:
        manifest = old  # another process wrote it: never rewritten by a process of several
    manifest_new = {
        "command": store.SWEEP,
        "sweep_file": sw.source,
        "sweep_digest": sw.digest,
        "sweep": sw.text,
        "base_config": cfg.source,
        "overrides": list(sw.overrides),
        "resolved_base": cfg.as_dict(),
        "parameters": {k: v.tolist() for k, v in vals.items()},
        "human": sw.human,
        "mismatch": None if drawn is None else {
            "spec": sw.mismatch, "stream": 0 if sw.human is None else sw.human["seed"],
            "values": {k: v.tolist() for k, v in drawn.items()}},
        "backend": ex.backend,
        "dtype": dtype,
        "plan": {"pairs": pl.n_pairs, "parameter_sets": n_params, "scenarios": n_scen, "chunk": pl.chunk,
                 "chunks": pl.n_chunks, "devices": [str(d) for d in pl.devices],
                 "record_bytes_per_rollout": pl.bytes_per_rollout, "memory_budget_bytes": pl.budget,
                 "measured_bytes_per_pair": pl.measured_bytes_per_pair, "chunk_rule": pl.rule},
        "fingerprint": fp,
        "versions": provenance.versions(),
        "git": provenance.git_commit(),
        "device": device,
        "date": provenance.now_utc(),
        "chunk_seconds": {} if old is None else old.get("chunk_seconds", {}),
        "resumed_with": sorted(done),
    }
    if process is None or old is None:
        manifest = manifest_new
        if process is not None:
            manifest["processes"] = process[1]
        store.write_manifest(out, manifest)
    mine = [i for i in range(pl.n_chunks) if process is None or i % process[1] == process[0]]
    proc_log = None if process is None else {
        "process": process[0], "processes": process[1], "coordinator": coordinator, "device": device,
        "date": provenance.now_utc(), "chunks": mine, "chunk_seconds": {}}
    proc_path = None if process is None else out / f"process-{process[0]}-of-{process[1]}.json"
    if proc_path is not None:
        files.write_json(proc_path, proc_log)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, file=sys.stderr))  # noqa: E731
    say(f"erg-jax sweep {sw.name}: {n_params} parameter sets x {n_scen} scenarios"
        + ("" if drawn is None else f" (each with its draw of {', '.join(drawn)})")
        + f" = {pl.n_pairs} rollouts "
        f"of {cfg.scenario['duration']:g} s, {pl.n_chunks} chunks of {pl.chunk} on {len(pl.devices)} device(s) "
        f"({ex.backend} plant); {len(done)} chunk(s) already done"
        + ("" if process is None else f"; this is process {process[0]} of {process[1]}: chunks "
           f"{', '.join(map(str, mine)) or 'none'}"))
    bar = _Progress(len(mine), len([i for i in mine if i in done]))

    def on_chunk(i, res, seconds):
        start = i * pl.chunk
        if moving_target:  # a moving target has no steps: tracking_error_integral measures performance
            res = {k: v for k, v in res.items() if k != "time_to_target"}
        rows = next(iter(res.values())).shape[0]
        data = {"pair": np.arange(start, start + rows), **res}
        store.write_chunk(out, i, data)
        done[i] = data
        if proc_log is None:
            manifest["chunk_seconds"][str(i)] = seconds
            store.write_manifest(out, manifest)
        else:
            proc_log["chunk_seconds"][str(i)] = seconds
            files.write_json(proc_path, proc_log)
        if not quiet:
            bar.step(seconds)
        _after_chunk(i)

    todo = [i for i in mine if i not in done]
    try:
        if todo:
            evaluate.evaluate(ex, params, tracks, keys, mismatch=drawn, chunk=pl.chunk, chunks=todo,
                              on_chunk=on_chunk)
    except KeyboardInterrupt:
        say(f"\ninterrupted: {len(done)} of {pl.n_chunks} chunks are kept in {out}; "
            f"`erg-jax sweep {sw.source} --out {out} --resume` completes it")
        raise
    if process is not None:  # the other processes' chunks, as far as they are on disk
        for i in range(pl.n_chunks):
            if i not in done and store.chunk_path(out, i).exists():
                done[i] = store.read_chunk(store.chunk_path(out, i), min(pl.chunk, pl.n_pairs - i * pl.chunk))
        missing = [i for i in range(pl.n_chunks) if i not in done]
        if missing:
            say(f"  process {process[0]} of {process[1]}: its {len(mine)} chunk(s) are in {out}; "
                f"{len(missing)} chunk(s) of other processes are not yet: the last process to finish writes the "
                f"results (or `erg-jax sweep {sw.source} --out {out} --resume` once they are all there)")
            return None
        manifest = {**manifest, "merged_by_process": process[0]}
    logs = sorted(out.glob("process-*-of-*.json"))
    if logs:  # the seconds each process recorded for its chunks, in the folder's manifest
        seconds = dict(manifest.get("chunk_seconds") or {})
        for f in logs:
            seconds.update(json.loads(f.read_text()).get("chunk_seconds", {}))
        manifest = {**manifest, "chunk_seconds": seconds}
        store.write_manifest(out, manifest)
    merged = {k: np.concatenate([done[i][k] for i in range(pl.n_chunks)]) for k in done[0]}
    summary = report.write_results(out, sw.name, vals, merged, n_scen, None if sw.human is None else sw.human["seed"],
                                   mismatch=drawn)
    say(f"  wrote {out}/ (manifest.json, metrics.parquet, summary.json, plots)")
    return summary


def _after_chunk(i: int) -> None:
    """Hook called after each chunk is on disk (tests interrupt a sweep here)."""
