"""A person next to the robot: a kinematic body and a seeded, vmappable motion sampler.

Body (sizes are parameters; written in docs/configuration.md, People): a head sphere
(r = 0.10 m, the paper's Exp 5–6), an upper-arm capsule shoulder→elbow and a forearm capsule
elbow→wrist (r = 0.05 m as in the paper; fixed lengths 0.29 m and 0.27 m, inside the usual
adult ranges of 0.28–0.30 m and 0.25–0.28 m). The elbow follows
from shoulder and wrist by two-link geometry with the elbow hanging below
the arm's line, so segment lengths never change.

Motion families, mixed by weights: ``reach`` (wrist from rest to a point in a
target region and back, minimum-jerk), ``intrusion`` (wrist straight at a
point of the robot, fast), ``lean`` (head towards the robot), ``idle`` (small
smooth jitter). Start time and dwell are random. Every family is a function
of a phase s ∈ [0, 1] through a minimum-jerk profile, so its duration sets
every point's speed exactly: the duration is made long enough that no point
of the arm exceeds ``hand_speed_cap`` (ISO 13855: 2.0 m/s) and the head does
not exceed ``body_speed_cap`` (1.6 m/s) — by construction, not by clipping.

Optional parts (:class:`Body`, static): a hand sphere beyond the wrist on
the forearm's line, the second arm hanging at rest from the other shoulder,
and a torso capsule from the hips to between the shoulders that leans with
the head (by half the head's lean, rotated about the hips, so its length is
fixed and its speed is at most half the head's).

``sample(key, params, n_steps, dt)`` is pure: the same key gives the same
motion; ``vmap`` over keys gives thousands of them. Every motion is the image of a point of
the unit cube [0, 1]^13 (:data:`COORDINATES`, :func:`from_unit`): uniform points give the
sampler's distribution, and a search or an importance-sampling proposal works on the points.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.errors import InputError
from erg_jax.law.params import Obstacles

__all__ = [
    "HumanParams", "Motion", "default_human", "sample", "from_unit", "draws", "point", "COORDINATES", "DIM", "scripted_reach", "to_obstacles", "elbow_position",
    "min_jerk", "FAMILIES", "REGION_MASS", "REGION_ENERGY_LIMIT", "Body", "regions", "parts",
]

FAMILIES = ("reach", "intrusion", "lean", "idle")
_N_PHASE = 1025  # phase samples used to bound speeds
# The elbow's speed grows without bound as the arm straightens (h = √(a² − x²)
# has an infinite slope at full stretch): reach stops at 95 % of a + b.
_MAX_STRETCH = 0.95


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HumanParams:
    """Body sizes (m), regions (m, base frame), speeds (m/s), family weights.

    shoulder_center/shoulder_half: box the shoulder is drawn from.
    target_center/target_half: box reach targets are drawn from.
    robot_points: (P, 3) points on the robot that intrusions aim at.
    head_offset: (3,) head centre relative to the shoulder.
    peak_speed_min/max: wrist peak speed range of reach and intrusion motions.
    weights: (4,) relative weights of :data:`FAMILIES`.
    """

    head_radius: jax.Array
    arm_radius: jax.Array
    upper_arm: jax.Array
    forearm: jax.Array
    shoulder_center: jax.Array
    shoulder_half: jax.Array
    target_center: jax.Array
    target_half: jax.Array
    robot_points: jax.Array
    head_offset: jax.Array
    peak_speed_min: jax.Array
    peak_speed_max: jax.Array
    hand_speed_cap: jax.Array
    body_speed_cap: jax.Array
    weights: jax.Array


def default_human(robot_points, dtype=jnp.float32) -> HumanParams:
    """A person standing across the table from the robot base (x ≈ 0.9 m)."""
    f = lambda x: jnp.asarray(np.asarray(x, np.float64), dtype)  # noqa: E731
    return HumanParams(
        head_radius=f(0.10),
        arm_radius=f(0.05),
        upper_arm=f(0.29),
        forearm=f(0.27),
        shoulder_center=f([0.95, 0.0, 0.45]),
        shoulder_half=f([0.10, 0.30, 0.05]),
        target_center=f([0.45, 0.0, 0.45]),
        target_half=f([0.15, 0.30, 0.15]),
        robot_points=f(robot_points),
        head_offset=f([0.05, 0.18, 0.27]),
        peak_speed_min=f(0.3),
        peak_speed_max=f(2.0),
        hand_speed_cap=f(2.0),
        body_speed_cap=f(1.6),
        weights=f([0.5, 0.2, 0.15, 0.15]),
    )


@dataclasses.dataclass(frozen=True)
class Body:
    """Which optional parts the person has, and their sizes (m). Static: it sets
    the number of obstacles. hand_offset: wrist to hand-sphere centre along the
    forearm; torso: capsule of ``torso_length`` from the hips up to the point
    between the shoulders (the other shoulder is mirrored about the head)."""

    hand: bool = False
    second_arm: bool = False
    torso: bool = False
    hand_radius: float = 0.10
    hand_offset: float = 0.09
    torso_radius: float = 0.15
    torso_length: float = 0.50

    def __post_init__(self):
        for name in ("hand_radius", "hand_offset", "torso_radius", "torso_length"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0.0):
                raise InputError(f"Body.{name}", v, "must be a positive length in m")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Motion:
    """Tracks at the sampling times (T, 3), m: head, shoulder, elbow, wrist; family index."""

    head: jax.Array
    shoulder: jax.Array
    elbow: jax.Array
    wrist: jax.Array
    family: jax.Array


def min_jerk(s: jax.Array) -> jax.Array:
    """10 s³ − 15 s⁴ + 6 s⁵ on [0, 1], clamped outside; peak slope 1.875 at s = ½."""
    s = jnp.clip(s, 0.0, 1.0)
    return s**3 * (10.0 + s * (-15.0 + 6.0 * s))


def elbow_position(shoulder, wrist, upper, fore):
    """Elbow of a two-link arm, hanging below the shoulder–wrist line; the wrist
    is pulled in along that line beyond 95 % of full reach. Returns (elbow, wrist)."""
    d_vec = wrist - shoulder
    d = jnp.linalg.norm(d_vec)
    u = d_vec / jnp.maximum(d, 1e-9)
    d_c = jnp.clip(d, jnp.abs(upper - fore) + 1e-3, _MAX_STRETCH * (upper + fore))
    wrist = shoulder + d_c * u
    x = (upper**2 - fore**2 + d_c**2) / (2.0 * d_c)
    h = jnp.sqrt(jnp.maximum(upper**2 - x**2, 0.0))
    down = jnp.asarray([0.0, 0.0, -1.0], shoulder.dtype)
    side = jnp.asarray([0.0, 1.0, 0.0], shoulder.dtype)
    n = down - jnp.dot(down, u) * u
    n_alt = side - jnp.dot(side, u) * u  # arm pointing straight down: bend sideways
    n = jnp.where(jnp.linalg.norm(n) > 1e-3, n, n_alt)
    n = n / jnp.maximum(jnp.linalg.norm(n), 1e-9)
    return shoulder + x * u + h * n, wrist


def _phase(t, t0, dur, dwell):
    """0 → 1 (out), hold, 1 → 0 (back): the phase of an out-and-back motion at time t."""
    out = min_jerk((t - t0) / dur)
    back = min_jerk((t - t0 - dur - dwell) / dur)
    return out - back


def _duration_for_cap(path, nominal, cap):
    """Shortest duration ≥ nominal at which the path point, driven by a minimum-jerk
    phase, never exceeds ``cap``. ``path``: s ∈ [0, 1] → (..., 3)."""
    s = jnp.linspace(0.0, 1.0, _N_PHASE, dtype=jnp.result_type(nominal))  # in the person's dtype, not x64's
    pts = jax.vmap(path)(min_jerk(s))  # (1025, ..., 3)
    step = jnp.linalg.norm(jnp.diff(pts, axis=0), axis=-1)  # (1024, ...)
    peak_unit = jnp.max(step) / (s[1] - s[0])  # max |dp/ds| with D = 1
    return jnp.maximum(nominal, peak_unit / (0.97 * cap))


def _rest(shoulder):
    return shoulder + jnp.asarray([-0.12, 0.0, -0.48], shoulder.dtype)


def _hand(elbow, wrist, offset):
    u = wrist - elbow
    return wrist + offset * u / jnp.maximum(jnp.linalg.norm(u, axis=-1, keepdims=True), 1e-9)


def _arm_duration(hp: HumanParams, shoulder, rest, target, peak, body: Body = Body()):
    def arm_path(s):
        elbow, wrist = elbow_position(shoulder, rest + s * (target - rest), hp.upper_arm, hp.forearm)
        pts = [elbow, wrist] + ([_hand(elbow, wrist, body.hand_offset)] if body.hand else [])
        return jnp.stack(pts)

    return _duration_for_cap(arm_path, 1.875 * jnp.linalg.norm(target - rest) / peak, hp.hand_speed_cap)


def _assemble(hp, t, shoulder, wrist_target, s_head, lean_to, family) -> Motion:
    elbow, wrist = jax.vmap(lambda w: elbow_position(shoulder, w, hp.upper_arm, hp.forearm))(wrist_target)
    head = shoulder[None] + hp.head_offset[None] + s_head[:, None] * lean_to[None]
    return Motion(
        head=head,
        shoulder=jnp.broadcast_to(shoulder, (t.shape[0], 3)),
        elbow=elbow,
        wrist=wrist,
        family=family,
    )


def scripted_reach(hp: HumanParams, shoulder, target, peak_speed, start, dwell, n_steps: int, dt: float,
                   body: Body = Body()) -> Motion:
    """One out-and-back reach of the wrist from rest to ``target`` (m) with the given
    peak speed (m/s; lowered if an arm point would exceed the cap), starting at
    ``start`` (s) and holding ``dwell`` (s) there. The head stays put."""
    dtype = hp.shoulder_center.dtype
    shoulder = jnp.asarray(shoulder, dtype)
    target = jnp.asarray(target, dtype)
    t = jnp.arange(n_steps, dtype=dtype) * dt
    rest = _rest(shoulder)
    dur = _arm_duration(hp, shoulder, rest, target, jnp.asarray(peak_speed, dtype), body)
    s_arm = _phase(t, jnp.asarray(start, dtype), dur, jnp.asarray(dwell, dtype))
    wrist_target = rest[None] + s_arm[:, None] * (target - rest)[None]
    return _assemble(hp, t, shoulder, wrist_target, jnp.zeros_like(t), jnp.zeros(3, dtype), jnp.asarray(0))


#: The person's unit cube [0, 1]^DIM: coordinate name → (first index, count, what it sets). Every
#: sampled person is the image of one point (:func:`from_unit`); :func:`unit` gives the point of a
#: key's own draws, so ``sample(key) == from_unit(unit(key))`` and uniform points give the
#: sampler's distribution. Ranges are those of :class:`HumanParams` (its boxes, speeds, weights).
COORDINATES = {
    "shoulder": (0, 3, "shoulder position: shoulder_center + shoulder_half (2u − 1), per axis (m)"),
    "family": (3, 1, "motion family: the inverse CDF of weights/Σweights over FAMILIES (reach, intrusion, lean, idle)"),
    "target": (4, 3, "reach target: target_center + target_half (2u − 1), per axis (m)"),
    "aim_link": (7, 1, "intrusion: which segment of robot_points is aimed at, ⌊u (P − 1)⌋"),
    "aim_along": (8, 1, "intrusion: the aim's fraction along that segment"),
    "peak_speed": (9, 1, "wrist peak speed: peak_speed_min + u (peak_speed_max − peak_speed_min) (m/s; intrusions ≥ 1 "
                         "m/s), lowered where an arm point would exceed hand_speed_cap"),
    "lean": (10, 1, "lean: the head moves 0.25 (0.5 + u) m towards the robot (−x)"),
    "start": (11, 1, "start time: u · 0.5 · horizon (s)"),
    "dwell": (12, 1, "dwell at the target: 0.2 + 1.3 u (s)"),
}
#: the dimension of the person's cube
DIM = 13
#: the two discrete draws' randomised coordinates stay this far inside their bin (unit: a bin's width)
_INSIDE = 1e-3


def point(key: jax.Array, hp: HumanParams) -> jax.Array:
    """(DIM,) the cube point whose image (:func:`from_unit`) is the motion ``key`` draws:
    ``sample(key, hp, ...) == from_unit(point(key, hp), hp, ...)``, bit for bit.

    The continuous coordinates are the sampler's own uniforms (``jax.random.uniform`` of its
    nine subkeys). The two discrete choices (the family, a Gumbel-max draw from the weights;
    the aimed segment, ``randint``) are placed by the randomised probability integral
    transform: choice i of probability p_i is put at F_i + v p_i, F_i the probability of the
    choices below it and v uniform from a key folded out of the choice's (kept ``_INSIDE`` of
    a bin's width from its edges). So the point is uniform on the cube when the key is random
    (up to randint's 2⁻³² bias), and the motion is the one the key always drew."""
    dtype = hp.shoulder_center.dtype
    k = jax.random.split(key, 9)
    u = lambda kk, shape=(): jax.random.uniform(kk, shape, dtype)  # noqa: E731
    v = lambda kk: _INSIDE + (1.0 - 2.0 * _INSIDE) * u(jax.random.fold_in(kk, 1))  # noqa: E731
    p = hp.weights / jnp.sum(hp.weights)
    below = jnp.concatenate([jnp.zeros(1, p.dtype), jnp.cumsum(p)[:-1]])
    family = jax.random.categorical(k[1], jnp.log(hp.weights))
    n_seg = hp.robot_points.shape[0] - 1
    idx = jax.random.randint(k[3], (), 0, n_seg)
    u_family = (below[family] + v(k[1]) * p[family]).astype(dtype)
    u_aim = ((idx + v(k[3])) / n_seg).astype(dtype)
    return jnp.concatenate([u(k[0], (3,)), u_family[None], u(k[2], (3,)),
                            jnp.stack([u_aim, u(k[4]), u(k[5]), u(k[6]), u(k[7]), u(k[8])])])


def draws(u: jax.Array, hp: HumanParams, n_steps: int, dt: float, body: Body = Body()) -> dict:
    """What cube point ``u`` (DIM,) (:data:`COORDINATES`) draws: ``shoulder`` (3,) m, ``family``
    (index into FAMILIES), ``target`` (3,) m (the reach target, or the aim of an intrusion: a point
    of robot_points' segment, 10 cm beyond it), ``peak`` m/s (asked for; intrusions at least 1),
    ``lean`` (3,) m, ``start`` and ``dwell`` s, and the durations ``arm`` and ``head`` s the caps set.
    Coordinates outside [0, 1] are clipped."""
    dtype = hp.shoulder_center.dtype
    u = jnp.clip(jnp.asarray(u, dtype), 0.0, 1.0)
    horizon = n_steps * dt
    shoulder = hp.shoulder_center + hp.shoulder_half * (2.0 * u[0:3] - 1.0)
    rest = _rest(shoulder)
    p = hp.weights / jnp.sum(hp.weights)
    last = len(FAMILIES) - 1 - jnp.argmax(p[::-1] > 0)  # the last family that can be drawn
    family = jnp.minimum(jnp.sum(jnp.cumsum(p)[:-1] <= u[3]), last)  # inverse CDF (zero-weight bins are empty)

    reach_target = hp.target_center + hp.target_half * (2.0 * u[4:7] - 1.0)
    n_seg = hp.robot_points.shape[0] - 1
    idx = jnp.clip(jnp.floor(u[7] * n_seg).astype(jnp.int32), 0, n_seg - 1)
    lam = u[8]
    aim = (1.0 - lam) * hp.robot_points[idx] + lam * hp.robot_points[idx + 1]
    aim = aim + 0.1 * (aim - rest) / jnp.maximum(jnp.linalg.norm(aim - rest), 1e-9)  # go through it
    target = jnp.where(family == 1, aim, reach_target)
    peak = hp.peak_speed_min + (hp.peak_speed_max - hp.peak_speed_min) * u[9]
    peak = jnp.where(family == 1, jnp.maximum(peak, 1.0), peak)
    lean_to = jnp.asarray([-0.25, 0.0, 0.0], dtype) * (0.5 + u[10])  # towards the robot (−x)
    return {
        "shoulder": shoulder, "family": family, "target": target, "peak": peak, "lean": lean_to,
        "start": u[11] * 0.5 * horizon, "dwell": 0.2 + 1.3 * u[12],
        "arm": _arm_duration(hp, shoulder, rest, target, peak, body),
        "head": _duration_for_cap(lambda s: s * lean_to, 1.875 * jnp.linalg.norm(lean_to) / hp.body_speed_cap,
                                  hp.body_speed_cap),
    }


def from_unit(u: jax.Array, hp: HumanParams, n_steps: int, dt: float, body: Body = Body()) -> Motion:
    """The motion at cube point ``u`` (DIM,) (:data:`COORDINATES`, :func:`draws`), ``n_steps``
    samples ``dt`` apart. Every point gives an admissible person: the arm's and head's speeds are
    held to ``hand_speed_cap`` and ``body_speed_cap`` by the motion's duration (with ``body.hand``
    the hand sphere too), whatever u; coordinates outside [0, 1] are clipped."""
    dtype = hp.shoulder_center.dtype
    d = draws(u, hp, n_steps, dt, body)
    t = jnp.arange(n_steps, dtype=dtype) * dt
    family, t0, dwell = d["family"], d["start"], d["dwell"]
    rest = _rest(d["shoulder"])
    s_arm = jnp.where((family == 0) | (family == 1), _phase(t, t0, d["arm"], dwell), 0.0)
    s_head = jnp.where(family == 2, _phase(t, t0, d["head"], dwell), 0.0)
    # idle: a slow 2 cm wobble of the wrist (peak speed 2π·0.02·0.5 ≈ 0.06 m/s)
    wobble = 0.02 * jnp.stack([jnp.sin(np.pi * t + 3.0 * t0), jnp.cos(0.8 * np.pi * t), 0.0 * t], axis=-1)
    wobble = jnp.where(family == 3, 1.0, 0.0) * wobble
    wrist_target = rest[None] + s_arm[:, None] * (d["target"] - rest)[None] + wobble
    return _assemble(hp, t, d["shoulder"], wrist_target, s_head, d["lean"], family)


def sample(key: jax.Array, hp: HumanParams, n_steps: int, dt: float, body: Body = Body()) -> Motion:
    """One random motion, ``n_steps`` samples ``dt`` apart: :func:`from_unit` at the key's point
    (:func:`point`), the same motion for the same key as ever. With ``body.hand`` the hand
    sphere is held to the arm's speed cap too."""
    return from_unit(point(key, hp), hp, n_steps, dt, body)


#: ISO/TS 15066 (its body-region table; docs/configuration.md): effective mass (kg) and transferable energy (J)
#: of the body regions of the primitives of :func:`to_obstacles`: head, upper arm, forearm.
REGION_MASS = (4.4, 3.0, 2.0)
REGION_ENERGY_LIMIT = (0.11, 1.5, 1.3)
_HAND, _UPPER, _FORE, _HEAD, _CHEST = (0.6, 0.49), (3.0, 1.5), (2.0, 1.3), (4.4, 0.11), (40.0, 1.6)


def regions(body: Body = Body()):
    """ISO/TS 15066 (mass kg, energy J) of each primitive of :func:`to_obstacles`:
    (spheres, capsules), in their order."""
    spheres = [_HEAD] + ([_HAND] if body.hand else [])
    capsules = [_UPPER, _FORE] + ([_UPPER, _FORE] if body.second_arm else []) + ([_CHEST] if body.torso else [])
    return spheres, capsules


def parts(motion: Motion, hp: HumanParams, body: Body = Body()) -> dict:
    """Tracks (T, 3) of the optional parts, derived from the motion (so recorded
    motions get them too): ``hand``; ``shoulder2``, ``elbow2``, ``wrist2``;
    ``torso_bottom``, ``torso_top``."""
    out = {}
    if body.hand:
        out["hand"] = _hand(motion.elbow, motion.wrist, body.hand_offset)
    side = (jnp.asarray([0.0, 1.0, 0.0], motion.head.dtype) * hp.head_offset[1])[None]
    if body.second_arm:  # mirrored about the head, hanging at rest
        s2 = motion.shoulder + 2.0 * side
        e2, w2 = jax.vmap(lambda sh: elbow_position(sh, _rest(sh), hp.upper_arm, hp.forearm))(s2)
        out.update(shoulder2=s2, elbow2=e2, wrist2=w2)
    if body.torso:
        mid = motion.shoulder + side
        hip = mid - jnp.asarray([[0.0, 0.0, body.torso_length]], mid.dtype)
        lean = motion.head - motion.shoulder - hp.head_offset[None]  # the head's lean from its rest offset
        up = mid + 0.5 * lean - hip
        top = hip + body.torso_length * up / jnp.linalg.norm(up, axis=-1, keepdims=True)
        out.update(torso_bottom=hip, torso_top=top)
    return out


def to_obstacles(motion: Motion, hp: HumanParams, walls: Obstacles | None = None, body: Body = Body()) -> Obstacles:
    """Obstacle tracks (T, ...) of the person (plus walls). Spheres: head (, hand);
    capsules: upper arm, forearm (, second upper arm, forearm)(, torso) — the
    order of :func:`regions`."""
    n = motion.head.shape[0]
    dtype = motion.head.dtype
    if walls is None:
        wall_n, wall_d = jnp.zeros((n, 0, 3), dtype), jnp.zeros((n, 0), dtype)
    else:
        wall_n = jnp.broadcast_to(walls.wall_normal, (n,) + walls.wall_normal.shape)
        wall_d = jnp.broadcast_to(walls.wall_offset, (n,) + walls.wall_offset.shape)
    extra = parts(motion, hp, body)
    centers, radii = [motion.head], [hp.head_radius]
    starts, ends, caps_r = [motion.shoulder, motion.elbow], [motion.elbow, motion.wrist], [hp.arm_radius] * 2
    if body.hand:
        centers.append(extra["hand"])
        radii.append(jnp.asarray(body.hand_radius, dtype))
    if body.second_arm:
        starts += [extra["shoulder2"], extra["elbow2"]]
        ends += [extra["elbow2"], extra["wrist2"]]
        caps_r += [hp.arm_radius] * 2
    if body.torso:
        starts.append(extra["torso_bottom"])
        ends.append(extra["torso_top"])
        caps_r.append(jnp.asarray(body.torso_radius, dtype))
    return Obstacles(
        wall_normal=wall_n,
        wall_offset=wall_d,
        sphere_center=jnp.stack(centers, axis=1),
        sphere_radius=jnp.broadcast_to(jnp.stack(radii), (n, len(radii))),
        capsule_start=jnp.stack(starts, axis=1),
        capsule_end=jnp.stack(ends, axis=1),
        capsule_radius=jnp.broadcast_to(jnp.stack(caps_r), (n, len(caps_r))),
    )
