"""The controller's knobs are defined once (law.settings) and every representation agrees with it."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.deploy import export
from erg_jax.errors import ConfigError
from erg_jax.fields import REQUIRED, Checker, Section, number, rows, vector
from erg_jax.law import params, robot, settings


def test_params_fields_are_the_rows_of_the_table():
    fields = {f.name for f in dataclasses.fields(params.Params)} - {"model", "certificate"}
    assert fields == set(settings.PARAM_FIELDS) | {"kp", "kd"}


def test_default_params_are_the_paper_values_of_the_table():
    p = settings.default_params(dtype=jnp.float64)
    erg, pd = settings.ERG.defaults(), settings.PD.defaults()
    for k in settings.PARAM_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(p, k)), np.asarray(erg[k], np.float64), err_msg=k)
    np.testing.assert_array_equal(np.asarray(p.kp), pd["kp"])
    # a few of the paper's numbers (Sec. 5.2-5.5, errata 17), typed here from the paper, not from the table
    assert (float(p.kappa_tau), float(p.kappa_q), float(p.e_term), float(p.update_dt)) == (9.0, 115.0, 12.0, 0.001)
    assert pd["kd"] == [8.0, 8.0, 8.0, 5.0, 2.0, 2.0, 1.0] and erg["zeta_s"] == 0.4 and erg["n_pred"] == 100
    np.testing.assert_array_equal(np.asarray(p.tau_max), robot.TAU_MAX)


def test_a_config_without_controller_sections_is_the_paper_controller():
    cfg = config.validate({"name": "bare"})
    paper = settings.defaults()
    assert (cfg.robot, cfg.pd, cfg.erg) == (paper.robot, paper.pd, paper.erg)
    true = dict(cfg.plant["robot"])
    # the true robot defaults to the modelled one, with the Panda's physical link capsules (docs/configuration.md)
    np.testing.assert_array_equal(true.pop("link_radii"), [0.135, 0.110, 0.110, 0.086, 0.086, 0.085, 0.112])
    assert true == cfg.robot
    assert cfg.erg["link_radii"] == [0.0] * 7  # while the paper's controller assumes points


def test_units_of_the_tuned_file_come_from_the_rows():
    assert export.UNITS["erg.kappa_s"] == settings.ERG["kappa_s"].unit == "rad/(s·m)"
    assert export.UNITS["pd.kp"] == "N·m/rad" and export.UNITS["robot.payload_mass"] == "kg"
    rows_with_units = {f"erg.{k}" for k, f in settings.ERG.fields.items() if f.unit}
    assert rows_with_units <= set(export.UNITS)
    # every number or vector knob has a unit
    missing = [k for k, f in settings.ERG.fields.items() if f.kind in ("number", "vector") and not f.unit]
    assert not missing, missing


def test_describe_lists_every_key_with_its_unit():
    text = config.describe()
    for key in ("erg.kappa_q = 115.0 [1/s]", "pd.kp = [120.0", "scenario.duration = 10.0 [s]",
                "plant.robot.payload_mass = 2.5 [kg]", "human.peak_speed = 0.3 [m/s]", "scenario.walls[].offset"):
        assert key in text, key


def test_the_machinery_names_key_value_and_what_is_allowed():
    row = Section("row", "", [number("t", REQUIRED, "s", "when", ge=0.0), vector("q", [0.0, 0.0], 2, "rad")])
    sec = Section("s", "", [number("x", 1.0, "m", gt=0.0), rows("items", row)])
    c = Checker("f.toml")
    assert sec.validate({}, c) == {"x": 1.0, "items": []}
    assert sec.validate({"items": [{"t": 1}]}, c)["items"] == [{"t": 1.0, "q": [0.0, 0.0]}]
    for raw, message in (
        ({"x": 0}, "f.toml: s.x = 0: must be > 0.0"),
        ({"y": 1}, "f.toml: s.y = 1: unknown key; allowed keys: ['items', 'x']"),
        ({"xx": 1}, "did you mean 'x'?"),
        ({"items": [{"q": [1, 2]}]}, "s.items[0] = {'q': [1, 2]}: needs 't' (s): when"),
        ({"items": [{"t": 1, "q": [1]}]}, "s.items[0].q = [1]: must have exactly 2 entries, got 1"),
        ({"items": {"t": 1}}, "s.items = {'t': 1}: must be a list of tables"),
    ):
        with pytest.raises(ConfigError) as err:
            sec.validate(raw, c)
        assert message in str(err.value), (raw, str(err.value))
