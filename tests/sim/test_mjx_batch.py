"""The MJX plant through the batch pipeline: a 2 x 1 sweep run on ``plant.backend = "mjx"``
(``sweep.run`` → ``evaluate`` → vmapped rollouts → metrics.parquet) equals the JAX plant's
metrics from ``evaluate``.

The two plants integrate the same model with the same Euler step (tests/sim/test_plant.py:
q within 1e-9 rad over a 1.5 s rollout), so without contact every metric agrees to
float64 rounding amplified by the loop; 1e-8 in each metric's units is that with margin.
MJX compiles slowly on CPU: one shape, 0.3 s (30 updates)."""

import math
import pathlib

import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq

from erg_jax import config
from erg_jax.batch import evaluate, sweep
from paths import REPO as ROOT

OVERRIDES = ["scenario.duration=0.3", "scenario.references=[{time=0.05,q=[0.72,0.21,0.05,-2.47,-0.07,2.69,0.75]}]"]
KAPPA_TAU = [9.0, 30.0]
SWEEP = f"""
name = "mjx-2x1"
base = "{ROOT / 'configs' / 'exp1.toml'}"
overrides = {OVERRIDES!r}
[parameters]
method = "grid"
[parameters.ranges]
"erg.kappa_tau" = {{ values = {KAPPA_TAU!r} }}
[run]
chunk = 2
"""
TOL = 1e-8


def test_mjx_sweep_equals_the_jax_plants_evaluate(tmp_path):
    ex = config.build(config.load(ROOT / "configs" / "exp1.toml", OVERRIDES), backend="jax")
    params = evaluate.stack_params(ex.params, {"kappa_tau": jnp.asarray(KAPPA_TAU)})
    want = evaluate.evaluate(ex, params)  # [2, 1, ...]

    path = tmp_path / "mjx.toml"
    path.write_text(SWEEP)
    out = tmp_path / "out"
    sweep.run(sweep.load(path), out, quiet=True, backend="mjx")
    import json

    assert json.loads((out / "manifest.json").read_text())["backend"] == "mjx"
    got = pq.read_table(out / "metrics.parquet").to_pydict()
    assert got["param_set"] == [0, 1] and got["scenario"] == [0, 0]
    compared = 0
    for name, w in want.items():
        w = np.asarray(w, np.float64)[:, 0]
        if name not in got or w.ndim != 1:
            continue
        g = np.asarray([np.nan if v is None else v for v in got[name]], np.float64)
        if name == "contact_force_max":  # MJX's contact solver: 0 N without contact; the JAX plant has none (NaN)
            np.testing.assert_array_equal(g, 0.0, err_msg=name)
            assert np.isnan(w).all()
        else:
            np.testing.assert_allclose(g, w, atol=TOL, rtol=0, err_msg=name)
        compared += 1
    assert "time_to_target_mean" in got and "time_to_target_mean" in want, "the step's settling time is compared"
    assert compared >= 15, f"only {compared} metrics in common: {sorted(got)}"
    # the two parameter sets differ: the comparison is not of two copies of one rollout
    assert not math.isclose(got["min_dsm"][0], got["min_dsm"][1], rel_tol=1e-6)
