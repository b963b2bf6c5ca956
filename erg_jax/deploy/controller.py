"""The single-instance controller: the evaluated control law, for a real robot loop.

    ctl = Controller.from_file("results/tune/tuned.toml")   # or Controller(config.load(path).controller)
    ctl.reset(q_measured)
    every 1 ms:   tau = ctl.torque(q, dq)                       # PD + g with the applied q_v
    every 10 ms:  q_v = ctl.update(q, dq, reference, obstacles)   # the ERG

``reference`` is a joint vector (7,) or a flange pose ``(position (3,),
rotation (3, 3))``, solved by the same warm-started IK the evaluator uses;
``obstacles`` an :class:`~erg_jax.law.params.Obstacles` or a dict with lists
``walls`` [(normal, offset)], ``spheres`` [(center, radius)], ``capsules``
[(start, end, radius)] (m). With ``erg.obstacle_motion = "velocity"`` the
controller tracks each obstacle's velocity over its last updates
(:mod:`erg_jax.law.tracking`), as the rollout does; when the obstacle counts
change the history starts again (a newly seen set has velocity 0). Each
distinct number of obstacles compiles once.

The ERG update is the law's own (``governor.update``, ``ik``), so driving a
plant through this class reproduces the evaluator's rollout (tested: q within
1e-6 rad in float64 over 10 s). The 1 kHz torque's gravity g(q) is MuJoCo C's
``mj_rne`` on the MuJoCo model of the controller's robot (the same arm as its
:class:`~erg_jax.law.dynamics.ArmModel`; tested equal to
``governor.pd_torque`` to 1e-9): ~2 µs a call where a jitted JAX call costs
~80 µs of dispatch on a 2-core CPU.

A Controller is not thread-safe, with one exception: ``update`` may run in one
thread while ``torque(..., q_v=...)`` runs in another (the two share no mutable
state then: ``torque`` writes into its own ``MjData``, ``update`` into the ERG's
state), which is how :mod:`erg_jax.deploy.realtime` runs them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from erg_jax.errors import InputError, NotReadyError
from erg_jax.law.settings import ControllerSettings

__all__ = ["Controller", "OBSTACLE_KEYS", "PREDICTIONS"]

#: Keys of an obstacles dict, and what each entry holds (m).
OBSTACLE_KEYS = {"walls": ("normal (3,)", "offset"), "spheres": ("center (3,)", "radius"),
                 "capsules": ("start (3,)", "end (3,)", "radius")}
_DTYPES = ("float32", "float64")
#: Where ``Controller.update`` runs the 100-step prediction: "jax" (the law's own scan) or
#: "mujoco" (MuJoCo C's rollout of the same closed loop, :mod:`erg_jax.deploy.mujoco_prediction`;
#: float64; the margins, field and step check stay the law's JAX code).
PREDICTIONS = ("jax", "mujoco")


class Controller:
    """PD+g at 1 kHz and the ERG at 100 Hz for one arm (see the module docstring).

    settings: the controller's validated ``robot``, ``pd`` and ``erg`` sections
      (:class:`~erg_jax.law.settings.ControllerSettings`; a config's ``.controller``).
    dtype: "float64" or "float32", of the ERG update (the torque is float64).
    prediction_form: how the law's prediction is computed, one of
      :data:`erg_jax.law.params.PREDICTION_FORMS` (the same values); None:
      :data:`erg_jax.law.params.ONE_ARM_PREDICTION`, the faster for one arm.
    prediction: one of :data:`PREDICTIONS`: "mujoco" computes the same update (to
      ~1e-9, tested) ~1.4x faster on a 2-core CPU (docs/speed.md); float64 only.
    solver: the 7×7 solve of the prediction, one of :data:`erg_jax.law.dynamics.SOLVERS`
      (``LawStructure.solver``).
    """

    def __init__(self, settings: ControllerSettings, dtype: str = "float64", prediction_form: str | None = None,
                 prediction: str = "jax", solver: str = "auto"):
        if not isinstance(settings, ControllerSettings):
            raise InputError("Controller(settings)", type(settings).__name__,
                             "must be an erg_jax.law.settings.ControllerSettings (a validated config's .controller)")
        if dtype not in _DTYPES:
            raise InputError("Controller(dtype)", dtype, f"allowed: {', '.join(_DTYPES)}")
        if prediction not in PREDICTIONS:
            raise InputError("Controller(prediction)", prediction, f"allowed: {', '.join(PREDICTIONS)}")
        if prediction == "mujoco" and dtype != "float64":
            raise InputError("Controller(dtype)", dtype,
                             'prediction = "mujoco" computes in float64: use dtype "float64"')
        import jax
        import jax.numpy as jnp
        import mujoco

        from erg_jax.law import governor, ik, robot, tracking
        from erg_jax.law import settings as settings_lib
        from erg_jax.law.dynamics import SOLVERS
        from erg_jax.law.params import ONE_ARM_PREDICTION, PREDICTION_FORMS

        form = ONE_ARM_PREDICTION if prediction_form is None else prediction_form
        if form not in PREDICTION_FORMS:
            raise InputError("Controller(prediction_form)", form, f"allowed: {', '.join(PREDICTION_FORMS)}")
        if solver not in SOLVERS:
            raise InputError("Controller(solver)", solver, f"allowed: {', '.join(SOLVERS)}")

        if dtype == "float64" and not jax.config.jax_enable_x64:
            jax.config.update("jax_enable_x64", True)
        self.dtype = jnp.float64 if dtype == "float64" else jnp.float32
        #: the numpy dtype of the arrays the controller takes and returns
        self.np_dtype = np.float64 if dtype == "float64" else np.float32
        self.settings = settings
        self.params, structure = settings_lib.law(settings, self.dtype)
        self.structure = dataclasses.replace(structure, prediction_form=form, solver=solver)
        self.t_erg = settings.erg["t_erg"]
        p, s = self.params, self.structure

        # g(q) at 1 kHz: qfrc_bias at q̇ = 0 is mj_rne without the inertial term on the frames
        # of mj_kinematics and mj_comPos (cvel stays 0: mj_comVel is never called, qvel is 0)
        self._mj_model = robot.load_mjmodel(settings_lib.robot_config(settings.robot))
        self._mj_data = mujoco.MjData(self._mj_model)
        self._gravity = np.zeros(self._mj_model.nv)
        self._mj_kinematics, self._mj_com_pos, self._mj_rne = mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_rne
        self._kp, self._kd = np.asarray(p.kp, np.float64), np.asarray(p.kd, np.float64)
        self._q_v_np = None

        def tracked_update(q, qd, qv, qr, obs, track):
            track = tracking.push(track, obs)
            vel = tracking.velocity(track, s.t_erg)
            return governor.update(p, s, q, qd, qv, qr, obs, vel).q_v, track

        self._update = jax.jit(tracked_update)
        #: the jitted q_v update without obstacle tracking: (q, q̇, q_v, q_r, Obstacles) → q_v⁺
        self.static_update = jax.jit(lambda q, qd, qv, qr, obs: governor.update(p, s, q, qd, qv, qr, obs).q_v)
        self.prediction = prediction
        self._mj_update = None
        if prediction == "mujoco":
            from erg_jax.deploy.mujoco_prediction import MujocoUpdate

            self._mj_update = MujocoUpdate(p, s, settings_lib.robot_config(settings.robot))
        self._ik_first = jax.jit(lambda pos, rot, q: ik.solve_multi(
            p.model, pos, rot, ik.starts(q, p.q_min, p.q_max, jax.random.key(0)), p.q_min, p.q_max))
        self._ik = jax.jit(lambda pos, rot, q: ik.solve(p.model, pos, rot, q, p.q_min, p.q_max, iterations=30))
        self.q_v = None
        self._q_ref = None  # the last IK solution (warm start)
        self._track = None  # the obstacle tracker's state (obstacle_motion = "velocity")
        self._track_counts = None
        self._tracking = tracking
        self.updates = 0

    @classmethod
    def from_file(cls, path, dtype: str = "float64", **kw) -> Controller:
        """Load an exported setting (:func:`erg_jax.deploy.export.load` checks it); ``kw``
        as for the constructor."""
        from erg_jax.deploy import export

        return cls(export.load(path), dtype, **kw)

    def _arr(self, x, shape, name, unit):
        """Checked numpy input in the controller's dtype (jit converts numpy arguments
        more cheaply than a separate ``jnp.asarray`` per array)."""
        try:
            a = np.asarray(x, self.np_dtype)
        except (TypeError, ValueError):
            raise InputError(name, x, f"must be an array of shape {shape} ({unit})") from None
        if a.shape != shape:
            raise InputError(name, a.tolist(), f"must have shape {shape} ({unit}), got shape {a.shape}")
        if not np.isfinite(a).all():
            raise InputError(name, a.tolist(), "must be finite")
        return a

    def reset(self, q) -> None:
        """Start from the measured configuration q (7,) rad: q_v = q, no IK or obstacle history."""
        self.q_v = self._arr(q, (7,), "q", "rad")
        self._q_v_np = np.asarray(self.q_v, np.float64)
        self._q_ref = None
        self._track = None
        self.updates = 0

    def torque(self, q, dq, q_v=None, gravity: bool = True) -> np.ndarray:
        """(7,) N·m: K_P (q_v − q) − K_D q̇ + g(q) with the current applied reference
        (:func:`erg_jax.law.governor.pd_torque`; g(q) from MuJoCo C's ``mj_rne``).
        q (7,) rad, dq (7,) rad/s.

        q_v: (7,) rad, the applied reference to use instead of the last update's (a loop
          that runs the ERG in another thread publishes its references itself,
          :mod:`erg_jax.deploy.realtime`); not checked: the caller's own float64 array.
        gravity: False leaves g(q) out, for a robot that compensates gravity itself
          (libfranka's torque commands are "without gravity").
        """
        if q_v is None:
            q_v = self._q_v_np
            if q_v is None:
                raise NotReadyError("Controller.torque before Controller.reset(q): reset with the measured q first")
        q = np.asarray(q, np.float64)
        dq = np.asarray(dq, np.float64)
        if q.shape != (7,):
            raise InputError("q", q.tolist(), f"must have shape (7,) (rad), got shape {q.shape}")
        if dq.shape != (7,):
            raise InputError("dq", dq.tolist(), f"must have shape (7,) (rad/s), got shape {dq.shape}")
        tau = self._kp * (q_v - q) - self._kd * dq
        if not gravity:
            return tau
        m, d = self._mj_model, self._mj_data
        d.qpos[:] = q
        self._mj_kinematics(m, d)
        self._mj_com_pos(m, d)
        self._mj_rne(m, d, 0, self._gravity)
        return tau + self._gravity

    def _reference(self, reference):
        if isinstance(reference, tuple) and len(reference) == 2:
            pos = self._arr(reference[0], (3,), "reference position", "m")
            rot = self._arr(reference[1], (3, 3), "reference rotation", "rotation matrix")
            if self._q_ref is None:  # as scenarios.ik_track: multi-start, then refined from it
                first = self._ik_first(pos, rot, self.q_v)
                self._q_ref = first.q if bool(first.success) else self.q_v
            res = self._ik(pos, rot, self._q_ref)
            if bool(res.success):  # an unsolved pose holds the previous target
                self._q_ref = res.q
            return self._q_ref
        return self._arr(reference, (7,), "reference", "rad, or a pose (position (3,), rotation (3, 3))")

    def checked_obstacles(self, obstacles):
        """``obstacles`` (an :class:`~erg_jax.law.params.Obstacles`, a dict of lists or None) as the
        Obstacles of arrays in this controller's dtype that :meth:`update` takes; a bad entry is an
        :class:`~erg_jax.errors.InputError` naming it."""
        from erg_jax.law.params import Obstacles

        if obstacles is None:
            obstacles = {}
        dt = self.np_dtype
        if isinstance(obstacles, Obstacles):
            return Obstacles(*(np.asarray(getattr(obstacles, f.name), dt) for f in dataclasses.fields(Obstacles)))
        if not isinstance(obstacles, dict):
            raise InputError("obstacles", type(obstacles).__name__,
                             "must be an erg_jax.law.params.Obstacles, a dict or None")
        unknown = sorted(set(obstacles) - set(OBSTACLE_KEYS))
        if unknown:
            raise InputError(f"obstacles[{unknown[0]!r}]", obstacles[unknown[0]],
                             f"unknown key; allowed: {', '.join(OBSTACLE_KEYS)}")

        def column(key, i, shape):
            entries = obstacles.get(key, [])
            try:
                if any(len(e) != len(OBSTACLE_KEYS[key]) for e in entries):
                    raise ValueError
                return np.asarray([e[i] for e in entries], dt).reshape((len(entries),) + shape)
            except (TypeError, ValueError):
                raise InputError(f"obstacles[{key!r}]", entries,
                                 f"must be a list of ({', '.join(OBSTACLE_KEYS[key])}) in m") from None

        out = Obstacles(
            wall_normal=column("walls", 0, (3,)), wall_offset=column("walls", 1, ()),
            sphere_center=column("spheres", 0, (3,)), sphere_radius=column("spheres", 1, ()),
            capsule_start=column("capsules", 0, (3,)), capsule_end=column("capsules", 1, (3,)),
            capsule_radius=column("capsules", 2, ()),
        )
        for f in dataclasses.fields(Obstacles):
            if not np.isfinite(getattr(out, f.name)).all():
                raise InputError(f"obstacles ({f.name})", getattr(out, f.name).tolist(), "must be finite")
        return out

    def update(self, q, dq, reference, obstacles=None) -> np.ndarray:
        """One ERG step from the measured q (7,) rad and dq (7,) rad/s: the new applied
        reference q_v (7,) rad, held until the next update."""
        if self.q_v is None:
            raise NotReadyError("Controller.update before Controller.reset(q): reset with the measured q first")
        q, dq = self._arr(q, (7,), "q", "rad"), self._arr(dq, (7,), "dq", "rad/s")
        q_r = self._reference(reference)
        obs = self.checked_obstacles(obstacles)
        velocity = self.structure.obstacle_motion == "velocity"
        if velocity and (self._track is None or self._track_counts != obs.counts):
            # a new set of obstacles: no history
            self._track, self._track_counts = self._tracking.init(obs), obs.counts
        if self._mj_update is not None:
            q_v, track = self._mj_update(q, dq, self.q_v, np.asarray(q_r, np.float64), obs,
                                         self._track if velocity else None)
            if velocity:
                self._track = track
            self.q_v = np.asarray(q_v)
        elif velocity:
            q_v, self._track = self._update(q, dq, self.q_v, q_r, obs, self._track)
            self.q_v = np.asarray(q_v)
        else:
            self.q_v = np.asarray(self.static_update(q, dq, self.q_v, q_r, obs))
        self.updates += 1
        self._q_v_np = np.asarray(self.q_v, np.float64)
        return self.q_v
