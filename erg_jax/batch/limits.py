"""Which plant-measured limits a batch counts: the one list of violation names and its subsets.

:data:`erg_jax.sim.rollout.VIOLATIONS` names the limits the plant measures at
1 kHz (the columns of ``Record.violation``). A "static violation" is any of
them exceeded. :data:`FAIL_SAFE` is the subset a real arm's reflexes stop on;
:data:`GUARDS` says which of them each DSM term is meant to prevent, so a
report or a tuning problem can hold a setting to the limits its DSM guards.
"""

from __future__ import annotations

from erg_jax.sim.rollout import VIOLATIONS

__all__ = ["STATIC", "FAIL_SAFE", "GUARDS", "guarded"]

#: every plant-measured limit
STATIC: tuple[str, ...] = tuple(VIOLATIONS)

#: the robot's own reflex limits (torque, joint range, joint speed, Cartesian speeds):
#: every limit except the workspace ones (walls, obstacles), which the robot does not know
FAIL_SAFE: tuple[str, ...] = tuple(v for v in VIOLATIONS if v not in ("violation_wall", "violation_obstacle"))

#: DSM term (:data:`erg_jax.law.params.DSM_TERMS`) → the violation columns it is meant to prevent
GUARDS: dict[str, tuple[str, ...]] = {
    "torque": ("violation_torque",), "joint": ("violation_joint",), "joint_speed": ("violation_joint_speed",),
    "ee_speed": ("violation_ee_linear_speed", "violation_ee_angular_speed"), "wall": ("violation_wall",),
    "sphere": ("violation_obstacle",), "cylinder": ("violation_obstacle",),
}


def guarded(dsm) -> list[str]:
    """The violation columns the DSM terms ``dsm`` guard, in :data:`STATIC`'s order."""
    cols = {c for t in dsm for c in GUARDS.get(t, ())}
    return [v for v in STATIC if v in cols]
