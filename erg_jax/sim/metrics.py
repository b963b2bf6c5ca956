"""Metrics of one rollout: pure reductions over its :class:`~erg_jax.sim.rollout.Record`.

``summarize`` is jnp-only (vmappable) and reduces a whole record; :class:`Running` computes
the same metrics as running reductions, one update at a time, inside the rollout's scan
(``rollout(..., running=Running(...))``): its state is O(1) per rollout whatever the rollout's
length, so the batch evaluator's chunk never holds a record. ``to_json`` turns one rollout's
metrics into the flat ``metrics.json`` object.
Violations are measured on the *plant's* trajectory at 1 kHz (the record's
violation columns hold each period's worst excess), against the Panda's
published limits, in their units; 0 when never exceeded.

The signed plant margin (``plant_margin``, ``plant_margins``) says how close a
rollout came to a limit, also when it never crossed one: per class of
:data:`~erg_jax.sim.rollout.VIOLATIONS` the smallest signed margin over the
rollout's 1 kHz plant steps, limit − value, made dimensionless by the scales of
:data:`~erg_jax.sim.rollout.MARGIN_SCALES`:

  class                       scale (what a scaled margin of 1 is)
  violation_torque            τ_max,i joint by joint (87 N·m joints 1-4, 12 N·m 5-7): no torque
  violation_joint             0.1 rad: 0.1 rad inside the range
  violation_joint_speed       q̇_max,i joint by joint (2.175 rad/s 1-4, 2.61 rad/s 5-7): at rest
  violation_ee_linear_speed   1.7 m/s: the flange at rest
  violation_ee_angular_speed  2.5 rad/s: the flange at rest
  violation_wall              0.1 m: 10 cm clear of every wall
  violation_obstacle          0.1 m: 10 cm clear of every sphere and capsule

``plant_margin`` is the smallest over the classes: negative exactly where some
``violation_*`` is > 0 (0: at a limit, not over it). A class with nothing to violate
(no walls; no spheres or capsules) is +inf there and never binds.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.law.geometry import safe_norm
from erg_jax.sim.rollout import VIOLATIONS, Record

__all__ = ["summarize", "to_json", "time_to_target", "time_to_target_statistics", "contact_metrics", "energy_ratio",
           "Running", "RunningState", "as_running", "METRIC_UNITS", "METRIC_DOCS"]

METRIC_UNITS = {
    "violation_torque": "N·m",
    "violation_joint": "rad",
    "violation_joint_speed": "rad/s",
    "violation_ee_linear_speed": "m/s",
    "violation_ee_angular_speed": "rad/s",
    "violation_wall": "m",
    "violation_obstacle": "m",
    "final_error": "rad",
    "final_reference_gap": "rad",
    "min_dsm": "1 (Δ before clipping)",
    "time_to_target": "s per reference step",
    "time_to_target_mean": "s (the mean of time_to_target over the reference steps; NaN where one never settled)",
    "time_to_target_unsettled": "1 (reference steps that never settled: time_to_target NaN)",
    "min_wall_distance": "m",
    "standstill_fraction": "1",
    "tracking_error_integral": "rad·s",
    "min_distance": "m (signed, surface to surface, spheres and capsules; the true robot's capsules, 1 kHz)",
    "contact_count": "1 (contact onsets, 1 kHz)",
    "first_contact_time": "s (the first contact onset; null without contact)",
    "contact_time": "s (plant steps in contact)",
    "contact_energy_ratio_max": "1 (ISO/TS 15066 transferred energy over its body-region limit)",
    "contact_robot_moving": "1 (onsets with the robot moving towards the person faster than the threshold)",
    "first_contact_robot_moving": "1 (1 where the rollout's first contact onset had the robot moving towards the "
                                  "person faster than the threshold: the same on both plants)",
    "moving_contact_margin": "m (how near a robot-moving contact came: < 0 exactly where contact_robot_moving > 0; "
                             "rollout.moving_margins)",
    "first_contact_moving_margin": "m (moving_contact_margin up to and including the first contact onset's ERG period: "
                                   "< 0 exactly where first_contact_robot_moving > 0, a sign the same on both plants; "
                                   "its value may differ by the plant steps after the onset in that 10 ms period)",
    "energy_margin": "1 (1 − contact_energy_ratio_max: < 0 where a contact's ISO/TS 15066 energy is over its limit)",
    "contact_speed_max": "m/s",
    "contact_force_max": "N (MJX plant's contact solver; null on the JAX plant)",
    "nonfinite": "bool",
    "plant_margin": "1 (smallest signed plant margin over the classes, each over its scale; < 0: a violation)",
    "plant_margin_class": "index into VIOLATIONS of the class that sets plant_margin",
    "plant_margins": "1 (7,): the smallest signed margin of each class of VIOLATIONS over its scale (inf: nothing to "
                     "violate)",
}

#: What the signed-margin metrics mean (the others are said by their names and units).
METRIC_DOCS = {
    "plant_margin": "how close the plant came to any of its limits: per class of VIOLATIONS the smallest limit − value "
                    "over the rollout's 1 kHz steps over the class's scale (rollout.MARGIN_SCALES), then the smallest "
                    "class; ≥ 0: never over a limit, < 0: violated",
    "plant_margin_class": "which class of VIOLATIONS (index from 0) set plant_margin",
    "plant_margins": "plant_margin of each class separately (a class with nothing to violate: inf)",
    "moving_contact_margin": "the harm score of a robot-moving contact: per ERG period and sphere or capsule the "
                             "smallest over its 1 kHz plant steps of MOVING_SCALE (threshold − v) at the period's "
                             "first contact onset, max(d, MOVING_SCALE (threshold − v)) outside contact and +inf inside "
                             "(d the signed distance, v the robot's speed towards it; rollout.moving_margins), then "
                             "the smallest; < 0 exactly where a contact onset had the robot moving towards the person "
                             "faster than the threshold; +inf without spheres or capsules",
    "energy_margin": "the harm score of energy: 1 − contact_energy_ratio_max (< 0: over the ISO/TS 15066 limit)",
}


def time_to_target(record: Record, ref_start: jax.Array, tolerance: float, t_erg: float) -> jax.Array:
    """(K,) s: per reference step, the time from its start after which
    ‖q_r − q‖ stays below ``tolerance`` until the next step (or the end);
    NaN if it never does (a non-finite q never counts as inside). ``ref_start``: (K,) update
    indices, ascending.
    """
    err = safe_norm(record.q_r - record.q)  # (T,)
    n = err.shape[0]
    k = ref_start.shape[0]
    idx = jnp.arange(n)
    # a step ends where the next starts, or with the record: one still outside the band on the
    # record's last update never settled, whenever the next step was due
    ends = jnp.minimum(jnp.concatenate([ref_start[1:], jnp.array([n], ref_start.dtype)]), n)
    # O(T + K), not (K, T): a moving reference steps at every update (K = T: 4 MB a rollout of 10 s).
    # Row i belongs to the last step started at or before it (the starts ascend; a step that
    # a later one starts at the same row owns no row); each step's last row outside the band:
    seg = jnp.searchsorted(ref_start, idx, side="right") - 1  # -1: before the first step
    bad = ~(err < tolerance) & (seg >= 0)  # a non-finite error is outside the band, never settled
    last_bad = jax.ops.segment_max(jnp.where(bad, idx, -1), jnp.maximum(seg, 0), num_segments=k,
                                   indices_are_sorted=True)
    settled = jnp.maximum(last_bad, ref_start - 1) + 1
    ok = (settled < ends) & (ref_start < n)
    return jnp.where(ok, (settled - ref_start) * t_erg, jnp.nan)


def energy_ratio(v, robot_mass, body_mass, energy_limit):
    """ISO/TS 15066 transferred energy over its body-region limit: E / E_max with
    E = ½ μ v², μ = (1/m_H + 1/m_R)⁻¹ the two-body reduced mass.

    v: m/s, the robot's speed towards the person, clipped at 0 by the caller (moving away
    transfers nothing);
    robot_mass m_R and body_mass m_H: kg (inf for an inanimate obstacle's m_H);
    energy_limit E_max: J (inf: no limit, ratio 0). Arrays of one shape (or
    broadcastable at equal rank), numpy or jnp: the result is of the same kind.
    """
    mu = 1.0 / (1.0 / body_mass + 1.0 / robot_mass)
    # times 1/E_max, not over E_max: what XLA makes of a division by a limit broadcast over the
    # updates, written out, so that one update's ratios (metrics.Running) have the same bits
    return 0.5 * mu * v * v * (1.0 / energy_limit)


def contact_metrics(record: Record, body_mass, energy_limit, moving_threshold: float) -> dict:
    """Contacts with spheres and capsules (signed distance < 0), per ISO/TS 15066,
    measured at every plant step with the true robot's geometry.

    body_mass, energy_limit: (Ns + Nc,) effective human mass (kg) and transferable
    energy (J) of each primitive's body region (inf for inanimate obstacles).
    At each contact onset (the first plant step inside): the robot's speed towards
    the person v (m/s, along the line of closest points), μ = (1/m_H + 1/m_R)⁻¹
    with the robot's effective mass m_R, E = ½ μ v², and E over the region's
    limit. Where one primitive has several onsets in one ERG period (in and out
    within 10 ms), all are counted and the first one's speed and mass stand for them.
    """
    dist = record.contact_dist_min  # (T, K)
    onsets = record.contact_onsets
    onset = onsets > 0
    v = jnp.maximum(record.contact_speed, 0.0)
    ratio = energy_ratio(v, record.contact_mass, body_mass[None, :], energy_limit[None, :])
    zero = jnp.zeros((), dist.dtype)
    first_time = jnp.where(onset, record.contact_onset_time, jnp.inf)
    t_first = jnp.min(first_time, initial=jnp.inf)
    at_first = onset & (first_time == t_first)  # (T, K): the first onset (ties across primitives included)
    # the moving margin before the first onset and at it: the periods before the first onset's, then in
    # that period each primitive's own margin where its onset is a first one, else ≥ 0 (a later onset in the
    # same 10 ms is no first contact; its steps before it were outside, d ≥ 0)
    rows = jnp.arange(onset.shape[0])[:, None]
    period = jnp.min(jnp.where(onset, rows, onset.shape[0]), initial=onset.shape[0])
    mm = record.moving_margin
    before = jnp.where(rows < period, mm, jnp.where((rows == period) & at_first, mm,
                                                    jnp.where(rows == period, jnp.maximum(mm, 0.0), jnp.inf)))
    return {
        "min_distance": jnp.min(dist, initial=jnp.inf),
        "contact_count": jnp.sum(onsets),
        "first_contact_time": t_first,
        "contact_time": jnp.sum(record.contact_time),
        "contact_energy_ratio_max": jnp.max(jnp.where(onset, ratio, zero), initial=zero),
        "contact_robot_moving": jnp.sum(jnp.where(v > moving_threshold, onsets, 0)),
        # decided before any contact force acts, so the JAX plant (no contact dynamics) and the MJX plant
        # (an unyielding person pushing the arm) agree on it; later onsets depend on the plant
        "first_contact_robot_moving": jnp.any(at_first & (v > moving_threshold)).astype(onsets.dtype),
        "first_contact_moving_margin": jnp.min(before, initial=jnp.inf),
        "moving_contact_margin": jnp.min(record.moving_margin, initial=jnp.inf),
        "energy_margin": 1.0 - jnp.max(jnp.where(onset, ratio, zero), initial=zero),
        "contact_speed_max": jnp.max(jnp.where(onset, v, zero), initial=zero),
        # NaN (→ null) where the plant computes no contact forces
        "contact_force_max": jnp.max(record.contact_force),
    }


@jax.jit
def summarize(
    record: Record,
    ref_start: jax.Array,
    tolerance: float,
    t_erg: float,
    body_mass=None,
    energy_limit=None,
    moving_threshold: float = 0.02,
) -> dict:
    """Scalar (and per-step) metrics of one rollout, as jnp arrays.

    Jitted: one compiled program per record shape, inlined where the caller is traced (the
    evaluator's chunk, a vmap). Called eagerly (``erg-jax run``, replay, a test's loop of single
    rollouts) its ~60 operations were ~60 small programs, each traced, lowered and compiled at the
    first call: 3.5 s against 0.6 s for an Exp 5 record on a 2-core CPU (measured 2026-12-25, the
    values bit for bit the same)."""
    worst = jnp.max(record.violation, axis=0)
    out = {name: worst[i] for i, name in enumerate(VIOLATIONS)}
    out["final_error"] = safe_norm(record.q_r[-1] - record.q[-1])
    out["final_reference_gap"] = safe_norm(record.q_r[-1] - record.q_v[-1])
    out["min_dsm"] = jnp.min(record.delta_raw)
    out["time_to_target"] = time_to_target(record, ref_start, tolerance, t_erg)
    out["min_wall_distance"] = jnp.min(record.wall_min, initial=jnp.inf)
    out["standstill_fraction"] = jnp.mean((record.delta <= 0.0).astype(record.delta.dtype))
    out["tracking_error_integral"] = jnp.sum(safe_norm(record.q_r - record.q)) * t_erg
    k = record.contact_speed.shape[-1]
    inf = jnp.full((k,), jnp.inf, record.q.dtype)
    out.update(contact_metrics(
        record,
        inf if body_mass is None else jnp.asarray(body_mass, record.q.dtype),
        inf if energy_limit is None else jnp.asarray(energy_limit, record.q.dtype),
        moving_threshold,
    ))
    out["nonfinite"] = jnp.any(record.nonfinite)
    if record.margin_scaled is not None:  # a hand-made record may have none
        per_class = jnp.min(record.margin_scaled, axis=0)  # (7,)
        out["plant_margins"] = per_class
        out["plant_margin"] = jnp.min(per_class)
        out["plant_margin_class"] = jnp.argmin(per_class).astype(jnp.int32)
    return out


def _divide(x: jax.Array, n: int) -> jax.Array:
    """x / n rounded once, as numpy divides: XLA would multiply by a rounded 1/n (an ulp off)."""
    return x / jax.lax.optimization_barrier(jnp.asarray(n, x.dtype))


def time_to_target_statistics(ttt: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(mean, unsettled)`` of per-step times to target ``ttt`` (K,) s (:func:`time_to_target`):
    the mean over the K steps, NaN where any never settled (is NaN), and the count of those
    (int32). The sum runs in step order, from 0, as :class:`Running` adds the steps, and is
    divided as numpy divides: the same bits from the record and from the running form, and as
    numpy's mean of the K times below 8 steps (numpy adds fewer than 8 numbers in order)."""
    unsettled = jnp.sum(jnp.isnan(ttt), dtype=jnp.int32)
    total = jax.lax.scan(lambda c, x: (c + x, None), jnp.zeros((), ttt.dtype), ttt)[0]
    return jnp.where(unsettled > 0, jnp.nan, _divide(total, ttt.shape[0])), unsettled


def as_running(m: dict) -> dict:
    """:func:`summarize`'s metrics as :class:`Running` gives them: the per-step ``time_to_target``
    (K,) replaced by its :func:`time_to_target_statistics`, ``time_to_target_mean`` and
    ``time_to_target_unsettled`` (what the batch evaluator returns, whichever form it ran)."""
    out = {k: v for k, v in m.items() if k != "time_to_target"}
    out["time_to_target_mean"], out["time_to_target_unsettled"] = time_to_target_statistics(m["time_to_target"])
    return out


class RunningState(NamedTuple):
    """The carry of :class:`Running`: scalars and one (7,) pair per rollout, whatever its length
    or its number of reference steps. ``dtype`` is the record's (float64 or float32), ``int``
    JAX's default integer, ``ttt_sum`` of JAX's default float (what an integer count of updates
    times t_erg gives, as :func:`time_to_target` computes it).

    worst (7,) dtype: the largest ``violation`` row so far (:data:`VIOLATIONS`, ≥ 0).
    low_scaled (7,) dtype: the smallest ``margin_scaled`` row so far (+inf at the start).
    min_dsm, min_wall () dtype: the smallest ``delta_raw`` and wall distance so far (+inf).
    standstill () int32: updates with Δ ≤ 0. error_sum () rad: Σ ‖q_r − q‖.
    final_error, final_gap () rad: the latest update's ‖q_r − q‖ and ‖q_r − q_v‖.
    step () int32: the reference step the latest update belongs to (−1: before the first).
    last_bad () int: the latest update of that step outside the band (−1: none yet).
    was_bad () bool: whether the latest update was outside the band (a step closed on one never
      settled). ttt_sum () s: Σ time to target of the steps closed and settled, in step order.
    unsettled () int32: steps closed without settling (empty steps and steps after the end
      included at the end).
    min_distance () m, contact_count () int, first_time () s (+inf: no onset yet),
    contact_time () s, energy_max () 1, moving_count () int, seen () bool (an onset happened),
    first_moving () int32, first_margin () m, moving_min () m, speed_max () m/s,
    force_max () N (−inf at the start), nonfinite () bool: the contact and health reductions of
    :func:`contact_metrics` and :func:`summarize`.
    """

    worst: jax.Array
    low_scaled: jax.Array
    min_dsm: jax.Array
    min_wall: jax.Array
    standstill: jax.Array
    error_sum: jax.Array
    final_error: jax.Array
    final_gap: jax.Array
    step: jax.Array
    last_bad: jax.Array
    was_bad: jax.Array
    ttt_sum: jax.Array
    unsettled: jax.Array
    min_distance: jax.Array
    contact_count: jax.Array
    first_time: jax.Array
    contact_time: jax.Array
    energy_max: jax.Array
    moving_count: jax.Array
    seen: jax.Array
    first_moving: jax.Array
    first_margin: jax.Array
    moving_min: jax.Array
    speed_max: jax.Array
    force_max: jax.Array
    nonfinite: jax.Array


class Running:
    """:func:`summarize`'s metrics as running reductions over a rollout's updates: what the
    rollout carries through its scan instead of stacking a :class:`~erg_jax.sim.rollout.Record`
    (``rollout(params, world, key, shape, running=Running(...))`` returns :meth:`result`).

    The arguments are :func:`summarize`'s: ``ref_start`` (K,) update indices (ascending),
    ``tolerance`` rad, ``t_erg`` s, ``body_mass`` and ``energy_limit`` (Ns + Nc,) kg and J per
    sphere then capsule (None: inanimate, inf), ``moving_threshold`` m/s. Arrays may be traced
    (built inside the caller's jit); the object itself is static structure, not a pytree.

    :meth:`init` gives the O(1) :class:`RunningState`, :meth:`update` folds in one update's
    record row (the Record of one update: every field without its leading T axis) and
    :meth:`result` gives every metric of :func:`summarize` except the per-step
    ``time_to_target`` (K,), which is replaced by ``time_to_target_mean`` and
    ``time_to_target_unsettled`` (:func:`as_running`): a moving reference steps at every
    update, and K entries per rollout would grow with its length. Each step's settling is
    decided when the next one starts (the last time its error was outside the band is carried).

    Equal to :func:`as_running` of :func:`summarize` bit for bit where the reduction is a max,
    a min, a count or the last row; the sums (``tracking_error_integral``, ``contact_time``)
    add the updates one by one in time order where ``summarize`` lets XLA order its sum, so
    they may differ in the last bits (tested to 1e-12 relative in float64).
    """

    def __init__(self, ref_start, tolerance: float, t_erg: float, body_mass=None, energy_limit=None,
                 moving_threshold: float = 0.02):
        self.ref_start = jnp.asarray(ref_start)
        self.tolerance, self.t_erg, self.moving_threshold = tolerance, t_erg, moving_threshold
        self.body_mass, self.energy_limit = body_mass, energy_limit

    def init(self, dtype) -> RunningState:
        """The state before the first update, for a record of ``dtype``."""
        inf = jnp.asarray(jnp.inf, dtype)
        count = jnp.zeros((), jnp.sum(jnp.zeros((0,), jnp.int32)).dtype)  # what jnp.sum of int32 counts gives
        zero = jnp.zeros((), dtype)
        n = len(VIOLATIONS)
        return RunningState(
            worst=jnp.zeros((n,), dtype), low_scaled=jnp.full((n,), jnp.inf, dtype), min_dsm=inf, min_wall=inf,
            standstill=jnp.zeros((), jnp.int32), error_sum=zero, final_error=jnp.asarray(jnp.nan, dtype),
            final_gap=jnp.asarray(jnp.nan, dtype), step=jnp.asarray(-1, jnp.int32),
            last_bad=jnp.asarray(-1, jnp.result_type(int)), was_bad=jnp.zeros((), bool),
            ttt_sum=jnp.zeros((), jnp.result_type(float)), unsettled=jnp.zeros((), jnp.int32),
            min_distance=inf, contact_count=count, first_time=inf, contact_time=zero, energy_max=zero,
            moving_count=count, seen=jnp.zeros((), bool), first_moving=jnp.zeros((), jnp.int32), first_margin=inf,
            moving_min=inf, speed_max=zero, force_max=-inf, nonfinite=jnp.zeros((), bool),
        )

    def _close(self, st: RunningState) -> tuple[jax.Array, jax.Array]:
        """(unsettled, ttt_sum) with the step ``st.step`` closed: settled unless its last update
        was outside the band; its time from its start to one update after its last bad one."""
        live = st.step >= 0
        start = self.ref_start[jnp.maximum(st.step, 0)]
        settled = jnp.maximum(st.last_bad, start - 1) + 1
        ttt = (settled - start) * self.t_erg
        return (st.unsettled + (live & st.was_bad).astype(jnp.int32),
                st.ttt_sum + jnp.where(live & ~st.was_bad, ttt, jnp.zeros((), st.ttt_sum.dtype)))

    def update(self, st: RunningState, k, row) -> RunningState:
        """The state after update ``k`` (int, from 0), whose record row is ``row``."""
        dtype = row.q.dtype
        k = jnp.asarray(k, st.last_bad.dtype)
        err = safe_norm(row.q_r - row.q)
        # time to target: the step this update belongs to (the last started at or before it)
        step = (jnp.searchsorted(self.ref_start, k, side="right") - 1).astype(jnp.int32)
        new = step != st.step
        unsettled, ttt_sum = self._close(st)
        # steps started and superseded before this update own no update: never settled
        skipped = step - st.step - 1
        unsettled = jnp.where(new, unsettled + skipped, st.unsettled)
        ttt_sum = jnp.where(new, ttt_sum, st.ttt_sum)
        bad = ~(err < self.tolerance) & (step >= 0)  # a non-finite error is outside the band
        last_bad = jnp.where(bad, k, jnp.where(new, jnp.asarray(-1, k.dtype), st.last_bad))
        # contacts (contact_metrics, one row at a time)
        zero = jnp.zeros((), dtype)
        onsets = row.contact_onsets
        onset = onsets > 0
        v = jnp.maximum(row.contact_speed, 0.0)
        n_k = onsets.shape[-1]
        inf_k = jnp.full((n_k,), jnp.inf, dtype)
        body = inf_k if self.body_mass is None else jnp.asarray(self.body_mass, dtype)
        limit = inf_k if self.energy_limit is None else jnp.asarray(self.energy_limit, dtype)
        ratio = energy_ratio(v, row.contact_mass, body, limit)
        time = jnp.where(onset, row.contact_onset_time, jnp.inf)
        t_row = jnp.min(time, initial=jnp.inf)
        any_onset = jnp.any(onset)
        at_first = onset & (time == t_row)  # this row's first onsets: the rollout's first where none came before
        mm = row.moving_margin
        first_row = jnp.min(jnp.where(any_onset, jnp.where(at_first, mm, jnp.maximum(mm, 0.0)), mm), initial=jnp.inf)
        first_moving = jnp.any(at_first & (v > self.moving_threshold)).astype(jnp.int32)
        return RunningState(
            worst=jnp.maximum(st.worst, row.violation),
            low_scaled=jnp.minimum(st.low_scaled, row.margin_scaled),
            min_dsm=jnp.minimum(st.min_dsm, row.delta_raw),
            min_wall=jnp.minimum(st.min_wall, jnp.min(row.wall_min, initial=jnp.inf)),
            standstill=st.standstill + (row.delta <= 0.0).astype(jnp.int32),
            error_sum=st.error_sum + err,
            final_error=err,
            final_gap=safe_norm(row.q_r - row.q_v),
            step=step, last_bad=last_bad, was_bad=bad, ttt_sum=ttt_sum, unsettled=unsettled,
            min_distance=jnp.minimum(st.min_distance, jnp.min(row.contact_dist_min, initial=jnp.inf)),
            contact_count=st.contact_count + jnp.sum(onsets),
            first_time=jnp.minimum(st.first_time, t_row),
            contact_time=st.contact_time + row.contact_time,
            energy_max=jnp.maximum(st.energy_max, jnp.max(jnp.where(onset, ratio, zero), initial=zero)),
            moving_count=st.moving_count + jnp.sum(jnp.where(v > self.moving_threshold, onsets, 0)),
            seen=st.seen | any_onset,
            first_moving=jnp.where(st.seen, st.first_moving, first_moving),
            first_margin=jnp.where(st.seen, st.first_margin, jnp.minimum(st.first_margin, first_row)),
            moving_min=jnp.minimum(st.moving_min, jnp.min(mm, initial=jnp.inf)),
            speed_max=jnp.maximum(st.speed_max, jnp.max(jnp.where(onset, v, zero), initial=zero)),
            force_max=jnp.maximum(st.force_max, row.contact_force),
            nonfinite=st.nonfinite | row.nonfinite,
        )

    def of_record(self, record: Record) -> dict:
        """The metrics of a stacked record, folded in one row at a time as the rollout's scan
        does (:meth:`init`, :meth:`update` per row, :meth:`result`): the running form's answer
        for a record made by hand or by ``rollout(...)`` without ``running``."""
        def step(st, k_row):
            k, row = k_row
            return self.update(st, k, row), None

        n = record.q.shape[0]
        st, _ = jax.lax.scan(step, self.init(record.q.dtype), (jnp.arange(n), record))
        return self.result(st, n)

    def result(self, st: RunningState, n_updates: int) -> dict:
        """The metrics (see the class docstring) after the last of ``n_updates`` updates."""
        unsettled, ttt_sum = self._close(st)
        n_steps = self.ref_start.shape[0]
        unsettled = unsettled + (n_steps - 1 - st.step)  # steps that start at or after the end
        out = {name: st.worst[i] for i, name in enumerate(VIOLATIONS)}
        out["final_error"] = st.final_error
        out["final_reference_gap"] = st.final_gap
        out["min_dsm"] = st.min_dsm
        out["time_to_target_mean"] = jnp.where(unsettled > 0, jnp.nan, _divide(ttt_sum, n_steps))
        out["time_to_target_unsettled"] = unsettled
        out["min_wall_distance"] = st.min_wall
        out["standstill_fraction"] = st.standstill.astype(st.error_sum.dtype) / n_updates
        out["tracking_error_integral"] = st.error_sum * self.t_erg
        out.update({
            "min_distance": st.min_distance,
            "contact_count": st.contact_count,
            "first_contact_time": st.first_time,
            "contact_time": st.contact_time,
            "contact_energy_ratio_max": st.energy_max,
            "contact_robot_moving": st.moving_count,
            "first_contact_robot_moving": st.first_moving,
            "first_contact_moving_margin": st.first_margin,
            "moving_contact_margin": st.moving_min,
            "energy_margin": 1.0 - st.energy_max,
            "contact_speed_max": st.speed_max,
            "contact_force_max": st.force_max,
        })
        out["nonfinite"] = st.nonfinite
        out["plant_margins"] = st.low_scaled
        out["plant_margin"] = jnp.min(st.low_scaled)
        out["plant_margin_class"] = jnp.argmin(st.low_scaled).astype(jnp.int32)
        return out


def _json_value(x):
    a = np.asarray(x)
    if a.dtype == bool:
        return bool(a) if a.ndim == 0 else [bool(v) for v in a]
    if a.dtype.kind in "iu" and a.ndim == 0:
        return int(a)
    if a.ndim == 0:
        v = float(a)
        return v if math.isfinite(v) else None
    return [(float(v) if math.isfinite(float(v)) else None) for v in a.ravel()]


def to_json(metrics: dict) -> dict:
    """Flat JSON-ready dict: floats, lists, bools; non-finite → null."""
    return {k: _json_value(v) for k, v in metrics.items()}
