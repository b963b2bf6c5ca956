"""How much ``erg-jax guide`` measures: a :class:`Budget` per ``--budget`` name (:data:`BUDGETS`).

A budget sets the rollouts' length, how many people, model-error draws and falsifier worlds
each measurement uses, the validation set's size, the batch shapes of the evaluate calls,
and every step's candidates (:mod:`erg_jax.batch.guide.steps` draws them from here).
``small`` fits this project's 2-core CPU (≤ 20 min); ``full`` is for a GPU.
"""

from __future__ import annotations

import dataclasses

__all__ = ["Budget", "BUDGETS"]


@dataclasses.dataclass(frozen=True)
class Budget:
    """How much each step measures. Durations s; counts of rollouts."""

    name: str
    duration: float = 3.0  # people and obstacle-free rollouts
    people: int = 8  # training people (one model-error draw each)
    fast_people: int = 8
    worlds: int = 16  # falsifier worlds per horizon (0: not measured)
    draws: int = 4  # model-error draws of the obstacle-free steps
    validation_people: int = 16
    validation_draws: int = 8
    chunk: int = 16
    batch: int | None = None  # candidates per evaluate call, the last call padded (None: a step's all at once);
    #                           a fixed batch makes every call of a role one compiled shape (P is part of it)
    latency_repeats: int = 200  # 0: not measured (no real-time constraint applied)
    pd_step: float = 0.2
    pd_duration: float = 3.0
    pd_scales: tuple = (0.5, 0.7, 1.0, 1.4, 2.0)
    pd_damping: tuple = (1.0, 1.5)
    horizons: tuple = ((50, 0.002), (100, 0.002), (150, 0.002))
    etas: tuple = (0.005, 0.02, 0.05, 0.1)
    eta_obstacles: tuple = (1e-4, 1e-3, 1e-2)
    kappa_scales: tuple = (0.5, 1.0, 2.0)
    e_terms: tuple = (3.0, 6.0, 12.0, 24.0, 48.0)
    zetas: tuple = (0.25, 0.40, 0.55)
    deltas: tuple = (0.005, 0.01, 0.02)


BUDGETS = {
    "small": Budget("small"),
    "full": Budget("full", duration=8.0, people=128, fast_people=128, worlds=1024, draws=64, validation_people=1024,
                   validation_draws=256, chunk=1024, latency_repeats=2000, pd_scales=(0.35, 0.5, 0.7, 0.85, 1.0, 1.2,
                   1.4, 1.7, 2.0, 2.5), pd_damping=(0.7, 1.0, 1.4),
                   horizons=((25, 0.002), (50, 0.002), (75, 0.002), (100, 0.002), (150, 0.002), (200, 0.002)),
                   etas=(0.002, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15),
                   eta_obstacles=(1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2), kappa_scales=(0.25, 0.5, 0.75, 1.0, 1.5, 2.0,
                   3.0, 4.0), e_terms=(1.5, 3.0, 6.0, 9.0, 12.0, 16.0, 24.0, 32.0, 48.0, 64.0),
                   zetas=(0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6), deltas=(0.0025, 0.005, 0.01, 0.015,
                   0.02, 0.03, 0.04)),
}
