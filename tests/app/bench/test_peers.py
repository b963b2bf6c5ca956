"""``bench --workload peers`` (the dynamics beside other JAX codes, docs/speed.md): each
implementation's q̈ against MuJoCo C (a loop of ``mj_forward``) on the same states, float64;
the written file; an absent peer."""

import json
import sys

import jax
import numpy as np
import pytest

from erg_jax.app.bench import peers
from erg_jax.errors import InputError


def test_implementations_equal_mujoco_c():
    jax.config.update("jax_enable_x64", True)
    q, qd, tau = peers.inputs(3, "float64", seed=5)
    ref = peers.mujoco_qacc(q, qd, tau)
    # the reference itself has only the rigid body in it: M q̈ + C q̇ + g = τ with MuJoCo's own M and bias
    import mujoco

    model = peers._mjmodel(peers._robot_config())
    data = mujoco.MjData(model)
    for i in range(3):
        data.qpos[:], data.qvel[:] = q[i], qd[i]
        mujoco.mj_forward(model, data)
        m_qacc = np.zeros(model.nv)
        mujoco.mj_mulM(model, data, m_qacc, ref[i])
        np.testing.assert_allclose(m_qacc + data.qfrc_bias, tau[i], rtol=0, atol=1e-9)
    assert np.max(np.abs(ref)) > 1.0
    # the element-wise form's terms are tested against the array form in tests/law/predict/test_forms.py (and every
    # bench run records its agreement with MuJoCo C): left out here for the suite's compile time
    impls = peers.implementations("float64", ("erg_jax", "erg_jax_constant", "mjx"))
    for name, (fn, model, _) in impls.items():
        got = np.asarray(fn(model, q, qd, tau))  # vmapped, against the reference's loop of single calls
        assert got.shape == (3, 7)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref)), err_msg=name)


def test_main_writes_rows_and_names_an_absent_peer(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "frax", None)  # import frax → ImportError, as where it is not installed
    monkeypatch.setitem(sys.modules, "frax.robots.franka_panda", None)
    result = peers.main(tmp_path, batches=[3], repeats=2, names=("erg_jax", "frax"), check=3)
    (path,) = tmp_path.glob("*-peers.json")
    saved = json.loads(path.read_text())
    assert saved["rows"] == result["rows"]
    assert "frax not importable" in saved["implementations"]["frax"]["unavailable"]
    (row,) = saved["rows"]
    assert row["implementation"] == "erg_jax" and row["batch"] == 3 and row["time_ratio_to_erg_jax"] == 1.0
    assert row["evaluations_per_s"] == pytest.approx(3 / row["median_s"])
    agree = saved["agreement"]["erg_jax"]
    assert agree["states"] == 3 and agree["max_abs_diff_qacc"] < 1e-9 * agree["max_abs_qacc"]


def test_unknown_implementation_is_named():
    with pytest.raises(InputError, match="implementation = 'bogus': must be among"):
        peers.implementations("float64", ("bogus",))
