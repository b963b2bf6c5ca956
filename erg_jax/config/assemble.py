"""World/controller configuration: TOML in, validated, frozen pytrees out.

Everything is checked before anything is compiled: unknown keys, wrong
types and vector lengths, negative gains, ζ ≤ δ, q_min ≥ q_max, non-finite
numbers, unknown constraint names, references outside the joint range.
Each error is a :class:`~erg_jax.errors.ConfigError` naming the key, the
value and what is allowed.

Layout (every key optional except where noted; defaults are the paper's)::

    name = "exp1"                      # used for the results folder
    description = "..."
    [scenario]
    duration = 10.0                    # s
    q0 = [7 floats]                    # rad, at rest
    references = [{time = 0.5, q = [7 floats]}, ...]   # joint step references
    walls = [{azimuth_deg = 310.0, offset = 0.55}]    # or normal = [3 floats]
    spheres = [{center = [3], radius = 0.1}]
    capsules = [{start = [3], end = [3], radius = 0.05}]
    [robot]                            # the robot the controller models
    payload_mass, payload_com, payload_inertia, armature, damping, friction_scale
    [pd]
    kp = [7], kd = [7]
    [erg]
    dsm = ["torque", "joint", ...]     # DSM terms in Δ (params.DSM_TERMS)
    nf = ["joint", "wall", ...]        # repulsion terms (params.NF_TERMS)
    obstacle_motion = "static"         # or "velocity": extrapolate tracked obstacles
    n_pred, t_erg, dt_pred, update_dt, eta, eta_w/s/c, zeta_q/w/s/c,
    delta_q/w/s/c, kappa_tau/q/qd/x/w/s/c/e, e_term, pinv_damping,
    link_radii, tau_max, q_min, q_max, qd_max, v_max, w_max
    [plant]
    backend = "auto" | "jax" | "mjx"   # auto: mjx on a GPU, jax otherwise
    dt = 0.001
    dtype = "float64" | "float32"
    [plant.robot]                      # the true robot, if it differs from [robot]
    [metrics]
    target_tolerance = 0.05            # rad, for time_to_target
    moving_threshold = 0.02            # m/s: a contact onset faster than this is the robot moving into it
    [sensing]                          # how the controller sees moving obstacles
    delay = 0.0                        # s, a multiple of erg.t_erg (Vicon: one 10 ms frame)
    noise = 0.0                        # m, std of Gaussian noise on every tracked position
    [pose_reference]                   # optional: a moving flange pose instead of joint steps
    kind = "plate"                     # the paper's reference plate (Exp 4, 6), solved by IK
    center, amplitude = [3 floats]     # m: Lissajous path of the plate; period (s)
    offset = 0.25                      # m above the plate; yaw_amplitude (rad); start (s)
    # or kind = "pick_and_place": seeded pick and place points in boxes (pick_center/_half,
    # place_center/_half, m), hover (m), cycles, segment (s per waypoint), yaw_max (rad), seed
    [human]                            # optional: a person (head sphere, arm capsules)
    motion = "reach"                   # scripted out-and-back reach of the wrist, or "file":
    file = "walk.csv"                  # recorded tracks (erg_jax.sim.recorded), relative to the config
    shoulder, target = [3 floats]      # m; peak_speed (m/s, <= 2.0), start, dwell (s)
    head_radius, arm_radius, upper_arm, forearm, head_offset
    hand, second_arm, torso = false    # optional parts (erg_jax.sim.human.Body): hand sphere,
    hand_radius, torso_radius          #   second arm at rest, torso capsule leaning with the head
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import pathlib
import tomllib
from typing import Any

import numpy as np

from erg_jax.law import robot as robot_lib
from erg_jax.errors import ConfigError, ErgJaxError
from erg_jax.law.params import DSM_TERMS, NF_TERMS

__all__ = ["load", "loads", "validate", "apply_overrides", "Config", "build", "Experiment", "DEFAULT_ERG", "DEFAULT_PD",
           "controller_law", "human_body", "robot_config", "resolve_backend", "with_people", "sample_people",
           "static_obstacles"]

N = robot_lib.N_JOINTS

DEFAULT_ERG = {
    "dsm": list(DSM_TERMS),
    "nf": list(NF_TERMS),
    "n_pred": 100,
    "obstacle_motion": "static",
    "t_erg": 0.01,
    "dt_pred": 0.002,
    "update_dt": 0.001,
    "eta": 0.05,
    "eta_w": 1e-3,
    "eta_s": 1e-3,
    "eta_c": 1e-3,
    "zeta_q": 0.15,
    "delta_q": 0.1,
    "zeta_w": 0.25,
    "delta_w": 0.01,
    "zeta_s": 0.40,
    "delta_s": 0.01,
    "zeta_c": 0.40,
    "delta_c": 0.01,
    "kappa_tau": 9.0,
    "kappa_q": 115.0,
    "kappa_qd": 70.0,
    "kappa_x": 70.0,
    "kappa_w": 100.0,
    "kappa_s": 150.0,
    "kappa_c": 150.0,
    "kappa_e": 7.5,
    "e_term": 12.0,
    "pinv_damping": 1e-3,
    "link_radii": [0.0] * N,
    "tau_max": robot_lib.TAU_MAX.tolist(),
    "q_min": robot_lib.Q_MIN.tolist(),
    "q_max": robot_lib.Q_MAX.tolist(),
    "qd_max": robot_lib.QD_MAX.tolist(),
    "v_max": robot_lib.V_MAX,
    "w_max": robot_lib.W_MAX,
}
DEFAULT_PD = {
    "kp": [120.0, 120.0, 120.0, 100.0, 50.0, 45.0, 15.0],
    "kd": [8.0, 8.0, 8.0, 5.0, 2.0, 2.0, 1.0],
}
DEFAULT_ROBOT = {
    "payload_mass": 2.5,
    "payload_com": [0.0, 0.0, 0.0],
    "payload_inertia": [0.0] * 6,
    "armature": [0.0] * N,
    "damping": [0.0] * N,
    "friction_scale": 0.0,
}
DEFAULT_PLANT = {"backend": "auto", "dt": 0.001, "dtype": "float64"}
DEFAULT_METRICS = {"target_tolerance": 0.05, "moving_threshold": 0.02}
DEFAULT_SCENARIO = {
    "duration": 10.0,
    "q0": robot_lib.Q0.tolist(),
    "references": [],
    "walls": [],
    "spheres": [],
    "capsules": [],
}

DEFAULT_HUMAN = {
    "motion": "reach",
    "file": "",
    "max_speed": 5.0,
    "shoulder": [0.75, 0.0, 0.55],
    "target": [0.31, 0.0, 0.59],
    "peak_speed": 0.3,
    "start": 1.0,
    "dwell": 1.0,
    "head_radius": 0.10,
    "arm_radius": 0.05,
    "upper_arm": 0.29,
    "forearm": 0.27,
    "head_offset": [0.05, 0.18, 0.27],
    "hand": False,
    "second_arm": False,
    "torso": False,
    "hand_radius": 0.10,
    "torso_radius": 0.15,
}

DEFAULT_SENSING = {"delay": 0.0, "noise": 0.0}
DEFAULT_POSE_REFERENCE = {
    "kind": "plate",
    "center": [0.45, 0.0, 0.30],
    "amplitude": [0.10, 0.25, 0.05],
    "period": 8.0,
    "offset": 0.25,
    "yaw_amplitude": 0.3,
    "start": 0.5,
    # kind = "pick_and_place" (erg_jax.sim.scenarios.pick_and_place)
    "pick_center": [0.45, -0.25, 0.25],
    "pick_half": [0.08, 0.08, 0.0],
    "place_center": [0.45, 0.25, 0.25],
    "place_half": [0.08, 0.08, 0.0],
    "hover": 0.15,
    "cycles": 2,
    "segment": 1.0,
    "yaw_max": 0.5,
    "seed": 0,
}

TOP_KEYS = (
    "name", "description", "scenario", "robot", "pd", "erg", "plant", "metrics", "human", "sensing", "pose_reference",
)

# --------------------------------------------------------------------------- checks


class _Checker:
    def __init__(self, source: str | None):
        self.source = source

    def fail(self, key, value, allowed):
        raise ConfigError(key, value, allowed, self.source)

    def number(self, key, value, *, gt=None, ge=None, le=None, lt=None) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, value, "must be a number")
        v = float(value)
        if not math.isfinite(v):
            self.fail(key, value, "must be a finite number")
        if gt is not None and not v > gt:
            self.fail(key, value, f"must be > {gt}")
        if ge is not None and not v >= ge:
            self.fail(key, value, f"must be >= {ge}")
        if le is not None and not v <= le:
            self.fail(key, value, f"must be <= {le}")
        if lt is not None and not v < lt:
            self.fail(key, value, f"must be < {lt}")
        return v

    def integer(self, key, value, *, ge=None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, value, "must be an integer")
        if ge is not None and value < ge:
            self.fail(key, value, f"must be an integer >= {ge}")
        return int(value)

    def vector(self, key, value, n, **bounds) -> list[float]:
        if not isinstance(value, (list, tuple)):
            self.fail(key, value, f"must be a list of {n} numbers")
        if len(value) != n:
            self.fail(key, value, f"must have exactly {n} entries, got {len(value)}")
        return [self.number(f"{key}[{i}]", x, **bounds) for i, x in enumerate(value)]

    def boolean(self, key, value) -> bool:
        if not isinstance(value, bool):
            self.fail(key, value, "must be true or false")
        return value

    def string(self, key, value, choices) -> str:
        if not isinstance(value, str) or value not in choices:
            self.fail(key, value, f"must be one of {list(choices)}")
        return value

    def table(self, key, value, allowed) -> dict:
        if not isinstance(value, dict):
            self.fail(key, value, "must be a table")
        for k in value:
            if k not in allowed:
                near = difflib.get_close_matches(str(k), [str(a) for a in allowed], n=1)
                hint = f"did you mean {near[0]!r}? " if near else ""
                self.fail(f"{key}.{k}" if key else k, value[k], f"unknown key; {hint}allowed keys: {sorted(allowed)}")
        return value


@dataclasses.dataclass(frozen=True)
class Config:
    """A validated configuration: every section filled with its defaults."""

    name: str
    description: str
    scenario: dict
    robot: dict
    pd: dict
    erg: dict
    plant: dict
    metrics: dict
    human: dict | None = None
    pose_reference: dict | None = None
    sensing: dict = dataclasses.field(default_factory=lambda: dict(DEFAULT_SENSING))
    source: str | None = None

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("source")
        return d

    @property
    def controller(self):
        """The controller's part (``robot``, ``pd``, ``erg``) as a
        :class:`~erg_jax.law.settings.ControllerSettings`."""
        from erg_jax.law.settings import ControllerSettings

        return ControllerSettings(name=self.name, robot=self.robot, pd=self.pd, erg=self.erg)


def _merged(defaults: dict, given: dict) -> dict:
    out = copy.deepcopy(defaults)
    out.update(copy.deepcopy(given))
    return out


def _robot_section(c: _Checker, prefix: str, raw: dict, defaults: dict) -> dict:
    c.table(prefix, raw, DEFAULT_ROBOT)
    r = _merged(defaults, raw)
    r["payload_mass"] = c.number(f"{prefix}.payload_mass", r["payload_mass"], ge=0.0)
    r["payload_com"] = c.vector(f"{prefix}.payload_com", r["payload_com"], 3)
    r["payload_inertia"] = c.vector(f"{prefix}.payload_inertia", r["payload_inertia"], 6)
    xx, yy, zz, xy, xz, yz = r["payload_inertia"]
    eig = np.linalg.eigvalsh(np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]))
    if eig.min() < -1e-12 or eig.sum() - 2 * eig.max() < -1e-12:
        c.fail(
            f"{prefix}.payload_inertia",
            raw.get("payload_inertia", r["payload_inertia"]),
            "must be a physical inertia (xx, yy, zz, xy, xz, yz): positive semi-definite, "
            "principal moments obeying the triangle inequality",
        )
    r["armature"] = c.vector(f"{prefix}.armature", r["armature"], N, ge=0.0)
    r["damping"] = c.vector(f"{prefix}.damping", r["damping"], N, ge=0.0)
    r["friction_scale"] = c.number(f"{prefix}.friction_scale", r["friction_scale"], ge=0.0)
    return r


def validate(raw: dict, source: str | None = None) -> Config:
    """Check a raw configuration dict; return it completed with defaults."""
    c = _Checker(source)
    c.table("", raw, TOP_KEYS)
    name = raw.get("name", pathlib.Path(source).stem if source else "run")
    if not isinstance(name, str) or not name or any(ch in name for ch in "/\\"):
        c.fail("name", name, "must be a non-empty string without path separators")
    description = raw.get("description", "")
    if not isinstance(description, str):
        c.fail("description", description, "must be a string")

    # ---- pd
    pd = _merged(DEFAULT_PD, c.table("pd", raw.get("pd", {}), DEFAULT_PD))
    pd["kp"] = c.vector("pd.kp", pd["kp"], N, gt=0.0)
    pd["kd"] = c.vector("pd.kd", pd["kd"], N, gt=0.0)

    # ---- erg
    erg = _merged(DEFAULT_ERG, c.table("erg", raw.get("erg", {}), DEFAULT_ERG))
    for key, allowed in (("dsm", DSM_TERMS), ("nf", NF_TERMS)):
        terms = erg[key]
        if not isinstance(terms, list) or not all(isinstance(t, str) for t in terms):
            c.fail(f"erg.{key}", terms, f"must be a list of names from {list(allowed)}")
        for t in terms:
            if t not in allowed:
                c.fail(f"erg.{key}", terms, f"unknown constraint name {t!r}; allowed: {list(allowed)}")
        if len(set(terms)) != len(terms):
            c.fail(f"erg.{key}", terms, "names must not repeat")
        erg[key] = [t for t in allowed if t in terms]  # canonical order
    if not erg["dsm"]:
        c.fail("erg.dsm", erg["dsm"], "must name at least one DSM term (an empty Δ would be unbounded)")
    erg["n_pred"] = c.integer("erg.n_pred", erg["n_pred"], ge=1)
    erg["obstacle_motion"] = c.string("erg.obstacle_motion", erg["obstacle_motion"], ("static", "velocity"))
    for key in ("t_erg", "dt_pred", "update_dt", "eta", "eta_w", "eta_s", "eta_c", "e_term", "v_max", "w_max"):
        erg[key] = c.number(f"erg.{key}", erg[key], gt=0.0)
    erg["pinv_damping"] = c.number("erg.pinv_damping", erg["pinv_damping"], gt=0.0)
    for key in ("kappa_tau", "kappa_q", "kappa_qd", "kappa_x", "kappa_w", "kappa_s", "kappa_c", "kappa_e"):
        erg[key] = c.number(f"erg.{key}", erg[key], gt=0.0)
    for cls in ("q", "w", "s", "c"):
        delta = c.number(f"erg.delta_{cls}", erg[f"delta_{cls}"], gt=0.0)
        zeta = c.number(f"erg.zeta_{cls}", erg[f"zeta_{cls}"], gt=0.0)
        if not zeta > delta:
            c.fail(f"erg.zeta_{cls}", zeta, f"must be > erg.delta_{cls} = {delta} (influence margin beyond the safety margin)")
        erg[f"delta_{cls}"], erg[f"zeta_{cls}"] = delta, zeta
    erg["link_radii"] = c.vector("erg.link_radii", erg["link_radii"], N, ge=0.0)
    erg["tau_max"] = c.vector("erg.tau_max", erg["tau_max"], N, gt=0.0)
    erg["qd_max"] = c.vector("erg.qd_max", erg["qd_max"], N, gt=0.0)
    erg["q_min"] = c.vector("erg.q_min", erg["q_min"], N)
    erg["q_max"] = c.vector("erg.q_max", erg["q_max"], N)
    for i in range(N):
        if not erg["q_min"][i] < erg["q_max"][i]:
            c.fail(f"erg.q_min[{i}]", erg["q_min"][i], f"must be < erg.q_max[{i}] = {erg['q_max'][i]}")

    # ---- plant
    plant_raw = dict(c.table("plant", raw.get("plant", {}), {**DEFAULT_PLANT, "robot": None}))
    plant_robot_raw = plant_raw.pop("robot", None)
    plant = _merged(DEFAULT_PLANT, plant_raw)
    plant["backend"] = c.string("plant.backend", plant["backend"], ("auto", "jax", "mjx"))
    plant["dtype"] = c.string("plant.dtype", plant["dtype"], ("float64", "float32"))
    plant["dt"] = c.number("plant.dt", plant["dt"], gt=0.0, le=0.01)
    ratio = erg["t_erg"] / plant["dt"]
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        c.fail("erg.t_erg", erg["t_erg"], f"must be a whole multiple of plant.dt = {plant['dt']}")

    # ---- robot (controller's model) and the plant's true robot
    robot = _robot_section(c, "robot", raw.get("robot", {}), DEFAULT_ROBOT)
    plant["robot"] = _robot_section(c, "plant.robot", plant_robot_raw or {}, robot)

    # ---- metrics
    metrics = _merged(DEFAULT_METRICS, c.table("metrics", raw.get("metrics", {}), DEFAULT_METRICS))
    metrics["target_tolerance"] = c.number("metrics.target_tolerance", metrics["target_tolerance"], gt=0.0)
    metrics["moving_threshold"] = c.number("metrics.moving_threshold", metrics["moving_threshold"], ge=0.0)

    # ---- scenario
    sc = _merged(DEFAULT_SCENARIO, c.table("scenario", raw.get("scenario", {}), DEFAULT_SCENARIO))
    sc["duration"] = c.number("scenario.duration", sc["duration"], gt=0.0)
    q_lo, q_hi = np.asarray(erg["q_min"]), np.asarray(erg["q_max"])

    def in_range(key, q):
        for i, v in enumerate(q):
            if not q_lo[i] <= v <= q_hi[i]:
                c.fail(f"{key}[{i}]", v, f"must be inside the joint range [{q_lo[i]}, {q_hi[i]}] rad")

    sc["q0"] = c.vector("scenario.q0", sc["q0"], N)
    in_range("scenario.q0", sc["q0"])
    if not isinstance(sc["references"], list):
        c.fail("scenario.references", sc["references"], "must be a list of {time, q} tables")
    refs, last_t = [], -math.inf
    for i, ref in enumerate(sc["references"]):
        key = f"scenario.references[{i}]"
        c.table(key, ref, ("time", "q"))
        if "time" not in ref or "q" not in ref:
            c.fail(key, ref, "needs both 'time' (s) and 'q' (7 rad)")
        t = c.number(f"{key}.time", ref["time"], ge=0.0, lt=sc["duration"])
        if not t > last_t:
            c.fail(f"{key}.time", t, f"must be later than the previous reference's time {last_t}")
        q = c.vector(f"{key}.q", ref["q"], N)
        in_range(f"{key}.q", q)
        refs.append({"time": t, "q": q})
        last_t = t
    sc["references"] = refs

    walls = []
    for i, w in enumerate(_list(c, "scenario.walls", sc["walls"])):
        key = f"scenario.walls[{i}]"
        c.table(key, w, ("normal", "azimuth_deg", "offset"))
        if ("normal" in w) == ("azimuth_deg" in w):
            c.fail(key, w, "needs exactly one of 'normal' (3 floats) or 'azimuth_deg' (rotation about z)")
        if "offset" not in w:
            c.fail(key, w, "needs 'offset' (m): the wall is normal·p <= offset")
        if "normal" in w:
            n = np.asarray(c.vector(f"{key}.normal", w["normal"], 3))
            norm = float(np.linalg.norm(n))
            if norm < 1e-9:
                c.fail(f"{key}.normal", w["normal"], "must be a non-zero vector")
            n = n / norm
        else:
            a = math.radians(c.number(f"{key}.azimuth_deg", w["azimuth_deg"]))
            n = np.array([math.cos(a), math.sin(a), 0.0])
        walls.append({"normal": n.tolist(), "offset": c.number(f"{key}.offset", w["offset"])})
    sc["walls"] = walls

    spheres = []
    for i, s in enumerate(_list(c, "scenario.spheres", sc["spheres"])):
        key = f"scenario.spheres[{i}]"
        c.table(key, s, ("center", "radius"))
        spheres.append(
            {
                "center": c.vector(f"{key}.center", s.get("center"), 3),
                "radius": c.number(f"{key}.radius", s.get("radius"), ge=0.0),
            }
        )
    sc["spheres"] = spheres

    capsules = []
    for i, s in enumerate(_list(c, "scenario.capsules", sc["capsules"])):
        key = f"scenario.capsules[{i}]"
        c.table(key, s, ("start", "end", "radius"))
        capsules.append(
            {
                "start": c.vector(f"{key}.start", s.get("start"), 3),
                "end": c.vector(f"{key}.end", s.get("end"), 3),
                "radius": c.number(f"{key}.radius", s.get("radius"), ge=0.0),
            }
        )
    sc["capsules"] = capsules

    sensing = _merged(DEFAULT_SENSING, c.table("sensing", raw.get("sensing", {}), DEFAULT_SENSING))
    sensing["delay"] = c.number("sensing.delay", sensing["delay"], ge=0.0, le=1.0)
    steps = sensing["delay"] / erg["t_erg"]
    if abs(steps - round(steps)) > 1e-9:
        c.fail("sensing.delay", sensing["delay"], f"must be a whole multiple of erg.t_erg = {erg['t_erg']} s")
    sensing["noise"] = c.number("sensing.noise", sensing["noise"], ge=0.0, le=0.5)

    pose = None
    if "pose_reference" in raw:
        pose = _merged(DEFAULT_POSE_REFERENCE, c.table("pose_reference", raw["pose_reference"], DEFAULT_POSE_REFERENCE))
        pose["kind"] = c.string("pose_reference.kind", pose["kind"], ("plate", "pick_and_place"))
        for key in ("pick_center", "place_center"):
            pose[key] = c.vector(f"pose_reference.{key}", pose[key], 3)
        for key in ("pick_half", "place_half"):
            pose[key] = c.vector(f"pose_reference.{key}", pose[key], 3, ge=0.0)
        pose["hover"] = c.number("pose_reference.hover", pose["hover"], ge=0.0)
        pose["cycles"] = c.integer("pose_reference.cycles", pose["cycles"], ge=1)
        pose["segment"] = c.number("pose_reference.segment", pose["segment"], gt=0.0)
        pose["yaw_max"] = c.number("pose_reference.yaw_max", pose["yaw_max"], ge=0.0, le=math.pi)
        pose["seed"] = c.integer("pose_reference.seed", pose["seed"], ge=0)
        pose["center"] = c.vector("pose_reference.center", pose["center"], 3)
        pose["amplitude"] = c.vector("pose_reference.amplitude", pose["amplitude"], 3, ge=0.0)
        pose["period"] = c.number("pose_reference.period", pose["period"], gt=0.0)
        pose["offset"] = c.number("pose_reference.offset", pose["offset"], ge=0.0)
        pose["yaw_amplitude"] = c.number("pose_reference.yaw_amplitude", pose["yaw_amplitude"], ge=0.0, le=math.pi)
        pose["start"] = c.number("pose_reference.start", pose["start"], ge=0.0)
        if sc["references"]:
            c.fail("scenario.references", raw["scenario"]["references"],
                   "must be empty when [pose_reference] gives the target")
        if pose["kind"] == "pick_and_place":
            from erg_jax.sim.scenarios import WAYPOINTS_PER_CYCLE

            need = pose["start"] + WAYPOINTS_PER_CYCLE * pose["cycles"] * pose["segment"]
            if sc["duration"] < need - 1e-9:
                c.fail("scenario.duration", sc["duration"],
                       f"must be >= pose_reference.start + {WAYPOINTS_PER_CYCLE} waypoints x cycles x segment = "
                       f"{need:g} s")

    human = None
    if "human" in raw:
        human = _merged(DEFAULT_HUMAN, c.table("human", raw["human"], DEFAULT_HUMAN))
        human["motion"] = c.string("human.motion", human["motion"], ("reach", "file"))
        human["max_speed"] = c.number("human.max_speed", human["max_speed"], gt=0.0)
        if human["motion"] == "file":
            from erg_jax.sim import recorded

            if not isinstance(human["file"], str) or not human["file"]:
                c.fail("human.file", human["file"], "must name a CSV or NPZ motion file (relative to the config)")
            path = pathlib.Path(human["file"])
            if not path.is_absolute() and source:
                path = pathlib.Path(source).parent / path
            recorded.read_tracks(path, human["max_speed"])  # validated now, before anything compiles
            human["file"] = str(path)
        for key in ("shoulder", "target", "head_offset"):
            human[key] = c.vector(f"human.{key}", human[key], 3)
        human["peak_speed"] = c.number("human.peak_speed", human["peak_speed"], gt=0.0, le=2.0)
        for key in ("start", "dwell"):
            human[key] = c.number(f"human.{key}", human[key], ge=0.0)
        for key in ("head_radius", "arm_radius", "upper_arm", "forearm", "hand_radius", "torso_radius"):
            human[key] = c.number(f"human.{key}", human[key], gt=0.0)
        for key in ("hand", "second_arm", "torso"):
            human[key] = c.boolean(f"human.{key}", human[key])

    return Config(
        name=name,
        description=description,
        human=human,
        sensing=sensing,
        pose_reference=pose,
        scenario=sc,
        robot=robot,
        pd=pd,
        erg=erg,
        plant=plant,
        metrics=metrics,
        source=source,
    )


def _list(c: _Checker, key, value) -> list:
    if not isinstance(value, list):
        c.fail(key, value, "must be a list of tables")
    return value


def apply_overrides(raw: dict, overrides: list[str] | tuple[str, ...], source: str | None = None) -> dict:
    """Apply ``--set key=value`` overrides (value in TOML syntax) to a raw dict."""
    out = copy.deepcopy(raw)
    for item in overrides:
        if "=" not in item:
            raise ConfigError("--set", item, "must look like section.key=value (value in TOML syntax)", source)
        key, text = item.split("=", 1)
        key = key.strip()
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()  # a bare word: treat as a string
        parts = key.split(".")
        if not all(parts):
            raise ConfigError("--set", item, "key must be dotted names, e.g. erg.kappa_q=100", source)
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(key, value, f"{p!r} is not a table, so it has no keys", source)
            node = nxt
        node[parts[-1]] = value
    return out


def loads(text: str, overrides=(), source: str | None = None) -> Config:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("<file>", source, f"is not valid TOML: {e}", source) from None
    return validate(apply_overrides(raw, list(overrides), source), source)


def load(path: str | pathlib.Path, overrides=()) -> Config:
    """Read, override and validate a TOML config file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ConfigError("CONFIG", str(path), "must be an existing TOML file")
    return loads(path.read_text(), overrides, str(path))


# --------------------------------------------------------------------------- build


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


def robot_config(section: dict) -> robot_lib.RobotConfig:
    return robot_lib.RobotConfig(
        payload_mass=section["payload_mass"],
        payload_com=tuple(section["payload_com"]),
        payload_inertia=tuple(section["payload_inertia"]),
        armature=tuple(section["armature"]),
        damping=tuple(section["damping"]),
        friction_scale=section["friction_scale"],
    )


def resolve_backend(name: str) -> str:
    if name != "auto":
        return name
    import jax

    return "mjx" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "jax"


def controller_law(cfg: Config, dtype):
    """(Params, LawStructure) of the controller a config describes: gains, margins,
    limits and the controller's robot model; which terms exist, horizon, period."""
    import jax.numpy as jnp

    from erg_jax.law import dynamics
    from erg_jax.law.params import Params, LawStructure

    f = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64), dtype)  # noqa: E731
    erg, pd = cfg.erg, cfg.pd
    params = Params(
        kp=f(pd["kp"]),
        kd=f(pd["kd"]),
        **{k: f(erg[k]) for k in (
            "eta", "eta_w", "eta_s", "eta_c", "zeta_q", "delta_q", "zeta_w", "delta_w", "zeta_s", "delta_s",
            "zeta_c", "delta_c", "pinv_damping", "kappa_tau", "kappa_q", "kappa_qd", "kappa_x", "kappa_w",
            "kappa_s", "kappa_c", "kappa_e", "e_term", "dt_pred", "update_dt", "tau_max", "q_min", "q_max",
            "qd_max", "v_max", "w_max", "link_radii",
        )},
        model=dynamics.arm_model(robot_config(cfg.robot), dtype),
    )
    structure = LawStructure(
        dsm=tuple(erg["dsm"]),
        nf=tuple(erg["nf"]),
        n_pred=erg["n_pred"],
        t_erg=erg["t_erg"],
        obstacle_motion=erg["obstacle_motion"],
    )
    return params, structure


def build(cfg: Config, backend: str | None = None):
    """Turn a validated config into an :class:`Experiment` (arrays in its dtype).

    float64 needs ``jax_enable_x64``; it is switched on here if asked for.
    """
    import jax
    import jax.numpy as jnp

    from erg_jax.law import dynamics
    from erg_jax.sim import plant as plant_lib, rollout as simulate
    from erg_jax.law.params import Obstacles

    if cfg.plant["dtype"] == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if cfg.plant["dtype"] == "float64" else jnp.float32
    f = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64), dtype)  # noqa: E731
    erg, sc = cfg.erg, cfg.scenario

    params, structure = controller_law(cfg, dtype)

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
    true_robot = robot_config(cfg.plant["robot"])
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
        the_plant = plant_lib.mjx_plant(
            true_robot, dtype, cfg.plant["dt"], people=people, link_radii=np.asarray(params.link_radii)
        )
    else:
        the_plant = plant_lib.jax_plant(true_robot, dtype, cfg.plant["dt"])
    world = simulate.World(
        q0=f(sc["q0"]),
        ref_q=f(ref_q),
        ref_start=jnp.asarray(ref_start),
        obstacles=obstacles,
        plant=the_plant,
        sensing_noise=f(cfg.sensing["noise"]),
    )
    shape = simulate.RolloutShape(
        structure=structure,
        n_updates=n_updates,
        substeps=int(round(erg["t_erg"] / cfg.plant["dt"])),
        moving_obstacles=moving,
        sensing_delay=int(round(cfg.sensing["delay"] / erg["t_erg"])),
    )
    body_mass, energy_limit = _regions(cfg, body)
    return Experiment(
        config=cfg, params=params, world=world, shape=shape, backend=backend, dtype=dtype, ref_start=ref_start,
        body_mass=body_mass, energy_limit=energy_limit, ik_failures=ik_failures,
    )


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
    else:
        motion = human_lib.scripted_reach(
            hp, section["shoulder"], section["target"], section["peak_speed"], section["start"], section["dwell"],
            n_updates, t_erg, human_body(section),
        )
    person = human_lib.to_obstacles(motion, hp, body=human_body(section))
    return params_lib.with_moving(static, person)


def with_people(ex: Experiment, keys, hp=None, body=None):
    """The experiment with sampled people instead of its scripted one: returns
    (experiment, tracks (S, T, ...)) for ``keys`` (S,). The scenario's static
    walls, spheres and capsules come first in every track
    (:func:`erg_jax.law.params.with_moving`); ``hp``: :class:`~erg_jax.sim.human.HumanParams`
    (default: ``default_human`` at the robot's q0); ``body``: optional parts (default:
    the config's ``[human]`` parts, else none)."""
    import jax

    from erg_jax.law import dynamics
    from erg_jax.law import params as params_lib
    from erg_jax.sim import human

    dtype = ex.dtype
    if hp is None:
        hp = human.default_human(np.asarray(dynamics.points(ex.params.model, ex.world.q0)), dtype)
    if body is None:
        body = human_body(ex.config.human) if ex.config.human else human.Body()
    static = static_obstacles(ex.config, dtype)
    n_up = ex.shape.n_updates

    def one(key):
        return params_lib.with_moving(static, human.to_obstacles(human.sample(key, hp, n_up, ex.t_erg, body), hp, body=body))

    tracks = jax.jit(jax.vmap(one))(keys)
    body_mass, energy_limit = _regions(ex.config, body)
    pl = ex.world.plant
    if ex.backend == "mjx" and (pl.n_spheres, pl.n_capsules) != tuple(len(x) for x in human.regions(body)):
        n_s, n_c = (len(x) for x in human.regions(body))
        raise ErgJaxError(
            f"with_people: the MJX plant holds {pl.n_spheres} sphere(s) and {pl.n_capsules} capsule(s) of people, "
            f"the sampled person has {n_s} and {n_c}: give the base config a [human] section with the same parts")
    ex2 = dataclasses.replace(ex, shape=dataclasses.replace(ex.shape, moving_obstacles=True),
                              body_mass=body_mass, energy_limit=energy_limit)
    return ex2, tracks


def sample_people(ex: Experiment, spec: dict | None):
    """(experiment, tracks, keys) with the people of a sampled-people spec ``{count, seed,
    weights (4,)}`` (sweep files' ``[human]``, tuning problems' ``[train]``/``[validation]``),
    or ``(ex, None, None)`` for None."""
    import jax
    import jax.numpy as jnp

    from erg_jax.law import dynamics
    from erg_jax.sim import human

    if spec is None:
        return ex, None, None
    hp = human.default_human(np.asarray(dynamics.points(ex.params.model, ex.world.q0)), ex.dtype)
    hp = dataclasses.replace(hp, weights=jnp.asarray(spec["weights"], ex.dtype))
    keys = jax.random.split(jax.random.key(spec["seed"]), spec["count"])
    ex2, tracks = with_people(ex, keys, hp)
    return ex2, tracks, keys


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
