"""The single-instance controller: the evaluated control law, for a real robot loop.

    ctl = Controller.from_file("results/tune/tuned.toml")
    ctl.reset(q_measured)
    every 1 ms:   tau = ctl.torque(q, dq)                       # PD + g with the applied q_v
    every 10 ms:  q_v = ctl.update(q, dq, reference, obstacles)   # the ERG

``reference`` is a joint vector (7,) or a flange pose ``(position (3,),
rotation (3, 3))``, solved by the same warm-started IK the evaluator uses;
``obstacles`` an :class:`~erg_jax.params.Obstacles` or a dict with lists
``walls`` [(normal, offset)], ``spheres`` [(center, radius)], ``capsules``
[(start, end, radius)] (m). With ``erg.obstacle_motion = "velocity"`` the
controller estimates each obstacle's velocity from its last two updates, as
the rollout does. Each distinct number of obstacles compiles once.

The functions are those of :mod:`erg_jax.simulate` (``governor.pd_torque``,
``governor.update``, ``ik``), so driving a plant through this class
reproduces the evaluator's rollout (tested: q within 1e-6 rad in float64
over 10 s).
"""

from __future__ import annotations

import numpy as np

__all__ = ["Controller"]


class Controller:
    """PD+g at 1 kHz and the ERG at 100 Hz for one arm (see the module docstring)."""

    def __init__(self, cfg, dtype: str = "float64"):
        import jax
        import jax.numpy as jnp

        from erg_jax import config as config_lib
        from erg_jax import governor

        if dtype == "float64" and not jax.config.jax_enable_x64:
            jax.config.update("jax_enable_x64", True)
        self.dtype = jnp.float64 if dtype == "float64" else jnp.float32
        self.config = cfg
        self.params, self.structure = config_lib.controller_law(cfg, self.dtype)
        self.t_erg = cfg.erg["t_erg"]
        p, s = self.params, self.structure
        self._torque = jax.jit(lambda q, qd, qv: governor.pd_torque(p, q, qd, qv))
        self._update = jax.jit(lambda q, qd, qv, qr, obs, vel: governor.update(p, s, q, qd, qv, qr, obs, vel).q_v)
        self._update_static = jax.jit(lambda q, qd, qv, qr, obs: governor.update(p, s, q, qd, qv, qr, obs).q_v)
        from erg_jax import ik

        self._ik_first = jax.jit(lambda pos, rot, q: ik.solve_multi(
            p.model, pos, rot, ik.starts(q, p.q_min, p.q_max, jax.random.key(0)), p.q_min, p.q_max))
        self._ik = jax.jit(lambda pos, rot, q: ik.solve(p.model, pos, rot, q, p.q_min, p.q_max, iterations=30))
        self.q_v = None
        self._q_ref = None  # the last IK solution (warm start)
        self._prev_obstacles = None
        self.updates = 0

    @classmethod
    def from_file(cls, path, dtype: str = "float64") -> Controller:
        """Load an exported setting (:func:`erg_jax.export.load` checks it)."""
        from erg_jax import export

        return cls(export.load(path), dtype)

    @classmethod
    def from_config(cls, path, overrides=(), dtype: str = "float64") -> Controller:
        """The controller of a scenario config (its [robot], [pd] and [erg])."""
        from erg_jax import config as config_lib

        return cls(config_lib.load(path, overrides), dtype)

    def _arr(self, x, shape, name):
        a = np.asarray(x, np.float64)
        if a.shape != shape:
            raise ValueError(f"{name}: shape {a.shape}, expected {shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: non-finite value {a.tolist()}")
        import jax.numpy as jnp

        return jnp.asarray(a, self.dtype)

    def reset(self, q) -> None:
        """Start from the measured configuration: q_v = q, no IK history."""
        self.q_v = self._arr(q, (7,), "q")
        self._q_ref = None
        self._prev_obstacles = None
        self.updates = 0

    def torque(self, q, dq) -> np.ndarray:
        """(7,) N·m: K_P (q_v − q) − K_D q̇ + g(q) with the current applied reference."""
        if self.q_v is None:
            raise RuntimeError("Controller.torque before reset(q)")
        return np.asarray(self._torque(self._arr(q, (7,), "q"), self._arr(dq, (7,), "dq"), self.q_v))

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
        import jax.numpy as jnp

        from erg_jax.params import Obstacles

        if obstacles is None:
            obstacles = {}
        if isinstance(obstacles, Obstacles):
            return jax_tree_as(obstacles, self.dtype)
        f = lambda x, shape: jnp.asarray(np.asarray(x, np.float64).reshape(shape), self.dtype)  # noqa: E731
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
                vel = jax.tree.map(lambda x: 0.0 * x, obs)
            else:
                vel = jax.tree.map(lambda a, b: (a - b) / self.t_erg, obs, self._prev_obstacles)
            self._prev_obstacles = obs
            self.q_v = self._update(q, dq, self.q_v, q_r, obs, vel)
        else:
            self.q_v = self._update_static(q, dq, self.q_v, q_r, obs)
        self.updates += 1
        return np.asarray(self.q_v)


def jax_tree_as(tree, dtype):
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda x: jnp.asarray(x, dtype), tree)
