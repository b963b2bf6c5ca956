"""Model error as a sampled dimension: what the real robot and its sensing differ in.

A ``[mismatch]`` table (sweep files and tuning problems) gives, per field below,
a fixed value or a range; each scenario draws its own values from a seed, as
people are drawn, and the plant, the sensing and the control loop of that
scenario's rollout take them. Fields not given keep the base config's values
(``[plant.robot]``, ``[plant]``, ``[sensing]``). The controller's model
(``[robot]``) never changes: that is the point.

:data:`FIELDS` are the fields (name, unit, kind, bounds, meaning);
:data:`REALISTIC` is the documented "realistic" preset: the project's best
estimate of a real Panda with a Vicon-tracked person, with the source of
every number.

The steps, each a plain function (the sweep, the tuner and the evaluator chain them):

  spec   = MISMATCH.validate(raw, checker)       # the table, checked (ConfigError)
  check_config(spec, cfg, checker)               # against the base config (t_erg)
  values = draw(spec, n, stream, t_erg)          # (n,) float64 per drawn field
         = from_unit(spec, unit(spec, n, stream), t_erg)   # the same: points of the cube [0, 1)^F
  world  = apply(world, {k: v[s]}, robot_cfg, t_erg=t_erg)   # traced, one scenario
  columns(values)                                # metrics.parquet columns

Scenario s of stream ``stream`` (the people's seed, 0 without people) has the key
``fold_in(fold_in(key(seed), stream), s)`` and field i of :data:`FIELDS` draws
from ``fold_in(key_s, i)``: a value depends on (seed, stream, s, field) only,
not on how many scenarios or which other fields are drawn, so a sweep resumes
and a range added later leaves the other fields' draws as they were.

The payload is merged into link 7 by :func:`erg_jax.law.robot.merge_payload`,
the same code that builds the MuJoCo model; on the MJX plant the merged
inertia is given to MuJoCo as principal moments and axes, as its compiler does
with ``fullinertia``, and the constants MuJoCo's ``mj_setConst`` derives from
the inertia at q = 0 (``body_invweight0``, ``dof_invweight0``,
``stat.meaninertia``: the scale of contact softness and of the solver's
tolerance) are recomputed, so a contact with a person is what MuJoCo C gives
for the model built with the drawn values.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.fields import Checker, Field, Section, choice, integer
from erg_jax.law import dynamics
from erg_jax.law import robot as robot_lib
from erg_jax.sim.plant import MjxPlant

__all__ = ["MismatchField", "FIELDS", "REALISTIC", "MISMATCH", "check_config", "drawn", "unit", "unit_at", "from_unit", "draw",
           "apply", "columns"]


@dataclasses.dataclass(frozen=True)
class MismatchField:
    """One sampled model error.

    kind: "real" (uniform in [min, max]), "period" (a whole multiple of erg.t_erg,
    uniform among those in [min, max]) or "steps" (an integer number of plant
    steps, uniform among the integers in [min, max]).
    """

    name: str
    unit: str
    kind: str
    lo: float
    hi: float
    doc: str


FIELDS = (
    MismatchField("payload_mass", "kg", "real", 0.0, 50.0, "the true payload at the flange (the controller "
                  "models [robot].payload_mass)"),
    MismatchField("payload_com_x", "m", "real", -0.5, 0.5, "the true payload CoM from the flange origin, flange x"),
    MismatchField("payload_com_y", "m", "real", -0.5, 0.5, "the true payload CoM from the flange origin, flange y"),
    MismatchField("payload_com_z", "m", "real", -0.5, 0.5, "the true payload CoM from the flange origin, flange z"),
    MismatchField("friction_scale", "1", "real", 0.0, 10.0, "multiplies Gaz et al.'s identified joint friction "
                  "(unknown to the controller)"),
    MismatchField("damping", "N·m·s/rad", "real", 0.0, 50.0, "viscous damping on every joint"),
    MismatchField("armature", "kg·m²", "real", 0.0, 1.0, "rotor inertia reflected to every joint"),
    MismatchField("sensing_delay", "s", "period", 0.0, 1.0, "latency of the tracked people (whole ERG periods)"),
    MismatchField("sensing_noise", "m", "real", 0.0, 0.5, "standard deviation of the noise on tracked positions"),
    MismatchField("control_latency", "plant steps", "steps", 0, 1, "the applied torque lags the command by this "
                  "many 1 kHz steps"),
)

#: The "realistic" preset: ranges (min, max) and the nominal value used one factor at a
#: time (Exp 2 study), each with its source. Estimates are said to be estimates.
REALISTIC = {
    "payload_mass": dict(min=2.25, max=2.75, nominal=2.5, source=(
        "paper Sec. 5.1: a 2.5 kg mass tied to the flange; +-10 % is an estimate of how well a strapped-on "
        "mass (hand, fixture, cable) is known without weighing")),
    "payload_com_x": dict(min=-0.02, max=0.02, nominal=0.0, source=(
        "not given in the paper (docs/sweeps.md, model error); estimate: within 2 cm of the flange axis")),
    "payload_com_y": dict(min=-0.02, max=0.02, nominal=0.0, source=(
        "not given in the paper; estimate: within 2 cm of the flange axis")),
    "payload_com_z": dict(min=0.0, max=0.06, nominal=0.03, source=(
        "not given in the paper; estimate: a mass tied on the flange has its CoM 0-6 cm out along the flange z "
        "(the controller assumes 0)")),
    "friction_scale": dict(min=0.75, max=1.25, nominal=1.0, source=(
        "Gaz et al. 2019 (RA-L), Table I: the friction identified on a real Panda (1.0); +-25 % is an estimate "
        "of the spread between robots and temperatures")),
    "damping": dict(min=0.0, max=0.1, nominal=0.0, source=(
        "Gaz et al.'s friction model already holds the identified viscous part (nominal 0); up to 0.1 N·m·s/rad "
        "of unmodelled viscous friction is an estimate")),
    "armature": dict(min=0.0, max=0.05, nominal=0.0, source=(
        "not a published Franka number (docs/sweeps.md, model error): the joint-torque interface is link-side and "
        "Franka's inner torque loop hides most rotor inertia (nominal 0); up to 0.05 kg·m² is an estimate "
        "(Menagerie's 0.1 is not a Franka number)")),
    "sensing_delay": dict(min=0.01, max=0.02, nominal=0.01, source=(
        "paper Sec. 5.5: Vicon at 100 Hz, one 10 ms frame; a second frame of processing is an estimate")),
    "sensing_noise": dict(min=0.0005, max=0.002, nominal=0.001, source=(
        "Vicon marker noise is sub-millimetre; 0.5-2 mm for a body segment's end point is an estimate")),
    "control_latency": dict(min=1, max=1, nominal=1, source=(
        "libfranka's 1 kHz loop: the torque computed from the state of cycle k is applied in cycle k + 1 "
        "(Franka FCI documentation, communication timing)")),
}

_INDEX = {f.name: i for i, f in enumerate(FIELDS)}
_PAYLOAD = ("payload_mass", "payload_com_x", "payload_com_y", "payload_com_z")
#: a period value counts as a whole multiple of t_erg within this many periods (as [sensing] delay)
_MULTIPLE_TOL = 1e-9


@dataclasses.dataclass(frozen=True)
class _RangeField(Field):
    """A key of ``[mismatch]``: a fixed value or ``{ min = .., max = .. }`` inside the
    field's bounds; checked into ``[lo, hi]``."""

    field: MismatchField | None = None

    def check(self, c: Checker, key: str, value):
        f = self.field
        bounds = dict(ge=f.lo, le=f.hi)
        one = c.integer if f.kind == "steps" else c.number
        what = " (an integer)" if f.kind == "steps" else ""
        if isinstance(value, dict):
            c.keys(key, value, ("min", "max"))
            if "min" not in value or "max" not in value:
                c.fail(key, value, "a range needs both min and max")
            lo, hi = one(f"{key}.min", value["min"], **bounds), one(f"{key}.max", value["max"], **bounds)
            if lo > hi:
                c.fail(key, value, f"min ({lo}) must be <= max ({hi})")
            return [lo, hi]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            c.fail(key, value, f"must be a number in [{f.lo}, {f.hi}] {f.unit}{what} (a fixed value) or a table "
                               "{ min = .., max = .. }")
        v = one(key, value, **bounds)
        return [v, v]


def _check(values: dict, c: Checker, prefix: str) -> None:
    """The validated rows → {seed, count, preset, ranges} (the preset's ranges, overridden
    by the keys given), in :data:`FIELDS` order."""
    start = {n: [r["min"], r["max"]] for n, r in REALISTIC.items()} if values["preset"] == "realistic" else {}
    given = {f.name: values[f.name] for f in FIELDS if values[f.name] is not None}
    merged = {**start, **given}
    ranges = {}
    for f in FIELDS:
        if f.name in merged:
            lo, hi = merged[f.name]
            ranges[f.name] = [int(lo), int(hi)] if f.kind == "steps" else [float(lo), float(hi)]
    out = dict(seed=values["seed"], count=values["count"], preset=values["preset"], ranges=ranges)
    values.clear()
    values.update(out)


def _range_row(f: MismatchField) -> _RangeField:
    what = "integer" if f.kind == "steps" else "whole multiple of erg.t_erg" if f.kind == "period" else "number"
    return _RangeField(f.name, None, "range", f.unit,
                       f"{f.doc}: a fixed {what} or {{ min, max }} in [{f.lo:g}, {f.hi:g}] (absent: the base "
                       "config's value)", field=f)


#: The ``[mismatch]`` table of sweep files and tuning problems. ``validate`` returns
#: ``{"seed": int, "count": int | None, "preset": str, "ranges": {name: [lo, hi]}}``.
MISMATCH = Section("mismatch", "model error drawn per scenario: what the true robot and its sensing differ in", [
    integer("seed", 0, "", "seed of the drawn model errors", ge=0, le=2**31 - 1),
    integer("count", None, "", "scenarios to draw when no people are sampled (with people: one draw per person)",
            ge=1),
    choice("preset", "", ("", "realistic"), "realistic: start from REALISTIC's ranges (the keys given override)"),
] + [_range_row(f) for f in FIELDS], check=_check)


def check_config(spec: dict, cfg, checker: Checker, prefix: str = "mismatch") -> None:
    """Cross-checks a validated ``[mismatch]`` ``spec`` against the base Config ``cfg``: the
    ends of every "period" range (sensing_delay) are whole multiples of ``cfg.erg["t_erg"]``."""
    t = cfg.erg["t_erg"]
    for f in FIELDS:
        if f.kind != "period" or f.name not in spec["ranges"]:
            continue
        lo, hi = spec["ranges"][f.name]
        ends = [(f"{prefix}.{f.name}", lo)] if lo == hi else [(f"{prefix}.{f.name}.min", lo),
                                                              (f"{prefix}.{f.name}.max", hi)]
        for key, v in ends:
            if abs(v / t - round(v / t)) > _MULTIPLE_TOL:
                checker.fail(key, v, f"must be a whole multiple of erg.t_erg = {t} s")


@jax.jit
def _bits(seed, stream, fields, scenarios):
    """(S, F) uint32: one random word per scenario and field (keys as the module says)."""
    base = jax.random.fold_in(jax.random.key(seed), stream)

    def scenario(s):
        key_s = jax.random.fold_in(base, s)
        return jax.vmap(lambda i: jax.random.bits(jax.random.fold_in(key_s, i), (), jnp.uint32))(fields)

    return jax.vmap(scenario)(scenarios)


def drawn(spec: dict) -> list[str]:
    """The fields a spec draws, in the order of the cube's coordinates (:func:`from_unit`)."""
    return list(spec["ranges"])


def unit(spec: dict, n: int, stream: int) -> np.ndarray:
    """(n, F) float64 points of the model-error cube [0, 1)^F, F = ``len(drawn(spec))``: scenario
    s's coordinate of field f is the uniform of its key (the module docstring), 32 bits."""
    return unit_at(spec, np.arange(n), stream)


def unit_at(spec: dict, scenarios, stream: int) -> np.ndarray:
    """(n, F) :func:`unit`'s rows of the given scenario indices (n,): scenario s's draw is
    its own key's, whatever else is drawn (a falsifier's world i gets draw i)."""
    names = drawn(spec)
    scenarios = np.asarray(scenarios, np.int64).reshape(-1)
    if not names or scenarios.size == 0:
        return np.zeros((scenarios.size, len(names)))
    words = np.asarray(_bits(jnp.asarray(spec["seed"], jnp.uint32), jnp.asarray(stream, jnp.uint32),
                             jnp.asarray([_INDEX[k] for k in names], jnp.uint32), jnp.asarray(scenarios, jnp.uint32)))
    return words.astype(np.float64) / 2.0**32  # uniform in [0, 1) from 32 bits, in float64 whatever JAX's precision


def from_unit(spec: dict, u: np.ndarray, t_erg: float) -> dict[str, np.ndarray]:
    """The drawn values of cube points ``u`` (n, F) (columns in :func:`drawn`'s order): per field,
    "real": lo + (hi − lo) u; "period": the whole multiple of ``t_erg`` (s) in [lo, hi] of bin
    ⌊u (m + 1)⌋ of its m + 1 multiples; "steps": the integer of bin ⌊u (hi − lo + 1)⌋. A fixed
    value (lo == hi) is itself. Points outside [0, 1] are clipped (searches)."""
    u = np.clip(np.asarray(u, np.float64), 0.0, 1.0)
    out = {}
    for j, name in enumerate(drawn(spec)):
        kind = FIELDS[_INDEX[name]].kind
        lo, hi = spec["ranges"][name]
        if kind == "real":
            out[name] = lo + (hi - lo) * u[:, j]
        elif kind == "period":
            a, b = round(lo / t_erg), round(hi / t_erg)
            k = a + np.minimum(np.floor(u[:, j] * (b - a + 1)), b - a)
            # 12 decimals: 3 × 0.01 is written 0.03, not 0.030000000000000002
            out[name] = np.round(k * t_erg, 12)
        else:  # steps
            out[name] = (lo + np.minimum(np.floor(u[:, j] * (hi - lo + 1)), hi - lo)).astype(np.float64)
    return out


def draw(spec: dict, n: int, stream: int, t_erg: float) -> dict[str, np.ndarray]:
    """(n,) float64 values of every field of ``spec["ranges"]`` for scenarios 0..n-1:
    :func:`from_unit` of :func:`unit` (uniform points of the model-error cube).

    "real": uniform in [lo, hi); "period": uniform among the whole multiples of ``t_erg``
    (s) in [lo, hi]; "steps": uniform among the integers in [lo, hi]. A fixed value
    (lo == hi) is drawn as itself. ``stream``: the sampled people's seed (0 without).
    """
    return from_unit(spec, unit(spec, n, stream), t_erg) if drawn(spec) else {}


def columns(values: dict) -> dict[str, np.ndarray]:
    """``{"mismatch.<name>": values}``: the metrics.parquet columns of drawn values."""
    return {f"mismatch.{k}": np.asarray(v) for k, v in values.items()}


def apply(world, values: dict, robot_cfg: robot_lib.RobotConfig, *, t_erg: float | None = None):
    """The World of one scenario with its drawn model error (traced: jnp only, vmappable).

    world: a :class:`erg_jax.sim.rollout.World` whose plant is a JaxPlant or an MjxPlant.
    values: field name → scalar (this scenario's draw, in the field's unit); fields
      absent keep the world's values.
    robot_cfg: the base config's true robot (static); its payload fields stand for the
      payload fields not drawn (payload_inertia always comes from it).
    t_erg: s, the ERG period: converts a drawn sensing_delay (s) to ERG updates (rounded).
      Needed only when ``values`` has sensing_delay (the World does not hold t_erg).

    Replaced: the plant (payload merged into link 7, friction_scale, damping and
    armature on every joint; on MJX the model and ``kin_model``), sensing_noise,
    sensing_delay (int32 updates) and control_latency (int32 plant steps).
    """
    unknown = sorted(set(values) - set(_INDEX))
    if unknown:
        raise KeyError(f"apply: unknown mismatch fields {unknown}; known: {list(_INDEX)}")
    plant = _applied_plant(world.plant, values, robot_cfg)
    changes = dict(plant=plant)
    if "sensing_noise" in values:
        changes["sensing_noise"] = jnp.asarray(values["sensing_noise"], jnp.asarray(world.q0).dtype)
    if "sensing_delay" in values:
        if t_erg is None:
            raise TypeError("apply: values has sensing_delay (s); pass t_erg= (s, the ERG period) to convert it "
                            "to ERG updates")
        changes["sensing_delay"] = jnp.round(jnp.asarray(values["sensing_delay"]) / t_erg).astype(jnp.int32)
    if "control_latency" in values:
        changes["control_latency"] = jnp.round(jnp.asarray(values["control_latency"])).astype(jnp.int32)
    return dataclasses.replace(world, **changes)


def _applied_plant(plant, values: dict, robot_cfg: robot_lib.RobotConfig):
    dtype = plant.tau_max.dtype
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    n = robot_lib.N_JOINTS
    arm = plant.arm
    arm_changes, changes = {}, {}
    if any(k in values for k in _PAYLOAD):
        mass = f(values.get("payload_mass", robot_cfg.payload_mass))
        com = jnp.stack([f(values.get(f"payload_com_{a}", robot_cfg.payload_com[i])) for i, a in enumerate("xyz")])
        arm_changes.update(zip(("mass", "com", "inertia"),
                               robot_lib.merge_payload(mass, com, f(np.asarray(robot_cfg.payload_inertia)), jnp)))
    if "armature" in values:
        arm_changes["armature"] = jnp.full((n,), f(values["armature"]))
    if "friction_scale" in values:
        changes["friction_scale"] = f(values["friction_scale"])
    damping = jnp.full((n,), f(values["damping"])) if "damping" in values else None
    new_arm = dataclasses.replace(arm, **arm_changes)
    if isinstance(plant, MjxPlant):
        changes["kin_model"] = new_arm
        changes["mjx_model"] = _applied_mjx_model(plant, new_arm, arm_changes, damping)
    else:
        changes["model"] = new_arm
        if damping is not None:
            changes["damping"] = damping
    return dataclasses.replace(plant, **changes)


def _applied_mjx_model(plant, arm, arm_changes: dict, damping):
    """The mjx.Model with link 7's inertial (principal moments and axes, as MuJoCo's
    compiler stores ``fullinertia``), the subtree masses above it, the arm's dof damping
    and armature, and the inertia constants of :func:`_inertia_constants` replaced."""
    m = plant.mjx_model
    n = robot_lib.N_JOINTS  # the arm's hinges are the model's only joints (people are mocap bodies)
    b = plant.link7_body
    chain = [b]  # link 7 and its ancestors up to the world
    while chain[-1] != 0:
        chain.append(int(m.body_parentid[chain[-1]]))
    links = np.asarray(chain[n - 1::-1])  # bodies of links 1..7
    dt = m.body_mass.dtype
    out = {}
    if "mass" in arm_changes:
        moments, quat = _principal(arm.inertia[6].astype(dt))
        new_mass = arm.mass[6].astype(dt)
        out.update(
            body_mass=m.body_mass.at[b].set(new_mass),
            body_ipos=m.body_ipos.at[b].set(arm.com[6].astype(dt)),
            body_inertia=m.body_inertia.at[b].set(moments),
            body_iquat=m.body_iquat.at[b].set(quat),
            body_subtreemass=m.body_subtreemass.at[np.asarray(chain)].add(new_mass - m.body_mass[b]),
        )
    if "armature" in arm_changes:
        out["dof_armature"] = m.dof_armature.at[:n].set(arm.armature.astype(m.dof_armature.dtype))
    if damping is not None:
        out["dof_damping"] = m.dof_damping.at[:n].set(damping.astype(m.dof_damping.dtype))
    if "mass" in arm_changes or "armature" in arm_changes:
        body_w, dof_w, mean = _inertia_constants(arm)
        # the payload picture's body (welded to link 7, massless, never collides) keeps its value
        out.update(body_invweight0=m.body_invweight0.at[links].set(body_w.astype(dt)),
                   dof_invweight0=m.dof_invweight0.at[:n].set(dof_w.astype(dt)),
                   stat=m.stat.replace(meaninertia=mean.astype(dt)))
    return m.replace(**out) if out else m


def _inertia_constants(arm):
    """What MuJoCo's ``mj_setConst`` derives from the inertia at qpos0 (q = 0):
    body_invweight0 (7, 2) of links 1..7, the mean diagonals of J M⁻¹ Jᵀ for the
    translational and rotational Jacobians of each link's CoM; dof_invweight0 (7,),
    diag(M⁻¹); meaninertia, tr(M) / 7."""
    n = robot_lib.N_JOINTS
    q = jnp.zeros((n,), arm.mass.dtype)
    kin = dynamics.kinematics(arm, q)
    mass = dynamics.mass_matrix(arm, q)
    inv = jnp.linalg.inv(mass)
    com = kin.origin + jnp.einsum("bij,bj->bi", kin.rot, arm.com)  # (7, 3) link CoMs
    moves = jnp.asarray(np.tril(np.ones((n, n))), q.dtype)[:, :, None]  # body b moves with joints j <= b
    axes = jnp.broadcast_to(kin.axes[None], (n, n, 3))
    jac_t = jnp.cross(axes, com[:, None, :] - kin.origin[None, :, :]) * moves  # (body, joint, 3)
    jac_r = axes * moves
    mean_diag = lambda j: jnp.einsum("bik,ij,bjk->b", j, inv, j) / 3.0  # noqa: E731
    return jnp.stack([mean_diag(jac_t), mean_diag(jac_r)], axis=-1), jnp.diag(inv), jnp.trace(mass) / n


def _principal(inertia: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(3,) principal moments and (4,) quaternion (w, x, y, z) of the principal axes of a
    (3, 3) symmetric inertia: inertia = R diag(moments) Rᵀ, R = quat's rotation."""
    moments, axes = jnp.linalg.eigh(inertia)
    axes = axes.at[:, 2].multiply(jnp.sign(jnp.linalg.det(axes)))  # a rotation, not a reflection
    return moments, _quat_of(axes)


def _quat_of(r: jax.Array) -> jax.Array:
    """(4,) unit quaternion (w, x, y, z) of a (3, 3) rotation, branch-free (Shepperd:
    of the four candidates, the one with the largest pivot is well conditioned)."""
    t = r[0, 0] + r[1, 1] + r[2, 2]
    cands = jnp.stack([
        jnp.stack([1.0 + t, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
        jnp.stack([r[2, 1] - r[1, 2], 1.0 + r[0, 0] - r[1, 1] - r[2, 2], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]),
        jnp.stack([r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1.0 - r[0, 0] + r[1, 1] - r[2, 2], r[1, 2] + r[2, 1]]),
        jnp.stack([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1.0 - r[0, 0] - r[1, 1] + r[2, 2]]),
    ])
    q = cands[jnp.argmax(jnp.stack([t, r[0, 0], r[1, 1], r[2, 2]]))]
    return q / jnp.linalg.norm(q)
