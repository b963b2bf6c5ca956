"""The scenario config file: its sections as declarative tables, and their validation.

A config (TOML) has the controller's sections ``[robot]``, ``[pd]``, ``[erg]``
(:mod:`erg_jax.law.settings`) and the world's: ``[scenario]``, ``[plant]``
(with ``[plant.robot]``, the true robot), ``[metrics]``, ``[sensing]``,
``[pose_reference]`` and ``[human]`` (both optional), plus ``name`` and
``description``. Every key is a row of one table below or in
:mod:`erg_jax.law.settings` (default, bounds, unit, doc); ``erg-jax describe [KEY]``
(:func:`describe`) lists them, and ``--set KEY=VALUE`` sets one (:func:`set_value`:
``pd.kp[0]=500`` sets one element of a vector). Every value is checked before anything is
compiled: unknown keys (with a suggestion), wrong types and lengths, bounds,
ζ ≤ δ, q_min ≥ q_max, references outside the joint range, periods that do not
divide; each error is a :class:`~erg_jax.errors.ConfigError` naming the file,
the key, the value and what is allowed.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import pathlib
import re

import numpy as np

from erg_jax import fields as fields_lib, files
from erg_jax.errors import ConfigError
from erg_jax.fields import (
    REQUIRED, Checker, Section, choice, flag, integer, number, rows, section, text, vector,
)
from erg_jax.law import robot as robot_lib
from erg_jax.law import settings
from erg_jax.law.params import BATCH_PREDICTION, PREDICTION_FORMS
from erg_jax.sim.step import FORMS as PHYSICS_FORMS

__all__ = ["Config", "SCENARIO", "PLANT", "METRICS", "SENSING", "POSE_REFERENCE", "HUMAN", "TOP", "validate",
           "apply_overrides", "set_value", "raw", "loads", "load", "describe", "describe_key", "units"]

N = robot_lib.N_JOINTS

REFERENCE = Section("reference", "a joint step reference", [
    number("time", REQUIRED, "s", "when it becomes the target", ge=0.0),
    vector("q", REQUIRED, N, "rad", "the target configuration"),
])


def _check_wall(w: dict, c: Checker, prefix: str) -> None:
    """Exactly one of normal / azimuth_deg; the row becomes {normal (unit), offset}."""
    if (w["normal"] is None) == (w["azimuth_deg"] is None):
        c.fail(prefix, {k: v for k, v in w.items() if v is not None},
               "needs exactly one of 'normal' (3 floats) or 'azimuth_deg' (rotation about z)")
    if w["normal"] is not None:
        n = np.asarray(w["normal"])
        if float(np.linalg.norm(n)) < 1e-9:
            c.fail(f"{prefix}.normal", w["normal"], "must be a non-zero vector")
        n = n / np.linalg.norm(n)
    else:
        a = math.radians(w["azimuth_deg"])
        n = np.array([math.cos(a), math.sin(a), 0.0])
    del w["azimuth_deg"]
    w["normal"] = n.tolist()


WALL = Section("wall", "a plane c·p ≤ d the robot must stay behind", [
    vector("normal", None, 3, "1", "normal c (normalised), pointing into the forbidden side"),
    number("azimuth_deg", None, "deg", "or: the normal horizontal, rotated this much about z"),
    number("offset", REQUIRED, "m", "d: the wall is normal·p ≤ offset"),
], check=_check_wall)
SPHERE = Section("sphere", "a static sphere", [
    vector("center", REQUIRED, 3, "m", "centre"),
    number("radius", REQUIRED, "m", "radius", ge=0.0),
])
CAPSULE = Section("capsule", "a static capsule (the paper's cylinder)", [
    vector("start", REQUIRED, 3, "m", "one end of the axis"),
    vector("end", REQUIRED, 3, "m", "the other end"),
    number("radius", REQUIRED, "m", "radius", ge=0.0),
])

SCENARIO = Section("scenario", "the world of a run: length, start, targets, static obstacles", [
    number("duration", 10.0, "s", "length of the run", gt=0.0),
    vector("q0", robot_lib.Q0.tolist(), N, "rad", "initial configuration, at rest (also the target before the "
           "first reference)"),
    rows("references", REFERENCE, "joint step references [{time, q}], times increasing"),
    rows("walls", WALL, "walls [{normal | azimuth_deg, offset}]"),
    rows("spheres", SPHERE, "static spheres [{center, radius}]"),
    rows("capsules", CAPSULE, "static capsules [{start, end, radius}]"),
])

#: The true robot: [robot]'s rows (defaults: the controller's [robot]) and the geometry that judges.
PLANT_ROBOT = Section("robot", "the true robot, if it differs from [robot] (default: [robot])", list(settings.ROBOT.fields.values()) + [
    vector("link_radii", robot_lib.SAFETY_SHIELD_RADII.tolist(), N, "m",
           "the true robot's link capsule radii (links 1-7): every distance, contact, energy, the MJX contact "
           "geoms and the recordings use them (default: the Panda's physical capsules, the generous bounding "
           "capsules of a published human-robot safety shield: docs/configuration.md); "
           "erg.link_radii is what the controller assumes", ge=0.0),
], check=settings.ROBOT.check)

PLANT = Section("plant", "the simulated robot", [
    choice("backend", "auto", ("auto", "jax", "mjx"), "auto: mjx on a GPU, the JAX plant otherwise"),
    number("dt", 0.001, "s", "plant step (PD+g rate)", gt=0.0, le=0.01),
    choice("dtype", "float64", ("float64", "float32"), "floating point type of the whole run"),
    integer("latency", 0, "plant steps", "the applied torque lags the command by this many 1 kHz steps (a real "
            "1 kHz loop sends its command in the next cycle: 1)", ge=0, le=1),
    integer("erg_delay", 0, "ERG periods", "periods between the state an ERG update reads and the q_v it applies: "
            "0 applies it at once; 1 from the next update on, as an ERG beside the 1 kHz loop (erg-jax drive, "
            "erg-jax franka) does", ge=0, le=1),
    choice("prediction_form", BATCH_PREDICTION, PREDICTION_FORMS,
           "how the evaluator computes each prediction of the ERG (the same values; erg_jax.law.params."
           "PREDICTION_FORMS): array (small matrix operations, each sample's margins in the scan), window (the same, "
           "the margins of all samples after the scan: faster for one arm, slower for batches), elementwise (every "
           "quantity a scalar, one arm per lane, for accelerators; on a CPU measured no faster and twice as long to "
           "compile: docs/speed.md) or kernel (the element-wise prediction scan as one Pallas kernel: Triton on a "
           "GPU, Pallas' slow interpret mode elsewhere; no derivatives through it). The exported controller is "
           "unaffected"),
    choice("physics_form", "array", PHYSICS_FORMS,
           "how the evaluator computes each 1 kHz plant step and what it judges there (the same values; "
           "erg_jax.sim.step.FORMS): array (small matrix operations), elementwise (every quantity a scalar, one arm "
           "per lane, for accelerators) or kernel (the element-wise step as one Pallas kernel: Triton on a GPU, "
           "Pallas' slow interpret mode elsewhere; no derivatives through it); elementwise and kernel need the JAX "
           "plant (plant.backend = 'jax', or 'auto' where it picks the JAX plant)"),
    section(PLANT_ROBOT),
])

METRICS = Section("metrics", "how a rollout is judged", [
    number("target_tolerance", 0.05, "rad", "‖q_r − q‖ below this counts as reached (time_to_target)", gt=0.0),
    number("moving_threshold", 0.02, "m/s", "a contact onset faster than this is the robot moving into the person",
           ge=0.0),
])

SENSING = Section("sensing", "how the controller sees moving obstacles", [
    number("delay", 0.0, "s", "latency, a whole multiple of erg.t_erg (Vicon: one 10 ms frame)", ge=0.0, le=1.0),
    number("noise", 0.0, "m", "standard deviation of Gaussian noise on every tracked position", ge=0.0, le=0.5),
])


POSE_REFERENCE = Section("pose_reference", "a moving flange pose instead of joint steps, solved by IK", [
    choice("kind", "plate", ("plate", "pick_and_place"),
           "plate: the paper's reference plate (Exp 4, 6); pick_and_place: seeded pick and place points"),
    vector("center", [0.45, 0.0, 0.30], 3, "m", "plate: centre of the Lissajous path"),
    vector("amplitude", [0.10, 0.25, 0.05], 3, "m", "plate: amplitude of the path", ge=0.0),
    number("period", 8.0, "s", "plate: period of the path", gt=0.0),
    number("offset", 0.25, "m", "plate: the flange's height above the plate", ge=0.0),
    number("yaw_amplitude", 0.3, "rad", "plate: yaw oscillation", ge=0.0, le=math.pi),
    number("start", 0.5, "s", "when the reference starts moving", ge=0.0),
    vector("pick_center", [0.45, -0.25, 0.25], 3, "m", "pick_and_place: centre of the pick box"),
    vector("pick_half", [0.08, 0.08, 0.0], 3, "m", "pick_and_place: half extents of the pick box", ge=0.0),
    vector("place_center", [0.45, 0.25, 0.25], 3, "m", "pick_and_place: centre of the place box"),
    vector("place_half", [0.08, 0.08, 0.0], 3, "m", "pick_and_place: half extents of the place box", ge=0.0),
    number("hover", 0.15, "m", "pick_and_place: approach height above each point", ge=0.0),
    integer("cycles", 2, "1", "pick_and_place: pick-and-place cycles", ge=1),
    number("segment", 1.0, "s", "pick_and_place: time per waypoint", gt=0.0),
    number("yaw_max", 0.5, "rad", "pick_and_place: largest sampled yaw", ge=0.0, le=math.pi),
    integer("seed", 0, "1", "pick_and_place: seed of the sampled points", ge=0),
])

HUMAN = Section("human", "a scripted or recorded person (head sphere, arm capsules, optional parts)", [
    choice("motion", "reach", ("reach", "file"), "reach: a scripted out-and-back reach; file: recorded tracks"),
    text("file", "", "motion: file: CSV or NPZ tracks (erg_jax.sim.recorded), relative to the config"),
    number("max_speed", 5.0, "m/s", "file: fastest plausible joint speed (faster = a broken file)", gt=0.0),
    vector("shoulder", [0.75, 0.0, 0.55], 3, "m", "reach: shoulder position"),
    vector("target", [0.31, 0.0, 0.59], 3, "m", "reach: where the wrist goes"),
    number("peak_speed", 0.3, "m/s", "reach: peak wrist speed (ISO 13855 arm cap 2.0 m/s)", gt=0.0, le=2.0),
    number("start", 1.0, "s", "reach: when it starts", ge=0.0),
    number("dwell", 1.0, "s", "reach: time at the target", ge=0.0),
    number("head_radius", 0.10, "m", "head sphere radius", gt=0.0),
    number("arm_radius", 0.05, "m", "arm capsule radius", gt=0.0),
    number("upper_arm", 0.29, "m", "upper arm length", gt=0.0),
    number("forearm", 0.27, "m", "forearm length", gt=0.0),
    vector("head_offset", [0.05, 0.18, 0.27], 3, "m", "head centre from the shoulder"),
    flag("hand", False, "add a hand sphere beyond the wrist"),
    flag("second_arm", False, "add the second arm, hanging at rest"),
    flag("torso", False, "add a torso capsule leaning with the head"),
    number("hand_radius", 0.10, "m", "hand sphere radius", gt=0.0),
    number("torso_radius", 0.15, "m", "torso capsule radius", gt=0.0),
])

#: The top level: every section of a config (the controller's three from law.settings).
TOP = Section("", "a scenario config", [
    text("name", "experiment", "used for the results folder"),
    text("base", "", "another config file (or a list of them) this one starts from, relative to this file; "
         "this file's keys replace theirs, tables merged key by key"),
    text("description", "", "one line shown on plots"),
    section(SCENARIO, required=True), section(settings.ROBOT, required=True), section(settings.PD, required=True),
    section(settings.ERG, required=True), section(PLANT, required=True), section(METRICS, required=True),
    section(SENSING, required=True), section(POSE_REFERENCE), section(HUMAN),
])


@dataclasses.dataclass(frozen=True)
class Config:
    """A validated config: every section filled with its defaults (dicts of plain values)."""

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
    sensing: dict = dataclasses.field(default_factory=SENSING.defaults)
    source: str | None = None

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("source")
        return d

    @property
    def controller(self) -> settings.ControllerSettings:
        """The controller's part (``robot``, ``pd``, ``erg``)."""
        return settings.ControllerSettings(name=self.name, robot=self.robot, pd=self.pd, erg=self.erg)


def validate(raw: dict, source: str | None = None) -> Config:
    """Check every key of a raw config dict (see the module docstring)."""
    c = Checker(source)
    raw = dict(raw)
    c.keys("", raw, TOP.fields)
    name = raw.get("name", "experiment")
    if not isinstance(name, str) or not name or any(ch in name for ch in "/\\"):
        c.fail("name", name, "must be a non-empty string without path separators")
    description = c.string("description", raw.get("description", ""))
    pd = settings.PD.validate(raw.get("pd"), c)
    erg = settings.ERG.validate(raw.get("erg"), c)
    settings.warn_discrete_update(pd, erg)
    robot = settings.ROBOT.validate(raw.get("robot"), c)
    plant_raw = dict(c.keys("plant", raw.get("plant", {}), PLANT.fields))
    plant_robot = plant_raw.pop("robot", None)
    plant = PLANT.validate(plant_raw, c)
    plant["robot"] = PLANT_ROBOT.validate(plant_robot, c, prefix="plant.robot",
                                          defaults={**robot, "link_radii": PLANT_ROBOT.defaults()["link_radii"]})
    ratio = erg["t_erg"] / plant["dt"]
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        c.fail("erg.t_erg", erg["t_erg"], f"must be a whole multiple of plant.dt = {plant['dt']}")
    metrics = METRICS.validate(raw.get("metrics"), c)
    sc = SCENARIO.validate(raw.get("scenario"), c)
    _check_scenario(sc, erg, c, raw)
    sensing = SENSING.validate(raw.get("sensing"), c)
    steps = sensing["delay"] / erg["t_erg"]
    if abs(steps - round(steps)) > 1e-9:
        c.fail("sensing.delay", sensing["delay"], f"must be a whole multiple of erg.t_erg = {erg['t_erg']} s")
    pose = None
    if "pose_reference" in raw:
        pose = POSE_REFERENCE.validate(raw["pose_reference"], c)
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
        human = HUMAN.validate(raw["human"], c)
        if human["motion"] == "file":
            from erg_jax.sim import recorded

            if not human["file"]:
                c.fail("human.file", human["file"], "must name a CSV or NPZ motion file (relative to the config)")
            path = pathlib.Path(human["file"])
            if not path.is_absolute() and source:
                path = pathlib.Path(source).parent / path
            recorded.read_tracks(path, human["max_speed"])  # validated now, before anything compiles
            human["file"] = str(path)
    return Config(name=name, description=description, human=human, sensing=sensing, pose_reference=pose,
                  scenario=sc, robot=robot, pd=pd, erg=erg, plant=plant, metrics=metrics, source=source)


def _check_scenario(sc: dict, erg: dict, c: Checker, raw: dict) -> None:
    q_lo, q_hi = np.asarray(erg["q_min"]), np.asarray(erg["q_max"])

    def in_range(key, q):
        for i, v in enumerate(q):
            if not q_lo[i] <= v <= q_hi[i]:
                c.fail(f"{key}[{i}]", v, f"must be inside the joint range [{q_lo[i]}, {q_hi[i]}] rad")

    in_range("scenario.q0", sc["q0"])
    last = -math.inf
    for i, ref in enumerate(sc["references"]):
        key = f"scenario.references[{i}]"
        if not ref["time"] < sc["duration"]:
            c.fail(f"{key}.time", ref["time"], f"must be < {sc['duration']}")
        if not ref["time"] > last:
            c.fail(f"{key}.time", ref["time"], f"must be later than the previous reference's time {last}")
        in_range(f"{key}.q", ref["q"])
        last = ref["time"]


def _start_from(raw: dict, path: list):
    """An index into ``plant.robot.<key>`` (absent from ``raw``) starts from the config's
    ``[robot]`` value, as the validation's default does; None: the row's own default."""
    if path[:2] == ["plant", "robot"] and len(path) == 3 and isinstance(raw.get("robot"), dict) \
            and isinstance(raw["robot"].get(path[2]), list):
        return list(raw["robot"][path[2]])
    return None


def set_value(raw: dict, key: str, value, source: str | None = None) -> None:
    """Set ``key`` to ``value`` in the raw (unvalidated) config ``raw``, in place
    (:func:`erg_jax.fields.set_value` on :data:`TOP`: ``erg.kappa_q``, ``pd.kp[0]``,
    ``scenario.references[1].time``; an unknown name or an index out of range is a named
    ConfigError)."""
    fields_lib.set_value(TOP, raw, key, value, source, _start_from)


def apply_overrides(raw: dict, overrides, source: str | None = None) -> dict:
    """Apply ``--set KEY=VALUE`` overrides (:func:`set_value`; value in TOML syntax, a bare word
    is a string) to a copy of a raw dict."""
    out = copy.deepcopy(raw)
    for item in overrides:
        key, value = fields_lib.parse_override(item, source)
        set_value(out, key, value, source)
    return out


def _merged(under: dict, over: dict) -> dict:
    """``over``'s keys replacing ``under``'s; tables merged key by key, any other value replaced."""
    out = dict(under)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _inherit(table: dict, source: str | None, seen: tuple = ()) -> dict:
    """A config's table with its ``base`` files under it: ``base = "exp6.toml"`` or a list of files
    (relative to this one), merged in order, then this file's own keys over them."""
    if "base" not in table:
        return table
    table = dict(table)
    bases = table.pop("base")
    names = [bases] if isinstance(bases, str) else bases
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise ConfigError("base", bases, "must name another config file, or a list of them, relative to this one",
                          source)
    out: dict = {}
    for name in names:
        path = pathlib.Path(name)
        if not path.is_absolute() and source:
            path = pathlib.Path(source).parent / path
        if not path.is_file():
            raise ConfigError("base", name, f"must be an existing TOML file (looked for {path})", source)
        key = path.resolve()
        if key in seen:
            raise ConfigError("base", name, "leads back to a file that includes it: "
                              + " -> ".join(str(s) for s in (*seen, key)), source)
        under = _inherit(files.parse_toml(path.read_text(), str(path)), str(path), (*seen, key))
        human = under.get("human")
        if isinstance(human, dict) and isinstance(human.get("file"), str) and not pathlib.Path(human["file"]).is_absolute():
            under["human"] = {**human, "file": str(path.parent / human["file"])}  # relative to the file that names it
        out = _merged(out, under)
    return _merged(out, table)


def raw(text_: str, overrides=(), source: str | None = None) -> dict:
    """A config file's text as its raw table (its ``base`` files merged under it) with
    ``overrides`` applied, before validation (what the knobs' checks and the guide's scenario edits
    start from); invalid TOML is a ConfigError."""
    table = _inherit(files.parse_toml(text_, source), source, () if source is None else (pathlib.Path(source).resolve(),))
    return apply_overrides(table, list(overrides), source)


def loads(text_: str, overrides=(), source: str | None = None) -> Config:
    return validate(raw(text_, overrides, source), source)


def load(path, overrides=()) -> Config:
    """Read, override and validate a TOML config file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ConfigError("CONFIG", str(path), "must be an existing TOML file")
    return loads(path.read_text(), overrides, str(path))


def describe(key: str | None = None) -> str:
    """Every key of a config, one line each: ``section.key = default [unit] (allowed): what it
    does``; with ``key``, that key's line, or every key of a section (``erg``,
    ``plant.robot``); an unknown one raises :class:`ConfigError` naming the nearest keys."""
    if key is None:
        return "\n".join(TOP.describe())
    return "\n".join(describe_key(key))


def describe_key(key: str) -> list[str]:
    """The lines of :func:`describe` for one key (``erg.kappa_q``; an index is dropped:
    ``pd.kp[0]`` is ``pd.kp``'s row) or a section prefix (``erg``, ``scenario.walls``)."""
    import difflib

    lines = TOP.describe()
    keys = [line.split(" = ", 1)[0] for line in lines]
    want = re.sub(r"\[[0-9]*\]", "[]", key.strip())
    if want.endswith("[]") and want not in keys:
        want = want[:-2]  # pd.kp[0]: the vector's row
    hits = [ln for k, ln in zip(keys, lines) if k == want or k.startswith(want + ".") or k.startswith(want + "[].")]
    if hits:
        return hits
    sections = sorted({k.rsplit(".", 1)[0] for k in keys if "." in k})
    near = difflib.get_close_matches(want, keys + sections, n=3, cutoff=0.5)
    raise ConfigError("describe", key, "unknown key" + (f"; nearest: {', '.join(near)}" if near else "")
                      + f"; sections: {', '.join(s for s in sections if '.' not in s)}")


def units() -> dict[str, str]:
    """``{"section.key": unit}`` of every key that has one."""
    return TOP.units()
