"""Every config, sweep file and tuning problem the project ships loads and validates (nothing compiles)."""

import pathlib
import tomllib

import pytest

from erg_jax import config
from erg_jax.batch import sweep
from erg_jax.batch.search import tune
from paths import REPO as ROOT



@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_config_loads(path):
    assert config.load(path).name


@pytest.mark.parametrize("path", sorted((ROOT / "sweeps").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_sweep_or_problem_loads(path):
    raw = tomllib.loads(path.read_text())
    if "free" in raw:
        pb = tune.load(path)
        assert pb.free and (pb.validation is not None)
    else:
        sw = sweep.load(path)
        assert sw.count >= 1


def test_the_262k_sweep_is_the_sweep_benchmarks_workload():
    """sweeps/gpu-262k.toml (the evaluator's workload at scale, docs/speed.md) runs what
    ``erg-jax bench --workload sweep`` measures, at 4,096 settings × 64 people, float32 on the
    JAX plant."""
    from erg_jax.app.bench import workloads

    sw = sweep.load(ROOT / "sweeps" / "gpu-262k.toml")
    assert sw.count * sw.n_scenarios == 262_144
    assert list(sw.overrides) == workloads.SWEEP_OVERRIDES + ["plant.dtype='float32'", "plant.backend='jax'"]
