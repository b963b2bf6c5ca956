"""Closed-loop rollout: ERG at 100 Hz, PD+g and the plant at 1 kHz.

``rollout(params, world, key, shape)`` is a pure function of one parameter
set and one scenario; a batch of parameter sets is ``jax.vmap`` over
``params`` (``in_axes`` a pytree that is ``None`` except for swept fields
works too). Nothing raises inside: non-finite values and constraint
violations are reported in the returned :class:`Record` (or, with
``running=``, in the metrics its rows are folded into as the scan goes).

Timing (errata 16–17): at t_k = k·T_erg the ERG reads the plant state and
q_r(t_k) and computes q_v(t_k); PD+g then runs every plant step with that
q_v held until t_{k+1} (with ``RolloutShape.erg_delay = 1``: from t_{k+1} to
t_{k+2}, as a robot whose ERG runs in a thread beside the torque loop). The record has one row per ERG update (100 Hz);
the violation columns are the worst excess over the 1 kHz plant states of
that period, so no violation between samples is missed.

The true robot judges: every distance, contact, speed towards a person and
effective mass is computed from the plant's own link capsules
(``plant.link_radii``, ``[plant.robot] link_radii``), not from what the
controller assumes (``params.link_radii``, ``erg.link_radii``), at every
1 kHz plant step. Moving obstacles' tracks have one entry per ERG update;
the truth between two entries (what the plant collides with and the metrics
measure) is their linear interpolation at each plant step, while the
controller sees the sampled, delayed, noisy entries (:func:`perceive`). A
contact onset is the first plant step inside a primitive; one shorter than
an ERG period is counted (the record's ``contact_onsets`` and
``contact_onset_time`` hold each period's onsets at 1 kHz).

``World.control_latency`` (plant steps, 0 or 1) delays the torque: the
plant applies the command computed one control period earlier, as a
1 kHz loop that sends its command in the next cycle does.

Signed plant margins: besides each period's worst excess over the limits
(``Record.violation``, clipped at 0, so a safe rollout carries no signal), the
record holds each period's smallest *signed* margin per class (``margin``,
limit − value in the class's units: the negative of the unclipped excess) and
the same made dimensionless element by element (``margin_scaled``, by
:data:`MARGIN_SCALES`), so that classes and rollouts can be compared and an
adversary can follow a margin that has not yet crossed 0. A class with nothing
to violate (no walls, no spheres or capsules) has margin +inf.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.errors import InputError
from erg_jax.law import dynamics, geometry, governor, robot, tracking
from erg_jax.law.params import Obstacles, Params, LawStructure
from erg_jax.sim import step as plant_step
from erg_jax.sim.plant import JaxPlant

__all__ = [
    "World", "RolloutShape", "Record", "SharedTracks", "track_entry", "track_length", "rollout", "reference_at", "sensed", "perceived", "VIOLATIONS", "plant_violations",
    "plant_excess", "plant_margins", "MARGIN_SCALES",
]

#: Columns of ``Record.violation``, in the units of metrics.json.
VIOLATIONS = (
    "violation_torque",
    "violation_joint",
    "violation_joint_speed",
    "violation_ee_linear_speed",
    "violation_ee_angular_speed",
    "violation_wall",
    "violation_obstacle",
)

#: The scale that makes each class's signed margin dimensionless (``Record.margin_scaled``,
#: the metric ``plant_margin``): class → (scale, unit, what). Torque and joint speed are
#: scaled joint by joint, by that joint's own limit, before the smallest is taken; the
#: others by one number. 1 means "a whole limit (or 10 cm, 0.1 rad) inside"; < 0 a violation.
MARGIN_SCALES = {
    "violation_torque": (robot.TAU_MAX, "N·m", "τ_max,i of each joint (87 N·m joints 1-4, 12 N·m joints 5-7)"),
    "violation_joint": (0.1, "rad", "0.1 rad"),
    "violation_joint_speed": (robot.QD_MAX, "rad/s", "q̇_max,i of each joint (2.175 rad/s joints 1-4, 2.61 rad/s 5-7)"),
    "violation_ee_linear_speed": (robot.V_MAX, "m/s", "the flange's linear speed limit, 1.7 m/s"),
    "violation_ee_angular_speed": (robot.W_MAX, "rad/s", "the flange's angular speed limit, 2.5 rad/s"),
    "violation_wall": (0.1, "m", "0.1 m"),
    "violation_obstacle": (0.1, "m", "0.1 m"),
}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class World:
    """The traced world of one rollout (what differs between scenarios of a batch).

    q0: (7,) rad, initial configuration (at rest); also q_r before the first step.
    ref_q: (K, 7) rad, joint references; ref_start: (K,) int, the ERG update
      index from which each is the target (ascending).
    obstacles: :class:`Obstacles`: static over the rollout, or, with
      ``RolloutShape.moving_obstacles``, tracks with a leading axis of one entry per
      ERG update (T, N, ...), each held over its 10 ms period, or the tracks of many
      scenarios with this rollout's row (:class:`SharedTracks`: what a batch passes).
    plant: a plant pytree (:mod:`erg_jax.sim.plant`).
    sensing_noise: m, standard deviation of the noise on the obstacle positions
      the controller sees (moving obstacles only; see :func:`perceived`). The plant
      and the metrics use the true geometry.
    sensing_delay: int, the latency of what the controller sees, in ERG updates
      (moving obstacles only).
    control_latency: int, 0 or 1: plant steps by which the applied torque lags
      the command (1: the command of the previous 1 kHz step).
    """

    q0: jax.Array
    ref_q: jax.Array
    ref_start: jax.Array
    obstacles: Obstacles
    plant: Any
    sensing_noise: jax.Array | float = 0.0
    sensing_delay: jax.Array | int = 0
    control_latency: jax.Array | int = 0


@dataclasses.dataclass(frozen=True)
class RolloutShape:
    """The static shape of a rollout (what is compiled): law structure, length, rates.

    erg_delay: 0 or 1, ERG periods between the state an update reads and the q_v it
      computes being applied. 0: at once (the update runs inside the control loop);
      1: from the next update instant on (the ERG runs in its own thread beside a
      1 kHz loop, :mod:`erg_jax.deploy.realtime`), the previous q_v held meanwhile.
    physics_form: how each 1 kHz plant step is computed (the same values), one of
      :data:`erg_jax.sim.step.FORMS`: "array" (any plant), "elementwise" or "kernel" (the
      JAX plant only).
    moving_threshold: m/s, a contact onset with the robot moving towards the person faster
      than this is a robot-moving contact (``metrics.moving_threshold``): the record's
      ``moving_margin`` is measured against it.
    """

    structure: LawStructure
    n_updates: int
    substeps: int = 10
    moving_obstacles: bool = False
    erg_delay: int = 0
    physics_form: str = "array"
    moving_threshold: float = 0.02

    def __post_init__(self):
        if self.erg_delay not in (0, 1) or isinstance(self.erg_delay, bool):
            raise InputError("RolloutShape.erg_delay", self.erg_delay,
                             "allowed: 0 (q_v applied at once) or 1 (from the next ERG update on)")
        if self.physics_form not in plant_step.FORMS:
            raise InputError("RolloutShape.physics_form", self.physics_form, f"allowed: {list(plant_step.FORMS)}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Record:
    """Per ERG update (T rows). Angles rad, torques N·m, lengths m, time s.

    t, q, qd, q_v (applied during the period), q_r, tau_cmd / tau_applied (first
    plant step of the period), delta (Δ), delta_raw (min(Δ_T, Δ_V) before
    clipping), dsm_terms (T, 8) κ-scaled, energy (V at the horizon's end),
    ee_pos (T, 3), ee_rot (T, 3, 3), ee_twist (T, 6).

    Distances are signed, surface to surface, with the *plant's* link radii:
    wall_dist (T, Nw), sphere_dist (T, Ns), capsule_dist (T, Nc) at the update
    instant t_k; wall_min (T, Nw) and contact_dist_min (T, Ns + Nc) (spheres
    then capsules) the smallest over the period's 1 kHz plant steps.

    Contacts, per sphere then capsule (K = Ns + Nc), at 1 kHz: contact_onsets
    (T, K) int, onsets in the period (a plant step inside after one outside);
    contact_onset_time (T, K) s, the time of the period's first onset (NaN if
    none); contact_speed (T, K) m/s, the speed of the robot's closest point
    towards the primitive along the line of closest points, and contact_mass
    (T, K) kg, the robot's effective mass (uᵀ J M⁻¹ Jᵀ u)⁻¹ there (true model),
    both at the period's first onset, or at t_k where there is none;
    moving_margin (T, K) m, how near the period came to a robot-moving contact with the
    primitive (:func:`moving_margins`; < 0 exactly where its first onset was one);
    contact_time (T,) s, the time of the period's plant steps with any contact;
    contact_force (T,) N: the largest summed normal force between arm and
    people over the period's plant steps (MJX plant; NaN on the JAX plant,
    which has no contact dynamics).

    violation (T, 7) worst excess over the period's plant steps (columns
    :data:`VIOLATIONS`; ≥ 0), margin (T, 7) the smallest signed margin over them,
    limit − value in the same units (the negative of the unclipped excess: violation
    = max(0, −margin); +inf for a class with nothing to violate), margin_scaled
    (T, 7) the smallest dimensionless margin (:func:`plant_margins`, scales
    :data:`MARGIN_SCALES`), nonfinite (T,) bool.
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    q_v: jax.Array
    q_r: jax.Array
    tau_cmd: jax.Array
    tau_applied: jax.Array
    delta: jax.Array
    delta_raw: jax.Array
    dsm_terms: jax.Array
    energy: jax.Array
    ee_pos: jax.Array
    ee_rot: jax.Array
    ee_twist: jax.Array
    wall_dist: jax.Array
    sphere_dist: jax.Array
    capsule_dist: jax.Array
    wall_min: jax.Array
    contact_dist_min: jax.Array
    contact_onsets: jax.Array
    contact_onset_time: jax.Array
    contact_speed: jax.Array
    contact_mass: jax.Array
    moving_margin: jax.Array
    contact_time: jax.Array
    contact_force: jax.Array
    violation: jax.Array
    margin: jax.Array
    margin_scaled: jax.Array
    nonfinite: jax.Array


#: s: a speed towards the person v counts as MOVING_SCALE · (v − threshold) metres in moving_margin
MOVING_SCALE = 1.0


def moving_margins(dist, speed, onset, first, threshold: float):
    """(K,) m: per primitive, the smallest over the period's plant steps (rows of dist, speed
    and onset, each (substeps, K)) of

      MOVING_SCALE · (threshold − v)      at the period's first contact onset (row ``first``),
      max(d, MOVING_SCALE · (threshold − v))   at a step outside (d ≥ 0),
      +inf                                 at any other step inside (after an onset: no new one),

    d the signed surface distance, v the robot's speed towards the primitive. Negative exactly
    where the period's first onset had the robot moving towards the person faster than the
    threshold, which is what ``contact_robot_moving`` counts; outside contact it is small only
    where the robot is both near the person and moving towards them: a robot-moving contact,
    nearly. A person walking into a robot at rest scores MOVING_SCALE · threshold (2 cm at the
    defaults), not 0: being touched is not the robot's harm, and a search must not take it
    for nearly one (with 0.1 s and −d inside, the first cross-entropy runs of Exp 6 did)."""
    rows = jnp.arange(dist.shape[0])[:, None]
    first_onset = onset & (rows == first[None, :])
    push = MOVING_SCALE * (threshold - speed)
    g = jnp.where(first_onset, push, jnp.where(dist >= 0.0, jnp.maximum(dist, push), jnp.inf))
    return jnp.min(g, axis=0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SharedTracks:
    """Obstacle tracks of S scenarios, of which this rollout's is row ``row``: ``stack`` an
    :class:`Obstacles` of (S, T, N, ...) leaves, ``row`` () int (traced). A batch of rollouts
    passes the one stack and each its own row, so that each reads its scenario's entries as it
    needs them (N, ...) per update: the batch holds the S tracks once, not a (T, N, ...) copy per
    rollout (O(batch × T))."""

    stack: Obstacles
    row: jax.Array


def track_entry(tracks, j) -> Obstacles:
    """Entry ``j`` (an ERG update, traced) of obstacle tracks: an :class:`Obstacles` of (T, ...)
    leaves, or :class:`SharedTracks`."""
    if isinstance(tracks, SharedTracks):
        return jax.tree.map(lambda x: x[tracks.row, j], tracks.stack)
    return jax.tree.map(lambda x: x[j], tracks)


def track_length(tracks) -> int:
    """T, the number of entries of obstacle tracks (as :func:`track_entry` takes them)."""
    if isinstance(tracks, SharedTracks):
        return tracks.stack.sphere_radius.shape[1]
    return tracks.sphere_radius.shape[0]


def reference_at(scenario: World, k: jax.Array) -> jax.Array:
    """q_r at ERG update k: the latest reference whose start is ≤ k, else q0."""
    idx = jnp.sum(scenario.ref_start <= k) - 1
    ref = scenario.ref_q[jnp.clip(idx, 0, scenario.ref_q.shape[0] - 1)]
    return jnp.where(idx >= 0, ref, scenario.q0)


def plant_excess(q, qd, tau_cmd, twist, wall, dist) -> jax.Array:
    """(7,) excess of one plant state over the Panda's published limits, not clipped
    (columns :data:`VIOLATIONS`, in their units; negative: inside by that much);
    ``wall`` (Nw,) and ``dist`` (Ns + Nc,): its signed distances (true geometry). A class
    with nothing to violate (no walls; no spheres or capsules) has excess −inf."""
    dt = q.dtype
    return jnp.stack(
        [
            jnp.max(jnp.abs(tau_cmd) - jnp.asarray(robot.TAU_MAX, dt)),
            jnp.max(jnp.maximum(jnp.asarray(robot.Q_MIN, dt) - q, q - jnp.asarray(robot.Q_MAX, dt))),
            jnp.max(jnp.abs(qd) - jnp.asarray(robot.QD_MAX, dt)),
            geometry.safe_norm(twist[:3]) - robot.V_MAX,
            geometry.safe_norm(twist[3:]) - robot.W_MAX,
            -jnp.min(wall, initial=jnp.inf),
            -jnp.min(dist, initial=jnp.inf),
        ]
    )


def plant_violations(q, qd, tau_cmd, twist, wall, dist) -> jax.Array:
    """(7,) excess of one plant state over the Panda's published limits (≥ 0);
    ``wall`` (Nw,) and ``dist`` (Ns + Nc,): its signed distances (true geometry)."""
    return jnp.maximum(plant_excess(q, qd, tau_cmd, twist, wall, dist), 0.0)


def plant_margins(q, qd, tau_cmd, twist, wall, dist) -> jax.Array:
    """(7,) dimensionless signed margins of one plant state (columns :data:`VIOLATIONS`):
    per class the smallest (limit − value) / scale over its elements, scales
    :data:`MARGIN_SCALES` (torque and joint speed joint by joint). ≥ 0: inside (0 at the
    limit); < 0 exactly where the class is violated; +inf for a class with nothing to violate."""
    dt = q.dtype
    s = {k: v[0] for k, v in MARGIN_SCALES.items()}
    rel = lambda x, scale: jnp.min(x / jnp.asarray(scale, dt), initial=jnp.inf)  # noqa: E731
    q_lo, q_hi = jnp.asarray(robot.Q_MIN, dt), jnp.asarray(robot.Q_MAX, dt)
    return jnp.stack(
        [
            rel(jnp.asarray(robot.TAU_MAX, dt) - jnp.abs(tau_cmd), s["violation_torque"]),
            rel(jnp.minimum(q - q_lo, q_hi - q), s["violation_joint"]),
            rel(jnp.asarray(robot.QD_MAX, dt) - jnp.abs(qd), s["violation_joint_speed"]),
            (robot.V_MAX - geometry.safe_norm(twist[:3])) / s["violation_ee_linear_speed"],
            (robot.W_MAX - geometry.safe_norm(twist[3:])) / s["violation_ee_angular_speed"],
            rel(wall, s["violation_wall"]),
            rel(dist, s["violation_obstacle"]),
        ]
    )


def sensed(tracks: Obstacles, k, delay: int, noise: jax.Array, key: jax.Array) -> Obstacles:
    """Obstacles as the controller sees them at update k: the track ``delay`` updates
    earlier (clamped at the start), with independent Gaussian noise of standard
    deviation ``noise`` (m) on every position; radii and walls are exact. ``tracks``:
    (T, ...) leaves, or :class:`SharedTracks`."""
    j = jnp.clip(k - delay, 0, track_length(tracks) - 1)
    obs = track_entry(tracks, j)
    kk = jax.random.fold_in(key, jnp.maximum(k, 0))
    names = ("sphere_center", "capsule_start", "capsule_end")
    keys = jax.random.split(kk, len(names))
    noisy = {
        n: getattr(obs, n) + noise * jax.random.normal(kq, getattr(obs, n).shape, getattr(obs, n).dtype)
        for n, kq in zip(names, keys)
    }
    return dataclasses.replace(obs, **noisy)


def perceived(tracks: Obstacles, key: jax.Array, noise, delay: int, t_erg: float, n_updates: int):
    """What the controller sees at every update k < n_updates: ``(seen, velocities)``.

    seen: :class:`Obstacles` (T, ...), the :func:`sensed` sample of update k.
    velocities: :class:`Obstacles` (T, ...) of rates (m/s; zero for radii and
      walls), as a tracker estimates them from the sensed samples up to k: the
      least-squares slope of :mod:`erg_jax.law.tracking` over the last
      ``tracking.WINDOW`` samples (zero at k = 0). Exact for constant-velocity
      motion from k = 1; with noise σ its noise is σ / t_erg · 0.154 (the
      two-sample difference: σ / t_erg · 1.41).

    Depends on the tracks and the noise only, not on the robot: a pure function,
    the same samples as the single-instance controller gets.
    """
    def step(track, k):
        track, seen, velocity = perceive(tracks, track, k, key, noise, delay, t_erg)
        return track, (seen, velocity)

    _, (seen, velocities) = jax.lax.scan(step, tracking.init(track_entry(tracks, 0)),
                                         jnp.arange(n_updates))
    return seen, velocities


def perceive(tracks: Obstacles, track: tracking.TrackState, k, key, noise, delay: int, t_erg: float):
    """One update of :func:`perceived`: ``(track, seen, velocity)`` at update k, from the
    tracker's state after update k − 1 (the rollout carries it in its scan)."""
    seen = sensed(tracks, k, delay, noise, key)
    track = tracking.push(track, seen)
    return track, seen, tracking.velocity(track, t_erg)


def between(tracks: Obstacles, k, frac) -> Obstacles:
    """The true obstacles at t_k + frac·T_erg (0 ≤ frac < 1): positions interpolated
    linearly between track entries k and k + 1 (held after the last); radii and
    walls of entry k. ``tracks``: (T, ...) leaves, or :class:`SharedTracks`."""
    last = track_length(tracks) - 1
    now = track_entry(tracks, k)
    nxt = track_entry(tracks, jnp.minimum(k + 1, last))
    mix = lambda a, b: a + frac * (b - a)  # noqa: E731
    return dataclasses.replace(
        now, sphere_center=mix(now.sphere_center, nxt.sphere_center),
        capsule_start=mix(now.capsule_start, nxt.capsule_start), capsule_end=mix(now.capsule_end, nxt.capsule_end),
    )


def _twist(arm: dynamics.ArmModel, q, qd, kin):
    return dynamics.ee_jacobian(arm, q, kin) @ qd


def rollout(params: Params, world: World, key: jax.Array, shape: RolloutShape, running=None):
    """Simulate one closed loop for ``shape.n_updates`` ERG periods.

    ``key`` seeds the rollout's randomness (the sensing noise); without
    noise the rollout is deterministic.

    ``running`` (static: which program is built) chooses what comes back. None: the
    :class:`Record`, T rows (what ``erg-jax run``, replay and the viewer show). A running
    reduction (:class:`erg_jax.sim.metrics.Running`: ``init(dtype)``, ``update(state, k, row)``,
    ``result(state, n_updates)``): its result, the metrics, with every update's record row
    folded into the scan's carry and none stacked, so a rollout holds O(1) state whatever its
    length (what the batch evaluator runs). The rows are the same in both: the same closed loop,
    the fields no reduction reads left out by the compiler.
    """
    plant = world.plant
    arm = plant.arm
    tracks = world.obstacles
    structure = shape.structure
    dtype = world.q0.dtype
    t_erg = structure.t_erg
    dt = t_erg / shape.substeps
    lagged = jnp.asarray(world.control_latency) > 0
    if shape.physics_form != "array" and not isinstance(plant, JaxPlant):
        raise InputError("RolloutShape.physics_form", shape.physics_form,
                         f"the element-wise plant step is the JAX plant's; this plant is {type(plant).__name__}")

    def period(carry, k):
        state, q_v, track, tau_prev, inside_prev, acc = carry
        q_r = reference_at(world, k)
        if shape.moving_obstacles:
            obstacles = track_entry(tracks, k)  # the truth at t_k
            # what the controller sees: `sensing_delay` updates old, noisy, velocities tracked
            # (the tracker's few samples ride in the carry: precomputed (T, ...) tracks of what
            # was seen cost 40 % of a batched 10 s rollout on a CPU, measured)
            track, seen, velocities = perceive(tracks, track, k, key, world.sensing_noise, world.sensing_delay, t_erg)
        else:
            obstacles = seen = tracks
            velocities = None
        erg = governor.update(params, structure, state.q, state.qd, q_v, q_r, seen, velocities)
        q_v_new = erg.q_v
        q_v_applied = q_v if shape.erg_delay else q_v_new  # erg_delay 1: the previous update's
        kin0 = dynamics.kinematics(arm, state.q)
        twist0 = _twist(arm, state.q, state.qd, kin0)

        def physics(c, j):
            st, worst, low, low_scaled, prev = c
            truth = between(tracks, k, j.astype(dtype) / shape.substeps) if shape.moving_obstacles else obstacles
            # the true robot judges: plant.link_radii and its model (the controller's: params)
            st_next, tau_cmd, tau_in, tau_app, twist, wall, dist, speed, mass = plant_step.step(
                shape.physics_form, plant, params, structure, st, q_v_applied, prev, lagged, truth)
            excess = plant_excess(st.q, st.qd, tau_in, twist, wall, dist)
            viol = jnp.maximum(excess, 0.0)  # = plant_violations
            scaled = plant_margins(st.q, st.qd, tau_in, twist, wall, dist)
            out = (tau_cmd, tau_app, plant.contact_force(st_next), wall, dist, speed, mass)
            return (st_next, jnp.maximum(worst, viol), jnp.minimum(low, -excess), jnp.minimum(low_scaled, scaled),
                    tau_cmd), out

        worst0 = jnp.zeros((len(VIOLATIONS),), dtype)
        low0 = jnp.full((len(VIOLATIONS),), jnp.inf, dtype)
        (state_next, worst, low, low_scaled, tau_last), (tau_c, tau_a, force, wall_j, dist_j, speed_j, mass_j) = \
            jax.lax.scan(physics, (state, worst0, low0, low0, tau_prev), jnp.arange(shape.substeps))
        # contacts at 1 kHz: an onset is a plant step inside after one outside
        inside = dist_j < 0.0  # (substeps, K)
        onset = inside & ~jnp.concatenate([inside_prev[None], inside[:-1]], axis=0)
        first = jnp.argmax(onset, axis=0)  # (K,): the period's first onset (0 where none)
        has = jnp.any(onset, axis=0)
        at_first = lambda x: jnp.where(has, jnp.take_along_axis(x, first[None], axis=0)[0], x[0])  # noqa: E731
        n_s = obstacles.sphere_radius.shape[0]
        finite = (
            jnp.all(jnp.isfinite(state.q))
            & jnp.all(jnp.isfinite(state.qd))
            & jnp.all(jnp.isfinite(q_v_new))
            & jnp.isfinite(erg.margin.delta)
        )
        t_k = k.astype(dtype) * t_erg
        rec = Record(
            t=t_k,
            q=state.q,
            qd=state.qd,
            q_v=q_v_applied,
            q_r=q_r,
            tau_cmd=tau_c[0],
            tau_applied=tau_a[0],
            delta=erg.margin.delta,
            delta_raw=erg.margin.raw,
            dsm_terms=erg.margin.terms,
            energy=erg.margin.energy,
            ee_pos=kin0.flange,
            ee_rot=kin0.rot[-1],
            ee_twist=twist0,
            wall_dist=wall_j[0],
            sphere_dist=dist_j[0, :n_s],
            capsule_dist=dist_j[0, n_s:],
            wall_min=jnp.min(wall_j, axis=0),
            contact_dist_min=jnp.min(dist_j, axis=0),
            contact_onsets=jnp.sum(onset, axis=0, dtype=jnp.int32),
            contact_onset_time=jnp.where(has, t_k + first.astype(dtype) * dt, jnp.nan),
            contact_speed=at_first(speed_j),
            contact_mass=at_first(mass_j),
            moving_margin=moving_margins(dist_j, speed_j, onset, first, shape.moving_threshold),
            contact_time=jnp.sum(jnp.any(inside, axis=1)).astype(dtype) * dt,
            contact_force=jnp.max(force),
            violation=worst,
            margin=low,
            margin_scaled=low_scaled,
            nonfinite=~finite,
        )
        if running is not None:  # folded into the carry, not stacked
            return (state_next, q_v_new, track, tau_last, inside[-1], running.update(acc, k, rec)), None
        return (state_next, q_v_new, track, tau_last, inside[-1], acc), rec

    state0 = plant.init(world.q0)
    track0 = tracking.init(track_entry(tracks, 0)) if shape.moving_obstacles else None
    tau0 = governor.pd_torque(params, world.q0, jnp.zeros_like(world.q0), world.q0)  # holding torque before t = 0
    first_obs = track_entry(tracks, 0) if shape.moving_obstacles else tracks
    n_k = first_obs.sphere_radius.shape[0] + first_obs.capsule_radius.shape[0]
    acc0 = None if running is None else running.init(dtype)
    carry0 = (state0, world.q0, track0, tau0, jnp.zeros((n_k,), bool), acc0)
    carry, record = jax.lax.scan(period, carry0, jnp.arange(shape.n_updates))
    return record if running is None else running.result(carry[-1], shape.n_updates)


def ref_starts_from_times(times, t_erg: float) -> np.ndarray:
    """ERG update indices at which references given at ``times`` (s) start."""
    return np.rint(np.asarray(times, dtype=np.float64) / t_erg).astype(np.int32)
