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
    [run]
    chunk = 256                            # rollouts per call (lowered to fit memory)

Every parameter set is validated by the base config's own checks (ranges,
margins ζ > δ, ...) before anything compiles; an error names the set.

Results folder: ``manifest.json`` (sweep, resolved base config, seeds,
versions, commit, device, plan, chunk timings), ``chunks/chunk-NNNNN.npz``
(written atomically as each chunk finishes), and, once all are there,
``metrics.parquet`` (one row per rollout), ``summary.json`` (per parameter
set: rates with Wilson 95 % intervals and means with 95 % intervals) and
plots. ``resume=True`` keeps the finished chunks of an interrupted sweep and
computes only the rest.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import os
import pathlib
import re
import shutil
import sys
import time
import tomllib

import numpy as np

from erg_jax.errors import ConfigError, ErgJaxError

__all__ = ["Sweep", "load", "loads", "parameter_sets", "run", "summarize", "sweepable"]

TOP = ("name", "description", "base", "overrides", "parameters", "human", "run")
METHODS = ("grid", "random", "sobol")
FAMILY_NAMES = ("reach", "intrusion", "lean", "idle")


def sweepable() -> tuple[str, ...]:
    """The knobs a sweep or a tuning problem may vary: ``erg.*`` keys whose value is
    one number, and each joint's PD gain, ``pd.kp[0]`` … ``pd.kd[6]`` (indices from 0, as
    in the config's ``pd.kp`` array and in its error messages)."""
    from erg_jax.law import params, settings

    fields = {f.name for f in dataclasses.fields(params.Params)}
    erg = [f"erg.{k}" for k, v in settings.ERG.defaults().items()
           if k in fields and isinstance(v, (int, float)) and not isinstance(v, bool) and k not in ("update_dt", "dt_pred")]
    pd = [f"pd.{g}[{j}]" for g in ("kp", "kd") for j in range(7)]
    return tuple(sorted(erg) + pd)


_PD_KNOB = re.compile(r"pd\.(kp|kd)\[([0-6])\]")


def knob_field(name: str) -> str:
    """The knob's key for :func:`erg_jax.batch.evaluate.stack_params`: ``erg.kappa_s`` → ``kappa_s``,
    ``pd.kp[3]`` → ``kp[3]``."""
    return name.split(".", 1)[1]


def set_knob(raw: dict, name: str, value: float) -> None:
    """Set knob ``name`` in a raw (unvalidated) config dict, in place."""
    from erg_jax.law import settings

    m = _PD_KNOB.fullmatch(name)
    if m:
        pd = raw.setdefault("pd", {})
        vec = list(pd.get(m[1], settings.PD[m[1]].default))
        vec[int(m[2])] = float(value)
        pd[m[1]] = vec
    else:
        sec, key = name.split(".", 1)
        raw.setdefault(sec, {})[key] = float(value)


def knob_value(cfg, name: str) -> float:
    """The knob's value in a validated config."""
    m = _PD_KNOB.fullmatch(name)
    return float(cfg.pd[m[1]][int(m[2])]) if m else float(cfg.erg[name.split(".", 1)[1]])


def knob_overrides(cfg, values: dict) -> list[str]:
    """``--set`` overrides that give ``cfg`` the knob values ``values`` (name → number)."""
    out, pd = [], {}
    for name, v in values.items():
        m = _PD_KNOB.fullmatch(name)
        if m:
            vec = pd.setdefault(m[1], [float(x) for x in cfg.pd[m[1]]])
            vec[int(m[2])] = float(v)
        else:
            out.append(f"{name}={float(v)!r}")
    return out + [f"pd.{g}={vec!r}" for g, vec in pd.items()]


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

    @property
    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]


def _fail(src, key, value, allowed):
    raise ConfigError(key, value, allowed, src)


def read_header(text: str, source: str, top) -> tuple[dict, pathlib.Path, list]:
    """Parse a sweep or tuning-problem file: (raw table, base config path, overrides),
    with unknown top-level keys, name, base and overrides checked (shared by both)."""
    from erg_jax import config

    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ErgJaxError(f"{source}: not valid TOML: {e}") from None
    for k in raw:
        if k not in top:
            near = difflib.get_close_matches(k, top, n=1)
            _fail(source, k, raw[k], f"unknown key; {'did you mean %r? ' % near[0] if near else ''}allowed: {list(top)}")
    for k in ("name", "base"):
        if not isinstance(raw.get(k), str) or not raw[k]:
            _fail(source, k, raw.get(k), "must be a non-empty string")
    base = pathlib.Path(raw["base"])
    if not base.is_absolute():
        base = pathlib.Path(source).parent / base
    if not base.is_file():
        _fail(source, "base", raw["base"], f"must name an existing config file (looked for {base})")
    overrides = raw.get("overrides", [])
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        _fail(source, "overrides", overrides, "must be a list of 'section.key=value' strings")
    config.load(base, overrides)  # the base must be valid on its own
    return raw, base, overrides


def check_parameter(source: str, key: str, name: str) -> None:
    """``name`` must be a sweepable parameter (with a suggestion if it is not)."""
    allowed = sweepable()
    if name not in allowed:
        near = difflib.get_close_matches(name, allowed, n=1)
        _fail(source, key, name, f"unknown parameter; {'did you mean %r? ' % near[0] if near else ''}"
                                 f"sweepable: {list(allowed)}")


def check_range(source: str, key: str, spec, what: str) -> None:
    """A { min, max, scale = 'linear'|'log' } table: finite, non-empty, log needs min > 0."""
    if not isinstance(spec, dict) or not set(spec) <= {"min", "max", "scale"} or "min" not in spec \
            or "max" not in spec:
        _fail(source, key, spec, f"{what} need {{ min, max, scale = 'linear'|'log' }}")
    lo, hi, scale = spec["min"], spec["max"], spec.get("scale", "linear")
    for v in (lo, hi):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            _fail(source, key, spec, f"min and max must be finite numbers, got {v!r}")
    if not lo < hi:
        _fail(source, key, spec, f"empty range: min = {lo} must be < max = {hi}")
    if scale not in ("linear", "log"):
        _fail(source, key, spec, "scale must be 'linear' or 'log'")
    if scale == "log" and lo <= 0:
        _fail(source, key, spec, f"a log range needs min > 0, got {lo}")


def people_spec(source: str, key: str, table) -> dict | None:
    """A sampled-people table {count, seed, weights} → {count, seed, weights (4,)}."""
    if table is None:
        return None
    if not isinstance(table, dict) or not set(table) <= {"count", "seed", "weights"}:
        _fail(source, key, table, "must be a table with count, seed and weights")
    n, seed = table.get("count"), table.get("seed", 0)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        _fail(source, f"{key}.count", n, "must be a positive integer")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        _fail(source, f"{key}.seed", seed, "must be an integer >= 0")
    w = table.get("weights", {"reach": 0.5, "intrusion": 0.2, "lean": 0.15, "idle": 0.15})
    if not isinstance(w, dict) or not set(w) <= set(FAMILY_NAMES):
        _fail(source, f"{key}.weights", w, f"must be a table of weights for {list(FAMILY_NAMES)}")
    for k, v in w.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v >= 0 and math.isfinite(v)):
            _fail(source, f"{key}.weights.{k}", v, "must be a number >= 0")
    if sum(w.values()) <= 0:
        _fail(source, f"{key}.weights", w, "at least one weight must be > 0")
    return {"count": n, "seed": seed, "weights": [float(w.get(k, 0.0)) for k in FAMILY_NAMES]}


def loads(text: str, source: str = "<sweep>") -> Sweep:
    """Validate a sweep file's text (paths relative to ``source``)."""
    raw, base, overrides = read_header(text, source, TOP)

    par = raw.get("parameters")
    if not isinstance(par, dict):
        _fail(source, "parameters", par, "must be a table with method, ranges (and count, seed)")
    for k in par:
        if k not in ("method", "count", "seed", "ranges"):
            _fail(source, f"parameters.{k}", par[k], "unknown key; allowed: ['count', 'method', 'ranges', 'seed']")
    method = par.get("method", "grid")
    if method not in METHODS:
        _fail(source, "parameters.method", method, f"must be one of {list(METHODS)}")
    ranges = par.get("ranges")
    if not isinstance(ranges, dict) or not ranges:
        _fail(source, "parameters.ranges", ranges, "must name at least one parameter")
    for name, spec in ranges.items():
        key = f"parameters.ranges.{name!r}"
        check_parameter(source, key, name)
        if not isinstance(spec, dict):
            _fail(source, key, spec, "must be a table {min, max, scale} or {values}")
        if method == "grid":
            vals = spec.get("values")
            if set(spec) != {"values"} or not isinstance(vals, list) or not vals:
                _fail(source, key, spec, "grid sweeps need { values = [numbers, ...] } (non-empty)")
            for v in vals:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    _fail(source, key, spec, f"values must be finite numbers, got {v!r}")
        else:
            check_range(source, key, spec, f"{method} sweeps")
    count = par.get("count", 0 if method == "grid" else None)
    if method != "grid":
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            _fail(source, "parameters.count", count, "must be a positive integer")
    seed = par.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        _fail(source, "parameters.seed", seed, "must be an integer >= 0")

    human = people_spec(source, "human", raw.get("human"))
    run_ = raw.get("run", {})
    if not isinstance(run_, dict) or not set(run_) <= {"chunk"}:
        _fail(source, "run", run_, "must be a table with chunk")
    chunk = run_.get("chunk")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        _fail(source, "run.chunk", chunk, "must be a positive integer")
    sw = Sweep(name=raw["name"], description=str(raw.get("description", "")), source=source, text=text, base=base,
               overrides=tuple(overrides), method=method, count=count or 0, seed=seed, ranges=ranges,
               human=human, chunk=chunk)
    parameter_sets(sw)  # every set is validated here, before anything compiles
    return sw


def load(path) -> Sweep:
    path = pathlib.Path(path)
    if not path.is_file():
        raise ErgJaxError(f"{path}: no such sweep file")
    return loads(path.read_text(), str(path))


def _values(sw: Sweep) -> dict[str, np.ndarray]:
    names = list(sw.ranges)
    if sw.method == "grid":
        grids = np.meshgrid(*[np.asarray(sw.ranges[n]["values"], np.float64) for n in names], indexing="ij")
        return {n: g.ravel() for n, g in zip(names, grids)}
    if sw.method == "random":
        u = np.random.default_rng(sw.seed).random((sw.count, len(names)))
    else:
        from scipy.stats import qmc

        u = qmc.Sobol(len(names), scramble=True, seed=sw.seed).random(sw.count)
    out = {}
    for j, n in enumerate(names):
        lo, hi, scale = sw.ranges[n]["min"], sw.ranges[n]["max"], sw.ranges[n].get("scale", "linear")
        out[n] = np.exp(np.log(lo) + u[:, j] * (np.log(hi) - np.log(lo))) if scale == "log" else lo + u[:, j] * (hi - lo)
    return out


def parameter_sets(sw: Sweep) -> dict[str, np.ndarray]:
    """{'erg.kappa_q': (P,) values, ...}, each set checked by the base config's validation."""
    from erg_jax import config

    vals = _values(sw)
    raw = config.apply_overrides(tomllib.loads(sw.base.read_text()), list(sw.overrides), str(sw.base))
    n = len(next(iter(vals.values())))
    for i in range(n):
        r = json.loads(json.dumps(raw))
        for name, v in vals.items():
            set_knob(r, name, v[i])
        try:
            config.validate(r, str(sw.base))
        except ConfigError as e:
            setting = ", ".join(f"{k}={vals[k][i]:.6g}" for k in vals)
            raise ErgJaxError(f"{sw.source}: parameter set {i} ({setting}) is not allowed: {e}") from None
    return vals


# --------------------------------------------------------------------------- running


def _atomic_npz(path: pathlib.Path, arrays: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _atomic_text(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _read_chunk(path: pathlib.Path, expect_rows: int, names) -> dict:
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any unreadable file is a corrupted chunk
        raise ErgJaxError(f"{path}: corrupted chunk ({type(e).__name__}: {e}); delete it and --resume again") from None
    missing = [n for n in names if n not in data]
    if missing:
        raise ErgJaxError(f"{path}: corrupted chunk: no {missing[0]!r}; delete it and --resume again")
    bad = [n for n in names if data[n].shape[0] != expect_rows]
    if bad:
        raise ErgJaxError(f"{path}: corrupted chunk: {bad[0]!r} has {data[bad[0]].shape[0]} rows, expected "
                          f"{expect_rows}; delete it and --resume again")
    return data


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


def run(sw: Sweep, out: pathlib.Path, *, resume: bool = False, force: bool = False, quiet: bool = False,
        backend: str | None = None) -> dict:
    """Evaluate the sweep into ``out`` (see the module docstring). Returns the summary."""
    from erg_jax import provenance
    from erg_jax.batch import evaluate

    out = pathlib.Path(out)
    if out.exists() and not (resume or force):
        raise ErgJaxError(f"{out}: results folder exists; pass --resume to complete it or --force to replace it")
    if out.exists() and force and not resume:
        shutil.rmtree(out)
    manifest_path = out / "manifest.json"
    if resume and out.exists():
        if not manifest_path.is_file():
            raise ErgJaxError(f"{out}: no manifest.json: not a sweep folder, cannot --resume")
        old = json.loads(manifest_path.read_text())
        if old.get("sweep_digest") != sw.digest:
            raise ErgJaxError(f"{out}: made by a different sweep file (digest {old.get('sweep_digest')} vs "
                              f"{sw.digest}); --force to replace it")
    vals = parameter_sets(sw)
    cfg, ex, params, tracks, keys = _build(sw, vals, backend)
    n_params = len(next(iter(vals.values())))
    n_scen = 1 if tracks is None else sw.human["count"]
    pl = evaluate.plan(ex, n_params, n_scen, tracks, sw.chunk)
    moving_target = cfg.pose_reference is not None and cfg.pose_reference["kind"] == "plate"
    chunk_dir = out / "chunks"
    chunk_dir.mkdir(parents=True, exist_ok=True)
    done = {}
    for i in range(pl.n_chunks):
        path = chunk_dir / f"chunk-{i:05d}.npz"
        if path.exists():
            rows = min(pl.chunk, pl.n_pairs - i * pl.chunk)
            data = _read_chunk(path, rows, ["pair"])
            done[i] = _read_chunk(path, rows, list(data))
    manifest = {
        "command": "erg-jax sweep",
        "sweep_file": sw.source,
        "sweep_digest": sw.digest,
        "sweep": sw.text,
        "base_config": cfg.source,
        "overrides": list(sw.overrides),
        "resolved_base": {"scenario": cfg.scenario, "erg": cfg.erg, "pd": cfg.pd, "human": cfg.human},
        "parameters": {k: v.tolist() for k, v in vals.items()},
        "human": sw.human,
        "backend": ex.backend,
        "dtype": str(np.dtype(ex.dtype)),
        "plan": {"pairs": pl.n_pairs, "parameter_sets": n_params, "scenarios": n_scen, "chunk": pl.chunk,
                 "chunks": pl.n_chunks, "devices": [str(d) for d in pl.devices],
                 "record_bytes_per_rollout": pl.bytes_per_rollout, "memory_budget_bytes": pl.budget},
        "versions": provenance.versions(),
        "git": provenance.git_commit(),
        "device": provenance.device_info(),
        "date": provenance.now_utc(),
        "chunk_seconds": {},
        "resumed_with": sorted(done),
    }
    if resume and manifest_path.is_file():
        manifest["chunk_seconds"] = json.loads(manifest_path.read_text()).get("chunk_seconds", {})
    _atomic_text(manifest_path, json.dumps(manifest, indent=2, default=str))
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, file=sys.stderr))  # noqa: E731
    say(f"erg-jax sweep {sw.name}: {n_params} parameter sets x {n_scen} scenarios = {pl.n_pairs} rollouts "
        f"of {cfg.scenario['duration']:g} s, {pl.n_chunks} chunks of {pl.chunk} on {len(pl.devices)} device(s) "
        f"({ex.backend} plant); {len(done)} chunk(s) already done")
    bar = _Progress(pl.n_chunks, len(done))

    def on_chunk(i, res, seconds):
        start = i * pl.chunk
        if moving_target:  # a moving target has no steps: tracking_error_integral measures performance
            res = {k: v for k, v in res.items() if k != "time_to_target"}
        rows = next(iter(res.values())).shape[0]
        data = {"pair": np.arange(start, start + rows), **res}
        _atomic_npz(chunk_dir / f"chunk-{i:05d}.npz", data)
        done[i] = data
        manifest["chunk_seconds"][str(i)] = seconds
        _atomic_text(manifest_path, json.dumps(manifest, indent=2, default=str))
        if not quiet:
            bar.step(seconds)
        _after_chunk(i)

    todo = [i for i in range(pl.n_chunks) if i not in done]
    try:
        if todo:
            evaluate.evaluate(ex, params, tracks, keys, chunk=pl.chunk, chunks=todo, on_chunk=on_chunk)
    except KeyboardInterrupt:
        say(f"\ninterrupted: {len(done)} of {pl.n_chunks} chunks are kept in {out}; "
            f"`erg-jax sweep {sw.source} --out {out} --resume` completes it")
        raise
    merged = {k: np.concatenate([done[i][k] for i in range(pl.n_chunks)]) for k in done[0]}
    summary = write_results(out, sw, vals, merged, n_scen, ex)
    say(f"  wrote {out}/ (manifest.json, metrics.parquet, summary.json, plots)")
    return summary


def _build(sw: Sweep, vals: dict, backend=None):
    """(config, experiment, params batch, people tracks or None, keys or None) of a sweep."""
    from erg_jax import config
    from erg_jax.batch import evaluate

    cfg = config.load(sw.base, list(sw.overrides))
    ex = config.build(cfg, backend=backend)
    params = evaluate.stack_params(ex.params, {knob_field(n): v for n, v in vals.items()})
    ex, tracks, keys = config.sample_people(ex, sw.human)
    return cfg, ex, params, tracks, keys


def rerun(folder, param_set: int, scenario: int, backend=None):
    """Re-simulate one rollout of a sweep alone, from its folder's manifest:
    (experiment with this rollout's parameters, scenario, key, record, metrics as JSON). The same setting and
    seed give the stored metrics (tested)."""
    import jax

    from erg_jax.sim import metrics, rollout as simulate

    folder = pathlib.Path(folder)
    man = _manifest(folder)
    sw = loads(man["sweep"], man["sweep_file"])
    vals = {k: np.asarray(v) for k, v in man["parameters"].items()}
    n_params = len(next(iter(vals.values())))
    n_scen = man["plan"]["scenarios"]
    if not 0 <= param_set < n_params:
        raise ErgJaxError(f"param_set = {param_set}: must be in 0..{n_params - 1}")
    if not 0 <= scenario < n_scen:
        raise ErgJaxError(f"scenario = {scenario}: must be in 0..{n_scen - 1}")
    one = {k: v[param_set:param_set + 1] for k, v in vals.items()}
    cfg, ex, params, tracks, keys = _build(sw, one, backend or man.get("backend"))
    p = jax.tree.map(lambda x: x[0], params)
    sc = ex.world if tracks is None else dataclasses.replace(
        ex.world, obstacles=jax.tree.map(lambda x: x[scenario], tracks))
    key = jax.random.key(scenario) if keys is None else keys[scenario]
    rec = jax.jit(simulate.rollout, static_argnums=3)(p, sc, key, ex.shape)
    m = metrics.to_json(metrics.summarize(rec, ex.ref_start, cfg.metrics["target_tolerance"], ex.t_erg,
                                          ex.body_mass, ex.energy_limit, cfg.metrics["moving_threshold"]))
    return dataclasses.replace(ex, params=p), sc, key, rec, m


def _manifest(folder: pathlib.Path) -> dict:
    """A sweep folder's manifest; a folder of another command (run, tune) is named as such."""
    path = pathlib.Path(folder) / "manifest.json"
    if not path.is_file():
        raise ErgJaxError(f"{folder}: no manifest.json: not a sweep results folder")
    man = json.loads(path.read_text())
    if man.get("command") != "erg-jax sweep":
        raise ErgJaxError(f"{folder}: a results folder of {man.get('command')!r}, not of 'erg-jax sweep'")
    return man


def _after_chunk(i: int) -> None:
    """Hook called after each chunk is on disk (tests interrupt a sweep here)."""


# --------------------------------------------------------------------------- results

STATIC = ("violation_torque", "violation_joint", "violation_joint_speed", "violation_ee_linear_speed",
          "violation_ee_angular_speed", "violation_wall", "violation_obstacle")
PERFORMANCE = ("time_to_target_mean", "tracking_error_integral", "min_distance", "standstill_fraction",
               "final_error", "contact_energy_ratio_max")


def rows(vals: dict, merged: dict, n_scen: int, human_seed) -> dict:
    """Columns of metrics.parquet: one row per rollout."""
    pair = merged["pair"]
    cols = {"param_set": pair // n_scen, "scenario": pair % n_scen}
    cols["human_seed"] = np.full(pair.shape, -1 if human_seed is None else human_seed)
    for name, v in vals.items():
        cols[name] = np.asarray(v)[pair // n_scen]
    for k, v in merged.items():
        if k == "pair":
            continue
        if v.ndim == 1:
            cols[k] = v
    if "time_to_target" in merged:
        ttt = merged["time_to_target"]
        with np.errstate(all="ignore"):
            cols["time_to_target_mean"] = np.where(np.isnan(ttt).any(axis=1), np.nan, ttt.mean(axis=1))
        cols["time_to_target_unsettled"] = np.isnan(ttt).sum(axis=1)
    return cols


def _mean_ci(x):
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": None, "ci95": [None, None], "n": 0}
    m = float(x.mean())
    h = 1.959963984540054 * float(x.std(ddof=1)) / math.sqrt(x.size) if x.size > 1 else float("nan")
    return {"mean": m, "ci95": [m - h, m + h] if math.isfinite(h) else [None, None], "n": int(x.size)}


def summarize(cols: dict, vals: dict) -> list[dict]:
    """Per parameter set: safety rates with Wilson 95 % intervals, performance means with 95 % intervals."""
    from erg_jax.app.studies import wilson

    out = []
    for p in range(len(next(iter(vals.values())))):
        sel = cols["param_set"] == p
        n = int(sel.sum())
        static = np.zeros(n, bool)
        for k in STATIC:
            if k in cols:
                static |= cols[k][sel] > 0
        events = {
            "static_violation": static,
            "contact": cols["contact_count"][sel] > 0,
            "robot_moving_contact": cols["contact_robot_moving"][sel] > 0,
            "energy_over_limit": cols["contact_energy_ratio_max"][sel] > 1.0,
            "nonfinite": cols["nonfinite"][sel].astype(bool),
        }
        row = {"param_set": p, "parameters": {k: float(v[p]) for k, v in vals.items()}, "rollouts": n}
        row["rates"] = {k: {"count": int(e.sum()), "rate": float(e.mean()), "wilson95": list(wilson(int(e.sum()), n))}
                        for k, e in events.items()}
        row["violations_by_kind"] = {k: int((cols[k][sel] > 0).sum()) for k in STATIC if k in cols}
        row["means"] = {k: _mean_ci(cols[k][sel]) for k in PERFORMANCE if k in cols}
        out.append(row)
    return out


def write_results(out: pathlib.Path, sw: Sweep, vals: dict, merged: dict, n_scen: int, ex) -> list[dict]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = rows(vals, merged, n_scen, None if sw.human is None else sw.human["seed"])
    table = pa.table({k: pa.array(np.asarray(v)) for k, v in cols.items()})
    tmp = out / ".metrics.parquet.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, out / "metrics.parquet")
    summary = summarize(cols, vals)
    _atomic_text(out / "summary.json", json.dumps({"sweep": sw.name, "parameter_sets": summary}, indent=2))
    _plots(out, cols, vals)
    return summary


def _plots(out: pathlib.Path, cols: dict, vals: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def varies(k):  # a metric worth a panel: present, with finite values that are not all equal
        x = np.asarray(cols.get(k, []), np.float64)
        x = x[np.isfinite(x)]
        return x.size > 0 and np.ptp(x) > 0

    shown = [k for k in ("time_to_target_mean", "tracking_error_integral", "min_distance", "min_wall_distance",
                         "min_dsm", "violation_wall", "violation_obstacle", "contact_energy_ratio_max",
                         "standstill_fraction") if varies(k)] or ["min_dsm"]
    fig, axes = plt.subplots(1, len(shown), figsize=(3.2 * len(shown), 2.8))
    for ax, k in zip(np.atleast_1d(axes), shown):
        x = np.asarray(cols[k], np.float64)
        v = x[np.isfinite(x)]
        # a spread of a few ulps cannot be cut into 30 bins (numpy raises): one bin then
        ax.hist(v, bins=30 if v.size and np.ptp(v) > 1e-9 * max(1.0, float(np.max(np.abs(v)))) else 1)
        ax.set_title(k, fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "distributions.png", dpi=110)
    plt.close(fig)

    names = list(vals)
    fig, axes = plt.subplots(len(shown), len(names), figsize=(3.2 * len(names), 2.4 * len(shown)), squeeze=False)
    for i, k in enumerate(shown):
        for j, n in enumerate(names):
            axes[i, j].scatter(cols[n], cols[k], s=4, alpha=0.5)
            axes[i, j].set_xlabel(n, fontsize=8)
            axes[i, j].set_ylabel(k, fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "response.png", dpi=110)
    plt.close(fig)

    if "time_to_target_mean" in cols or "tracking_error_integral" in cols:
        perf = "time_to_target_mean" if np.isfinite(np.asarray(cols.get("time_to_target_mean", [np.nan]))).any() \
            else "tracking_error_integral"
        fig, ax = plt.subplots(figsize=(4.5, 3.5))
        ax.scatter(cols[perf], cols["min_distance"] if np.isfinite(cols["min_distance"]).any() else cols["min_dsm"],
                   s=4, alpha=0.5)
        ax.set_xlabel(perf)
        ax.set_ylabel("min_distance (m)" if np.isfinite(cols["min_distance"]).any() else "min_dsm")
        ax.set_title("safety against performance", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "safety_performance.png", dpi=110)
        plt.close(fig)


# --------------------------------------------------------------------------- report

#: DSM term → the violation columns it is meant to prevent
GUARDS = {
    "torque": ("violation_torque",), "joint": ("violation_joint",), "joint_speed": ("violation_joint_speed",),
    "ee_speed": ("violation_ee_linear_speed", "violation_ee_angular_speed"), "wall": ("violation_wall",),
    "sphere": ("violation_obstacle",), "cylinder": ("violation_obstacle",),
}
WORST = (("min_distance", "lowest"), ("contact_energy_ratio_max", "highest"), ("violation_wall", "highest"),
         ("violation_torque", "highest"), ("time_to_target_mean", "highest"), ("tracking_error_integral", "highest"))


def report_data(folder, *, max_robot_moving_rate: float = 0.0, max_energy_rate: float = 0.0,
                all_kinds: bool = False, top: int = 5) -> dict:
    """What the reports show, as data: the header, the stated constraints, the best
    parameter sets meeting them and the worst rollouts by each metric of :data:`WORST`."""
    import pyarrow.parquet as pq

    folder = pathlib.Path(folder)
    man = _manifest(folder)
    if not (folder / "summary.json").is_file() or not (folder / "metrics.parquet").is_file():
        raise ErgJaxError(f"{folder}: the sweep is not complete (no summary.json / metrics.parquet); "
                          f"run it again with --resume")
    summary = json.loads((folder / "summary.json").read_text())["parameter_sets"]
    cols = pq.read_table(folder / "metrics.parquet").to_pydict()
    dsm = man["resolved_base"]["erg"]["dsm"]
    kinds = list(STATIC) if all_kinds else sorted({c for t in dsm for c in GUARDS.get(t, ())})
    perf = "time_to_target_mean" if any(r["means"].get("time_to_target_mean", {}).get("mean") is not None
                                        for r in summary) else "tracking_error_integral"
    plan = man["plan"]
    feasible = []
    for r in summary:
        ok = all(r["violations_by_kind"].get(k, 0) == 0 for k in kinds)
        ok &= r["rates"]["robot_moving_contact"]["rate"] <= max_robot_moving_rate
        ok &= r["rates"]["energy_over_limit"]["rate"] <= max_energy_rate
        ok &= r["rates"]["nonfinite"]["count"] == 0
        if ok and r["means"].get(perf, {}).get("mean") is not None:
            feasible.append(r)
    feasible.sort(key=lambda r: r["means"][perf]["mean"])
    worst = []
    for metric, which in WORST:
        if metric not in cols:
            continue
        x = np.asarray([np.nan if v is None else v for v in cols[metric]], np.float64)
        fin = np.isfinite(x)
        if metric.startswith("violation") or metric == "contact_energy_ratio_max":
            fin &= x > 0
        if not fin.any():
            continue
        order = np.argsort(np.where(fin, x, np.inf) if which == "lowest" else np.where(fin, -x, np.inf))
        order = order[:min(top, int(fin.sum()))]
        worst.append({"metric": metric, "which": which, "rollouts": [
            {"param_set": int(cols["param_set"][i]), "scenario": int(cols["scenario"][i]), "value": float(x[i])}
            for i in order]})
    return {
        "title": f"Sweep report: {man['sweep_file']}",
        "plan": f"{plan['parameter_sets']} parameter sets × {plan['scenarios']} scenarios = {plan['pairs']} rollouts; "
                f"{man['backend']} plant, {man['dtype']}; {man.get('device', {}).get('device_kind', '?')}; "
                f"{man.get('date', '?')}.",
        "constraints": [
            f"no static violation of: {', '.join(k.removeprefix('violation_') for k in kinds)}"
            + ("" if all_kinds else " (the limits the base config's DSM guards; `--all-kinds` for every limit)"),
            f"robot-moving contact rate ≤ {max_robot_moving_rate:g}, energy-over-limit rate ≤ {max_energy_rate:g}",
            "no non-finite values"],
        "perf": perf, "n_sets": len(summary), "feasible": feasible[:top], "n_feasible": len(feasible), "worst": worst,
    }


def _best_rows(d: dict):
    """(header, rows) of the best-settings table, as strings."""
    perf = d["perf"]
    names = list(d["feasible"][0]["parameters"]) if d["feasible"] else []
    head = ["set", *names, f"{perf} (95 % CI)", "min distance (m)", "contact rate (Wilson 95 %)"]
    out = []
    for r in d["feasible"]:
        m, ci = r["means"][perf]["mean"], r["means"][perf]["ci95"]
        ci_s = f"[{ci[0]:.3f}, {ci[1]:.3f}]" if ci[0] is not None else "—"
        md = r["means"].get("min_distance", {}).get("mean")
        c = r["rates"]["contact"]
        out.append([str(r["param_set"]), *(f"{r['parameters'][n]:.4g}" for n in names), f"{m:.3f} {ci_s}",
                    "—" if md is None else f"{md:.3f}",
                    f"{c['count']}/{r['rollouts']} [{c['wilson95'][0]:.2f}, {c['wilson95'][1]:.2f}]"])
    return head, out


def report(folder, *, max_robot_moving_rate: float = 0.0, max_energy_rate: float = 0.0, all_kinds: bool = False,
           top: int = 5) -> str:
    """Markdown: the best parameter sets under the stated safety constraints and the
    worst rollouts (with what re-runs each alone). Also written to ``folder/report.md``."""
    folder = pathlib.Path(folder)
    d = report_data(folder, max_robot_moving_rate=max_robot_moving_rate, max_energy_rate=max_energy_rate,
                    all_kinds=all_kinds, top=top)
    lines = [f"# {d['title']}", "", d["plan"], "", "## Safety constraints", ""]
    lines += [f"- {c}" for c in d["constraints"]] + [""]
    lines += [f"## Best settings ({d['n_feasible']} of {d['n_sets']} sets meet the constraints; by mean {d['perf']})", ""]
    if d["feasible"]:
        head, body = _best_rows(d)
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|---" * len(head) + "|")
        lines += ["| " + " | ".join(row) + " |" for row in body]
    else:
        lines.append("No parameter set meets the constraints.")
    lines += ["", "## Worst rollouts", "",
              "Re-run one alone: `erg-jax rerun DIR --param-set P --scenario S` (same setting, same seed).", ""]
    for w in d["worst"]:
        lines.append(f"**{w['metric']}** ({w['which']}): " + "; ".join(
            f"P {r['param_set']} S {r['scenario']} → {r['value']:.4g}" for r in w["rollouts"]))
        lines.append("")
    text = "\n".join(lines) + "\n"
    _atomic_text(folder / "report.md", text)
    return text
