"""Metrics of one rollout: pure reductions over its :class:`~erg_jax.sim.rollout.Record`.

``summarize`` is jnp-only (vmappable, for the batch evaluator);
``to_json`` turns one rollout's metrics into the flat ``metrics.json`` object.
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

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.law.geometry import safe_norm
from erg_jax.sim.rollout import VIOLATIONS, Record

__all__ = ["summarize", "to_json", "time_to_target", "contact_metrics", "energy_ratio", "METRIC_UNITS",
           "METRIC_DOCS"]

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
    ends = jnp.concatenate([ref_start[1:], jnp.array([n], ref_start.dtype)])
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
    return 0.5 * mu * v * v / energy_limit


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
