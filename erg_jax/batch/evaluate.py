"""The batch evaluator: metrics of every (parameter set, scenario) pair.

``evaluate(ex, params, tracks, keys)`` runs P parameter sets (a
:class:`~erg_jax.law.params.Params` with a leading axis P on every leaf) against S
scenarios (obstacle tracks with a leading axis S, one rollout key each) and
returns every metric of :func:`erg_jax.sim.metrics.summarize` as an array
[P, S, ...], the per-step ``time_to_target`` reduced to ``time_to_target_mean`` and
``time_to_target_unsettled`` (:func:`erg_jax.sim.metrics.as_running`). The base experiment
``ex`` gives everything else (q0, references, plant, static setup).

Metrics as running reductions: each rollout carries its metrics through its scan
(:class:`erg_jax.sim.metrics.Running`) and never stacks its per-update record, and the
pairs read their scenario's obstacle tracks in place, one entry per update
(:class:`erg_jax.sim.rollout.SharedTracks`), so a chunk holds O(chunk) state plus the S
tracks once, whatever the rollout's length. Only an ``extra`` reduction (below), which reads
the record, makes the chunk keep each rollout's record (``Plan.form = "record"``).

Chunking: the P·S pairs are evaluated in chunks of a fixed size (one compiled
shape; the last chunk is padded with repeats of its first pair and trimmed).
The chunk size is the requested one (default: all pairs), where the pairs are fewer the
power of two at or above their number and at least ``ERG_JAX_MIN_CHUNK`` (default 1), so
that runs of a few different sizes on one experiment share one compiled program (the
chunk's shape and the tracks' are all the rollout program sees, each pair's other inputs
being gathered before it); lowered to what fits the memory budget
(half the device's memory, ``bytes_limit``, on an accelerator; a quarter of the
machine's RAM on a CPU) beside the tracks. First guess: :func:`rollout_bytes` (the
pair's inputs and one ERG period's working set; with an ``extra``, the record), times a
safety factor of 3 for XLA's temporaries. Where that guess binds
(the chunk is cut to fit) or the chunk would take over a quarter of the budget,
the chunk function is compiled once at a probe of up to 1,024 pairs per device
and XLA's buffer assignment (``memory_analysis()``: arguments + outputs +
temporaries − aliased, less the tracks) divided by the probe's pairs gives the bytes per
pair (the rest of the fixed part counted in: an upper bound), which then sets the chunk
(``Plan.rule = "measured"``; remembered per experiment and input shapes). If
even one rollout does not fit, :class:`ChunkTooLarge` is raised before
compiling; if the measured pair does not, after the probe.

Sharding: each chunk's pairs (their gathered parameter sets, scenario rows, keys, drawn
values and worlds) are split over all local devices along a 1-D mesh, the tracks replicated
(``jax.sharding.NamedSharding``); the chunk size is a multiple of the device count. On several
hosts, call ``jax.distributed.initialize()`` first and give each process its
own ``chunks`` (e.g. ``range(jax.process_index(), n_chunks, jax.process_count())``)
and output folder: chunks are independent and results are per chunk.

Model error (``mismatch``): each scenario s may carry its own drawn plant,
sensing and control-loop errors (:mod:`erg_jax.sim.mismatch`), given as
``{name: (S,) values}``; scenario s's world is
``mismatch.apply(world, {name: values[s]}, true robot, t_erg=...)`` inside the compiled
chunk (the values are arguments, so new draws of the same fields compile
nothing).

Per-scenario static worlds (``worlds``): each scenario s may also carry its own
start, references and static obstacles, ``{"q0": (S, 7), "ref_q": (S, K, 7),
"ref_start": (S, K) int, "obstacles": Obstacles with a leading axis S and no time
axis}`` (any subset; the falsifier, :mod:`erg_jax.batch.adversary.falsify`, gives them all).
Scenario s's world is the base world with those fields replaced by entry s
(:func:`world_of`), and the metrics that time reference steps (time to target)
use the scenario's own ``ref_start``; a world's own obstacles are inanimate (no
ISO/TS 15066 body region: infinite mass and energy limit). The values are
arguments, so new worlds of the same shapes compile nothing. Static obstacles
need a base experiment without moving ones, and exclude ``tracks``;
:func:`check_worlds` names a bad field before anything compiles.

Extra reductions (``extra``): a function ``extra(record, world) -> {name: array}`` of one
rollout's :class:`~erg_jax.sim.rollout.Record` and its World, traced inside the chunk next to
:func:`erg_jax.sim.metrics.summarize`; its entries join the metrics (a name summarize already
uses is an error). Pass the same function object to reuse the compiled chunk (it is part of
the cache key).

Deterministic: a pair's metrics depend only on its parameter set, scenario,
key, drawn values and world, not on the chunk or device it ran on (tested
against a loop of single rollouts and against 4 forced CPU devices).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.law import certificate, settings
from erg_jax.sim import metrics as metrics_lib
from erg_jax.sim import mismatch as mismatch_lib
from erg_jax.sim import rollout as simulate
from erg_jax.errors import ErgJaxError, InputError
from erg_jax.memo import Memo

__all__ = ["evaluate", "evaluate_pairs", "make_chunk_fn", "ChunkFn", "world_of", "world_with", "true_robot", "Plan", "plan", "ChunkTooLarge", "record_bytes", "rollout_bytes", "shared_bytes", "chunk_program_bytes", "keep_record", "stack_params",
           "set_params", "memory_budget", "measured_pair_bytes", "WORLD_FIELDS", "check_worlds"]

_SAFETY = 3.0

#: The World fields a scenario may carry of its own (``worlds=``), leading axis S.
WORLD_FIELDS = ("q0", "ref_q", "ref_start", "obstacles")


class ChunkTooLarge(ErgJaxError):
    """Not even one rollout fits the memory budget."""


_BYTES: dict = {}  # id(ex), input shapes → (ex, bytes): tracing a rollout for its shapes costs ~0.3 s a call


def _signature(tree) -> tuple:
    """Per-scenario shapes and dtypes of a tree with a leading axis S (S itself does not matter)."""
    return tuple((tuple(np.shape(x))[1:], str(getattr(x, "dtype", type(x)))) for x in jax.tree.leaves(tree))


def record_bytes(ex, tracks=None, worlds=None) -> int:
    """Bytes of one rollout's record (measured from its shapes, not run; remembered per
    experiment and input shapes)."""
    key = (id(ex), _signature(tracks), tuple(sorted(worlds or ())), _signature(worlds))
    hit = _BYTES.get(key)
    if hit is not None and hit[0] is ex:
        return hit[1]
    if len(_BYTES) >= 16:
        _BYTES.pop(next(iter(_BYTES)))
    _BYTES[key] = (ex, _record_bytes(ex, tracks, worlds))  # holds ex, so its id is not reused while cached
    return _BYTES[key][1]


def _record_bytes(ex, tracks, worlds) -> int:
    scenario = ex.world if tracks is None else dataclasses.replace(
        ex.world, obstacles=jax.tree.map(lambda x: x[0], tracks))
    if worlds:
        scenario = dataclasses.replace(scenario, **{k: jax.tree.map(lambda x: x[0], v) for k, v in worlds.items()})
    shape = jax.eval_shape(lambda p, s: simulate.rollout(p, s, jax.random.key(0), _setup(ex, tracks)),
                           ex.params, scenario)
    return int(sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(shape)))


def _tree_bytes(tree) -> int:
    return int(sum(math.prod(np.shape(x)) * np.dtype(getattr(x, "dtype", np.float64)).itemsize
                   for x in jax.tree.leaves(tree)))


def rollout_bytes(ex, tracks=None, worlds=None, record: bool = False) -> int:
    """Bytes one pair of a chunk is guessed to hold (from shapes, not run). ``record`` (an
    ``extra`` reduction reads each rollout's record): the record (:func:`record_bytes`). Else,
    with the metrics as running reductions, what a pair holds whatever its rollout's length: its
    own inputs (parameter set, world fields) and the working set of one ERG period, taken as a
    record row for each of the period's plant steps and one more (the period stacks its plant
    steps' torques, distances and contact terms; the prediction's scan only carries its state).
    On the Exp 6 sweep workload (float64, n_pred = 100, this project's CPU) that is 11 kB, and
    XLA's temporaries were 21 kB a pair at 0.5 s and at 2 s: inside the guess's safety factor of 3."""
    if record:
        return record_bytes(ex, tracks, worlds)
    row = -(-record_bytes(ex, tracks, worlds) // ex.shape.n_updates)
    own = _tree_bytes(ex.params) + sum(_tree_bytes(jax.tree.map(lambda x: x[0], v)) for v in (worlds or {}).values())
    return row * (ex.shape.substeps + 1) + own


def shared_bytes(tracks) -> int:
    """Bytes of the tracks every pair of a chunk reads in place (all S scenarios, held once per
    device whatever the chunk: :class:`~erg_jax.sim.rollout.SharedTracks`); 0 without tracks."""
    return 0 if tracks is None else _tree_bytes(tracks)


def _setup(ex, tracks):
    return ex.shape if tracks is None else dataclasses.replace(ex.shape, moving_obstacles=True)


def memory_budget(device=None) -> int:
    """Bytes a chunk may use on ``device``: half its memory limit, or a quarter of RAM on a CPU."""
    device = device or jax.local_devices()[0]
    stats = None
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - CPU devices may not report
        stats = None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"] * 0.5)
    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        ram = 8 << 30
    return int(ram * 0.25)


@dataclasses.dataclass(frozen=True)
class Plan:
    """How P·S pairs are cut: ``chunk`` pairs per call, ``n_chunks`` calls, over ``devices``.
    ``bytes_per_rollout``: one pair's guessed bytes (:func:`rollout_bytes`); ``measured_bytes_per_pair``:
    XLA's bytes per pair of a compiled probe chunk (None: not measured); ``rule``: what set the
    chunk ("guess": the guess × 3, "measured": the probe); ``shared_bytes``: the tracks all pairs
    read (:func:`shared_bytes`); ``form``: "running" (the metrics as running reductions) or
    "record" (each rollout's record kept, for an ``extra`` reduction)."""

    n_params: int
    n_scenarios: int
    chunk: int
    n_chunks: int
    devices: tuple
    bytes_per_rollout: int
    budget: int
    measured_bytes_per_pair: int | None = None
    rule: str = "guess"
    shared_bytes: int = 0
    form: str = "running"

    @property
    def n_pairs(self) -> int:
        return self.n_params * self.n_scenarios

    def record(self) -> dict:
        """The plan as a results manifest records it."""
        return {"pairs": self.n_pairs, "parameter_sets": self.n_params, "scenarios": self.n_scenarios,
                "chunk": self.chunk, "chunks": self.n_chunks, "devices": [str(d) for d in self.devices],
                "bytes_per_rollout": self.bytes_per_rollout, "shared_bytes": self.shared_bytes,
                "metrics_form": self.form, "memory_budget_bytes": self.budget,
                "measured_bytes_per_pair": self.measured_bytes_per_pair, "chunk_rule": self.rule,
                "min_chunk": min_chunk()}


def min_chunk() -> int:
    """The smallest chunk per device a run is rounded up to: ``ERG_JAX_MIN_CHUNK`` (default 1).
    On a GPU, where a batch of 16 rollouts takes about the time of 512, a floor of 512 leaves a
    tuner's race rounds a few compiled sizes (512, 1024, ...) instead of one per power of two."""
    raw = os.environ.get("ERG_JAX_MIN_CHUNK", "1")
    try:
        value = int(raw)
    except ValueError:
        value = 0
    if value < 1:
        raise ErgJaxError(f"ERG_JAX_MIN_CHUNK = {raw!r}: must be a positive number of rollouts")
    return value


def plan(ex, n_params: int, n_scenarios: int, tracks=None, chunk: int | None = None, budget: int | None = None,
         devices=None, worlds=None, measure: bool = True, record: bool = False) -> Plan:
    """Choose the chunk size (see the module docstring: the guess, then XLA's measured buffers
    where the guess binds or the chunk is large; ``measure=False``: the guess only). ``record``:
    the chunk keeps each rollout's record (an ``extra`` reduction), else the running metrics."""
    devices = tuple(devices or jax.local_devices())
    n_dev = len(devices)
    per = rollout_bytes(ex, tracks, worlds, record)
    shared = shared_bytes(tracks)
    form = "record" if record else "running"
    what = "its record" if record else "its inputs and one ERG period's working set"
    budget = memory_budget(devices[0]) if budget is None else int(budget)
    room = budget - shared  # per device, beside the tracks every pair reads
    n_pairs = n_params * n_scenarios
    # fewer pairs than a chunk: the power of two at or above them (per device), so that the runs
    # of a few sizes one tool makes (generations, validation, race rounds) share one program;
    # ERG_JAX_MIN_CHUNK raises that floor (a GPU runs a small batch in about a large one's time)
    round_up = max((1 << (-(-n_pairs // n_dev) - 1).bit_length()) * n_dev, min_chunk() * n_dev)
    want = round_up if chunk is None else int(chunk)
    if want < 1:
        raise ErgJaxError(f"chunk = {chunk!r}: must be a positive number of rollouts")
    if per > room:
        raise ChunkTooLarge(
            f"one rollout alone needs {per / 2**20:.3g} MiB ({what}) beside the tracks' {shared / 2**20:.3g} MiB, "
            f"more than the memory budget of {budget / 2**20:.3g} MiB per device: shorten scenario.duration or use "
            "a device with more memory")
    cap = min(want, round_up)  # the most a chunk needs to hold

    def sized(fits):
        size = min(cap, fits * n_dev)
        return max(n_dev, (size // n_dev) * n_dev)

    fits = int(room // (_SAFETY * per))  # per device
    size = sized(fits)
    if not measure or (fits * n_dev >= cap and _SAFETY * per * (size // n_dev) <= budget / 4):
        if fits < 1:
            raise ChunkTooLarge(
                f"one rollout needs about {_SAFETY * per / 2**20:.3g} MiB ({per / 2**20:.3g} MiB, {what}, x "
                f"{_SAFETY:g}) beside the tracks' {shared / 2**20:.3g} MiB, more than the memory budget of "
                f"{budget / 2**20:.3g} MiB per device: shorten scenario.duration or use a device with more memory")
        return Plan(n_params, n_scenarios, size, -(-n_pairs // size), devices, per, budget, shared_bytes=shared,
                    form=form)
    pair = measured_pair_bytes(ex, tracks, worlds, devices[0], min(1024, max(1, size // n_dev)), record)
    fits = int(room // pair)
    if fits < 1:
        raise ChunkTooLarge(
            f"one rollout needs {pair / 2**20:.3g} MiB as compiled (XLA's buffers per pair of a probe chunk) beside "
            f"the tracks' {shared / 2**20:.3g} MiB, more than the memory budget of {budget / 2**20:.3g} MiB per "
            "device: shorten scenario.duration or use a device with more memory")
    size = sized(fits)
    return Plan(n_params, n_scenarios, size, -(-n_pairs // size), devices, per, budget, pair, "measured", shared, form)


def keep_record(rec, world) -> dict:
    """An ``extra`` reduction of nothing: passed as ``extra``, the chunk keeps each rollout's
    record and summarizes it (the form a benchmark compares the running metrics against; the
    same metrics)."""
    return {}


_PAIR_BYTES = Memo(16)  # id(ex), input shapes, device, probe → bytes per pair


def measured_pair_bytes(ex, tracks=None, worlds=None, device=None, probe: int = 1024, record: bool = False) -> int:
    """Bytes per pair of the chunk function compiled for ``probe`` pairs on one device:
    XLA's buffer assignment (``memory_analysis()``: arguments + outputs + temporaries −
    aliased) less the tracks all pairs read (:func:`shared_bytes`), over ``probe``, rounded up.
    The rest of the fixed part (replicated inputs, code) is spread over the probe's pairs, so this
    bounds a larger chunk's need per pair from above. ``record``: the chunk that keeps each
    rollout's record (for an ``extra`` reduction), else the running metrics. Compiles once per
    experiment, input shapes, form, device and probe (remembered)."""
    device = device or jax.local_devices()[0]
    key = (id(ex), _signature(tracks), tuple(sorted(worlds or ())), _signature(worlds), str(device), int(probe),
           bool(record))
    return _PAIR_BYTES.get(key, lambda: _pair_bytes(ex, tracks, worlds, device, probe, record), ex)


def _pair_bytes(ex, tracks, worlds, device, probe: int, record: bool) -> int:
    n_scen = 1
    for tree in (tracks, worlds):
        if tree is not None:
            n_scen = int(jax.tree.leaves(tree)[0].shape[0])
    params = jax.tree.map(lambda x: jnp.asarray(x)[None], ex.params)
    keys = jax.vmap(jax.random.key)(jnp.arange(n_scen))
    idx = jnp.zeros(int(probe), jnp.int32)
    worlds = check_worlds(ex, worlds, tracks)
    fn = make_chunk_fn(ex, tracks, (), ex.config.metrics["target_tolerance"], ex.config.metrics["moving_threshold"],
                       (device,), keep_record if record else None)
    with jax.default_device(device):
        stats = fn.lower(params, tracks, keys, {}, worlds, idx, idx).compile().memory_analysis()
    if stats is None:  # a backend without buffer statistics: the guess stands
        return int(math.ceil(_SAFETY * rollout_bytes(ex, tracks, worlds, record)))
    used = (stats.argument_size_in_bytes + stats.output_size_in_bytes + stats.temp_size_in_bytes
            - stats.alias_size_in_bytes - shared_bytes(tracks))
    return int(-(-used // int(probe)))


def chunk_program_bytes(ex, params, tracks, keys, pl: Plan, extra: Callable | None = None) -> int | None:
    """XLA's buffer assignment (arguments + outputs + temporaries − aliased) of the chunk program
    :func:`evaluate` runs for ``pl`` on these inputs (no model error, no own worlds; ``extra`` as
    given to it; the experiment's tolerance and threshold): after an ``evaluate`` call, its
    compiled executable from JAX's in-memory cache, so nothing is compiled again. None where the
    backend gives no buffer statistics."""
    fn = _chunk_fn(ex, tracks, (), ex.config.metrics["target_tolerance"], ex.shape.moving_threshold, pl.devices,
                   extra=extra)
    idx = jnp.zeros(pl.chunk, jnp.int32)
    stats = fn.lower(params, tracks, keys, {}, None, idx, idx).compile().memory_analysis()
    if stats is None:
        return None
    return int(stats.argument_size_in_bytes + stats.output_size_in_bytes + stats.temp_size_in_bytes
               - stats.alias_size_in_bytes)


_FNS = Memo(8)  # id(ex), ... → jitted chunk function: compiled once per experiment


def _chunk_fn(ex, tracks, drawn, tolerance, moving_threshold, devices, own=(), extra=None):
    """The jitted chunk function of ``ex``, reused across calls (a tuner calls
    ``evaluate`` many times on one experiment: each new closure would compile again).
    ``drawn``: the names of the mismatch fields drawn (a different set is another function);
    ``own``: the World fields the scenarios carry of their own (``worlds``)."""
    key = (id(ex), tracks is None, drawn, float(tolerance), float(moving_threshold), tuple(devices), own, id(extra))
    return _FNS.get(key, lambda: make_chunk_fn(ex, tracks, drawn, tolerance, moving_threshold, devices, extra),
                    ex, extra)


def world_of(ex, tracks, values, robot_cfg, s, worlds=None):
    """Scenario ``s``'s world: the base world with its obstacles ``tracks[s]`` (None: the
    base obstacles), its own fields ``worlds[name][s]`` (:data:`WORLD_FIELDS`; None or
    empty: the base world's) and its drawn model errors ``values[name][s]`` applied
    (empty: none). Traced; shared by the chunk function and the tuner's gradient path."""
    at = lambda tree: None if tree is None else jax.tree.map(lambda x: x[s], tree)  # noqa: E731
    return world_with(ex, at(tracks), {k: v[s] for k, v in (values or {}).items()}, robot_cfg,
                      None if not worlds else {k: at(v) for k, v in worlds.items()})


def world_with(ex, track, value, robot_cfg, own=None):
    """One scenario's world from its own entries (:func:`world_of` after the indexing): its
    obstacle track (None: the base obstacles), its World fields ``own`` and its drawn values."""
    world = ex.world if track is None else dataclasses.replace(ex.world, obstacles=track)
    if own:
        world = dataclasses.replace(world, **own)
    if value:
        world = mismatch_lib.apply(world, value, robot_cfg, t_erg=ex.t_erg)
    return world


def true_robot(ex):
    """The base config's true robot (``[plant.robot]``): what mismatch fields not drawn keep."""
    return settings.robot_config(ex.config.plant["robot"])


class ChunkFn:
    """A compiled chunk: ``fn(params, tracks, keys, values, worlds, p_idx, s_idx)`` → metrics of
    the pairs ``(p_idx[i], s_idx[i])``. Two programs: a gather of each pair's parameter set,
    key, drawn values and world (small, one per input shape), and the rollouts of the
    gathered pairs, whose shapes are the chunk's and the tracks' (S people's, one copy: each
    rollout reads its own row update by update, :class:`~erg_jax.sim.rollout.SharedTracks`),
    not P: a tuner's generations, its validation and a race's rounds of one experiment run one
    compiled rollout program (at one chunk size, :func:`plan`)."""

    def __init__(self, pairs, take):
        self._pairs, self._take = pairs, take

    def gathered(self, params, tracks, keys, values, worlds, p_idx, s_idx) -> tuple:
        """The rollout program's inputs: the pairs' parameter sets, the tracks whole, the pairs'
        scenario rows, keys, drawn values and worlds (leading axis: the chunk, but the tracks')."""
        return ((self._take(params, p_idx), tracks, jnp.asarray(s_idx))
                + self._take((keys, values, worlds), s_idx))

    def __call__(self, *args):
        return self._pairs(*self.gathered(*args))

    def lower(self, *args):
        """The rollout program lowered for these inputs' chunk (``.compile().memory_analysis()``:
        what a chunk of this size needs: its gathered inputs, outputs and temporaries)."""
        return self._pairs.lower(*self.gathered(*args))


def make_chunk_fn(ex, tracks, drawn, tolerance, moving_threshold, devices, extra=None) -> ChunkFn:
    """A new jitted chunk function of ``ex`` (what :func:`evaluate` compiles and caches):
    ``fn(params_batch, tracks, keys, values, worlds, p_idx, s_idx)`` → metrics per pair
    (:class:`ChunkFn`). ``drawn``: the names of the mismatch fields drawn; ``extra(rec, world)``:
    more metrics."""
    setup = _setup(ex, tracks)
    body_mass = jnp.asarray(ex.body_mass, ex.dtype)
    energy_limit = jnp.asarray(ex.energy_limit, ex.dtype)
    ref_start = jnp.asarray(ex.ref_start)
    robot_cfg = true_robot(ex) if drawn else None  # static: the payload fields not drawn
    # ex.world is closed over (in world_of): an mjx.Model as a jit argument costs ~1 s per call

    def one(p, tracks, s, key, value, own):
        track = None if tracks is None else simulate.SharedTracks(tracks, s)  # read in place, never copied
        sc = world_with(ex, track, value, robot_cfg, own)
        starts = ref_start if not own or "ref_start" not in own else own["ref_start"]
        bm, el = body_mass, energy_limit
        if own and "obstacles" in own:  # a world's own static obstacles are inanimate: no body region
            bm = el = None
        if extra is None:  # the metrics as running reductions: no record is stacked
            return simulate.rollout(p, sc, key, setup, metrics_lib.Running(starts, tolerance, ex.t_erg, bm, el,
                                                                           moving_threshold))
        rec = simulate.rollout(p, sc, key, setup)
        out = metrics_lib.as_running(metrics_lib.summarize(rec, starts, tolerance, ex.t_erg, bm, el, moving_threshold))
        more = extra(rec, sc)
        clash = sorted(set(more) & set(out))
        if clash:
            raise ErgJaxError(f"extra: {clash[0]!r} is already a metric of summarize; name it otherwise")
        return {**out, **more}

    def take(tree, idx):
        return jax.tree.map(lambda x: x[idx], tree)

    batched = jax.vmap(one, in_axes=(0, None, 0, 0, 0, 0))
    if len(devices) > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        mesh = Mesh(np.asarray(devices), ("pairs",))
        split = NamedSharding(mesh, PartitionSpec("pairs"))
        whole = NamedSharding(mesh, PartitionSpec())  # the tracks: on every device
        return ChunkFn(jax.jit(batched, in_shardings=(split, whole, split, split, split, split), out_shardings=split),
                       jax.jit(take, out_shardings=split))
    return ChunkFn(jax.jit(batched), jax.jit(take))


def evaluate(
    ex,
    params,
    tracks=None,
    keys=None,
    *,
    mismatch: dict | None = None,
    worlds: dict | None = None,
    chunk: int | None = None,
    budget: int | None = None,
    devices=None,
    chunks: Iterable[int] | None = None,
    on_chunk: Callable[[int, dict, float], None] | None = None,
    tolerance: float | None = None,
    moving_threshold: float | None = None,
    extra: Callable | None = None,
) -> dict:
    """Metrics [P, S, ...] of every pair (see the module docstring).

    params: Params with a leading axis P. tracks: Obstacles tracks (S, T, ...)
    or None (the base scenario's obstacles). keys: (S,) rollout keys
    (default: ``jax.random.key(s)``). mismatch: ``{name: (S,) values}`` of drawn
    model errors (:func:`erg_jax.sim.mismatch.draw`; units of
    :data:`erg_jax.sim.mismatch.FIELDS`), or None. worlds: per-scenario World fields
    (see the module docstring and :func:`check_worlds`), or None. S is the tracks'
    leading axis, else the worlds', else the mismatch values' length, else 1 (all that
    are given must agree). chunks: which chunk indices to compute
    (default all); on_chunk(i, metrics, seconds) is called with each finished
    chunk's metrics (numpy, flat over its pairs, in their own dtypes).

    With every chunk computed, each metric keeps its dtype (counts int, flags
    bool). Where ``chunks`` leaves some out, every metric comes back as float64
    with NaN in the pairs not computed (a count or a flag as 0.0 / 1.0), so an
    uncomputed entry can never pass for a zero or a False. extra: more reductions of each
    rollout (see the module docstring), or None.
    """
    n_params = jax.tree.leaves(params)[0].shape[0]
    mismatch = mismatch or {}
    worlds = check_worlds(ex, worlds, tracks)
    lengths = sorted({int(np.shape(v)[0]) if np.ndim(v) else -1 for v in mismatch.values()})
    n_worlds = None if worlds is None else int(jax.tree.leaves(worlds)[0].shape[0])
    if tracks is not None:
        n_scen = jax.tree.leaves(tracks)[0].shape[0]
        if n_worlds is not None and n_worlds != n_scen:
            raise ErgJaxError(f"worlds: {n_worlds} scenarios, the tracks {n_scen}: one world per scenario")
    elif n_worlds is not None:
        n_scen = n_worlds
    else:
        n_scen = lengths[-1] if lengths else 1
    if lengths and lengths != [n_scen]:
        raise ErgJaxError(f"mismatch: every drawn field needs one value per scenario ({n_scen}), got lengths "
                          f"{lengths} for {sorted(mismatch)}")
    unknown = sorted(set(mismatch) - {f.name for f in mismatch_lib.FIELDS})
    if unknown:
        raise ErgJaxError(f"mismatch: {unknown[0]!r} is not a mismatch field; allowed: "
                          f"{[f.name for f in mismatch_lib.FIELDS]}")
    keys = jax.vmap(jax.random.key)(jnp.arange(n_scen)) if keys is None else keys
    pl = plan(ex, n_params, n_scen, tracks, chunk, budget, devices, worlds, record=extra is not None)
    tol = ex.config.metrics["target_tolerance"] if tolerance is None else tolerance
    thr = ex.shape.moving_threshold if moving_threshold is None else moving_threshold
    if thr != ex.shape.moving_threshold:  # the record's moving_margin is measured against the shape's
        raise InputError("moving_threshold", thr, f"must be the experiment's metrics.moving_threshold = "
                         f"{ex.shape.moving_threshold} m/s (the rollout measures moving_margin against it): "
                         "set it in the config")
    drawn = tuple(f.name for f in mismatch_lib.FIELDS if f.name in mismatch)  # FIELDS order: one key per set
    values = {k: jnp.asarray(np.asarray(mismatch[k], np.float64)) for k in drawn}
    fn = _chunk_fn(ex, tracks, drawn, tol, thr, pl.devices, () if worlds is None else tuple(sorted(worlds)), extra)
    todo = range(pl.n_chunks) if chunks is None else sorted(set(chunks))
    bad = [i for i in todo if not 0 <= i < pl.n_chunks]
    if bad:
        raise ErgJaxError(f"chunks: {bad[0]} is not a chunk index; allowed: 0..{pl.n_chunks - 1}")
    partial = len(todo) < pl.n_chunks

    import time

    out = None
    for i in todo:
        start = i * pl.chunk
        idx = np.arange(start, start + pl.chunk)
        valid = idx < pl.n_pairs
        idx = np.where(valid, idx, start)  # pad with the chunk's first pair
        t0 = time.perf_counter()
        res = fn(params, tracks, keys, values, worlds, jnp.asarray(idx // n_scen), jnp.asarray(idx % n_scen))
        res = jax.tree.map(lambda x: np.asarray(x)[valid], res)
        seconds = time.perf_counter() - t0
        if on_chunk is not None:
            on_chunk(i, res, seconds)
        if out is None:
            # every pair is written below unless `partial`: then NaN marks the ones not computed
            out = {k: np.full((pl.n_pairs,) + v.shape[1:], np.nan) if partial
                   else np.empty((pl.n_pairs,) + v.shape[1:], v.dtype) for k, v in res.items()}
        for k, v in res.items():
            out[k][start:start + v.shape[0]] = v
    if out is None:
        return {}
    return {k: v.reshape((n_params, n_scen) + v.shape[1:]) for k, v in out.items()}


def evaluate_pairs(ex, params, tracks, keys, p_idx, s_idx, *, mismatch: dict | None = None,
                   chunk: int | None = None) -> dict:
    """Metrics of the given (parameter set, scenario) pairs only: ``p_idx`` and ``s_idx`` (n,)
    into ``params`` (leading axis P) and ``tracks`` / ``keys`` / ``mismatch`` (leading axis S);
    each metric (n, ...), numpy. Chunks of ``chunk`` pairs (the last padded with its first
    pair). With P and S fixed, any subset of pairs runs one compiled chunk function: what a
    race asks for (:mod:`erg_jax.batch.search.racing`), round after round, without a compile each."""
    p_idx, s_idx = np.asarray(p_idx, np.int64), np.asarray(s_idx, np.int64)
    if p_idx.shape != s_idx.shape or p_idx.ndim != 1 or p_idx.size == 0:
        raise ErgJaxError(f"evaluate_pairs: p_idx and s_idx must be non-empty and of one length, got "
                          f"{p_idx.shape} and {s_idx.shape}")
    mismatch = mismatch or {}
    drawn = tuple(f.name for f in mismatch_lib.FIELDS if f.name in mismatch)
    values = {k: jnp.asarray(np.asarray(mismatch[k], np.float64)) for k in drawn}
    n_scen = jax.tree.leaves(tracks)[0].shape[0]
    size = int(chunk) if chunk else 1 << (p_idx.size - 1).bit_length()  # as plan rounds: one program
    pl = plan(ex, jax.tree.leaves(params)[0].shape[0], n_scen, tracks, size)
    fn = _chunk_fn(ex, tracks, drawn, ex.config.metrics["target_tolerance"], ex.shape.moving_threshold, pl.devices)
    out = None
    for start in range(0, p_idx.size, pl.chunk):
        p, sc = p_idx[start:start + pl.chunk], s_idx[start:start + pl.chunk]
        valid = p.size
        p = np.concatenate([p, np.full(pl.chunk - valid, p[0])])
        sc = np.concatenate([sc, np.full(pl.chunk - valid, sc[0])])
        res = fn(params, tracks, keys, values, None, jnp.asarray(p), jnp.asarray(sc))
        res = jax.tree.map(lambda x: np.asarray(x)[:valid], res)
        if out is None:
            out = {k: np.empty((p_idx.size,) + v.shape[1:], v.dtype) for k, v in res.items()}
        for k, v in res.items():
            out[k][start:start + valid] = v
    return out


def check_worlds(ex, worlds: dict | None, tracks=None) -> dict | None:
    """``worlds`` checked before compiling and made into arrays of the experiment's dtype
    (``ref_start`` int32), or None. Raises :class:`~erg_jax.errors.ErgJaxError` naming the
    field: an unknown one, leading axes that differ, shapes other than q0 (S, 7), ref_q
    (S, K, 7), ref_start (S, K) with K ≥ 1, obstacles an Obstacles of (S, N, ...) static
    fields; static obstacles with moving ones (a base experiment with people, or ``tracks``)."""
    if not worlds:
        return None
    from erg_jax.law.params import Obstacles

    unknown = sorted(set(worlds) - set(WORLD_FIELDS))
    if unknown:
        raise ErgJaxError(f"worlds: {unknown[0]!r} is not a World field a scenario may carry; allowed: "
                          f"{list(WORLD_FIELDS)}")
    n_joints = int(np.shape(ex.world.q0)[0])
    out = {}
    for k in WORLD_FIELDS:
        if k not in worlds:
            continue
        v = worlds[k]
        if k == "obstacles":
            if not isinstance(v, Obstacles):
                raise ErgJaxError(f"worlds['obstacles']: must be an Obstacles with a leading axis S, got "
                                  f"{type(v).__name__}")
            if tracks is not None or ex.shape.moving_obstacles:
                raise ErgJaxError("worlds['obstacles']: static per-scenario obstacles need a base experiment "
                                  "without moving obstacles (no people, no tracks)")
            want = {"wall_normal": 3, "wall_offset": 2, "sphere_center": 3, "sphere_radius": 2, "capsule_start": 3,
                    "capsule_end": 3, "capsule_radius": 2}
            for name, nd in want.items():
                a = np.shape(getattr(v, name))
                if len(a) != nd or (nd == 3 and a[-1] != 3):
                    raise ErgJaxError(f"worlds['obstacles'].{name}: shape {a}, must be (S, N" + (", 3)" if nd == 3
                                                                                              else ")"))
            out[k] = jax.tree.map(lambda x: jnp.asarray(x, ex.dtype), v)
        elif k == "ref_start":
            a = np.asarray(v)
            if a.ndim != 2 or a.shape[1] < 1 or a.dtype.kind not in "iu":
                raise ErgJaxError(f"worlds['ref_start']: shape {a.shape} of {a.dtype}, must be (S, K) integers, K ≥ 1")
            down = np.argwhere(np.diff(a, axis=1) < 0)
            if down.size:
                s_, j = (int(x) for x in down[0])
                raise ErgJaxError(f"worlds['ref_start'][{s_}] = {a[s_].tolist()}: the starts must not decrease "
                                  f"(entry {j + 1} is below entry {j})")
            out[k] = jnp.asarray(a, jnp.int32)
        else:
            a = np.shape(v)
            shape_ok = (len(a) == 2 and a[1] == n_joints) if k == "q0" else (len(a) == 3 and a[2] == n_joints
                                                                              and a[1] >= 1)
            if not shape_ok:
                raise ErgJaxError(f"worlds[{k!r}]: shape {a}, must be " + (f"(S, {n_joints})" if k == "q0" else
                                                                          f"(S, K, {n_joints}), K ≥ 1"))
            out[k] = jnp.asarray(v, ex.dtype)
    sizes = {k: int(v.shape[0]) for k, v in out.items() if k != "obstacles"}
    if "obstacles" in out:
        sizes.update({f"obstacles.{n}": int(np.shape(x)[0]) for n, x in vars(out["obstacles"]).items()})
    if len(set(sizes.values())) != 1:
        raise ErgJaxError(f"worlds: every field needs the same leading axis S (one entry per scenario), got {sizes}")
    if "ref_q" in out and "ref_start" in out and out["ref_q"].shape[1] != out["ref_start"].shape[1]:
        raise ErgJaxError(f"worlds: ref_q has {out['ref_q'].shape[1]} references, ref_start "
                          f"{out['ref_start'].shape[1]}: one start per reference")
    base_k = int(np.shape(ex.world.ref_start)[0])
    for k, other in (("ref_q", "ref_start"), ("ref_start", "ref_q")):
        if k in out and other not in out and out[k].shape[1] != base_k:
            raise ErgJaxError(f"worlds: {k} has {out[k].shape[1]} references, the base world {base_k}: give {other} "
                              f"too")
    return out


def field_of(name: str) -> tuple[str, int | None]:
    """A knob's Params field and element: ``"kappa_s"`` → ("kappa_s", None),
    ``"kp[3]"`` → ("kp", 3) (indices from 0, as in the config's arrays and its errors)."""
    m = re.fullmatch(r"(\w+)\[(\d+)\]", name)
    return (m[1], int(m[2])) if m else (name, None)


def stack_params(base, values: dict) -> object:
    """A Params batch: ``base`` repeated P times with the named knobs set to
    ``values[name]`` ((P,) arrays). Names are :class:`~erg_jax.law.params.Params` fields
    (a scalar field, or a vector field set whole) or one element of a vector
    field, ``"kp[3]"`` (element 3 from 0: the fourth joint)."""
    sizes = {len(np.asarray(v)) for v in values.values()}
    if len(sizes) != 1:
        raise ErgJaxError(f"stack_params: every value list needs the same length, got {sorted(sizes)}")
    certificate.check_knobs(base, values)
    n = sizes.pop()
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), base)
    fields = {}
    for name, v in values.items():
        field, index = field_of(name)
        if not hasattr(base, field):
            raise ErgJaxError(f"stack_params: {name!r} is not a Params field")
        ref = getattr(base, field)
        v = jnp.asarray(np.asarray(v, np.float64), ref.dtype)
        if index is None:
            fields[field] = jnp.broadcast_to(v.reshape((n,) + (1,) * ref.ndim), (n,) + ref.shape)
        else:
            if ref.ndim != 1 or not 0 <= index < ref.shape[0]:
                raise ErgJaxError(f"stack_params: {name!r}: {field} has shape {ref.shape}, no element {index}")
            cur = fields.get(field, getattr(batch, field))
            fields[field] = cur.at[:, index].set(v)
    return dataclasses.replace(batch, **fields)


def set_params(base, values: dict) -> object:
    """One Params with the named knobs (as for :func:`stack_params`) set to scalars
    (traced values allowed: used to differentiate through a rollout)."""
    certificate.check_knobs(base, values)
    fields = {}
    for name, v in values.items():
        field, index = field_of(name)
        ref = fields.get(field, getattr(base, field))
        v = jnp.asarray(v, ref.dtype)
        fields[field] = v if index is None else ref.at[index].set(v)
    return dataclasses.replace(base, **fields)
