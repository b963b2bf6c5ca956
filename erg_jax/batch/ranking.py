"""Scoring and ranking candidates: constraints first (Deb's rules), then the objective.

A candidate's metrics are (P, S) arrays, P candidates over S scenarios (motions × model-error
draws). :func:`scores` reduces them to a mean objective and a total constraint excess per
candidate; :func:`rank` orders candidates so that any feasible one (excess 0) is ahead of any
infeasible one: feasible ones by the objective, infeasible ones by their excess. No penalty
weight lets an unsafe setting win.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Constraints", "rank", "excess", "per_motion", "scores", "DETAILS"]

#: the per-candidate details :func:`scores` returns beside objective and excess
DETAILS = ("static_violations", "robot_moving_rate", "energy_over_limit_rate", "min_distance_mean", "min_dsm_mean")


#: [constraints] robot_moving → the metric whose count > 0 is a robot-moving contact
ROBOT_MOVING = {"every_onset": "contact_robot_moving", "first_contact": "first_contact_robot_moving"}


@dataclasses.dataclass(frozen=True)
class Constraints:
    """What makes a candidate feasible on its scenarios.

    static: the violation columns (``violation_*``) that must be 0 on every scenario;
    max_robot_moving_rate / max_energy_rate: the largest allowed fraction of scenarios with a
    contact while the robot moves towards the person / over the ISO/TS 15066 energy limit;
    moving_metric: the metric that counts robot-moving contacts (a value of ROBOT_MOVING).
    A non-finite rollout always counts against its candidate."""

    static: tuple[str, ...]
    max_robot_moving_rate: float = 0.0
    max_energy_rate: float = 0.0
    moving_metric: str = "contact_robot_moving"


def rank(objective: np.ndarray, excess_: np.ndarray) -> np.ndarray:
    """Order (best first) by Deb's feasibility rules: feasible (excess == 0) by the
    objective (NaN last), then infeasible by total excess."""
    objective = np.where(np.isfinite(objective), objective, np.inf)
    feasible = excess_ <= 0.0
    key = np.where(feasible, objective, np.inf)
    return np.lexsort((objective, excess_, key, ~feasible))


def excess(m: dict, con: Constraints) -> tuple[np.ndarray, dict]:
    """(P,) total constraint excess (0: feasible) and its parts: the number of scenarios'
    static violations (each class counted), non-finite rollouts, and the rates beyond
    their bounds."""
    n = m["contact_count"].shape[0]
    static = sum(np.sum(m[k] > 0, axis=1) for k in con.static) if con.static else np.zeros(n)
    moving = np.mean(m[con.moving_metric] > 0, axis=1)
    energy = np.mean(m["contact_energy_ratio_max"] > 1.0, axis=1)
    nonfinite = np.sum(m["nonfinite"], axis=1)
    total = (static + nonfinite + np.maximum(moving - con.max_robot_moving_rate, 0.0)
             + np.maximum(energy - con.max_energy_rate, 0.0))
    return np.asarray(total, np.float64), {"static_violations": static, "robot_moving_rate": moving,
                                           "energy_over_limit_rate": energy}


def per_motion(m: dict, objective: str, values: dict | None = None) -> np.ndarray:
    """(P, S) objective of each candidate on each scenario (minimised): a metric, the mean
    over the reference steps of ``time_to_target`` (``"time_to_target_mean"``, as the evaluator
    gives it or from a per-step ``time_to_target``; NaN where a step never settled), or
    ``"-KNOB"``: the negative of a free knob's value (``values``)."""
    if objective.startswith("-"):
        shape = m["contact_count"].shape
        return -np.broadcast_to(np.asarray(values[objective[1:]], np.float64)[:, None], shape)
    if objective == "time_to_target_mean" and "time_to_target_mean" not in m:
        ttt = m["time_to_target"]
        with np.errstate(all="ignore"):
            return np.where(np.isnan(ttt).any(axis=-1), np.nan, np.nanmean(ttt, axis=-1))
    return np.asarray(m[objective], np.float64)


def scores(m: dict, con: Constraints, objective: str, values: dict | None = None,
           rejected=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Per candidate (P,): the mean objective over the scenarios (NaN if any is NaN), the
    total constraint excess and the :data:`DETAILS`. ``rejected`` (P,) bool: candidates the
    base config refuses (not simulated): infinite excess, NaN objective and details."""
    total, detail = excess(m, con)
    per = per_motion(m, objective, values)
    with np.errstate(all="ignore"):
        obj = np.where(np.isnan(per).any(axis=1), np.nan, per.mean(axis=1))
    detail = {**detail, "min_distance_mean": np.mean(m["min_distance"], axis=1),
              "min_dsm_mean": np.mean(m["min_dsm"], axis=1)}
    if rejected is not None and np.any(rejected):
        total = np.where(rejected, np.inf, total)
        obj = np.where(rejected, np.nan, obj)
        detail = {k: np.where(rejected, np.nan, np.asarray(v, np.float64)) for k, v in detail.items()}
    return obj, total, detail
