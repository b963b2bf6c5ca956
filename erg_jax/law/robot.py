"""The Franka Panda: published numbers, configuration, and the MuJoCo model.

Numbers are published ones: Franka's modified DH table and limits (Franka's FCI
documentation, the robot's control parameters; the seven joints' limits are also in
docs/paper.md), Gaz et al. 2019 (RA-L) inertials and friction. Everything a user may change
(payload, rotor inertia, damping, friction, link radii) is a field of
:class:`RobotConfig`; the MJCF file ``assets/panda.xml`` holds only the bare
arm and is completed from the configuration by :func:`load_mjmodel`.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import xml.etree.ElementTree as ET

import numpy as np

from erg_jax.errors import ErgJaxError

__all__ = [
    "N_JOINTS",
    "N_POINTS",
    "DH_A",
    "DH_D",
    "DH_ALPHA",
    "FLANGE_D",
    "Q_MIN",
    "Q_MAX",
    "QD_MAX",
    "TAU_MAX",
    "V_MAX",
    "W_MAX",
    "Q0",
    "LINK_MASS",
    "LINK_COM",
    "LINK_INERTIA",
    "FRICTION_PHI",
    "SAFETY_SHIELD_RADII",
    "RobotConfig",
    "ASSET_PATH",
    "load_mjmodel",
    "PeopleGeometry",
    "fixed_transforms",
    "merged_link_inertials",
    "merge_payload",
]

N_JOINTS = 7
#: Joint points p_1 ... p_7 and the flange p_8 (the paper's p_{n+1}).
N_POINTS = N_JOINTS + 1

# Modified (Craig) DH: T_{i-1,i} = RotX(alpha_i) TransX(a_i) RotZ(q_i) TransZ(d_i).
DH_A = np.array([0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088])
DH_D = np.array([0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0])
DH_ALPHA = np.array([0.0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2])
FLANGE_D = 0.107

Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
QD_MAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
V_MAX = 1.7  # m/s, norm of the flange's linear velocity
W_MAX = 2.5  # rad/s, norm of the flange's angular velocity
Q0 = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])

# Gaz et al. 2019, links 1..7: mass (kg), CoM (m, link frame), inertia about the
# CoM in link axes (xx, yy, zz, xy, xz, yz).
LINK_MASS = np.array([4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522])
LINK_COM = np.array(
    [
        [0.003875, 0.002081, -0.04762],
        [-0.003141, -0.02872, 0.003495],
        [0.027518, 0.039252, -0.066502],
        [-0.05317, 0.104419, 0.027454],
        [-0.011953, 0.041065, -0.038437],
        [0.060149, -0.014117, -0.010517],
        [0.010517, -0.004252, 0.061597],
    ]
)
LINK_INERTIA = np.array(
    [
        [0.70337, 0.70661, 0.009117, -0.000139, 0.006772, 0.019169],
        [0.007962, 0.02811, 0.025995, -0.003925, 0.010254, 0.000704],
        [0.037242, 0.036155, 0.01083, -0.004761, -0.011396, -0.012805],
        [0.025853, 0.019552, 0.028323, 0.007796, -0.001332, 0.008641],
        [0.035549, 0.029474, 0.008627, -0.002117, -0.004037, 0.000229],
        [0.001964, 0.004354, 0.005433, 0.000109, -0.001158, 0.000341],
        [0.012516, 0.010027, 0.004815, -0.000428, -0.001196, -0.000741],
    ]
)
#: Gaz et al. Table I friction, rows phi1 (Nm), phi2 (s/rad), phi3 (rad/s).
FRICTION_PHI = np.array(
    [
        [0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489],
        [5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336],
        [0.039533, 0.025882, -0.04607, 0.036194, 0.026226, -0.021047, 0.0035526],
    ]
)
#: Generous bounding-capsule radii of links 1..7 used by a published safety shield (m).
SAFETY_SHIELD_RADII = np.array([0.135, 0.110, 0.110, 0.086, 0.086, 0.085, 0.112])

ASSET_PATH = pathlib.Path(__file__).parent / "assets" / "panda.xml"


def _inertia_matrix(six, xp=np):
    """(3, 3) symmetric inertia from (xx, yy, zz, xy, xz, yz); ``xp``: numpy or jax.numpy."""
    xx, yy, zz, xy, xz, yz = (six[i] for i in range(6))
    return xp.stack([xp.stack([xx, xy, xz]), xp.stack([xy, yy, yz]), xp.stack([xz, yz, zz])])


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """What distinguishes one physical Panda set-up from another.

    Attributes:
      payload_mass: kg, rigidly tied to the flange (paper: 2.5 kg). 0 = none.
      payload_com: (3,) m, payload CoM in flange axes, from the flange origin.
      payload_inertia: (6,) kg·m², about the payload CoM, flange axes,
        (xx, yy, zz, xy, xz, yz). Zeros make it a point mass.
      armature: (7,) kg·m², rotor inertia reflected to each joint, added to
        the diagonal of M. 0 by default: not a published Franka number.
      damping: (7,) N·m·s/rad viscous joint damping (integrated implicitly by
        MuJoCo's Euler integrator, and so by the JAX plant).
      friction_scale: multiplies Gaz et al.'s identified sigmoid friction,
        applied in the plant only (model mismatch). 0 = frictionless.
    """

    payload_mass: float = 2.5
    payload_com: tuple = (0.0, 0.0, 0.0)
    payload_inertia: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    armature: tuple = (0.0,) * N_JOINTS
    damping: tuple = (0.0,) * N_JOINTS
    friction_scale: float = 0.0


def fixed_transforms() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The constant part of each DH step.

    Returns:
      pos: (7, 3) origin of frame i in frame i-1 (m).
      rot: (7, 3, 3) rotation RotX(alpha_i) of frame i (before q_i) in frame i-1.
      flange: (3,) flange origin in frame 7 (m); the flange axes are frame 7's.
    """
    ca, sa = np.cos(DH_ALPHA), np.sin(DH_ALPHA)
    pos = np.stack([DH_A, -DH_D * sa, DH_D * ca], axis=-1)
    rot = np.zeros((N_JOINTS, 3, 3))
    rot[:, 0, 0] = 1.0
    rot[:, 1, 1] = ca
    rot[:, 1, 2] = -sa
    rot[:, 2, 1] = sa
    rot[:, 2, 2] = ca
    return pos, rot, np.array([0.0, 0.0, FLANGE_D])


def merged_link_inertials(cfg: RobotConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Link masses, CoMs and CoM inertias with ``cfg``'s payload merged into link 7.

    Returns (mass (7,), com (7, 3), inertia (7, 3, 3)), all in link frames (float64).
    """
    return merge_payload(np.float64(cfg.payload_mass), np.asarray(cfg.payload_com, np.float64),
                         np.asarray(cfg.payload_inertia, np.float64))


def merge_payload(payload_mass, payload_com, payload_inertia, xp=np):
    """Link masses, CoMs and CoM inertias with a payload welded to the flange merged
    into link 7: the one implementation, for numpy (model building) and for
    jax.numpy (traced model error, :mod:`erg_jax.sim.mismatch`).

    Args:
      payload_mass: kg, scalar; 0 (or less) leaves link 7 as published.
      payload_com: (3,) m, payload CoM in flange axes, from the flange origin.
      payload_inertia: (6,) kg·m², about the payload CoM, flange axes (xx, yy, zz, xy, xz, yz).
      xp: ``numpy`` or ``jax.numpy``. With jax.numpy there is no branch on the values
        (jit- and vmap-safe).

    Returns (mass (7,), com (7, 3), inertia (7, 3, 3)) in link frames, in the dtype of
    the payload's arrays.
    """
    mp, cp_flange, ip6 = xp.asarray(payload_mass), xp.asarray(payload_com), xp.asarray(payload_inertia)
    dtype = xp.result_type(mp, cp_flange, ip6)
    mass = xp.asarray(LINK_MASS, dtype)
    com = xp.asarray(LINK_COM, dtype)
    inertia = xp.stack([_inertia_matrix(xp.asarray(r, dtype), xp) for r in LINK_INERTIA])
    m7, c7, i7 = mass[6], com[6], inertia[6]
    has = mp > 0.0
    mp_ = xp.where(has, mp, 0.0).astype(dtype)  # a zero payload is not merged (no 0/0 below)
    cp = xp.asarray([0.0, 0.0, FLANGE_D], dtype) + cp_flange.astype(dtype)
    mt = m7 + mp_
    ct = (m7 * c7 + mp_ * cp) / mt
    eye = xp.eye(3, dtype=dtype)

    def shifted(i_c, m, c):  # parallel-axis theorem, about ct
        r = c - ct
        return i_c + m * (xp.sum(r * r) * eye - r[:, None] * r[None, :])

    i_t = shifted(i7, m7, c7) + shifted(_inertia_matrix(ip6.astype(dtype), xp), mp_, cp)
    mass = xp.concatenate([mass[:6], xp.where(has, mt, m7)[None]])
    com = xp.concatenate([com[:6], xp.where(has, ct, c7)[None]])
    inertia = xp.concatenate([inertia[:6], xp.where(has, i_t, i7)[None]])
    return mass, com, inertia


@dataclasses.dataclass(frozen=True)
class PeopleGeometry:
    """Collision primitives of the people in the plant (m): spheres then capsules,
    each a mocap body moved to the true track at every plant step. A capsule's
    length is fixed (the body's segment length); its track sets the midpoint and
    the axis."""

    sphere_radius: tuple[float, ...] = ()
    capsule_radius: tuple[float, ...] = ()
    capsule_length: tuple[float, ...] = ()

    def __post_init__(self):
        if len(self.capsule_radius) != len(self.capsule_length):
            raise ErgJaxError("PeopleGeometry: capsule_radius and capsule_length differ in length")
        for name in ("sphere_radius", "capsule_radius", "capsule_length"):
            bad = [x for x in getattr(self, name) if not (x > 0.0 and np.isfinite(x))]
            if bad:
                raise ErgJaxError(f"PeopleGeometry.{name}: {bad[0]!r} is not a positive length (m)")


#: Contact classes: link capsules collide with people only (not with each other).
_ROBOT_CONTYPE, _PEOPLE_CONTYPE = 2, 1


def load_mjmodel(cfg: RobotConfig = RobotConfig(), timestep: float = 0.001, *,
                 link_radii=None, people: PeopleGeometry | None = None):
    """The MuJoCo model of the arm, completed from ``cfg``.

    The payload's inertia is merged into link 7 (it is welded to the flange)
    and a massless body ``payload`` shows it; armature and damping are set
    per joint. Gaz friction is not a MuJoCo passive force:
    the plant applies it through ``qfrc_applied``.

    With ``people``, the model holds their primitives as mocap bodies
    (``person_sphere{j}``, ``person_capsule{j}``) whose geoms collide with the
    link capsules p_i → p_{i+1} (radii ``link_radii``, 7 values, m; default
    the file's): frictionless (condim 1) contacts, so each contact's constraint
    force is its normal force. The base and the payload picture never collide.
    """
    import mujoco  # deferred: the JAX-only paths need no MuJoCo

    root = _panda_root(cfg, timestep, cfg.damping)
    if people is not None:
        _add_people(root, people, link_radii)
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


#: The sensors of :func:`prediction_mjmodel`, in the order of its ``sensordata``:
#: (name, width). Points p_1..p_7 are the link frames' origins (MuJoCo's ``xpos``), p_8 the
#: flange; the twist is the flange's, in the base frame; ``tau`` is each joint's actuator torque.
PREDICTION_SENSORS = (("points", 3 * N_POINTS), ("flange_linvel", 3), ("flange_angvel", 3), ("tau", N_JOINTS))


def prediction_mjmodel(cfg: RobotConfig, kp, kd, timestep: float):
    """The MuJoCo model of the ERG's prediction (:mod:`erg_jax.deploy.mujoco_prediction`):
    the controller's internal model of the arm under its own PD+g law.

    The same arm as :func:`load_mjmodel` and :func:`erg_jax.law.dynamics.arm_model`
    (payload merged, armature), without what the internal model leaves out: no joint
    damping, no friction, no contacts or constraints, no actuator limits (the prediction's
    torque is not saturated: its margin is what the torque term measures). Actuator i
    is a general actuator with ``ctrl`` = q_v,i: force K_P,i (q_v,i − q_i) − K_D,i q̇_i; every
    link carries ``gravcomp = 1`` with ``actuatorgravcomp``, so MuJoCo adds g(q) to that
    force (the actuator torque sensors read τ̂ = K_P e − K_D q̇ + g(q), eq. 9) and gravity
    and the compensation cancel in the dynamics, as g(q) does in the law's closed loop.
    Euler integration at ``timestep`` (the prediction's dt_pred): q̇ ← q̇ + dt q̈, q ← q + dt q̇,
    the law's symplectic Euler. Sensors: :data:`PREDICTION_SENSORS`.

    kp, kd: (7,) N·m/rad and N·m·s/rad, the law's gains (floats, fixed in the model).
    """
    import mujoco

    kp, kd = np.asarray(kp, np.float64), np.asarray(kd, np.float64)
    if kp.shape != (N_JOINTS,) or kd.shape != (N_JOINTS,):
        raise ErgJaxError(f"prediction_mjmodel: kp and kd must have shape ({N_JOINTS},), got {kp.shape}, {kd.shape}")
    root = _panda_root(cfg, timestep, np.zeros(N_JOINTS))
    ET.SubElement(root.find("option"), "flag", contact="disable", constraint="disable")
    for i in range(N_JOINTS):
        root.find(f".//joint[@name='joint{i + 1}']").set("actuatorgravcomp", "true")
        root.find(f".//body[@name='link{i + 1}']").set("gravcomp", "1")
    actuators = root.find("actuator")
    for a in list(actuators):
        actuators.remove(a)
    for i in range(N_JOINTS):
        ET.SubElement(actuators, "general", name=f"pd{i + 1}", joint=f"joint{i + 1}", ctrllimited="false",
                      forcelimited="false", gainprm=repr(float(kp[i])), biastype="affine",
                      biasprm=f"0 {-float(kp[i])!r} {-float(kd[i])!r}")
    sensors = ET.SubElement(root, "sensor")
    for i in range(N_JOINTS):
        ET.SubElement(sensors, "framepos", objtype="xbody", objname=f"link{i + 1}")
    ET.SubElement(sensors, "framepos", objtype="site", objname="flange")
    ET.SubElement(sensors, "framelinvel", objtype="site", objname="flange")
    ET.SubElement(sensors, "frameangvel", objtype="site", objname="flange")
    for i in range(N_JOINTS):
        ET.SubElement(sensors, "jointactuatorfrc", joint=f"joint{i + 1}")
    model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    assert model.nsensordata == sum(w for _, w in PREDICTION_SENSORS)
    return model


def _panda_root(cfg: RobotConfig, timestep: float, damping) -> ET.Element:
    """The MJCF tree of the arm from the asset, with ``cfg``'s armature, ``damping`` (7,)
    and payload (merged into link 7; a massless body ``payload`` shows it)."""
    root = ET.parse(ASSET_PATH).getroot()
    root.find("option").set("timestep", repr(float(timestep)))
    for i in range(N_JOINTS):
        joint = root.find(f".//joint[@name='joint{i + 1}']")
        joint.set("armature", repr(float(cfg.armature[i])))
        joint.set("damping", repr(float(damping[i])))
    if cfg.payload_mass > 0.0:
        # The payload is welded to link 7: MuJoCo would merge the two bodies'
        # inertia anyway, and a point-mass payload (zero inertia) is not a
        # valid MuJoCo body. So link 7 carries the merged inertial, and the
        # payload body is a massless picture of it.
        mass, com, inertia = merged_link_inertials(cfg)
        link7 = root.find(".//body[@name='link7']")
        i7 = inertia[6]
        six = (i7[0, 0], i7[1, 1], i7[2, 2], i7[0, 1], i7[0, 2], i7[1, 2])
        inertial = link7.find("inertial")
        inertial.set("pos", " ".join(repr(float(x)) for x in com[6]))
        inertial.set("mass", repr(float(mass[6])))
        inertial.set("fullinertia", " ".join(repr(float(x)) for x in six))
        body = ET.SubElement(link7, "body", name="payload", pos=f"0 0 {FLANGE_D!r}")
        ET.SubElement(
            body,
            "geom",
            name="payload_geom",
            type="box",
            size="0.04 0.04 0.03",
            pos=" ".join(repr(float(x)) for x in cfg.payload_com),
            mass="0",
            rgba="0.8 0.4 0.1 1",
        )
    return root


def _add_people(root, people: PeopleGeometry, link_radii) -> None:
    for i in range(N_JOINTS):
        geom = root.find(f".//geom[@name='link{i + 1}_geom']")
        if link_radii is not None:
            # a radius of 0 (a point constraint) still needs a geom: 0.1 mm
            r = max(float(link_radii[i]), 1e-4)
            size = geom.get("size").split()
            geom.set("size", " ".join([repr(r)] + size[1:]))
        geom.set("contype", str(_ROBOT_CONTYPE))
        geom.set("conaffinity", str(_PEOPLE_CONTYPE))
        geom.set("condim", "1")  # a contact takes the larger condim of its two geoms
    world = root.find("worldbody")
    common = dict(contype=str(_PEOPLE_CONTYPE), conaffinity=str(_ROBOT_CONTYPE), condim="1", group="2",
                  rgba="0.9 0.6 0.5 0.6", mass="0")
    # far away until the first step moves them.
    # Each primitive carries a touch sensor: the summed normal force of its body's contacts
    # (read from MJX's public sensordata). Its zone, a site 5 cm larger than the geom,
    # holds every contact point of the geom (the mid-points of the penetrations).
    sensors = root.find("sensor")
    if sensors is None:
        sensors = ET.SubElement(root, "sensor")
    zone = dict(group="5", rgba="0 0 0 0")
    for j, r in enumerate(people.sphere_radius):
        body = ET.SubElement(world, "body", name=f"person_sphere{j}", mocap="true", pos=f"0 0 {-10.0 - j}")
        ET.SubElement(body, "geom", name=f"person_sphere{j}_geom", type="sphere", size=repr(float(r)), **common)
        ET.SubElement(body, "site", name=f"person_sphere{j}_zone", type="sphere", size=repr(float(r) + 0.05), **zone)
        ET.SubElement(sensors, "touch", name=f"person_sphere{j}_touch", site=f"person_sphere{j}_zone")
    for j, (r, length) in enumerate(zip(people.capsule_radius, people.capsule_length)):
        body = ET.SubElement(world, "body", name=f"person_capsule{j}", mocap="true", pos=f"0 0 {-20.0 - j}")
        ET.SubElement(body, "geom", name=f"person_capsule{j}_geom", type="capsule",
                      size=f"{float(r)!r} {0.5 * float(length)!r}", **common)
        ET.SubElement(body, "site", name=f"person_capsule{j}_zone", type="capsule",
                      size=f"{float(r) + 0.05!r} {0.5 * float(length)!r}", **zone)
        ET.SubElement(sensors, "touch", name=f"person_capsule{j}_touch", site=f"person_capsule{j}_zone")
