"""Every config, sweep file and tuning problem the project ships loads and validates (nothing compiles)."""

import pathlib
import tomllib

import pytest

from erg_jax import config
from erg_jax.batch import sweep, tune

ROOT = pathlib.Path(__file__).resolve().parent.parent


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
