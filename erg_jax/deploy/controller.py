"""The single-instance controller: the evaluated control law, for a real robot loop.

    ctl = Controller.from_file("results/tune/tuned.toml")
    ctl.reset(q_measured)
    every 1 ms:   tau = ctl.torque(q, dq)                       # PD + g with the applied q_v
    every 10 ms:  q_v = ctl.update(q, dq, reference, obstacles)   # the ERG

``reference`` is a joint vector (7,) or a flange pose ``(position (3,),
rotation (3, 3))``, solved by the same warm-started IK the evaluator uses;
``obstacles`` an :class:`~erg_jax.law.params.Obstacles` or a dict with lists
``walls`` [(normal, offset)], ``spheres`` [(center, radius)], ``capsules``
[(start, end, radius)] (m). With ``erg.obstacle_motion = "velocity"`` the
controller estimates each obstacle's velocity from its last two updates, as
the rollout does. Each distinct number of obstacles compiles once.

The functions are those of :mod:`erg_jax.sim.rollout` (``governor.pd_torque``,
``governor.update``, ``ik``), so driving a plant through this class
reproduces the evaluator's rollout (tested: q within 1e-6 rad in float64
over 10 s).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Controller", "NumpyGravity"]


class NumpyGravity:
    """g(q) of an :class:`~erg_jax.law.dynamics.ArmModel` in plain numpy, for the 1 kHz
    loop: a jitted call costs ~80 µs of dispatch on a 2-core CPU, this ~45 µs.
    Same formula as :func:`erg_jax.law.dynamics.gravity` (tested equal to 1e-12):
    g_i = −z_i · Σ_{b ≥ i} (c_b − o_i) × m_b g."""

    def __init__(self, model):
        f = lambda x: np.asarray(x, np.float64)  # noqa: E731
        self.jp, self.jr, self.com = f(model.joint_pos), f(model.joint_rot), f(model.com)
        self.force = f(model.mass)[:, None] * f(model.gravity)[None, :]  # (7, 3) m_b g

    def __call__(self, q) -> np.ndarray:
        c, s = np.cos(q)[:, None], np.sin(q)[:, None]
        jr = self.jr
        local = np.empty((7, 3, 3))  # joint_rot @ Rz(q), column by column
        local[:, :, 0] = jr[:, :, 0] * c + jr[:, :, 1] * s
        local[:, :, 1] = jr[:, :, 1] * c - jr[:, :, 0] * s
        local[:, :, 2] = jr[:, :, 2]
        rot = np.empty((7, 3, 3))
        org = np.empty((7, 3))
        r, p = np.eye(3), np.zeros(3)
        for i in range(7):
            p = p + r @ self.jp[i]
            r = r @ local[i]
            rot[i], org[i] = r, p
        com_w = org + (rot * self.com[:, None, :]).sum(axis=2)
        cf = _cross(com_w, self.force)[::-1].cumsum(axis=0)[::-1]  # Σ_{b≥i} c_b × F_b
        f_sum = self.force[::-1].cumsum(axis=0)[::-1]  # Σ_{b≥i} F_b
        moment = cf - _cross(org, f_sum)
        return -(rot[:, :, 2] * moment).sum(axis=1)


def _cross(a, b):
    """Row-wise cross product of (n, 3) arrays (np.cross is slow on tiny arrays)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


class Controller:
    """PD+g at 1 kHz and the ERG at 100 Hz for one arm (see the module docstring)."""

    def __init__(self, cfg, dtype: str = "float64", margins_in_scan: bool = False):
        import jax
        import jax.numpy as jnp

        from erg_jax import config as config_lib
        from erg_jax.law import governor

        if dtype == "float64" and not jax.config.jax_enable_x64:
            jax.config.update("jax_enable_x64", True)
        self.dtype = jnp.float64 if dtype == "float64" else jnp.float32
        self._np_dtype = np.float64 if dtype == "float64" else np.float32
        self.config = cfg
        self.params, structure = config_lib.controller_law(cfg, self.dtype)
        # one arm: the margins of all predicted samples in one vectorised pass after the
        # prediction scan are ~1.5x faster than inside it (same values; LawStructure docs)
        self.structure = dataclasses.replace(structure, margins_in_scan=margins_in_scan)
        self.t_erg = cfg.erg["t_erg"]
        p, s = self.params, self.structure
        self._torque = jax.jit(lambda q, qd, qv: governor.pd_torque(p, q, qd, qv))  # the reference
        self._gravity = NumpyGravity(p.model)
        self._kp, self._kd = np.asarray(p.kp, np.float64), np.asarray(p.kd, np.float64)
        self._q_v_np = None
        self._update = jax.jit(lambda q, qd, qv, qr, obs, vel: governor.update(p, s, q, qd, qv, qr, obs, vel).q_v)
        self._update_static = jax.jit(lambda q, qd, qv, qr, obs: governor.update(p, s, q, qd, qv, qr, obs).q_v)
        from erg_jax.law import ik

        self._ik_first = jax.jit(lambda pos, rot, q: ik.solve_multi(
            p.model, pos, rot, ik.starts(q, p.q_min, p.q_max, jax.random.key(0)), p.q_min, p.q_max))
        self._ik = jax.jit(lambda pos, rot, q: ik.solve(p.model, pos, rot, q, p.q_min, p.q_max, iterations=30))
        self.q_v = None
        self._q_ref = None  # the last IK solution (warm start)
        self._prev_obstacles = None
        self.updates = 0

    @classmethod
    def from_file(cls, path, dtype: str = "float64") -> Controller:
        """Load an exported setting (:func:`erg_jax.deploy.export.load` checks it)."""
        from erg_jax.deploy import export

        return cls(export.load(path), dtype)

    @classmethod
    def from_config(cls, path, overrides=(), dtype: str = "float64", **kw) -> Controller:
        """The controller of a scenario config (its [robot], [pd] and [erg]); ``kw`` as for the constructor."""
        from erg_jax import config as config_lib

        return cls(config_lib.load(path, overrides), dtype, **kw)

    def _arr(self, x, shape, name):
        """Checked numpy input in the controller's dtype (jit converts numpy arguments
        more cheaply than a separate ``jnp.asarray`` per array)."""
        a = np.asarray(x, self._np_dtype)
        if a.shape != shape:
            raise ValueError(f"{name}: shape {a.shape}, expected {shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{name}: non-finite value {a.tolist()}")
        return a

    def reset(self, q) -> None:
        """Start from the measured configuration: q_v = q, no IK history."""
        self.q_v = self._arr(q, (7,), "q")
        self._q_v_np = None
        self._q_ref = None
        self._prev_obstacles = None
        self.updates = 0

    def torque(self, q, dq) -> np.ndarray:
        """(7,) N·m: K_P (q_v − q) − K_D q̇ + g(q) with the current applied reference
        (:func:`erg_jax.law.governor.pd_torque`, computed in numpy: see :class:`NumpyGravity`)."""
        if self.q_v is None:
            raise RuntimeError("Controller.torque before reset(q)")
        q = np.asarray(q, np.float64)
        dq = np.asarray(dq, np.float64)
        if q.shape != (7,) or dq.shape != (7,):
            raise ValueError(f"q, dq: shapes {q.shape}, {dq.shape}, expected (7,)")
        if self._q_v_np is None:
            self._q_v_np = np.asarray(self.q_v, np.float64)
        return self._kp * (self._q_v_np - q) - self._kd * dq + self._gravity(q)

    def _reference(self, reference):
        if isinstance(reference, tuple) and len(reference) == 2:
            pos = self._arr(reference[0], (3,), "reference position")
            rot = self._arr(reference[1], (3, 3), "reference rotation")
            if self._q_ref is None:  # as scenarios.ik_track: multi-start, then refined from it
                first = self._ik_first(pos, rot, self.q_v)
                self._q_ref = first.q if bool(first.success) else self.q_v
            res = self._ik(pos, rot, self._q_ref)
            if bool(res.success):  # an unsolved pose holds the previous target
                self._q_ref = res.q
            return self._q_ref
        return self._arr(reference, (7,), "reference")

    def _obstacles(self, obstacles):
        from erg_jax.law.params import Obstacles

        if obstacles is None:
            obstacles = {}
        dt = self._np_dtype
        if isinstance(obstacles, Obstacles):
            return Obstacles(*(np.asarray(getattr(obstacles, f.name), dt) for f in _fields(Obstacles)))
        f = lambda x, shape: np.asarray(x, dt).reshape(shape)  # noqa: E731
        walls, spheres, caps = obstacles.get("walls", []), obstacles.get("spheres", []), obstacles.get("capsules", [])
        return Obstacles(
            wall_normal=f([w[0] for w in walls], (-1, 3)), wall_offset=f([w[1] for w in walls], (-1,)),
            sphere_center=f([s[0] for s in spheres], (-1, 3)), sphere_radius=f([s[1] for s in spheres], (-1,)),
            capsule_start=f([c[0] for c in caps], (-1, 3)), capsule_end=f([c[1] for c in caps], (-1, 3)),
            capsule_radius=f([c[2] for c in caps], (-1,)),
        )

    def update(self, q, dq, reference, obstacles=None) -> np.ndarray:
        """One ERG step: the new applied reference q_v (7,), held until the next update."""
        import jax

        if self.q_v is None:
            raise RuntimeError("Controller.update before reset(q)")
        q, dq = self._arr(q, (7,), "q"), self._arr(dq, (7,), "dq")
        q_r = self._reference(reference)
        obs = self._obstacles(obstacles)
        if self.structure.obstacle_motion == "velocity":
            if self._prev_obstacles is None:
                vel = jax.tree.map(np.zeros_like, obs)
            else:
                vel = jax.tree.map(lambda a, b: (a - b) / self.t_erg, obs, self._prev_obstacles)
            self._prev_obstacles = obs
            self.q_v = np.asarray(self._update(q, dq, self.q_v, q_r, obs, vel))
        else:
            self.q_v = np.asarray(self._update_static(q, dq, self.q_v, q_r, obs))
        self.updates += 1
        self._q_v_np = np.asarray(self.q_v, np.float64)
        return self.q_v


def _fields(cls):
    import dataclasses

    return dataclasses.fields(cls)
