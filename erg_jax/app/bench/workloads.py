"""The benchmarks' workloads as data: the config they start from, the sweep workload, the
person beside the start pose, and the compiled layouts measured against each other.

Read by the ``bench_*`` workloads, :mod:`erg_jax.app.bench.peers` and :mod:`erg_jax.app.bench.profile`;
nothing here compiles or times anything (JAX is imported only when an experiment is built).
"""

from __future__ import annotations

import dataclasses
import pathlib

__all__ = ["EXP6_CONFIG", "START_Q", "HEAD", "ARMS", "WALL", "SWEEP_OVERRIDES", "sweep_experiment", "sweep_config", "Layout",
           "LAYOUTS"]

#: the config every Exp 6 workload reads (the controller's settings, the sweep's base)
EXP6_CONFIG = pathlib.Path(__file__).resolve().parents[3] / "configs" / "exp6.toml"

#: rad: the start pose of the controller and prediction benchmarks: Exp 6's q0 (``robot.Q0``) to three
#: decimals, as every figure in results/bench/ was measured
START_Q = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
#: the person beside :data:`START_Q`: the head, a sphere (center (m), radius (m)) ...
HEAD = ((0.55, 0.25, 0.80), 0.10)
#: ... and the upper arm and forearm, capsules (start (m), end (m), radius (m))
ARMS = (((0.80, 0.20, 0.55), (0.60, 0.15, 0.40), 0.05), ((0.60, 0.15, 0.40), (0.45, 0.05, 0.50), 0.05))
#: the sweep workload's one wall, behind the base (unit normal, offset (m)): one more constraint to check
WALL = ((-1.0, 0.0, 0.0), 0.4)

#: the sweep workload: these overrides on :data:`EXP6_CONFIG` (sweeps/gpu-262k.toml runs the same)
SWEEP_OVERRIDES = [
    "scenario.duration=10.0",
    f"scenario.walls=[{{normal={list(WALL[0])}, offset={WALL[1]}}}]",
    "erg.dsm=['torque','joint','joint_speed','ee_speed','wall','sphere','cylinder','energy']",
    "erg.nf=['joint','wall','sphere','cylinder']",
    "erg.link_radii=[0.135, 0.110, 0.110, 0.086, 0.086, 0.085, 0.112]",
    "human.start=0.0",
]


def sweep_experiment(dtype: str, backend: str, duration: float = 10.0, overrides=(), solver: str = "auto"):
    """The evaluator's benchmark workload as an Experiment: Exp 6 (moving pose reference),
    ``duration`` s, head sphere + two arm capsules (sampled people) + one wall, 7 link
    capsules, 100-step prediction; ``overrides`` (config ``key=value``) after
    :data:`SWEEP_OVERRIDES`, e.g. a :class:`Layout`'s; ``solver``: ``LawStructure.solver``
    (the 7×7 solves of the prediction, the JAX plant and the contact's effective mass)."""
    from erg_jax import config as config_lib

    ex = config_lib.build(sweep_config(dtype, duration, overrides), backend=backend)
    if solver == ex.shape.structure.solver:
        return ex
    structure = dataclasses.replace(ex.shape.structure, solver=solver)
    return dataclasses.replace(ex, shape=dataclasses.replace(ex.shape, structure=structure))


def sweep_config(dtype: str, duration: float = 10.0, overrides=()):
    """The config of :func:`sweep_experiment`, loaded and checked (a bad value is named here, before
    anything is built or compiled)."""
    from erg_jax import config as config_lib

    over = [o for o in SWEEP_OVERRIDES if not o.startswith("scenario.duration")] + [
        f"scenario.duration={duration}", f"plant.dtype='{dtype}'", *overrides]
    return config_lib.load(EXP6_CONFIG, over)


@dataclasses.dataclass(frozen=True)
class Layout:
    """One compiled layout of the prediction (and plant), measured against the others.

    ``what`` says what it is; ``solver`` the 7×7 solve it computes with (``LawStructure.solver``,
    :data:`erg_jax.law.dynamics.SOLVERS`), ``overrides`` the config overrides that select it in
    the sweep workload (:func:`sweep_experiment`)."""

    what: str
    solver: str = "auto"
    overrides: tuple[str, ...] = ()


#: the compiled layouts side by side (``bench --workload layout``, the profile's loops): name → Layout.
LAYOUTS = {
    "lu": Layout("jnp.linalg.solve (LU with pivoting: library calls) for the 7x7 solves of the prediction, the "
                 "JAX plant and the contact's effective mass", solver="lu"),
    "cholesky": Layout("dynamics.spd_solve: an unrolled Cholesky solve in element-wise operations", solver="cholesky"),
    "elementwise": Layout("plant.prediction_form = 'elementwise': each predicted step in scalar form, one arm per "
                          "lane (erg_jax.law.predict.elementwise); the evaluator only (the controller is unchanged)",
                          overrides=("plant.prediction_form='elementwise'",)),
    "kernel": Layout("plant.prediction_form = 'kernel': the element-wise prediction scan as one Pallas kernel, a "
                     "block of arms per program (erg_jax.law.predict.kernel; Triton on a GPU, interpret mode elsewhere); "
                     "the evaluator only", overrides=("plant.prediction_form='kernel'",)),
    "physics": Layout("plant.physics_form = 'elementwise': each 1 kHz plant step and what it judges in scalar form "
                      "(erg_jax.sim.step.elementwise; the JAX plant); the prediction in the array form",
                      overrides=("plant.physics_form='elementwise'",)),
    "kernel/elementwise": Layout("the prediction as the Pallas kernel, the plant step element-wise",
                                 overrides=("plant.prediction_form='kernel'", "plant.physics_form='elementwise'")),
    "kernel/kernel": Layout("the prediction as the Pallas kernel, each plant step as another (one launch per step)",
                            overrides=("plant.prediction_form='kernel'", "plant.physics_form='kernel'")),
}
