"""Assembly of a validated config into an :class:`Experiment`: everything one run needs.

This module owns every construction from a config: the law's parameters
(:func:`erg_jax.law.settings.law`), the static obstacles, the person's tracks
and their ISO/TS 15066 body regions, the joint or pose references (IK), the
plant (true robot, MJX contact geoms for people) and the rollout's static
shape. The batch layer asks it for experiments and sampled people
(:func:`with_people`, :func:`sample_people`) and builds none of these itself.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np

from erg_jax.config.schema import Config
from erg_jax.errors import ConfigError, ErgJaxError
from erg_jax.law import robot as robot_lib
from erg_jax.law import settings
from erg_jax.memo import Memo

__all__ = ["Experiment", "build", "experiment", "resolve_backend", "human_body", "static_obstacles", "with_people",
           "people_at", "people_params", "sample_people", "geometry", "CACHED"]

#: experiments (and their sampled people) kept per process by :func:`experiment` and :func:`sample_people`
CACHED = 8


@dataclasses.dataclass(frozen=True)
class Experiment:
    """Everything one run needs: the config it came from, the law's traced parameters,
    the traced world and the static rollout shape, and how the metrics judge it."""

    config: Config
    params: Any  # law.params.Params: gains, margins, limits, internal model (traced)
    world: Any  # sim.rollout.World: q0, references, obstacle tracks, plant (traced)
    shape: Any  # sim.rollout.RolloutShape: law structure, length, rates (static: what is compiled)
    backend: str
    dtype: Any
    ref_start: np.ndarray
    ik_failures: int  # pose-reference steps IK did not solve (the previous target was held)
    body_mass: np.ndarray  # (Ns + Nc,) kg per sphere then capsule; inf = not a person
    energy_limit: np.ndarray  # (Ns + Nc,) J, ISO/TS 15066; inf = not a person

    @property
    def t_erg(self) -> float:
        return self.config.erg["t_erg"]


def resolve_backend(name: str) -> str:
    if name != "auto":
        return name
    import jax

    return "mjx" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "jax"


_EXPERIMENTS = Memo(CACHED)  # (resolved config, source, backend) → Experiment
_PEOPLE = Memo(CACHED)  # (id(ex), people spec) → (experiment with people, tracks, keys)
_TRACKS = Memo(CACHED)  # (id(ex), body, motion map) → jitted (inputs, hp) → tracks
_WITH_PEOPLE = Memo(CACHED)  # (id(ex), body regions) → the experiment with moving people


def experiment(cfg: Config, backend: str | None = None):
    """:func:`build` of ``cfg``, built once per resolved config and backend in a process.

    The evaluator compiles its chunk function once per Experiment object
    (:func:`erg_jax.batch.evaluate.evaluate`), so every runner that asks here for the same
    resolved config (a sweep and its replay, a tuner's search and its validation, a resume,
    the tests) compiles nothing again. The :data:`CACHED` most recent are kept."""
    import json

    key = (json.dumps(cfg.as_dict(), sort_keys=True, default=str), cfg.source, backend)
    return _EXPERIMENTS.get(key, lambda: build(cfg, backend=backend))


def build(cfg: Config, backend: str | None = None):
    """Turn a validated config into an :class:`Experiment` (arrays in its dtype).

    float64 needs ``jax_enable_x64``; it is switched on here if asked for.
    """
    import jax
    import jax.numpy as jnp

    from erg_jax.law import dynamics
    from erg_jax.sim import plant as plant_lib, rollout as simulate

    if cfg.plant["dtype"] == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if cfg.plant["dtype"] == "float64" else jnp.float32
    f = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64), dtype)  # noqa: E731
    erg, sc = cfg.erg, cfg.scenario

    try:  # a law whose certificate fails for these gains (erg.tilt) is named with the config that asked for it
        params, structure = settings.law(cfg.controller, dtype)
    except ConfigError as e:
        if e.source is not None or cfg.source is None:
            raise
        raise ConfigError(e.key, e.value, e.allowed, cfg.source) from None

    obstacles = static_obstacles(cfg, dtype)
    n_updates = int(round(sc["duration"] / erg["t_erg"]))
    moving = cfg.human is not None
    from erg_jax.sim import human as human_lib

    body = human_body(cfg.human) if moving else None
    if moving:
        obstacles = _with_human(cfg.human, obstacles, n_updates, erg["t_erg"], dtype)
    refs = sc["references"]
    ik_failures = 0
    if cfg.pose_reference is not None:
        from erg_jax.sim import scenarios

        pr = cfg.pose_reference
        rot0 = dynamics.kinematics(params.model, f(sc["q0"])).rot[-1]
        if pr["kind"] == "pick_and_place":
            ref_q, solved, ref_start = _pick_and_place(pr, params, f(sc["q0"]), rot0, erg["t_erg"])
            ik_failures = int((~np.asarray(solved)).sum())
        else:
            pos, rot = scenarios.plate_track(
                n_updates, erg["t_erg"], pr["center"], pr["amplitude"], pr["period"], pr["offset"], np.asarray(rot0),
                pr["yaw_amplitude"], pr["start"],
            )
            ref_q, solved = scenarios.ik_track(params.model, f(pos), f(rot), f(sc["q0"]), params.q_min, params.q_max)
            ref_q = np.asarray(ref_q)
            ref_start = np.arange(n_updates, dtype=np.int32)
            ik_failures = int((~np.asarray(solved)).sum())
    elif refs:
        ref_q = np.asarray([r["q"] for r in refs])
        ref_start = simulate.ref_starts_from_times([r["time"] for r in refs], erg["t_erg"])
    else:  # hold q0
        ref_q = np.asarray([sc["q0"]])
        ref_start = np.zeros(1, np.int32)
    backend = resolve_backend(backend or cfg.plant["backend"])
    true_robot = settings.robot_config(cfg.plant["robot"])
    true_radii = np.asarray(cfg.plant["robot"]["link_radii"], np.float64)  # the geometry that judges
    if backend == "mjx" and cfg.plant["physics_form"] != "array":
        raise ConfigError("plant.physics_form", cfg.plant["physics_form"],
                         "the element-wise plant step is the JAX plant's: set plant.backend = 'jax' (the "
                         "backend here is mjx)")
    if backend == "mjx":
        people = None
        if moving:  # the person's spheres and capsules (the last in the lists) collide with the arm
            n_s, n_c = (len(x) for x in human_lib.regions(body))
            seg = np.asarray(obstacles.capsule_end[0, -n_c:] - obstacles.capsule_start[0, -n_c:])
            people = robot_lib.PeopleGeometry(
                sphere_radius=tuple(float(x) for x in np.asarray(obstacles.sphere_radius[0, -n_s:])),
                capsule_radius=tuple(float(x) for x in np.asarray(obstacles.capsule_radius[0, -n_c:])),
                capsule_length=tuple(float(x) for x in np.linalg.norm(seg, axis=-1)),
            )
        the_plant = plant_lib.mjx_plant(true_robot, dtype, cfg.plant["dt"], people=people, link_radii=true_radii)
    else:
        the_plant = plant_lib.jax_plant(true_robot, dtype, cfg.plant["dt"], link_radii=true_radii)
    world = simulate.World(
        q0=f(sc["q0"]),
        ref_q=f(ref_q),
        ref_start=jnp.asarray(ref_start),
        obstacles=obstacles,
        plant=the_plant,
        sensing_noise=f(cfg.sensing["noise"]),
        sensing_delay=jnp.asarray(int(round(cfg.sensing["delay"] / erg["t_erg"])), jnp.int32),
        control_latency=jnp.asarray(cfg.plant["latency"], jnp.int32),
    )
    shape = simulate.RolloutShape(
        structure=dataclasses.replace(structure, prediction_form=cfg.plant["prediction_form"]),
        n_updates=n_updates,
        substeps=int(round(erg["t_erg"] / cfg.plant["dt"])),
        moving_obstacles=moving,
        erg_delay=int(cfg.plant["erg_delay"]),
        physics_form=cfg.plant["physics_form"],
        moving_threshold=float(cfg.metrics["moving_threshold"]),
    )
    body_mass, energy_limit = _regions(cfg, body)
    return Experiment(
        config=cfg, params=params, world=world, shape=shape, backend=backend, dtype=dtype, ref_start=ref_start,
        body_mass=body_mass, energy_limit=energy_limit, ik_failures=ik_failures,
    )


def geometry(cfg: Config) -> dict:
    """Which robot geometry judged a run's distances, contacts and energies (for
    metrics.json and manifests): the true robot's capsules, not the controller's."""
    return {
        "judged_by": "plant.robot.link_radii",
        "plant_link_radii_m": list(cfg.plant["robot"]["link_radii"]),
        "controller_link_radii_m": list(cfg.erg["link_radii"]),
        "sampled_at": f"every plant step (plant.dt = {cfg.plant['dt']:g} s); obstacle tracks interpolated linearly "
                      "between ERG updates",
    }


def _pick_and_place(pr: dict, params, q0, rot0, t_erg: float):
    """(ref_q (K, 7), solved (K,), ref_start (K,)) of a sampled pick-and-place sequence."""
    import jax
    import jax.numpy as jnp

    from erg_jax.sim import scenarios
    from erg_jax.sim.rollout import ref_starts_from_times as ref_starts

    f = lambda x: jnp.asarray(np.asarray(x, np.float64), q0.dtype)  # noqa: E731
    pos, rot = scenarios.pick_and_place(
        jax.random.key(pr["seed"]), pr["cycles"], f(pr["pick_center"]), f(pr["pick_half"]), f(pr["place_center"]),
        f(pr["place_half"]), pr["hover"], rot0, pr["yaw_max"],
    )
    ref_q, solved = scenarios.ik_sequence(params.model, pos, rot, q0, params.q_min, params.q_max)
    times = pr["start"] + pr["segment"] * np.arange(pos.shape[0])
    return np.asarray(ref_q), np.asarray(solved), ref_starts(times, t_erg)


def human_body(section: dict):
    """The optional parts of the ``[human]`` section as an :class:`erg_jax.sim.human.Body`."""
    from erg_jax.sim import human as human_lib

    return human_lib.Body(
        hand=section["hand"], second_arm=section["second_arm"], torso=section["torso"],
        hand_radius=section["hand_radius"], torso_radius=section["torso_radius"],
    )


def static_obstacles(cfg: Config, dtype):
    """The scenario's walls, spheres and capsules as :class:`~erg_jax.law.params.Obstacles` (no time axis)."""
    import jax.numpy as jnp

    from erg_jax.law.params import Obstacles

    sc = cfg.scenario
    f = lambda rows, key, width: jnp.asarray(  # noqa: E731
        np.asarray([r[key] for r in rows], np.float64).reshape((len(rows),) + width), dtype)
    return Obstacles(
        wall_normal=f(sc["walls"], "normal", (3,)), wall_offset=f(sc["walls"], "offset", ()),
        sphere_center=f(sc["spheres"], "center", (3,)), sphere_radius=f(sc["spheres"], "radius", ()),
        capsule_start=f(sc["capsules"], "start", (3,)), capsule_end=f(sc["capsules"], "end", (3,)),
        capsule_radius=f(sc["capsules"], "radius", ()),
    )


def _with_human(section: dict, static, n_updates: int, t_erg: float, dtype):
    """Obstacle tracks (one entry per ERG update): the scenario's static obstacles
    followed by the person's primitives (head sphere, arm capsules, optional parts;
    :func:`erg_jax.sim.human.to_obstacles`)."""
    import jax.numpy as jnp

    from erg_jax.law import params as params_lib
    from erg_jax.sim import human as human_lib

    f = lambda x: jnp.asarray(np.asarray(x, np.float64), dtype)  # noqa: E731
    hp = human_lib.HumanParams(
        head_radius=f(section["head_radius"]),
        arm_radius=f(section["arm_radius"]),
        upper_arm=f(section["upper_arm"]),
        forearm=f(section["forearm"]),
        shoulder_center=f(section["shoulder"]),
        shoulder_half=f(np.zeros(3)),
        target_center=f(section["target"]),
        target_half=f(np.zeros(3)),
        robot_points=f(np.zeros((2, 3))),
        head_offset=f(section["head_offset"]),
        peak_speed_min=f(section["peak_speed"]),
        peak_speed_max=f(section["peak_speed"]),
        hand_speed_cap=f(2.0),
        body_speed_cap=f(1.6),
        weights=f([1.0, 0.0, 0.0, 0.0]),
    )
    if section["motion"] == "file":
        from erg_jax.sim import recorded

        motion = recorded.load_motion(section["file"], n_updates, t_erg, section["max_speed"], dtype)
        person = human_lib.to_obstacles(motion, hp, body=human_body(section))
    else:
        numbers = [f(section[k]) for k in ("shoulder", "target", "peak_speed", "start", "dwell")]
        person = _scripted_person(hp, *numbers, n_updates=n_updates, t_erg=t_erg, body=human_body(section))
    return params_lib.with_moving(static, person)


def _scripted_person(hp, shoulder, target, peak_speed, start, dwell, *, n_updates: int, t_erg: float, body):
    """The config's scripted reach as obstacle tracks, as one compiled program (per duration, period
    and body): built op by op it compiled about 60 small programs for every run's duration (1.5 s on
    a 2-core CPU, measured 2026-12-24)."""
    return _scripted_program()(hp, shoulder, target, peak_speed, start, dwell, n_updates=n_updates, t_erg=t_erg,
                               body=body)


@functools.cache
def _scripted_program():
    import jax

    from erg_jax.sim import human as human_lib

    def person(hp, shoulder, target, peak_speed, start, dwell, n_updates, t_erg, body):
        motion = human_lib.scripted_reach(hp, shoulder, target, peak_speed, start, dwell, n_updates, t_erg, body)
        return human_lib.to_obstacles(motion, hp, body=body)

    return jax.jit(person, static_argnames=("n_updates", "t_erg", "body"))


def people_params(ex: Experiment, weights=None):
    """The sampled people's :class:`~erg_jax.sim.human.HumanParams` of ``ex``: ``default_human`` at
    the robot's q0 (the intrusions aim at its joint points), with ``weights`` (4,) of the
    motion families if given."""
    import jax.numpy as jnp

    from erg_jax.law import dynamics
    from erg_jax.sim import human

    hp = human.default_human(np.asarray(dynamics.points(ex.params.model, ex.world.q0)), ex.dtype)
    return hp if weights is None else dataclasses.replace(hp, weights=jnp.asarray(weights, ex.dtype))


def _people(ex: Experiment, hp, body, motion_of, inputs):
    """(experiment with people, tracks (S, T, ...)): ``motion_of(x, hp, n_updates, t_erg, body)``
    of each input's leading entry, as obstacle tracks after the scenario's static ones."""
    import jax

    from erg_jax.law import params as params_lib
    from erg_jax.sim import human

    dtype = ex.dtype
    if hp is None:
        hp = people_params(ex)
    if body is None:
        body = human_body(ex.config.human) if ex.config.human else human.Body()
    def make():  # one compiled track function per experiment, body and map
        static = static_obstacles(ex.config, dtype)
        n_up = ex.shape.n_updates

        def one(x, hp):
            return params_lib.with_moving(static, human.to_obstacles(motion_of(x, hp, n_up, ex.t_erg, body), hp,
                                                                     body=body))

        return jax.jit(jax.vmap(one, in_axes=(0, None)))

    tracks = _TRACKS.get((id(ex), body, motion_of), make, ex)(inputs, hp)
    body_mass, energy_limit = _regions(ex.config, body)
    pl = ex.world.plant
    if ex.backend == "mjx" and (pl.n_spheres, pl.n_capsules) != tuple(len(x) for x in human.regions(body)):
        n_s, n_c = (len(x) for x in human.regions(body))
        raise ErgJaxError(
            f"with_people: the MJX plant holds {pl.n_spheres} sphere(s) and {pl.n_capsules} capsule(s) of people, "
            f"the sampled person has {n_s} and {n_c}: give the base config a [human] section with the same parts")
    # one object per experiment and regions (its every field is given by those), so the people of
    # another spec or seed (a tuner's training and validation sets) reuse its compiled chunk function
    key = (id(ex), str(body_mass.dtype), body_mass.tobytes(), energy_limit.tobytes())
    ex2 = _WITH_PEOPLE.get(key, lambda: dataclasses.replace(
        ex, shape=dataclasses.replace(ex.shape, moving_obstacles=True), body_mass=body_mass,
        energy_limit=energy_limit), ex)
    return ex2, tracks


def with_people(ex: Experiment, keys, hp=None, body=None):
    """The experiment with sampled people instead of its scripted one: returns
    (experiment, tracks (S, T, ...)) for ``keys`` (S,). The scenario's static
    walls, spheres and capsules come first in every track
    (:func:`erg_jax.law.params.with_moving`); ``hp``: :class:`~erg_jax.sim.human.HumanParams`
    (default: :func:`people_params`); ``body``: optional parts (default: the config's
    ``[human]`` parts, else none)."""
    from erg_jax.sim import human

    return _people(ex, hp, body, human.sample, keys)


def people_at(ex: Experiment, u, hp=None, body=None):
    """:func:`with_people` for people given as points of their unit cube, ``u`` (S, DIM)
    (:func:`erg_jax.sim.human.from_unit`): ``people_at(ex, point(keys))`` has the tracks of
    ``with_people(ex, keys)``."""
    from erg_jax.sim import human

    return _people(ex, hp, body, human.from_unit, u)


def sample_people(ex: Experiment, spec: dict | None):
    """(experiment, tracks, keys) with the people of a sampled-people spec ``{count, seed,
    weights (4,)}`` (sweep files' ``[human]``, tuning problems' ``[train]``/``[validation]``),
    or ``(ex, None, None)`` for None. Made once per experiment object and spec (the
    :data:`CACHED` most recent): the same experiment asked for the same people gets the same
    objects back, so nothing compiles again."""
    import json

    import jax

    if spec is None:
        return ex, None, None
    def make():  # the same experiment object gets the same objects back: its compiled functions are reused
        keys = jax.random.split(jax.random.key(spec["seed"]), spec["count"])
        ex2, tracks = with_people(ex, keys, people_params(ex, spec["weights"]))
        return ex2, tracks, keys

    return _PEOPLE.get((id(ex), json.dumps(spec, sort_keys=True, default=str)), make, ex)


def _regions(cfg: Config, body):
    """(body_mass, energy_limit) (Ns + Nc,) of every sphere then capsule: inf for the scenario's
    static obstacles, the ISO/TS 15066 region of each of the person's primitives after them."""
    from erg_jax.sim import human

    ns, nc = len(cfg.scenario["spheres"]), len(cfg.scenario["capsules"])
    inf = [np.inf]
    if body is None:
        return np.full(ns + nc, np.inf), np.full(ns + nc, np.inf)
    sph, cap = human.regions(body)
    body_mass = np.array(inf * ns + [m for m, _ in sph] + inf * nc + [m for m, _ in cap])
    energy_limit = np.array(inf * ns + [e for _, e in sph] + inf * nc + [e for _, e in cap])
    return body_mass, energy_limit
