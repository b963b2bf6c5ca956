"""The falsifier: a search of static worlds for a violation of the limits a config's DSM guards.

    erg-jax falsify CONFIG [--set key=value ...] [--n N] [--method random|cmaes] [--seed S]
                    [--ranges FILE] [--chunk C] [--out DIR] [--resume] [--force]

A world is a start at rest, joint reference steps and static obstacles, drawn in the
ranges of :data:`RANGES` (defaults below; a TOML file of the same keys, ``--ranges``,
narrows them) and judged as every rollout here is: by the plant at 1 kHz, with the
true robot's capsules (``plant.robot.link_radii``). The config's own references
and static obstacles are cleared (:data:`CLEARED`, applied before the user's
``--set``) and replaced by the drawn ones, its q0 by the drawn start; everything
else (controller, plant, duration, dtype) is the config's. A world *violates* when any
limit the config's DSM guards (:func:`erg_jax.batch.limits.guarded`) is exceeded,
or its rollout goes non-finite.

World parameterisation: one point ``u`` of the unit cube [0, 1]^d, mapped the same way
in both methods (:class:`Layout` names its coordinates), d = 7 + 8 K + 3 Nw + 5 Ns + 8 Nc:

- q0 (7): uniform in [q_lo + q0_margin, q_hi − q0_margin], q_lo/q_hi the intersection
  of ``erg.q_min``/``erg.q_max`` with the Panda's published range.
- K reference steps (7 + 1 each): joint targets uniform in [q_lo + reference_margin,
  q_hi − reference_margin] and within ``step_max`` of the previous target (q0 for the
  first); update indices one per equal slot of [step_start, step_end] × duration
  (distinct, increasing).
- Nw walls (3 each): the normal's azimuth uniform in [wall_azimuth_min, max], its
  elevation uniform in sine over [wall_elevation_min, max] (uniform directions on the
  sphere for −90..90°), the gap uniform in [wall_gap_min, max]; the offset is set so the
  arm's capsules at q0 are exactly ``gap`` from the wall (admissible side c·p ≤ d).
- Ns spheres (5 each): centre uniform in the box [center_min, center_max], radius and
  clearance uniform in their ranges.
- Nc capsules (8 each): centre in the box, axis direction uniform on the sphere (2),
  length, radius and clearance uniform in their ranges.

The counts K, Nw, Ns, Nc are static shapes, fixed per run by the ranges. Only the
obstacle classes the DSM guards get obstacles (walls: ``wall``; spheres: ``sphere``;
capsules: ``cylinder``): by default one of each guarded class, none of the others;
asking for obstacles of an unguarded class is an error.

Admissible starts, by construction (no world is rejected): at rest at q0 every
plant margin is ≥ 0 (:func:`erg_jax.sim.rollout.plant_margins`) and the true robot's
gravity torque is within τ_max. Joint range and speeds hold by the ranges; torque:
where the holding torque at the drawn q0 (the controller's g(q0), which it commands,
and the true robot's) exceeds ``hold_torque`` × τ_max, q0 is pulled towards the
config's own q0 along the straight line, to the first of 16 equally spaced points
that holds (the config's q0 itself is checked before anything compiles); walls get
their offset from the arm (above); a sphere or capsule whose surface is nearer than
its clearance to the arm's capsules at q0 is pushed away along the line of closest
points, to the first point of a 64-point grid out to 8 m where it has the clearance,
refined by 16 bisections keeping the clear end (a box within ±2 m makes the grid's
end always clear). Every world's start margins are computed and recorded
(``world.start_margin``); a world without them would be refused before evaluation.

Methods, each with the same budget of N rollouts:

- ``random``: world i is drawn from (seed, i) alone (numpy's PCG64 seeded with
  ``[seed, i]``), so it does not depend on N or on the chunking.
- ``cmaes``: CMA-ES (:func:`erg_jax.batch.tune.cmaes_init`, ``cmaes_ask``,
  ``cmaes_step``, ranked by :func:`erg_jax.batch.tune.rank`) on the unit cube,
  minimising the guarded plant margin (the smallest scaled margin of the guarded
  classes, ``guarded_margin``; a non-finite rollout ranks as the most violating;
  a point outside the cube is evaluated at its clipped twin and ranked by its margin
  plus its distance outside), from the cube's centre with σ = 0.3 and Hansen's
  population 4 + ⌊3 ln d⌋; each population is one :func:`erg_jax.batch.evaluate.evaluate`
  call. The last generation is evaluated whole (one compiled shape) and only its
  first rollouts up to N are kept.

The results folder is a sweep's (:mod:`erg_jax.batch.store`): ``manifest.json``
(command ``erg-jax falsify``, config, overrides, ranges, method, seed, layout,
versions, device, plan, timings, fingerprint), ``chunks/`` (one per chunk of worlds,
one per generation for cmaes; ``--resume`` keeps them under
:func:`erg_jax.batch.store.check_resume`), ``metrics.parquet`` (one row per world: every
metric, ``guarded_margin``, ``violation``, the world's parameters as ``world.*``
columns), ``summary.json`` (``falsify``: the violation rate with its exact
Clopper–Pearson interval, per-class counts, the worst margin and its world, the
rollouts until the first violation; and the sweep summary of the one parameter set),
the plots of :func:`erg_jax.batch.report.plots` and ``falsify.png``. ``erg-jax report``,
``replay`` and ``viz`` read it as a sweep's.

The plant: both backends. Static obstacles are not part of either plant's physics
(the MJX model holds only people as contact geoms, :func:`erg_jax.law.robot.load_mjmodel`):
on both they are judged geometrically, so per-scenario worlds are arguments to one
compiled function either way. The JAX plant is the practical one on a CPU.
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
from erg_jax.batch import limits, stats, store
from erg_jax.errors import ConfigError, ErgJaxError, InputError
from erg_jax.fields import Checker, Section, integer, number, vector
from erg_jax.law import robot as robot_lib
from erg_jax.sim.rollout import VIOLATIONS as _VIOLATIONS

__all__ = ["RANGES", "METHODS", "CLEARED", "Layout", "load_ranges", "check_config", "unit_points", "generator",
           "make_generator", "run", "replay", "summary_lines", "GENERATOR"]

METHODS = ("random", "cmaes")
#: Overrides applied before the user's: the drawn worlds replace these.
CLEARED = ("scenario.references=[]", "scenario.walls=[]", "scenario.spheres=[]", "scenario.capsules=[]")
DEFAULT_N = 256
#: rollouts per chunk on a CPU unless --chunk (elsewhere: as many as fit). Measured on this project's 2-core CPU,
#: exp3's 6.5 s worlds: 0.39 s per rollout in chunks of 8, 0.35 at 16, 0.36 at 32, 0.57 at 64
DEFAULT_CPU_CHUNK = 16
PULL_STEPS = 16  # points from the drawn q0 to the config's q0 (holding torque)
RAY = 8.0  # m: how far an obstacle may be pushed away from the arm
GRID = 64  # points on that ray
BISECT = 16  # bisections between the last grid point without clearance and the first with it
SIGMA0 = 0.3  # CMA-ES initial step size (unit cube), from its centre
NONFINITE_RANK = -1e9  # a non-finite rollout's margin for CMA-ES ranking: the most violating

GENERATOR = ("admissible by construction: q0 pulled towards the config's q0 where its holding torque exceeds "
             f"hold_torque x tau_max ({PULL_STEPS} points), walls offset by their gap from the arm's capsules at q0, "
             f"spheres and capsules pushed away from the arm along the line of closest points until clear by their "
             f"gap ({GRID}-point grid to {RAY:g} m, {BISECT} bisections); none rejected")


def _pairs(r: dict, c: Checker, prefix: str) -> None:
    for lo, hi in (("wall_azimuth_min", "wall_azimuth_max"), ("wall_elevation_min", "wall_elevation_max"),
                   ("wall_gap_min", "wall_gap_max"), ("sphere_radius_min", "sphere_radius_max"),
                   ("sphere_gap_min", "sphere_gap_max"), ("capsule_radius_min", "capsule_radius_max"),
                   ("capsule_length_min", "capsule_length_max"), ("capsule_gap_min", "capsule_gap_max"),
                   ("step_start", "step_end")):
        if not r[lo] <= r[hi]:
            c.fail(f"{prefix}.{hi}", r[hi], f"must be >= {prefix}.{lo} = {r[lo]}")
    for i in range(3):
        if not r["center_min"][i] <= r["center_max"][i]:
            c.fail(f"{prefix}.center_max[{i}]", r["center_max"][i],
                   f"must be >= {prefix}.center_min[{i}] = {r['center_min'][i]}")


#: The ranges worlds are drawn in (a --ranges file narrows them: same keys, top level).
RANGES = Section("ranges", "the ranges the falsifier draws its static worlds in", [
    number("q0_margin", 0.2, "rad", "the start q0 is uniform in [q_lo + margin, q_hi - margin] per joint (q_lo, q_hi: "
           "erg.q_min/q_max within the Panda's published range)", gt=0.0, le=1.5),
    number("hold_torque", 0.9, "1", "largest holding torque at the start, as a fraction of tau_max (the controller's "
           "g(q0) and the true robot's): a q0 beyond it is pulled towards the config's q0", gt=0.0, le=1.0),
    integer("references", 2, "steps", "joint reference steps per world", ge=1, le=8),
    number("reference_margin", 0.05, "rad", "reference targets are uniform in [q_lo + margin, q_hi - margin]",
           ge=0.0, le=1.5),
    number("step_max", 6.0, "rad", "largest change of one joint from the previous target (q0 for the first); "
           "6 rad: anywhere in the range", gt=0.0),
    number("step_start", 0.05, "1", "the steps start in [step_start, step_end] x scenario.duration, one per equal "
           "slot", ge=0.0, lt=1.0),
    number("step_end", 0.6, "1", "see step_start", gt=0.0, le=1.0),
    integer("walls", None, "walls", "walls per world (default: 1 if erg.dsm guards walls, else 0)", ge=0, le=4),
    number("wall_azimuth_min", 0.0, "deg", "the wall normal's azimuth about z, uniform in [min, max]",
           ge=-360.0, le=360.0),
    number("wall_azimuth_max", 360.0, "deg", "see wall_azimuth_min", ge=-360.0, le=360.0),
    number("wall_elevation_min", -90.0, "deg", "the wall normal's elevation, uniform in its sine over [min, max] "
           "(-90..90: uniform directions; the normal points into the forbidden side)", ge=-90.0, le=90.0),
    number("wall_elevation_max", 90.0, "deg", "see wall_elevation_min", ge=-90.0, le=90.0),
    number("wall_gap_min", 0.03, "m", "the wall's distance from the arm's capsules at q0, uniform in [min, max]",
           gt=0.0, le=1.0),
    number("wall_gap_max", 0.3, "m", "see wall_gap_min", gt=0.0, le=1.0),
    integer("spheres", None, "spheres", "static spheres per world (default: 1 if erg.dsm guards spheres, else 0)",
            ge=0, le=4),
    vector("center_min", [-0.8, -0.8, 0.0], 3, "m", "corner of the box sphere and capsule centres are drawn in "
           "(base frame)", ge=-2.0, le=2.0),
    vector("center_max", [0.8, 0.8, 1.2], 3, "m", "the box's other corner", ge=-2.0, le=2.0),
    number("sphere_radius_min", 0.03, "m", "sphere radius, uniform in [min, max]", ge=0.0, le=0.5),
    number("sphere_radius_max", 0.15, "m", "see sphere_radius_min", ge=0.0, le=0.5),
    number("sphere_gap_min", 0.03, "m", "a sphere's least clearance from the arm's capsules at q0, uniform in "
           "[min, max] (one drawn nearer is pushed away)", gt=0.0, le=0.5),
    number("sphere_gap_max", 0.3, "m", "see sphere_gap_min", gt=0.0, le=0.5),
    integer("capsules", None, "capsules", "static capsules per world (default: 1 if erg.dsm guards cylinders, else 0)",
            ge=0, le=4),
    number("capsule_radius_min", 0.03, "m", "capsule radius, uniform in [min, max]", ge=0.0, le=0.5),
    number("capsule_radius_max", 0.1, "m", "see capsule_radius_min", ge=0.0, le=0.5),
    number("capsule_length_min", 0.1, "m", "capsule axis length, uniform in [min, max]", ge=0.0, le=1.0),
    number("capsule_length_max", 0.6, "m", "see capsule_length_min", ge=0.0, le=1.0),
    number("capsule_gap_min", 0.03, "m", "a capsule's least clearance from the arm's capsules at q0, uniform in "
           "[min, max] (one drawn nearer is pushed away)", gt=0.0, le=0.5),
    number("capsule_gap_max", 0.3, "m", "see capsule_gap_min", gt=0.0, le=0.5),
], check=_pairs)

#: erg.dsm term that guards each obstacle class (limits.GUARDS)
_CLASS_TERM = {"walls": "wall", "spheres": "sphere", "capsules": "cylinder"}


def load_ranges(path=None) -> tuple[dict, str | None]:
    """(checked ranges, the file's text or None): :data:`RANGES`' defaults, narrowed by the
    TOML file ``path`` (its keys at top level); a bad key or value is a ConfigError naming it."""
    if path is None:
        return RANGES.validate({}, Checker("<default ranges>")), None
    path = pathlib.Path(path)
    if not path.is_file():
        raise ConfigError("--ranges", str(path), "must be an existing TOML file of ranges")
    text = path.read_text()
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("<file>", str(path), f"is not valid TOML: {e}", str(path)) from None
    return RANGES.validate(raw, Checker(str(path))), text


def joint_range(cfg) -> tuple[np.ndarray, np.ndarray]:
    """(q_lo, q_hi) (7,) rad: the config's erg.q_min/q_max within the Panda's published range."""
    return (np.maximum(np.asarray(cfg.erg["q_min"], np.float64), robot_lib.Q_MIN),
            np.minimum(np.asarray(cfg.erg["q_max"], np.float64), robot_lib.Q_MAX))


@dataclasses.dataclass(frozen=True)
class Layout:
    """The static shape of a run's worlds: K reference steps, Nw walls, Ns spheres, Nc capsules."""

    references: int
    walls: int
    spheres: int
    capsules: int

    @property
    def dim(self) -> int:
        return 7 + 8 * self.references + 3 * self.walls + 5 * self.spheres + 8 * self.capsules

    @property
    def coordinates(self) -> list[str]:
        """The name of each unit-cube coordinate, in order."""
        out = [f"q0[{j}]" for j in range(7)]
        for k in range(self.references):
            out += [f"ref{k + 1}.q[{j}]" for j in range(7)] + [f"ref{k + 1}.time"]
        for i in range(self.walls):
            out += [f"wall{i + 1}.{x}" for x in ("azimuth", "elevation", "gap")]
        for i in range(self.spheres):
            out += [f"sphere{i + 1}.center[{j}]" for j in range(3)] + [f"sphere{i + 1}.{x}" for x in ("radius", "gap")]
        for i in range(self.capsules):
            out += ([f"capsule{i + 1}.center[{j}]" for j in range(3)]
                    + [f"capsule{i + 1}.{x}" for x in ("azimuth", "elevation", "length", "radius", "gap")])
        return out


def _slots(cfg, ranges) -> tuple[np.ndarray, int, int]:
    """(edges, a, b): reference step k starts at an ERG update in [edges[k], edges[k + 1])
    (K + 1 edges), equal slots of the updates a..b that [step_start, step_end] × duration spans."""
    n_up = round(cfg.scenario["duration"] / cfg.erg["t_erg"])
    a = math.ceil(ranges["step_start"] * n_up - 1e-9)
    b = min(math.floor(ranges["step_end"] * n_up + 1e-9), n_up - 1)
    k = ranges["references"]
    return np.asarray([a + (i * (b - a + 1)) // k for i in range(k + 1)], np.int64), a, b


def check_config(cfg, ranges: dict, source: str | None = None) -> Layout:
    """Cross-check the ranges with the config before anything compiles; the static layout.
    Errors (:class:`~erg_jax.errors.ConfigError`) name the key, its value and what is allowed."""
    c = Checker(source or "<ranges>")
    if cfg.human is not None:
        raise ConfigError("human", cfg.human.get("motion"), "falsify searches static worlds: remove the [human] "
                          "section (moving people) from the config", cfg.source)
    dsm = list(cfg.erg["dsm"])
    if not limits.guarded(dsm):
        raise ConfigError("erg.dsm", dsm, "guards no plant limit: nothing to falsify", cfg.source)
    counts = {}
    for name, term in _CLASS_TERM.items():
        v = ranges[name]
        if v is None:
            v = 1 if term in dsm else 0
        elif v > 0 and term not in dsm:
            c.fail(f"ranges.{name}", v, f"must be 0: the config's DSM does not guard them (erg.dsm = {dsm} has no "
                   f"{term!r}); only the obstacle classes it guards get obstacles")
        counts[name] = int(v)
    lo, hi = joint_range(cfg)
    for key in ("q0_margin", "reference_margin"):
        m = ranges[key]
        for j in range(7):
            if hi[j] - lo[j] < 2 * m:
                c.fail(f"ranges.{key}", m, f"must leave room in joint {j}'s range [{lo[j]:.4g}, {hi[j]:.4g}] rad: "
                       f"at most {(hi[j] - lo[j]) / 2:.4g}")
    _, a, b = _slots(cfg, ranges)
    if b - a + 1 < ranges["references"]:
        c.fail("ranges.references", ranges["references"], f"must be at most {max(b - a + 1, 0)}: the ERG updates "
               f"between step_start and step_end x scenario.duration ({a}..{b}) hold one step each")
    return Layout(ranges["references"], counts["walls"], counts["spheres"], counts["capsules"])


def unit_points(seed: int, indices, dim: int) -> np.ndarray:
    """(len(indices), dim) unit-cube points of random worlds: world i's from numpy's PCG64
    seeded with [seed, i] alone (independent of N and of chunking)."""
    return np.stack([np.random.default_rng([int(seed), int(i)]).random(dim) for i in indices]) if len(indices) \
        else np.zeros((0, dim))


# --------------------------------------------------------------------------- the world generator


def _home_check(ex, ranges) -> None:
    """The config's own q0 must be an admissible start (the generator pulls towards it)."""
    import jax.numpy as jnp

    from erg_jax.law import dynamics, governor

    q = ex.world.q0
    cap = ranges["hold_torque"] * robot_lib.TAU_MAX
    ctrl = np.asarray(governor.pd_torque(ex.params, q, jnp.zeros_like(q), q))
    true = np.asarray(dynamics.gravity(ex.world.plant.arm, q))
    lo, hi = joint_range(ex.config)
    qn = np.asarray(q, np.float64)
    for j in range(7):
        if not lo[j] < qn[j] < hi[j]:
            raise ConfigError(f"scenario.q0[{j}]", float(qn[j]), f"must be strictly inside [{lo[j]:.4g}, {hi[j]:.4g}] "
                              f"rad: falsify pulls drawn starts towards it", ex.config.source)
        for what, t in (("the controller's", ctrl), ("the true robot's", true)):
            if abs(t[j]) > cap[j]:
                raise ConfigError(f"scenario.q0[{j}]", float(qn[j]), f"{what} holding torque there is {t[j]:.3g} N·m, "
                                  f"over ranges.hold_torque x tau_max = {cap[j]:.3g} N·m: falsify pulls drawn starts "
                                  f"towards the config's q0, which must hold (raise ranges.hold_torque or change "
                                  f"scenario.q0)", ex.config.source)


_GENERATORS: dict = {}  # id(ex), ranges, layout → (ex, jitted generator): compiled once per shape


def generator(ex, ranges: dict, layout: Layout):
    """:func:`make_generator`'s function, made once per experiment, ranges and layout (a
    new jitted function would compile again)."""
    key = (id(ex), json.dumps(ranges, sort_keys=True), layout)
    hit = _GENERATORS.get(key)
    if hit is not None and hit[0] is ex:
        return hit[1]
    if len(_GENERATORS) >= 8:
        _GENERATORS.pop(next(iter(_GENERATORS)))
    _GENERATORS[key] = (ex, make_generator(ex, ranges, layout))
    return _GENERATORS[key][1]


def make_generator(ex, ranges: dict, layout: Layout):
    """The jitted map from unit-cube points ``u`` (S, d) to S worlds (see the module
    docstring): a dict with ``q0`` (S, 7), ``ref_q`` (S, K, 7), ``ref_start`` (S, K),
    ``obstacles`` (Obstacles with a leading axis S), ``columns`` (name → (S,) values: the
    world's parameters, ``world.*``), ``start_margins`` (S, 7) and ``admissible`` (S,)."""
    import jax
    import jax.numpy as jnp

    from erg_jax.law import dynamics, geometry, governor, navigation
    from erg_jax.law.dsm import obstacle_distances
    from erg_jax.law.params import Obstacles
    from erg_jax.sim import rollout as simulate

    dt = ex.dtype
    f = lambda x: jnp.asarray(np.asarray(x, np.float64), dt)  # noqa: E731
    r = ranges
    lo, hi = joint_range(ex.config)
    q0_lo, q0_hi = f(lo + r["q0_margin"]), f(hi - r["q0_margin"])
    r_lo, r_hi = f(lo + r["reference_margin"]), f(hi - r["reference_margin"])
    q_home = ex.world.q0
    cap = f(r["hold_torque"] * robot_lib.TAU_MAX)
    tau_max = f(robot_lib.TAU_MAX)
    params, arm, radii = ex.params, ex.world.plant.arm, ex.world.plant.link_radii
    r_pt = navigation.point_radii(radii)
    edges = _slots(ex.config, r)[0]
    t_erg = ex.t_erg
    step = f(r["step_max"])
    box_lo, box_hi = f(r["center_min"]), f(r["center_max"])
    ez = f([0.0, 0.0, 1.0])
    lin = lambda u, a, b: a + u * (b - a)  # noqa: E731
    deg = math.pi / 180.0

    def holds(q):
        zero = jnp.zeros_like(q)
        return (jnp.all(jnp.abs(governor.pd_torque(params, q, zero, q)) <= cap)
                & jnp.all(jnp.abs(dynamics.gravity(arm, q)) <= cap))

    def point_clear(pts, c):  # surface distance of point c to the arm's capsules, and the closest axis point
        d, pc = jax.vmap(lambda a, b: geometry.point_segment_distance(c, a, b))(pts[:-1], pts[1:])
        d = d - radii
        i = jnp.argmin(d)
        return d[i], pc[i]

    def segment_clear(pts, a, b):  # the same for segment [a, b]: distance, closest points on arm and segment
        d, pc, qc = jax.vmap(lambda s0, s1: geometry.segment_segment_distance(s0, s1, a, b))(pts[:-1], pts[1:])
        d = d - radii
        i = jnp.argmin(d)
        return d[i], pc[i], qc[i]

    def push(clear, need):
        """Smallest push t ≥ 0 with clear(t) ≥ need: the first of GRID + 1 points on [0, RAY]
        (t = 0 if already clear), refined by bisection keeping the clear end."""
        ts = jnp.linspace(0.0, RAY, GRID + 1).astype(dt)
        ok = jax.vmap(clear)(ts) >= need
        j = jnp.argmax(ok)

        def halve(_, ab):
            a, b = ab
            mid = 0.5 * (a + b)
            good = clear(mid) >= need
            return jnp.where(good, a, mid), jnp.where(good, mid, b)

        _, t = jax.lax.fori_loop(0, BISECT, halve, (ts[jnp.maximum(j - 1, 0)], ts[j]))
        return jnp.where(j > 0, t, jnp.zeros((), dt))

    def away(v):
        n = jnp.linalg.norm(v)
        return jnp.where(n > 1e-9, v / jnp.where(n > 1e-9, n, 1.0), ez)

    def one(u):
        u = u.astype(dt)
        pos = [0]

        def take(n):
            x = u[pos[0]:pos[0] + n]
            pos[0] += n
            return x

        cols = {}
        q_draw = lin(take(7), q0_lo, q0_hi)
        ts = jnp.linspace(1.0, 0.0, PULL_STEPS).astype(dt)
        cands = q_home[None, :] + ts[:, None] * (q_draw - q_home)[None, :]
        j = jnp.argmax(jax.vmap(holds)(cands))  # the last, the config's q0, holds (checked before)
        q0 = cands[j]
        cols.update({f"q0[{i}]": q0[i] for i in range(7)})
        cols["q0_pull"] = 1.0 - ts[j]
        refs, starts, prev = [], [], q0
        for k in range(layout.references):
            a, b = jnp.clip(prev - step, r_lo, r_hi), jnp.clip(prev + step, r_lo, r_hi)
            qk = lin(take(7), a, b)
            width = int(edges[k + 1] - edges[k])
            idx = int(edges[k]) + jnp.minimum(jnp.floor(take(1)[0] * width).astype(jnp.int32), width - 1)
            refs.append(qk)
            starts.append(idx)
            cols.update({f"ref{k + 1}.q[{i}]": qk[i] for i in range(7)})
            cols[f"ref{k + 1}.time"] = idx.astype(dt) * t_erg
            prev = qk
        pts = dynamics.points(arm, q0)  # (8, 3): the true robot's joint points at the start
        normals, offsets = [], []
        for i in range(layout.walls):
            w = take(3)
            az = lin(w[0], r["wall_azimuth_min"], r["wall_azimuth_max"]) * deg
            el = jnp.arcsin(jnp.clip(lin(w[1], math.sin(r["wall_elevation_min"] * deg),
                                         math.sin(r["wall_elevation_max"] * deg)), -1.0, 1.0))
            gap = lin(w[2], r["wall_gap_min"], r["wall_gap_max"])
            nrm = jnp.stack([jnp.cos(az) * jnp.cos(el), jnp.sin(az) * jnp.cos(el), jnp.sin(el)])
            off = jnp.max(pts @ nrm + r_pt) + gap  # the arm's capsules exactly `gap` inside
            normals.append(nrm)
            offsets.append(off)
            cols.update({f"wall{i + 1}.azimuth_deg": az / deg, f"wall{i + 1}.elevation_deg": el / deg,
                         f"wall{i + 1}.gap": gap, f"wall{i + 1}.offset": off,
                         **{f"wall{i + 1}.normal[{x}]": nrm[x] for x in range(3)}})
        centers, sradii = [], []
        for i in range(layout.spheres):
            s = take(5)
            c = lin(s[:3], box_lo, box_hi)
            rad = lin(s[3], r["sphere_radius_min"], r["sphere_radius_max"])
            gap = lin(s[4], r["sphere_gap_min"], r["sphere_gap_max"])
            direction = away(c - point_clear(pts, c)[1])
            t = push(lambda t, c=c, d=direction, rad=rad: point_clear(pts, c + t * d)[0] - rad, gap)
            c = c + t * direction
            centers.append(c)
            sradii.append(rad)
            cols.update({**{f"sphere{i + 1}.center[{x}]": c[x] for x in range(3)}, f"sphere{i + 1}.radius": rad,
                         f"sphere{i + 1}.gap": gap, f"sphere{i + 1}.push": t,
                         f"sphere{i + 1}.clearance": point_clear(pts, c)[0] - rad})
        c_start, c_end, cradii = [], [], []
        for i in range(layout.capsules):
            s = take(8)
            c = lin(s[:3], box_lo, box_hi)
            az, el = 2.0 * math.pi * s[3], jnp.arcsin(jnp.clip(2.0 * s[4] - 1.0, -1.0, 1.0))
            axis = jnp.stack([jnp.cos(az) * jnp.cos(el), jnp.sin(az) * jnp.cos(el), jnp.sin(el)])
            length = lin(s[5], r["capsule_length_min"], r["capsule_length_max"])
            rad = lin(s[6], r["capsule_radius_min"], r["capsule_radius_max"])
            gap = lin(s[7], r["capsule_gap_min"], r["capsule_gap_max"])
            a0, b0 = c - 0.5 * length * axis, c + 0.5 * length * axis
            _, pa, pb = segment_clear(pts, a0, b0)
            direction = away(pb - pa)
            t = push(lambda t, a0=a0, b0=b0, d=direction, rad=rad: segment_clear(pts, a0 + t * d, b0 + t * d)[0] - rad,
                     gap)
            a, b = a0 + t * direction, b0 + t * direction
            c_start.append(a)
            c_end.append(b)
            cradii.append(rad)
            cols.update({**{f"capsule{i + 1}.start[{x}]": a[x] for x in range(3)},
                         **{f"capsule{i + 1}.end[{x}]": b[x] for x in range(3)}, f"capsule{i + 1}.radius": rad,
                         f"capsule{i + 1}.length": length, f"capsule{i + 1}.gap": gap, f"capsule{i + 1}.push": t,
                         f"capsule{i + 1}.clearance": segment_clear(pts, a, b)[0] - rad})
        stack = lambda xs, shape: jnp.stack(xs) if xs else jnp.zeros(shape, dt)  # noqa: E731
        obstacles = Obstacles(
            wall_normal=stack(normals, (0, 3)), wall_offset=stack(offsets, (0,)),
            sphere_center=stack(centers, (0, 3)), sphere_radius=stack(sradii, (0,)),
            capsule_start=stack(c_start, (0, 3)), capsule_end=stack(c_end, (0, 3)), capsule_radius=stack(cradii, (0,)),
        )
        # the start's margins, as the rollout measures a plant state (at rest, holding torque commanded)
        wall_d, sph_d, cap_d = obstacle_distances(radii, pts, obstacles)
        zero = jnp.zeros_like(q0)
        margins = simulate.plant_margins(q0, zero, governor.pd_torque(params, q0, zero, q0), jnp.zeros((6,), dt),
                                         wall_d, jnp.concatenate([sph_d, cap_d]))
        admissible = jnp.all(margins >= 0.0) & jnp.all(jnp.abs(dynamics.gravity(arm, q0)) <= tau_max)
        cols["start_margin"] = jnp.min(margins)
        return {"q0": q0, "ref_q": jnp.stack(refs), "ref_start": jnp.stack(starts).astype(jnp.int32),
                "obstacles": obstacles, "columns": {f"world.{k}": v for k, v in cols.items()},
                "start_margins": margins, "admissible": admissible}

    return jax.jit(jax.vmap(one))


# --------------------------------------------------------------------------- running

_EXPERIMENTS: dict = {}  # (resolved config, backend) → Experiment: one compiled chunk function per config


def _experiment(cfg, backend):
    """The experiment of ``cfg``, built once per resolved config and backend (the
    evaluator's compiled functions are per experiment: a resume, a replay or a test in
    the same process then compiles nothing again)."""
    from erg_jax import config

    key = (json.dumps(cfg.as_dict(), sort_keys=True, default=str), backend)
    if key not in _EXPERIMENTS:
        if len(_EXPERIMENTS) >= 4:
            _EXPERIMENTS.pop(next(iter(_EXPERIMENTS)))
        _EXPERIMENTS[key] = config.build(cfg, backend=backend)
    return _EXPERIMENTS[key]


def _check_inputs(n, method, seed, chunk, population) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError("--n", n, "must be a positive number of rollouts")
    if method not in METHODS:
        raise InputError("--method", method, f"must be one of {list(METHODS)}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError("--seed", seed, "must be an integer >= 0")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise InputError("--chunk", chunk, "must be a positive number of rollouts")
    if population is not None and (isinstance(population, bool) or not isinstance(population, int) or population < 2):
        raise InputError("population", population, "must be an integer >= 2")


def _digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a, np.float64)).tobytes())
    return h.hexdigest()[:16]


def _evaluate(ex, gen, u, idx, chunk, guarded_idx):
    """Metrics (rows, ...) of the worlds of the unit points ``u`` (rows, d) with global
    indices ``idx``, and their chunk arrays (world columns, u, guarded margin, violation)."""
    import jax
    import jax.numpy as jnp

    from erg_jax.batch import evaluate

    w = gen(jnp.asarray(u))
    bad = np.flatnonzero(~np.asarray(w["admissible"]))
    if bad.size:  # by construction this cannot happen: a bug, never a finding
        i = int(idx[bad[0]])
        raise ErgJaxError(f"world {i}: the generator made a start that is not admissible (start margins "
                          f"{np.asarray(w['start_margins'][bad[0]]).round(4).tolist()}); refused before evaluation")
    worlds = {k: w[k] for k in ("q0", "ref_q", "ref_start", "obstacles")}
    params = jax.tree.map(lambda x: x[None], ex.params)
    keys = jax.vmap(jax.random.key)(jnp.asarray(np.asarray(idx)))
    m = evaluate.evaluate(ex, params, keys=keys, worlds=worlds, chunk=chunk)
    m = {k: np.asarray(v)[0] for k, v in m.items()}
    g = np.min(m["plant_margins"][:, guarded_idx], axis=1)
    viol = np.asarray(m["nonfinite"], bool).copy()
    for k in guarded_idx:
        viol |= np.asarray(m[_VIOLATIONS[k]]) > 0
    extra = {"u": np.asarray(u, np.float64), "guarded_margin": g, "violation": viol,
             **{k: np.asarray(v) for k, v in w["columns"].items()}}
    return m, extra


def default_out(cfg, method: str, seed: int, n: int, robot: str = "nominal") -> pathlib.Path:
    tail = "" if robot == "nominal" else f"-{robot}-robot"
    return pathlib.Path("results") / "falsify" / f"{cfg.name}-{method}-seed{seed}-n{n}{tail}"


def nominal_overrides(cfg) -> list[str]:
    """``--set`` overrides that make the plant the robot the controller models: ``[plant.robot]``
    = ``[robot]`` with ``link_radii`` = ``erg.link_radii``, no control latency, no ERG delay. A guarantee is a
    statement about the controller's own model; judged on another robot, a violation could be
    the model error's, not the guarantee's (``robot = "true"`` measures that)."""
    vals = {**cfg.robot, "link_radii": list(cfg.erg["link_radii"])}
    return [f"plant.robot.{k}={json.dumps(v)}" for k, v in vals.items()] + ["plant.latency=0", "plant.erg_delay=0"]


ROBOTS = ("nominal", "true")


def run(config_path, overrides=(), *, n: int = DEFAULT_N, method: str = "random", seed: int = 0, ranges=None,
        chunk: int | None = None, out=None, resume: bool = False, force: bool = False, quiet: bool = False,
        population: int | None = None, backend: str | None = None, robot: str = "nominal") -> dict:
    """Falsify the config ``config_path`` (with ``overrides``, as --set) on N static worlds
    into the results folder ``out`` (default results/falsify/<name>-<method>-seed<S>-n<N>);
    see the module docstring. ``ranges``: a ranges TOML file or None (the defaults);
    ``population``: CMA-ES population (default Hansen's); ``robot``: "nominal" (default:
    the plant is the controller's model, :func:`nominal_overrides`, appended after
    ``overrides``) or "true" (the config's ``[plant.robot]``: the physical capsules,
    friction, latency). Returns the summary's ``falsify`` part with ``out``."""
    import jax

    from erg_jax import config, provenance
    from erg_jax.batch import evaluate, sweep, tune

    _check_inputs(n, method, seed, chunk, population)
    if robot not in ROBOTS:
        raise ErgJaxError(f"robot = {robot!r}: must be one of {list(ROBOTS)}")
    overrides = list(overrides)
    cfg = config.load(config_path, list(CLEARED) + overrides)
    if robot == "nominal":
        overrides = overrides + nominal_overrides(cfg)
        cfg = config.load(config_path, list(CLEARED) + overrides)
    rng, ranges_text = load_ranges(ranges)
    layout = check_config(cfg, rng, str(ranges) if ranges else None)
    out = default_out(cfg, method, seed, n, robot) if out is None else pathlib.Path(out)
    if out.exists() and not (resume or force):
        raise ErgJaxError(f"{out}: results folder exists; pass --resume to complete it or --force to replace it")
    old = store.manifest(out, store.FALSIFY) if resume and out.exists() else None
    guarded = limits.guarded(cfg.erg["dsm"])
    guarded_idx = [_VIOLATIONS.index(k) for k in guarded]
    ex = _experiment(cfg, backend)
    _home_check(ex, rng)
    d = layout.dim
    lam = population or (4 + math.floor(3 * math.log(d)))
    gen = generator(ex, rng, layout)
    t_start = time.perf_counter()

    # the plan: rows per stored chunk (a chunk of worlds; for cmaes one generation), sized by the worlds' shapes
    shapes = jax.eval_shape(gen, jax.ShapeDtypeStruct((1, d), np.float64))
    probe_worlds = {k: jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), shapes[k])
                    for k in ("q0", "ref_q", "ref_start", "obstacles")}
    if method == "random":
        default = min(DEFAULT_CPU_CHUNK, n) if jax.default_backend() == "cpu" else n
        pl = evaluate.plan(ex, 1, n, chunk=chunk or default, worlds=probe_worlds)
        rows, inner = pl.chunk, pl.chunk
        n_chunks = -(-n // rows)
        first = unit_points(seed, range(min(rows, n)), d)
        draws = _digest(unit_points(seed, range(n), d), np.asarray(gen(first)["q0"]))
    else:
        pl = evaluate.plan(ex, 1, lam, chunk=chunk or lam, worlds=probe_worlds)
        rows, inner = lam, pl.chunk
        n_chunks = -(-n // lam)
        state0 = tune.cmaes_init(d, np.full(d, 0.5), SIGMA0, lam)
        x0 = np.asarray(tune.cmaes_ask(state0, jax.random.split(jax.random.key(seed))[1], lam))
        draws = _digest(x0, np.asarray(gen(np.clip(x0, 0.0, 1.0))["q0"]))
    store_plan = evaluate.Plan(1, n, rows, n_chunks, pl.devices, pl.bytes_per_rollout, pl.budget)
    dtype = str(np.dtype(ex.dtype))
    device = provenance.device_info()
    spec = {"method": method, "seed": seed, "n": n, "robot": robot, "ranges": rng, "layout": dataclasses.asdict(layout),
            "population": lam if method == "cmaes" else None, "sigma0": SIGMA0 if method == "cmaes" else None,
            "generator": GENERATOR}
    fp = store.fingerprint(json.dumps(spec, sort_keys=True), cfg, store_plan, ex.backend, dtype,
                           device["device_kind"], source="falsify spec", extra={"world draws": draws})
    if old is not None:
        store.check_resume(out, old.get("fingerprint"), fp)  # before any chunk is touched
    elif out.exists() and force:
        shutil.rmtree(out)
    done = {}
    for i in range(n_chunks):
        path = store.chunk_path(out, i)
        if path.exists():
            done[i] = store.read_chunk(path, min(rows, n - i * rows))
    manifest = {
        "command": store.FALSIFY,
        "config": cfg.source,
        "overrides": overrides,
        "cleared": list(CLEARED),
        "resolved_base": cfg.as_dict(),
        "method": method,
        "seed": seed,
        "n": n,
        "ranges": rng,
        "ranges_file": None if ranges is None else str(ranges),
        "ranges_text": ranges_text,
        "layout": {**dataclasses.asdict(layout), "dimension": d, "coordinates": layout.coordinates},
        "search": {"population": lam, "generations": n_chunks, "sigma0": SIGMA0, "mean0": 0.5,
                   "last_generation_kept": n - (n_chunks - 1) * lam} if method == "cmaes" else None,
        "guarded": guarded,
        "generator": GENERATOR,
        "parameters": {},
        "human": None,
        "backend": ex.backend,
        "dtype": dtype,
        "plan": {"pairs": n, "parameter_sets": 1, "scenarios": n, "chunk": rows, "chunks": n_chunks,
                 "evaluate_chunk": inner, "devices": [str(x) for x in pl.devices],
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
    store.write_manifest(out, manifest)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, file=sys.stderr))  # noqa: E731
    say(f"erg-jax falsify {cfg.name}: {method}, {n} static worlds ({layout.references} reference step(s), "
        f"{layout.walls} wall(s), {layout.spheres} sphere(s), {layout.capsules} capsule(s); d = {d}) of "
        f"{cfg.scenario['duration']:g} s, {n_chunks} chunk(s) of {rows} ({ex.backend} plant); guarded: "
        f"{', '.join(k.removeprefix('violation_') for k in guarded)}; {len(done)} chunk(s) already done")
    bar = sweep._Progress(n_chunks, len(done))

    def keep(i, m, extra, rows_i, seconds, more=None):
        start = i * rows
        data = {"pair": np.arange(start, start + rows_i), **{k: v[:rows_i] for k, v in m.items()},
                **{k: v[:rows_i] for k, v in extra.items()}, **(more or {})}
        store.write_chunk(out, i, data)
        done[i] = data
        manifest["chunk_seconds"][str(i)] = seconds
        store.write_manifest(out, manifest)
        if not quiet:
            bar.step(seconds)
        _after_chunk(i)

    try:
        if method == "random":
            for i in range(n_chunks):
                if i in done:
                    continue
                t0 = time.perf_counter()
                idx = np.arange(i * rows, min(n, (i + 1) * rows))
                full = np.concatenate([idx, np.full(rows - idx.size, idx[0])])  # pad with the chunk's first world
                m, extra = _evaluate(ex, gen, unit_points(seed, full, d), full, inner, guarded_idx)
                keep(i, m, extra, idx.size, time.perf_counter() - t0)
        else:
            state, key = state0, jax.random.key(seed)
            for g in range(n_chunks):
                key, sub = jax.random.split(key)
                x = np.asarray(tune.cmaes_ask(state, sub, lam))
                kept = min(lam, n - g * lam)
                if g in done:
                    if not np.array_equal(done[g]["x"], x[:kept]):
                        raise ErgJaxError(f"{out}: cannot --resume: generation {g}'s stored candidates differ from "
                                          f"those CMA-ES draws again here; --force to start again")
                    margin = np.asarray(done[g]["guarded_margin"], np.float64)
                else:
                    t0 = time.perf_counter()
                    u = np.clip(x, 0.0, 1.0)
                    m, extra = _evaluate(ex, gen, u, np.arange(g * lam, (g + 1) * lam), inner, guarded_idx)
                    margin = extra["guarded_margin"]
                    keep(g, m, extra, kept, time.perf_counter() - t0,
                         {"x": x[:kept], "search.generation": np.full(kept, g)})
                if g < n_chunks - 1:  # the last generation's ranking would feed no one
                    objective = np.where(np.isfinite(margin), margin, NONFINITE_RANK)
                    objective = objective + np.abs(x - np.clip(x, 0.0, 1.0)).sum(axis=1)
                    order = tune.rank(objective, np.zeros(lam))
                    state = tune.cmaes_step(state, x, np.asarray(order))
    except KeyboardInterrupt:
        say(f"\ninterrupted: {len(done)} of {n_chunks} chunks are kept in {out}; the same command with --resume "
            f"completes it")
        raise
    merged = {k: np.concatenate([done[i][k] for i in range(n_chunks)]) for k in done[0]}
    result = _write_results(out, manifest, merged, guarded, layout)
    manifest["timings"] = {"this_call_s": time.perf_counter() - t_start,
                           "chunks_s": float(sum(manifest["chunk_seconds"].values())),
                           "note": "chunk seconds include each chunk's compilation on first use"}
    store.write_manifest(out, manifest)
    say(f"  wrote {out}/ (manifest.json, metrics.parquet, summary.json, plots)")
    return {**result, "out": str(out)}


def _after_chunk(i: int) -> None:
    """Hook called after each chunk is on disk (tests interrupt a run here)."""


def _write_results(out: pathlib.Path, man: dict, merged: dict, guarded: list[str], layout: Layout) -> dict:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from erg_jax.batch import report

    n = man["n"]
    cols = report.columns({}, merged, n, None)
    table = pa.table({k: pa.array(np.asarray(v)) for k, v in cols.items()})
    files.write_with(out / "metrics.parquet", lambda fh: pq.write_table(table, fh))
    viol = np.asarray(merged["violation"], bool)
    margin = np.asarray(merged["guarded_margin"], np.float64)
    key = np.where(np.isnan(margin), -np.inf, margin)  # a non-finite rollout is the worst
    worst = int(np.argmin(key))
    per_class = np.asarray(merged["plant_margins"])[worst]
    binding = min(guarded, key=lambda k: per_class[_VIOLATIONS.index(k)])
    first = np.flatnonzero(viol)
    world = {k.removeprefix("world."): float(np.asarray(v)[worst]) for k, v in cols.items() if k.startswith("world.")}
    f = {
        "config": man["config"], "overrides": man["overrides"], "method": man["method"], "seed": man["seed"],
        "n": n, "ranges_file": man["ranges_file"], "guarded": guarded, "worlds": GENERATOR,
        "layout": man["layout"], "search": man["search"],
        "rule": "a world violates where any limit the config's DSM guards is exceeded (violation_* > 0) at a 1 kHz "
                "plant step, or its rollout goes non-finite",
        "violation": stats.rate(int(viol.sum()), n),
        "by_class": {k: int((np.asarray(merged[k]) > 0).sum()) for k in guarded},
        "unguarded_by_class": {k: int((np.asarray(merged[k]) > 0).sum()) for k in _VIOLATIONS if k not in guarded},
        "nonfinite": int(np.asarray(merged["nonfinite"], bool).sum()),
        "worst": {"guarded_margin": float(margin[worst]), "class": binding, "scenario": worst, "world": world},
        "first_violation_after": int(first[0]) + 1 if first.size else None,
        "first_violation_rule": "rollouts evaluated until the first violating one (its index in evaluation order + 1; "
                                "for cmaes the order of the generations), None without a violation",
    }
    summary = report.summarize(cols, {})
    files.write_json(out / "summary.json", {"falsify": f, "rates": stats.RATE_METHOD, "means": stats.MEAN_METHOD,
                                            "ranking": report.RANK_RULE, "parameter_sets": summary})
    report.plots(out, cols, {})
    _plot(out, margin, viol, man["method"])
    return f


def _plot(out: pathlib.Path, margin: np.ndarray, viol: np.ndarray, method: str) -> None:
    """falsify.png: the guarded margin's distribution, and against the rollout's index with its
    running minimum (how fast the search closed in)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fin = np.isfinite(margin)
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4))
    v = margin[fin]
    axes[0].hist(v, bins=30 if v.size and np.ptp(v) > 1e-12 else 1)
    axes[0].axvline(0.0, color="r", lw=1)
    axes[0].set_xlabel("guarded plant margin (1; < 0: violation)")
    axes[0].set_title(f"{int(viol.sum())} of {viol.size} worlds violate", fontsize=9)
    idx = np.arange(1, margin.size + 1)
    axes[1].scatter(idx[fin], v, s=4, alpha=0.5, c=np.where(viol[fin], "r", "C0"))
    running = np.minimum.accumulate(np.where(fin, margin, -np.inf))
    axes[1].plot(idx, running, "k-", lw=1, label="smallest so far")
    axes[1].axhline(0.0, color="r", lw=1)
    axes[1].set_xlabel(f"rollout ({method} order)")
    axes[1].set_ylabel("guarded plant margin")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "falsify.png", dpi=110)
    plt.close(fig)


def replay(folder, param_set: int, scenario: int, backend=None):
    """Re-simulate world ``scenario`` of a falsifier's folder alone (``param_set`` must be 0:
    the config's own setting): (experiment, world, key, record, metrics as JSON, with the
    world's guarded_margin and violation). The config file must still resolve to the
    recorded config."""
    import jax

    from erg_jax import config
    from erg_jax.batch import evaluate
    from erg_jax.sim import metrics, rollout

    folder = pathlib.Path(folder)
    man = store.manifest(folder, store.FALSIFY)
    n = man["n"]
    if param_set != 0:
        raise ErgJaxError(f"param_set = {param_set}: must be in 0..0 (a falsifier's run has the config's own setting)")
    if not 0 <= scenario < n:
        raise ErgJaxError(f"scenario = {scenario}: must be in 0..{n - 1}")
    cfg = config.load(man["config"], man["cleared"] + man["overrides"])
    if json.loads(json.dumps(cfg.as_dict(), default=str)) != man["resolved_base"]:
        raise ErgJaxError(f"{folder}: {man['config']} with {man['overrides']} no longer resolves to the config the run "
                          f"recorded (manifest.json's resolved_base): it was edited since")
    rng = RANGES.validate({k: v for k, v in man["ranges"].items() if v is not None}, Checker(f"{folder}/manifest.json"))
    layout = Layout(**{k: man["layout"][k] for k in ("references", "walls", "spheres", "capsules")})
    ex = _experiment(cfg, backend or man["backend"])
    rows = man["plan"]["chunk"]
    i = scenario // rows
    path = store.chunk_path(folder, i)
    if not path.is_file():
        raise ErgJaxError(f"{path}: missing: world {scenario}'s chunk is not there; --resume the run")
    data = store.read_chunk(path, min(rows, n - i * rows))
    u = np.asarray(data["u"], np.float64)
    u = np.concatenate([u, np.repeat(u[:1], rows - u.shape[0], axis=0)])  # the chunk as it was generated
    w = generator(ex, rng, layout)(u)
    j = scenario - i * rows
    worlds = {k: w[k] for k in ("q0", "ref_q", "ref_start", "obstacles")}
    world = evaluate.world_of(ex, None, {}, None, j, worlds)
    key = jax.random.key(scenario)
    rec = jax.jit(rollout.rollout, static_argnums=3)(ex.params, world, key, ex.shape)
    s = metrics.summarize(rec, w["ref_start"][j], cfg.metrics["target_tolerance"], ex.t_erg, None, None,
                          cfg.metrics["moving_threshold"])  # static obstacles: no body regions (as evaluate)
    m = metrics.to_json(s)
    guarded = man["guarded"]
    margins = np.asarray(s["plant_margins"])
    m["guarded_margin"] = float(min(margins[_VIOLATIONS.index(k)] for k in guarded))
    m["violation"] = bool(any(m[k] > 0 for k in guarded) or m["nonfinite"])
    k = int(np.shape(world.obstacles.sphere_radius)[0] + np.shape(world.obstacles.capsule_radius)[0])
    inanimate = np.full(k, np.inf)  # the world's own obstacles: no body regions (as the evaluator judges them)
    return dataclasses.replace(ex, body_mass=inanimate, energy_limit=inanimate), world, key, rec, m


def summary_lines(f: dict) -> list[str]:
    """The short summary the command prints."""
    w = f["worst"]
    first = f["first_violation_after"]
    by = ", ".join(f"{k.removeprefix('violation_')} {v}" for k, v in f["by_class"].items() if v) or "none"
    return [
        (f"erg-jax falsify {f['config']} ({f['method']}, seed {f['seed']}): {f['violation']['count']} of {f['n']} "
         f"static worlds violate a limit the DSM guards: {stats.format_rate(f['violation'], 4)} "
         f"({f['violation']['method']})"),
        f"  by class: {by}" + (f"; non-finite rollouts: {f['nonfinite']}" if f["nonfinite"] else ""),
        (f"  worst guarded margin {w['guarded_margin']:.4g} ({w['class'].removeprefix('violation_')}) in world "
         f"{w['scenario']}; first violation: " + ("none" if first is None else f"after {first} rollouts")),
        f"  wrote {f['out']}/ (erg-jax report / viz / replay read it)",
    ]
