"""Static worlds as points of the unit cube: the falsifier's (and the guide's) world layout and generator.

A world is a start at rest, joint reference steps and static obstacles, drawn in the
ranges of :data:`RANGES` (defaults below; a TOML file of the same keys narrows them) and
made admissible at its start by construction.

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
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import numpy as np

from erg_jax import files
from erg_jax.batch import limits
from erg_jax.errors import ConfigError
from erg_jax.fields import Checker, Section, integer, number, vector
from erg_jax.law import robot as robot_lib
from erg_jax.memo import Memo

__all__ = ["RANGES", "Layout", "load_ranges", "joint_range", "check_config", "check_home", "generator",
           "make_generator", "GENERATOR", "PULL_STEPS", "RAY", "GRID", "BISECT"]

PULL_STEPS = 16  # points from the drawn q0 to the config's q0 (holding torque)
RAY = 8.0  # m: how far an obstacle may be pushed away from the arm
GRID = 64  # points on that ray
BISECT = 16  # bisections between the last grid point without clearance and the first with it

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
    raw, text = files.read_toml(path, "TOML file of ranges", "--ranges")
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


# --------------------------------------------------------------------------- the world generator


def check_home(ex, ranges) -> None:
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


_GENERATORS = Memo(8)  # id(ex), ranges, layout → jitted generator: compiled once per shape


def generator(ex, ranges: dict, layout: Layout):
    """:func:`make_generator`'s function, made once per experiment, ranges and layout (a
    new jitted function would compile again)."""
    key = (id(ex), json.dumps(ranges, sort_keys=True), layout)
    return _GENERATORS.get(key, lambda: make_generator(ex, ranges, layout), ex)


def make_generator(ex, ranges: dict, layout: Layout):
    """The jitted map from unit-cube points ``u`` (S, d) to S worlds (see the module
    docstring): a dict with ``q0`` (S, 7), ``ref_q`` (S, K, 7), ``ref_start`` (S, K),
    ``obstacles`` (Obstacles with a leading axis S), ``columns`` (name → (S,) values: the
    world's parameters, ``world.*``), ``start_margins`` (S, 7) and ``admissible`` (S,)."""
    import jax
    import jax.numpy as jnp

    from erg_jax.law import dynamics, geometry, governor
    from erg_jax.law.predict.margins import obstacle_distances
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
    r_pt = geometry.point_radii(radii)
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
