"""The controller's fast update (:class:`erg_jax.deploy.mujoco_prediction.MujocoUpdate`)
against the law's own update (``governor.update``, JAX prediction) on recorded states: the
same q_v to 1e-9 in float64, the step check's accept, half step and hold included."""

import jax
import numpy as np
import pytest

from erg_jax import config
from erg_jax.deploy.controller import Controller
from erg_jax.deploy.franka import MujocoArm
from erg_jax.law import governor
from erg_jax.law import settings as settings_lib
from paths import REPO as ROOT

Q0 = np.asarray([0.0, -0.7853981633974483, 0.0, -2.356194490192345, 0.0, 1.5707963267948966, 0.7853981633974483])
#: the person beside the start pose (as the controller benchmark's): a head sphere and two arm capsules (m)
OBSTACLES = {"spheres": [((0.55, 0.25, 0.80), 0.10)],
             "capsules": [((0.80, 0.20, 0.55), (0.60, 0.15, 0.40), 0.05), ((0.60, 0.15, 0.40), (0.45, 0.05, 0.50), 0.05)]}
#: rad: the joint targets, each held for a third of the recording (far enough to move every joint)
TARGETS = (Q0 + np.asarray([0.6, 0.4, -0.3, 0.5, 0.4, -0.5, 0.6]), Q0 + np.asarray([-0.4, 0.3, 0.3, 0.4, -0.4, 0.3, -0.5]),
           Q0)
N_STATES = 200  # 2 s of updates
#: the law's variants: both terminal sets, with and without the step check (config, overrides)
CASES = {"certified + step check (the preset)": ("exp6-certified.toml", []), "paper": ("exp6.toml", [])}


def _controller(case):
    name, overrides = CASES[case]
    return Controller(config.load(ROOT / "configs" / name, overrides).controller, prediction="mujoco")


@pytest.fixture(scope="module")
def recorded():
    """(the preset's controller, the (q, q̇, q_v, q_r) of every update of 2 s of it driving a
    MuJoCo arm toward :data:`TARGETS`), kept in memory."""
    cfg = config.load(ROOT / "configs" / "exp6-certified.toml")
    ctl = _controller("certified + step check (the preset)")
    arm = MujocoArm(settings_lib.robot_config(cfg.plant["robot"]), Q0, float(cfg.plant["dt"]))
    state = arm.state
    ctl.reset(state.q)
    rows = []
    for k in range(N_STATES):
        q_r = TARGETS[k * len(TARGETS) // N_STATES]
        rows.append((state.q.copy(), state.qd.copy(), ctl.q_v.copy(), q_r))
        ctl.update(state.q, state.qd, q_r, OBSTACLES)
        for _ in range(10):
            state = arm.drive_step(state, ctl.torque(state.q, state.qd))
    return ctl, rows


@pytest.mark.parametrize("case", CASES)
def test_fast_update_equals_the_law_update(recorded, case):
    """q_v⁺ of the fast update equals the law's on every recorded state (1e-9 rad); where the
    step check is on, its three outcomes (full step, half step, hold) all occur, and each
    fraction tried costs one prediction. Fails if the check tried the half step first or
    were skipped (both planted: q_v⁺ differ by half a step, or take a rejected step)."""
    preset, recorded = recorded
    ctl = preset if CASES[case] == CASES["certified + step check (the preset)"] else _controller(case)
    p, s = ctl.params, ctl.structure
    law = jax.jit(lambda q, qd, qv, qr, obs: (lambda u: (u.q_v, u.step))(governor.update(p, s, q, qd, qv, qr, obs)))
    obs = ctl.checked_obstacles(OBSTACLES)
    worst, taken, rollouts = 0.0, [], []
    for q, qd, q_v, q_r in recorded:
        want, fraction = law(q, qd, q_v, q_r, obs)
        ours, _ = ctl._mj_update(q, qd, q_v, q_r, obs)
        worst = max(worst, float(np.abs(ours - np.asarray(want)).max()))
        taken.append(float(fraction))
        rollouts.append(ctl._mj_update.rollouts)
    assert worst < 1e-9, f"{case}: max |q_v fast − q_v law| over {len(recorded)} states = {worst:.3g} rad"
    outcomes = {f: taken.count(f) for f in (1.0, 0.5, 0.0)}
    if not s.step_check:
        assert set(rollouts) == {1}, f"{case}: no step check, one prediction an update: {set(rollouts)}"
    else:
        assert all(outcomes.values()), f"{case}: every outcome of the step check must occur: {outcomes}"
        assert rollouts == [{1.0: 2, 0.5: 3, 0.0: 3}[f] for f in taken], f"{case}: one prediction per fraction tried"
