"""MuJoCo C references for the tests (independent of erg_jax's JAX code)."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from erg_jax.law import robot


def separate_payload_model(cfg: robot.RobotConfig) -> mujoco.MjModel:
    """The arm with the payload as its *own* MuJoCo body (not merged into link 7),
    so that MuJoCo, not erg_jax's parallel-axis code, combines the inertias."""
    root = ET.parse(robot.ASSET_PATH).getroot()
    for i in range(robot.N_JOINTS):
        j = root.find(f".//joint[@name='joint{i + 1}']")
        j.set("armature", repr(float(cfg.armature[i])))
        j.set("damping", repr(float(cfg.damping[i])))
    link7 = root.find(".//body[@name='link7']")
    body = ET.SubElement(link7, "body", name="payload", pos=f"0 0 {robot.FLANGE_D!r}")
    ET.SubElement(
        body,
        "inertial",
        pos=" ".join(repr(float(x)) for x in cfg.payload_com),
        mass=repr(float(cfg.payload_mass)),
        fullinertia=" ".join(repr(float(x)) for x in cfg.payload_inertia),
    )
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


def full_mass(m, d) -> np.ndarray:
    out = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, out)
    return out


def gravity(m, d_scratch, q) -> np.ndarray:
    """g(q) from MuJoCo: qfrc_bias at zero velocity."""
    d_scratch.qpos[:] = q
    d_scratch.qvel[:] = 0.0
    mujoco.mj_forward(m, d_scratch)
    return d_scratch.qfrc_bias.copy()


def gaz_friction_np(qd, scale):
    phi1, phi2, phi3 = robot.FRICTION_PHI
    sig = lambda x: 1.0 / (1.0 + np.exp(-x))  # noqa: E731
    return -scale * (phi1 * sig(phi2 * (qd + phi3)) - phi1 * sig(phi2 * phi3))


def pd_closed_loop(m, q0, q_v_schedule, kp, kd, n_steps, *, friction_scale=0.0, substeps=10):
    """PD+g at every mj_step with MuJoCo's own g(q); q_v from a schedule
    indexed by step // substeps. Returns qpos (n_steps + 1, 7)."""
    d = mujoco.MjData(m)
    scratch = mujoco.MjData(m)
    d.qpos[:] = q0
    qs = [d.qpos.copy()]
    for k in range(n_steps):
        q_v = q_v_schedule[k // substeps]
        g = gravity(m, scratch, d.qpos)
        d.ctrl[:] = kp * (q_v - d.qpos) - kd * d.qvel + g
        d.qfrc_applied[:] = gaz_friction_np(d.qvel, friction_scale)
        mujoco.mj_step(m, d)
        qs.append(d.qpos.copy())
    return np.array(qs)
