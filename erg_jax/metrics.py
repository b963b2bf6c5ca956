"""Metrics of one rollout: pure reductions over its :class:`~erg_jax.simulate.Record`.

``summarize`` is jnp-only (vmappable, for the batch evaluator);
``to_json`` turns one rollout's metrics into the flat ``metrics.json`` object.
Violations are measured on the *plant's* trajectory at 1 kHz (the record's
violation columns hold each period's worst excess), against the Panda's
published limits, in their units; 0 when never exceeded.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.simulate import VIOLATIONS, Record

__all__ = ["summarize", "to_json", "time_to_target", "METRIC_UNITS"]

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
    "nonfinite": "bool",
}


def time_to_target(record: Record, ref_start: jax.Array, tolerance: float, t_erg: float) -> jax.Array:
    """(K,) s: per reference step, the time from its start after which
    ‖q_r − q‖ stays below ``tolerance`` until the next step (or the end);
    NaN if it never does.
    """
    err = jnp.linalg.norm(record.q_r - record.q, axis=-1)  # (T,)
    n = err.shape[0]
    idx = jnp.arange(n)
    ends = jnp.concatenate([ref_start[1:], jnp.array([n], ref_start.dtype)])

    def one(start, end):
        inside = (idx >= start) & (idx < end)
        bad = inside & (err >= tolerance)
        last_bad = jnp.max(jnp.where(bad, idx, start - 1))
        settled = last_bad + 1
        ok = (settled < end) & (start < n)
        return jnp.where(ok, (settled - start) * t_erg, jnp.nan)

    return jax.vmap(one)(ref_start, ends)


def summarize(record: Record, ref_start: jax.Array, tolerance: float, t_erg: float) -> dict:
    """Scalar (and per-step) metrics of one rollout, as jnp arrays."""
    worst = jnp.max(record.violation, axis=0)
    out = {name: worst[i] for i, name in enumerate(VIOLATIONS)}
    out["final_error"] = jnp.linalg.norm(record.q_r[-1] - record.q[-1])
    out["final_reference_gap"] = jnp.linalg.norm(record.q_r[-1] - record.q_v[-1])
    out["min_dsm"] = jnp.min(record.delta_raw)
    out["time_to_target"] = time_to_target(record, ref_start, tolerance, t_erg)
    out["min_wall_distance"] = jnp.min(record.wall_dist, initial=jnp.inf)
    out["standstill_fraction"] = jnp.mean((record.delta <= 0.0).astype(record.delta.dtype))
    out["nonfinite"] = jnp.any(record.nonfinite)
    return out


def _json_value(x):
    a = np.asarray(x)
    if a.dtype == bool:
        return bool(a) if a.ndim == 0 else [bool(v) for v in a]
    if a.ndim == 0:
        v = float(a)
        return v if math.isfinite(v) else None
    return [(float(v) if math.isfinite(float(v)) else None) for v in a.ravel()]


def to_json(metrics: dict) -> dict:
    """Flat JSON-ready dict: floats, lists, bools; non-finite → null."""
    return {k: _json_value(v) for k, v in metrics.items()}
