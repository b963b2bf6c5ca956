"""The simulated robot the controller drives: MuJoCo physics, two backends.

``MjxPlant`` steps MuJoCo MJX (``mjx.step``) on the model of
:func:`erg_jax.law.robot.load_mjmodel`: the product's plant, built for wide
batches on accelerators. ``JaxPlant`` reproduces MuJoCo's ``Euler`` step for
the arm without contact in plain JAX, which compiles in seconds and runs
fast on a CPU (an MJX rollout compiles in ~6 s on this project's 2-core CPU
with the XLA flag :mod:`erg_jax` sets, but steps slower):

  τ_a = clip(τ_cmd, −τ_max, τ_max)                    (actuator saturation)
  f   = τ_a + τ_friction(q̇) − c(q, q̇) − D q̇           (qfrc_smooth, c = C q̇ + g)
  q̈   = (M(q) + h D)⁻¹ f                                (implicit damping, eulerdamp)
  q̇  ← q̇ + h q̈,  q ← q + h q̇                          (semi-implicit Euler)

Both are tested against MuJoCo C's ``mj_step``. Only ``MjxPlant`` simulates
contact with people (mocap primitives, :class:`erg_jax.law.robot.PeopleGeometry`):
a person there is kinematic and does not yield, so a contact force is what an
unyielding body would feel; on the JAX plant contact is measured geometrically. Gaz et al.'s joint friction,
if enabled, enters both as ``qfrc_applied`` computed from q̇ at the start of
the step: the controller's model does not know it.

A plant is a pytree (its arrays are traced, so plant parameters can be
swept); ``init``/``step`` are pure functions.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.law import dynamics, geometry, robot

__all__ = ["PlantState", "JaxPlant", "MjxPlant", "jax_plant", "mjx_plant", "gaz_friction", "BACKENDS"]

BACKENDS = ("jax", "mjx")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlantState:
    """q, q̇: (7,); ``data``: the backend's own state (mjx.Data or None)."""

    q: jax.Array
    qd: jax.Array
    data: Any = None


def gaz_friction(qd: jax.Array, phi: jax.Array, scale: jax.Array) -> jax.Array:
    """(7,) N·m friction torque acting on the joints (opposing motion).

    Gaz et al.: τ_f(q̇) = φ1/(1+exp(−φ2(q̇+φ3))) − φ1/(1+exp(−φ2 φ3)) is the
    torque the motor spends on friction; the joint feels −τ_f.
    """
    phi1, phi2, phi3 = phi[0], phi[1], phi[2]
    tau_f = phi1 * jax.nn.sigmoid(phi2 * (qd + phi3)) - phi1 * jax.nn.sigmoid(phi2 * phi3)
    return -scale * tau_f


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class JaxPlant:
    """MuJoCo's Euler step of the contact-free arm, in JAX.

    model: the plant's true rigid-body parameters (armature included).
    damping: (7,) N·m·s/rad. tau_max: (7,) N·m actuator saturation.
    friction_phi: (3, 7) Gaz parameters; friction_scale: scalar (0 = off).
    dt: s, the physics step (1 ms).
    link_radii: (7,) m, the true robot's link capsule radii (what the rollout's
      distances and contacts are measured with; ``[plant.robot] link_radii``).
    """

    model: dynamics.ArmModel
    damping: jax.Array
    tau_max: jax.Array
    friction_phi: jax.Array
    friction_scale: jax.Array
    dt: jax.Array
    link_radii: jax.Array

    @property
    def arm(self) -> dynamics.ArmModel:
        """The plant's true rigid-body model (for recorded kinematics)."""
        return self.model

    def init(self, q0: jax.Array, qd0: jax.Array | None = None) -> PlantState:
        return PlantState(q=q0, qd=jnp.zeros_like(q0) if qd0 is None else qd0)

    def step(self, state: PlantState, tau_cmd: jax.Array, obstacles=None,
             solver: str = "auto") -> tuple[PlantState, jax.Array, dynamics.Kinematics]:
        """One physics step. Returns (next state, applied τ, kinematics at the start).
        ``obstacles`` are ignored: this plant has no contact (it is measured
        geometrically by the rollout). ``solver``: how M q̈ = f is solved
        (:data:`erg_jax.law.dynamics.SOLVERS`, ``LawStructure.solver``)."""
        q, qd = state.q, state.qd
        mass, coriolis, grav, kin = dynamics.dynamics_terms(self.model, q, qd)
        tau = jnp.clip(tau_cmd, -self.tau_max, self.tau_max)
        force = tau + gaz_friction(qd, self.friction_phi, self.friction_scale) - coriolis - grav - self.damping * qd
        qdd = dynamics.spd_solve(mass + jnp.diag(self.dt * self.damping), force, solver)
        qd_n = qd + self.dt * qdd
        return PlantState(q=q + self.dt * qd_n, qd=qd_n), tau, kin

    def contact_force(self, state: PlantState) -> jax.Array:
        """NaN: this plant computes no contact forces."""
        return jnp.full((), jnp.nan, state.q.dtype)


def jax_plant(cfg: robot.RobotConfig = robot.RobotConfig(), dtype=jnp.float32, dt: float = 0.001, *,
              link_radii=robot.SAFETY_SHIELD_RADII) -> JaxPlant:
    """The JAX plant of the robot ``cfg``, whose link capsules have ``link_radii`` (m)."""
    f = lambda x: jnp.asarray(np.asarray(x, np.float64), dtype)  # noqa: E731
    return JaxPlant(
        model=dynamics.arm_model(cfg, dtype),
        damping=f(cfg.damping),
        tau_max=f(robot.TAU_MAX),
        friction_phi=f(robot.FRICTION_PHI),
        friction_scale=f(cfg.friction_scale),
        dt=f(dt),
        link_radii=f(link_radii),
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MjxPlant:
    """MuJoCo MJX stepping the model of :func:`robot.load_mjmodel`.

    mjx_model: ``mjx.Model``. kin_model: the same arm as an ArmModel, for the
    kinematics that the rollout records (identical to MuJoCo's body frames).
    n_spheres, n_capsules: the people's primitives in the model (static): at
    every step they are moved to the *last* n_spheres spheres and n_capsules
    capsules of the true obstacles (the person follows any static obstacles in
    a scenario's lists), so the arm's capsules collide with them.
    touch_adr: addresses in ``sensordata`` of the people's touch sensors (static).
    link_radii: (7,) m, the true robot's link capsule radii: the model's collision
      capsules and what the rollout's distances are measured with.
    link7_body: the body index of link 7 (static): the body that carries the payload
      (:mod:`erg_jax.sim.mismatch` replaces its inertial).
    """

    mjx_model: Any
    kin_model: dynamics.ArmModel
    tau_max: jax.Array
    friction_phi: jax.Array
    friction_scale: jax.Array
    link_radii: jax.Array
    link7_body: int = dataclasses.field(metadata=dict(static=True))
    n_spheres: int = dataclasses.field(default=0, metadata=dict(static=True))
    n_capsules: int = dataclasses.field(default=0, metadata=dict(static=True))
    touch_adr: tuple[int, ...] = dataclasses.field(default=(), metadata=dict(static=True))

    @property
    def arm(self) -> dynamics.ArmModel:
        return self.kin_model

    def init(self, q0: jax.Array, qd0: jax.Array | None = None) -> PlantState:
        from mujoco import mjx

        qd0 = jnp.zeros_like(q0) if qd0 is None else qd0
        with jax.numpy_rank_promotion("allow"):  # MJX's own code broadcasts implicitly
            data = mjx.make_data(self.mjx_model)
        data = data.replace(qpos=q0.astype(data.qpos.dtype), qvel=qd0.astype(data.qvel.dtype))
        return PlantState(q=q0, qd=qd0, data=data)

    def _mocap(self, data, obstacles):
        ns, nc = self.n_spheres, self.n_capsules
        if ns + nc == 0 or obstacles is None:
            return data
        dt = data.mocap_pos.dtype
        pos, quat = [], []
        if ns:
            pos.append(obstacles.sphere_center[-ns:])
            quat.append(jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0, 0.0], dt), (ns, 4)))
        if nc:
            a, b = obstacles.capsule_start[-nc:], obstacles.capsule_end[-nc:]
            pos.append(0.5 * (a + b))
            quat.append(jax.vmap(geometry.quat_z_to)(b - a))  # MuJoCo's (w, x, y, z)
        return data.replace(mocap_pos=jnp.concatenate(pos).astype(dt), mocap_quat=jnp.concatenate(quat).astype(dt))

    def step(self, state: PlantState, tau_cmd: jax.Array, obstacles=None, solver: str = "auto"):
        """One ``mjx.step``; ``obstacles``: the true obstacles now (people moved there first);
        ``solver`` unread (MJX solves with its own)."""
        from mujoco import mjx

        data = self._mocap(state.data, obstacles)
        kin = dynamics.kinematics(self.kin_model, state.q)
        tau = jnp.clip(tau_cmd, -self.tau_max, self.tau_max)
        applied = gaz_friction(state.qd, self.friction_phi, self.friction_scale)
        data = data.replace(ctrl=tau_cmd.astype(data.ctrl.dtype), qfrc_applied=applied.astype(data.qfrc_applied.dtype))
        with jax.numpy_rank_promotion("allow"):
            data = mjx.step(self.mjx_model, data)
        q = data.qpos.astype(state.q.dtype)
        qd = data.qvel.astype(state.qd.dtype)
        return PlantState(q=q, qd=qd, data=data), tau, kin

    def contact_force(self, state: PlantState) -> jax.Array:
        """N: the summed normal force of the arm's contacts with people in the
        step that produced ``state`` (0 without contact; NaN for a model without
        the people's touch sensors).

        Read from MJX's public ``sensordata``: one MuJoCo touch sensor per person
        primitive (:func:`robot.load_mjmodel`) sums the normal forces of that body's
        contacts, computed by ``mjx.step`` from its own contacts and constraint forces.
        """
        if self.n_spheres + self.n_capsules == 0:
            return jnp.zeros((), state.q.dtype)
        if not self.touch_adr:
            return jnp.full((), jnp.nan, state.q.dtype)
        return jnp.sum(state.data.sensordata[np.asarray(self.touch_adr)]).astype(state.q.dtype)


def mjx_plant(cfg: robot.RobotConfig = robot.RobotConfig(), dtype=jnp.float32, dt: float = 0.001, *,
              people: robot.PeopleGeometry | None = None, link_radii=robot.SAFETY_SHIELD_RADII) -> MjxPlant:
    """The MJX plant; with ``people``, their primitives collide with the arm's link
    capsules (radii ``link_radii``, m; see :func:`robot.load_mjmodel`)."""
    from mujoco import mjx

    import mujoco

    mj_model = robot.load_mjmodel(cfg, timestep=dt, people=people, link_radii=link_radii)
    touch = [int(mj_model.sensor_adr[i]) for i in range(mj_model.nsensor)
             if mj_model.sensor_type[i] == mujoco.mjtSensor.mjSENS_TOUCH]
    f = lambda x: jnp.asarray(np.asarray(x, np.float64), dtype)  # noqa: E731
    return MjxPlant(
        mjx_model=mjx.put_model(mj_model),
        kin_model=dynamics.arm_model(cfg, dtype),
        tau_max=f(robot.TAU_MAX),
        friction_phi=f(robot.FRICTION_PHI),
        friction_scale=f(cfg.friction_scale),
        link_radii=f(link_radii),
        link7_body=int(mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "link7")),
        n_spheres=len(people.sphere_radius) if people else 0,
        n_capsules=len(people.capsule_radius) if people else 0,
        touch_adr=tuple(touch),
    )
