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
with tuning problems (:mod:`erg_jax.batch.search.tune`). Every parameter set is
validated by the base config's own checks (ranges, margins ζ > δ, ...) before
anything compiles; an error names the set.

Random sets are uniform on the unit cube (numpy's PCG64 with ``seed``), Sobol
sets scrambled Sobol points (``scipy.stats.qmc.Sobol(d, scramble=True,
seed=seed)``; both :func:`erg_jax.batch.cube.points`); both are mapped onto the
ranges by :func:`erg_jax.batch.knobs.from_unit`.

Model error (``[mismatch]``, :data:`erg_jax.sim.mismatch.MISMATCH`): with
sampled people, one draw per person (the draws' stream is the people's seed;
a ``count`` that differs from ``human.count`` is an error); without them,
``count`` draws of the base scenario (required). The draws are checked against
the base config (:func:`erg_jax.sim.mismatch.check_config`) before anything
compiles, recorded in the manifest, and each rollout's values are columns
``mismatch.<name>`` of metrics.parquet.

The run writes a results folder (:mod:`erg_jax.batch.results.store`: manifest,
fingerprint, chunks) and, once every chunk is there, the tables and plots of
:mod:`erg_jax.batch.results.report`. ``resume=True`` keeps the finished chunks of an
interrupted sweep and computes only the rest, provided nothing that changes a
result has changed since (:func:`erg_jax.batch.results.store.check_resume`).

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

import numpy as np

from erg_jax.batch import cube, knobs, sections
from erg_jax.batch.results import store
from erg_jax.batch.sections import HEADER, RUN, people
from erg_jax.errors import ErgJaxError, InputError
from erg_jax.fields import Checker, Field, Section, choice, integer, section, table
from erg_jax.output import printer
from erg_jax.sim import mismatch as mismatch_lib

__all__ = ["Sweep", "load", "loads", "parameter_sets", "run", "build", "parse_process", "METHODS"]

METHODS = ("grid", "random", "sobol")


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
        sections.positive(c, f"{prefix}.count", p["count"])


PARAMETERS = Section("parameters", "the parameter sets: a grid, or random / Sobol points in ranges", [
    choice("method", "grid", METHODS, "grid: every combination of the listed values; random / sobol: count "
           "points in the ranges"),
    integer("count", None, "sets", "how many points (random and sobol)"),
    integer("seed", 0, "", "seed of the random / Sobol points", ge=0),
    table("ranges", None, "knob → { values = [...] } (grid) or { min, max, scale = 'linear'|'log' }"),
], check=_check_parameters)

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
    given: dict = dataclasses.field(default_factory=dict)  # the command line's {"overrides", "people"} (loads)

    @property
    def n_scenarios(self) -> int:
        """Scenarios per parameter set: the people, else the mismatch draws, else 1."""
        if self.human is not None:
            return self.human["count"]
        return 1 if self.mismatch is None else self.mismatch["count"]

    @property
    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]


def loads(text_: str, source: str = "<sweep>", overrides=(), people: int | None = None) -> Sweep:
    """Validate a sweep file's text (paths relative to ``source``). ``overrides``: ``--set``
    strings applied to the base config after the file's own ``overrides``; ``people``: the
    number of sampled people instead of the file's ``[human] count`` (``--people``)."""
    from erg_jax import config

    def edit(raw):
        if people is None:
            return
        if not isinstance(raw.get("human"), dict):
            Checker(source).fail("human.count", people, "--people: this sweep samples no people (no [human] table); "
                                 "add one to the sweep file")
        raw["human"]["count"] = people

    v, base, overrides_all = sections.read_header(text_, source, TOP, overrides, edit)
    par = v["parameters"]
    if par is None:
        Checker(source).fail("parameters", None, "must be a table with method, ranges (and count, seed)")
    sections.check_mismatch(v["mismatch"], {"human": v["human"]}, config.load(base, overrides_all), Checker(source))
    given = {**({"overrides": list(overrides)} if overrides else {}), **({"people": people} if people is not None else {})}
    sw = Sweep(name=v["name"], description=v["description"], source=source, text=text_, base=base,
               overrides=tuple(overrides_all), method=par["method"], count=par["count"], seed=par["seed"],
               ranges=par["ranges"], human=v["human"], chunk=v["run"]["chunk"], mismatch=v["mismatch"], given=given)
    parameter_sets(sw)  # every set is validated here, before anything compiles
    return sw


def load(path, overrides=(), people: int | None = None) -> Sweep:
    """:func:`loads` of the sweep file ``path``."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ErgJaxError(f"{path}: no such sweep file")
    return loads(path.read_text(), str(path), overrides, people)


def _values(sw: Sweep) -> dict[str, np.ndarray]:
    names = list(sw.ranges)
    if sw.method == "grid":
        grids = np.meshgrid(*[np.asarray(sw.ranges[n]["values"], np.float64) for n in names], indexing="ij")
        return {n: g.ravel() for n, g in zip(names, grids)}
    return knobs.from_unit(sw.ranges, cube.points(sw.method, sw.count, len(names), sw.seed))


def parameter_sets(sw: Sweep) -> dict[str, np.ndarray]:
    """{'erg.kappa_q': (P,) values, ...}, each set checked by the base config's validation."""
    from erg_jax import config

    vals = _values(sw)
    raw = config.raw(sw.base.read_text(), list(sw.overrides), str(sw.base))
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
    ex = config.experiment(cfg, backend)  # built once per resolved config: a resume or a replay compiles nothing again
    params = evaluate.stack_params(ex.params, {knobs.knob_field(n): v for n, v in vals.items()})
    ex, tracks, keys = config.sample_people(ex, sw.human)
    return cfg, ex, params, tracks, keys


# --------------------------------------------------------------------------- running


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
    (:func:`erg_jax.batch.results.report.summarize`), or None for a process of several whose
    folder still misses other processes' chunks."""
    import time

    from erg_jax import provenance
    from erg_jax.batch import evaluate
    from erg_jax.batch.results import report

    started = time.perf_counter()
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
    folder = store.ChunkedRun(out, store.SWEEP, resume=resume, force=force, process=process, coordinator=coordinator)
    vals = parameter_sets(sw)
    cfg, ex, params, tracks, keys = build(sw, vals, backend)
    drawn = sections.mismatch_draws(sw.mismatch, sw.human, ex.t_erg)
    n_params = len(next(iter(vals.values())))
    n_scen = sw.n_scenarios
    pl = evaluate.plan(ex, n_params, n_scen, tracks, sw.chunk)
    dtype = str(np.dtype(ex.dtype))
    device = provenance.device_info()
    fp = store.fingerprint(sw.text, cfg, pl, ex.backend, dtype, device["device_kind"], drawn,
                           extra={"command line": sw.given} if sw.given else None)
    moving_target = cfg.pose_reference is not None and cfg.pose_reference["kind"] == "plate"
    folder.start(fp, {
        "command": store.SWEEP,
        "sweep_file": sw.source,
        "sweep_digest": sw.digest,
        "sweep": sw.text,
        "base_config": cfg.source,
        "overrides": list(sw.overrides),
        "command_line": sw.given,
        "resolved_base": cfg.as_dict(),
        "parameters": {k: v.tolist() for k, v in vals.items()},
        "human": sw.human,
        "mismatch": None if drawn is None else {
            "spec": sw.mismatch, "stream": 0 if sw.human is None else sw.human["seed"],
            "values": {k: v.tolist() for k, v in drawn.items()}},
        "backend": ex.backend,
        "dtype": dtype,
        "plan": pl.record(),
        **provenance.stamp(),
    }, pl.n_chunks, pl.chunk, pl.n_pairs, quiet=quiet, after_chunk=lambda i: _after_chunk(i))
    say = printer(quiet)
    say(f"erg-jax sweep {sw.name}: {n_params} parameter sets x {n_scen} scenarios"
        + ("" if drawn is None else f" (each with its draw of {', '.join(drawn)})")
        + f" = {pl.n_pairs} rollouts "
        f"of {cfg.scenario['duration']:g} s, {pl.n_chunks} chunks of {pl.chunk} on {len(pl.devices)} device(s) "
        f"({ex.backend} plant); {len(folder.done)} chunk(s) already done"
        + ("" if process is None else f"; this is process {process[0]} of {process[1]}: chunks "
           f"{', '.join(map(str, folder.mine)) or 'none'}"))

    def on_chunk(i, res, seconds):
        if moving_target:  # a moving target has no steps: tracking_error_integral measures performance
            res = {k: v for k, v in res.items() if not k.startswith("time_to_target")}
        folder.keep(i, res, seconds)

    again = (f"erg-jax sweep {sw.source} --out {out}" + "".join(f" --set '{x}'" for x in sw.given.get("overrides", ()))
             + (f" --people {sw.given['people']}" if "people" in sw.given else "") + " --resume")
    before_chunks = time.perf_counter()
    try:
        if folder.todo:
            evaluate.evaluate(ex, params, tracks, keys, mismatch=drawn, chunk=pl.chunk, chunks=folder.todo,
                              on_chunk=on_chunk)
    except KeyboardInterrupt:
        folder.interrupted(f"`{again}`", say)
        raise
    after_chunks = time.perf_counter()
    manifest = folder.manifest
    if process is not None:  # the other processes' chunks, as far as they are on disk
        missing = folder.load_others()
        if missing:
            say(f"  process {process[0]} of {process[1]}: its {len(folder.mine)} chunk(s) are in {out}; "
                f"{len(missing)} chunk(s) of other processes are not yet: the last process to finish writes the "
                f"results (or `{again}` once they are all there)")
            return None
        manifest = {**manifest, "merged_by_process": process[0]}
    logs = sorted(out.glob("process-*-of-*.json"))
    if logs:  # the seconds each process recorded for its chunks, in the folder's manifest
        seconds = dict(manifest.get("chunk_seconds") or {})
        for f in logs:
            seconds.update(json.loads(f.read_text()).get("chunk_seconds", {}))
        manifest = {**manifest, "chunk_seconds": seconds}
        store.write_manifest(out, manifest)
    merged = folder.merged()
    summary = report.write_results(out, sw.name, vals, merged, n_scen, None if sw.human is None else sw.human["seed"],
                                   mismatch=drawn)
    # this call's wall-clock seconds by phase (a resumed run's own): building the experiment, drawing the
    # people and planning; the chunks (compiles included); the table, the statistics and the plots
    phases = {"setup": before_chunks - started, "chunks": after_chunks - before_chunks,
              "results": time.perf_counter() - after_chunks}
    folder.finish({**manifest, "phase_seconds": phases})
    say(f"  wrote {out}/ (manifest.json, metrics.parquet, summary.json, plots); "
        + ", ".join(f"{k} {v:.1f} s" for k, v in phases.items()))
    return summary


def _after_chunk(i: int) -> None:
    """Hook called after each chunk is on disk (tests interrupt a sweep here)."""
