"""The ERG's prediction through MuJoCo C: the single-instance controller's fast path on a CPU.

On a CPU the JAX prediction is bound by XLA's per-kernel dispatch, not by its
flops: ~60 small kernels per predicted step, ~15 µs a step (issue 15; README
"Speed"). MuJoCo C integrates the same closed loop at a few µs a step. This
module runs the 100-step prediction of one update as a ``mujoco.rollout`` of
:func:`erg_jax.law.robot.prediction_mjmodel` (the controller's internal model
of the arm under its own PD+g law, Euler at dt_pred: the law's symplectic Euler)
and hands its samples to the law's own margins
(:func:`erg_jax.law.dsm.window_margin`): the constraint margins, the terminal
energy, the κ scaling, the navigation field and the step check stay the JAX
code the evaluator runs. Only q̂, q̂̇, τ̂, the joint points and the flange twist of
each sample come from MuJoCo (its sensors); q̂̈ is recovered from the velocity
increments (exact for the Euler step up to rounding).

Tested against the JAX prediction (``tests/deploy/test_controller.py``): the same
samples to ~1e-12 and the same updates to 1e-9 in float64 over a drive with a
moving person, and the step check's candidates. float64 only (MuJoCo computes in
float64).
"""

from __future__ import annotations

import numpy as np

from erg_jax.law import robot

__all__ = ["MujocoPrediction"]


class MujocoPrediction:
    """``window(q, qd, q_vs)``: the samples of the predictions from one measured state
    (q (7,) rad, qd (7,) rad/s) toward each applied reference of ``q_vs`` (k, 7) rad.

    cfg: the controller's :class:`~erg_jax.law.robot.RobotConfig` (its internal model).
    kp, kd: (7,) the law's PD gains; dt: s, the prediction step; n_pred: steps.
    max_rollouts: the largest k asked for (buffers are allocated once for each k ≤ it).

    Not thread-safe (one ``MjData``, shared buffers); the arrays it returns are
    overwritten by the next call with the same k.
    """

    def __init__(self, cfg: robot.RobotConfig, kp, kd, dt: float, n_pred: int, max_rollouts: int = 2):
        import mujoco
        from mujoco import rollout as mj_rollout

        self.model = robot.prediction_mjmodel(cfg, kp, kd, dt)
        self.n_pred, self.dt = int(n_pred), float(dt)
        self._data = [mujoco.MjData(self.model)]
        self._rollout = mj_rollout.Rollout(nthread=0)  # in the caller's thread: the loop keeps the other core
        size = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        nq, nv = self.model.nq, self.model.nv
        # FULLPHYSICS state: time, qpos, qvel, act, ...
        self._qpos, self._qvel = slice(1, 1 + nq), slice(1 + nq, 1 + nq + nv)
        steps = self.n_pred + 1  # the sensors of step k read sample k: n + 1 steps read samples 0..n
        self._buffers = {
            k: dict(initial_state=np.zeros((k, size)), control=np.zeros((k, steps, self.model.nu)),
                    state=np.empty((k, steps, size)), sensordata=np.empty((k, steps, self.model.nsensordata)))
            for k in range(1, max_rollouts + 1)
        }
        self._models = {k: [self.model] * k for k in self._buffers}
        widths = dict(robot.PREDICTION_SENSORS)
        self._points = slice(0, widths["points"])
        self._twist = slice(self._points.stop, self._points.stop + widths["flange_linvel"] + widths["flange_angvel"])
        self._tau = slice(self._twist.stop, self._twist.stop + widths["tau"])

    def rollout(self, q: np.ndarray, qd: np.ndarray, q_vs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run the predictions from (q, qd) toward each row of ``q_vs`` (k, 7); return the raw
        (q̂, q̂̇) of samples 1..n (k, n, 14) and the sensors of samples 0..n (k, n+1, 37), for
        :meth:`window` (inside jit). The arrays are this object's buffers: the next call
        with the same k overwrites them."""
        k = len(q_vs)
        buf = self._buffers[k]
        init = buf["initial_state"]
        init[:, self._qpos] = q
        init[:, self._qvel] = qd
        buf["control"][:] = np.asarray(q_vs)[:, None, :]
        self._rollout.rollout(self._models[k], self._data, skip_checks=True, nstep=self.n_pred + 1, **buf)
        return buf["state"][:, :-1, self._qpos.start:self._qvel.stop], buf["sensordata"]

    def window(self, q, qd, states, sensors):
        """The samples k = 0..n of one prediction from :meth:`rollout`'s (states (n, 14),
        sensors (n+1, 37)) of one row, as a :class:`~erg_jax.law.predict.margins.Window` (numpy or
        jax.numpy: traceable). q̂̈_k = (q̂̇_{k+1} − q̂̇_k) / dt, the Euler step's own increment."""
        import jax.numpy as jnp

        from erg_jax.law.predict.margins import Window

        nq, n = q.shape[0], self.n_pred
        qs = jnp.concatenate([q[None], states[:, :nq]], axis=0)
        qds = jnp.concatenate([qd[None], states[:, nq:]], axis=0)
        qdd = jnp.concatenate([(qds[1:] - qds[:-1]) / self.dt, jnp.zeros_like(qd)[None]], axis=0)
        return Window(q=qs, qd=qds, tau=sensors[:, self._tau], qdd=qdd,
                      points=sensors[:, self._points].reshape(n + 1, robot.N_POINTS, 3), twist=sensors[:, self._twist])
