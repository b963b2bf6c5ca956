"""The ERG's prediction through MuJoCo C: the single-instance controller's fast path on a CPU.

On a CPU the JAX prediction is bound by XLA's per-kernel dispatch, not by its
flops: ~60 small kernels per predicted step, ~15 µs a step (docs/speed.md).
MuJoCo C integrates the same closed loop at ~4 µs a step. :class:`MujocoPrediction`
runs the n_pred-step prediction of one update as a ``mujoco.rollout`` of
:func:`erg_jax.law.robot.prediction_mjmodel` (the controller's internal model
of the arm under its own PD+g law, Euler at dt_pred: the law's symplectic Euler)
and hands its samples to the law's own margins
(:func:`erg_jax.law.dsm.window_margin`): the constraint margins, the terminal
energy, the κ scaling, the navigation field and the step check stay the JAX
code the evaluator runs. Only q̂, q̂̇, τ̂, the joint points and the flange twist of
each sample come from MuJoCo (its sensors); q̂̈ is recovered from the velocity
increments (exact for the Euler step up to rounding). :class:`MujocoUpdate` is the
whole ERG step on it (``Controller(prediction="mujoco")``), its step check trying one
candidate at a time.

Where an update's time goes (the certified preset, 301 MuJoCo steps a prediction, this
project's 2-core CPU; ``erg-jax bench --workload controller``): each prediction is
1.3–1.7 ms of MuJoCo (~4.3 µs a step) and 0.2–1 ms of the law's margins (a quiet to a
loaded machine), and an update needs two in turn (the applied q_v's, then the full step's
candidate, which depends on the first's Δ), so the MuJoCo rollouts are most of it. What
does not pay, measured: a model without gravity (its compensation cancels it; 13 % faster
a step) needs g(q̂) for τ̂ from JAX, which costs more than it saves; float32 margins are
no faster; rolling a prediction in chunks in a second thread while the margins of the
chunk before are computed was slower under load (the threads' hand-overs cost more than the overlap);
stopping a prediction where the certificate proves the rest cannot lower the margin
(the terminal set's invariance bounds every later sample by V at the stop) never
triggers for Exp 6's constraint set: Δ's value needs V at the horizon's end wherever
the energy term is the smallest (most updates), and a candidate's sign needs the
joint- and flange-speed terms, which the "certified" terminal set does not bound
(docs/certified.md); a rejected candidate fails on its terminal energy, at
the horizon's end, so it cannot be rejected early either.

Tested against the JAX prediction (``tests/deploy/test_mujoco_prediction.py``): the
same samples to ~1e-12 and the same updates to 1e-9 in float64 over a drive with a
moving person; and the update against the law's ``governor.update`` on recorded states
(``tests/deploy/test_mujoco_update.py``). float64 only (MuJoCo computes in float64).
"""

from __future__ import annotations

import numpy as np

from erg_jax.law import robot

__all__ = ["MujocoPrediction", "MujocoUpdate"]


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


class MujocoUpdate:
    """``update(q, qd, q_v, q_r, obstacles, track)``: :func:`erg_jax.law.governor.update` with
    its predictions rolled in MuJoCo C (:class:`MujocoPrediction`); the navigation field, the
    margins, the certificate's level and the step check's rule are the law's JAX code.

    The same decision as the law's update (tested to 1e-9 in float64, the step check's accept
    or reject included), with less work in the step check:

    * its candidates are tried one at a time, largest fraction first (one prediction each),
      and the first whose raw margin is ≥ 0 is taken: the law takes the largest such
      fraction, so the rest need not be predicted. The full step is the one taken in nearly
      every update, so the check costs one prediction, not one per fraction;
    * a zero step (Δ = 0, or a non-finite step held by :func:`~erg_jax.law.governor.finite_step`)
      needs no check: every candidate is q_v itself, and so is the result.

    params, structure: the law's (float64); cfg: the controller's
    :class:`~erg_jax.law.robot.RobotConfig` (its internal model).

    ``rollouts``: predictions rolled by the last call (1, 2 or, after a rejected full step, 3).
    Not thread-safe (the buffers of its :class:`MujocoPrediction`).
    """

    def __init__(self, params, structure, cfg: robot.RobotConfig):
        import jax

        from erg_jax.law import dsm, governor, navigation, tracking

        p, s = params, structure
        self.params, self.structure = p, s
        self.prediction = MujocoPrediction(cfg, p.kp, p.kd, float(p.dt_pred), s.n_pred, max_rollouts=1)
        mj = self.prediction
        self._fractions = tuple(float(a) for a in governor.STEP_FRACTIONS)
        self.rollouts = 0

        def first(q, qd, qv, qr, obs, states, sensors, track):
            vel = None
            if track is not None:
                track = tracking.push(track, obs)
                vel = tracking.velocity(track, s.t_erg)
            nf = navigation.field(p, s, qv, qr, obs)
            m = dsm.window_margin(p, s, qv, mj.window(q, qd, states[0], sensors[0]), obs, vel)
            return governor.finite_step(p.update_dt * nf.rho * m.delta), track, vel

        def candidate_raw(q, qd, qv, states, sensors, obs, vel):
            return dsm.window_margin(p, s, qv, mj.window(q, qd, states[0], sensors[0]), obs, vel).raw

        self._first = jax.jit(first)
        self._candidate_raw = jax.jit(candidate_raw)

    def __call__(self, q: np.ndarray, qd: np.ndarray, q_v: np.ndarray, q_r: np.ndarray, obstacles, track=None):
        """(q_v⁺ (7,) rad, the obstacle tracker's state) from the measured q (7,) rad, qd (7,)
        rad/s, the applied q_v (7,) and the target q_r (7,) (float64 numpy), ``obstacles`` an
        :class:`~erg_jax.law.params.Obstacles` of arrays, ``track`` the tracker's state or
        None (``obstacle_motion`` "static")."""
        pred = self.prediction
        states, sensors = pred.rollout(q, qd, q_v[None])
        step, track, vel = self._first(q, qd, q_v, q_r, obstacles, states, sensors, track)
        step = np.asarray(step)
        self.rollouts = 1
        if not self.structure.step_check or not step.any():
            return q_v + step, track
        for a in self._fractions:
            candidate = q_v + a * step
            states, sensors = pred.rollout(q, qd, candidate[None])
            self.rollouts += 1
            if float(self._candidate_raw(q, qd, candidate, states, sensors, obstacles, vel)) >= 0.0:
                return candidate, track
        return q_v + 0.0 * step, track
