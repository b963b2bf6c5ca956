"""Export of a chosen setting: ``tuned.toml``, the file a single-instance controller loads.

Layout (schema ``erg_jax.tuned/1``)::

    schema = "erg_jax.tuned/1"
    robot_model = "franka_panda/craig-dh/gaz2019"   # the arm the law was tuned for
    [robot]        payload and rotor model the controller uses (the config's [robot])
    [pd]           kp (N·m/rad), kd (N·m·s/rad), per joint
    [erg]          every ERG parameter: which DSM / navigation terms exist, horizon,
                   periods, gains, margins, limits, link radii
    [units]        the unit of every value above
    [provenance]   where the setting came from: source config or tuning problem,
                   seeds, git commit, date, validation statistics (free-form)

``load(path)`` checks the schema version and the robot identity and passes
every value through the same validation as a scenario config (ranges, ζ > δ,
joint limits), so an error names the file, the field, its value and what is
allowed. ``load(path, overrides)`` changes values first, as ``--set`` changes a
config's (``erg.kappa_s=80``, ``pd.kp[0]=500``): what ``erg-jax export`` does to a
tuned file.
"""

from __future__ import annotations

import json
import math
import pathlib

from erg_jax import fields, files
from erg_jax.errors import ConfigError, ErgJaxError
from erg_jax.law import settings as settings_lib
from erg_jax.law.settings import ControllerSettings

__all__ = ["SCHEMA", "ROBOT_MODEL", "UNITS", "CONTROLLER", "export", "load", "loads", "is_tuned", "dumps",
           "provenance_of"]

SCHEMA = "erg_jax.tuned/1"
ROBOT_MODEL = "franka_panda/craig-dh/gaz2019"

#: The unit of every value a tuned file holds, from the rows of :mod:`erg_jax.law.settings`.
UNITS = {**settings_lib.PD.units(), **settings_lib.ERG.units(), **settings_lib.ROBOT.units()}
#: The controller's sections of a tuned file: what an override may change
CONTROLLER = fields.Section("", "a tuned file's controller", [
    fields.section(settings_lib.ROBOT), fields.section(settings_lib.PD), fields.section(settings_lib.ERG)])


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ErgJaxError(f"export: non-finite value {v!r} cannot be written")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise ErgJaxError(f"export: cannot write {type(v).__name__} {v!r}")


def _table(name: str, values: dict) -> list[str]:
    lines = [f"[{name}]"]
    for k, v in values.items():
        key = k if k.replace("_", "").isalnum() else json.dumps(k)
        lines.append(f"{key} = {_value(v)}")
    return lines + [""]


def dumps(cfg: ControllerSettings, provenance: dict | None = None) -> str:
    """The tuned.toml text of the controller ``cfg`` (a :class:`ControllerSettings`, or a
    validated config: its ``.controller``)."""
    cfg = getattr(cfg, "controller", cfg)
    prov = {k: (v if isinstance(v, (str, int, float, bool, list)) else json.dumps(v, default=str))
            for k, v in (provenance or {}).items()}
    erg = {k: (float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "n_pred" else v)
           for k, v in cfg.erg.items()}
    lines = [f"# erg_jax tuned controller setting: {cfg.name}", f"schema = {_value(SCHEMA)}",
             f"robot_model = {_value(ROBOT_MODEL)}", f"name = {_value(cfg.name)}", ""]
    lines += _table("robot", cfg.robot)
    lines += _table("pd", {k: [float(x) for x in v] for k, v in cfg.pd.items()})
    lines += _table("erg", erg)
    lines += _table("units", UNITS)
    lines += _table("provenance", prov)
    return "\n".join(lines)


def export(cfg: ControllerSettings, path, provenance: dict | None = None) -> pathlib.Path:
    """Write the controller ``cfg`` (as for :func:`dumps`) to ``path`` atomically, after
    checking that the text loads back."""
    text = dumps(cfg, provenance)
    loads(text, str(path))  # what is written must load
    return files.write_text(path, text)


def load(path, overrides=()) -> ControllerSettings:
    """The validated controller of a tuned file (every value through the rows of
    :mod:`erg_jax.law.settings`, as a scenario config's), with ``overrides`` (``--set``
    strings of its [robot], [pd] and [erg] keys) applied first."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ErgJaxError(f"{path}: no such tuned-controller file")
    return loads(path.read_text(), str(path), overrides)


def is_tuned(path) -> bool:
    """Whether ``path`` is a tuned file (its ``schema`` is a tuned file's), not a scenario config."""
    path = pathlib.Path(path)
    return path.is_file() and files.parse_toml(path.read_text(), str(path)).get("schema") == SCHEMA


def loads(text: str, source: str = "<tuned>", overrides=()) -> ControllerSettings:
    raw = files.parse_toml(text, source)
    for item in overrides:
        key, value = fields.parse_override(item, source)
        fields.set_value(CONTROLLER, raw, key, value, source)
    if raw.get("schema") != SCHEMA:
        raise ConfigError("schema", raw.get("schema"), f"must be {SCHEMA!r} (this erg_jax reads that version)", source)
    if raw.get("robot_model") != ROBOT_MODEL:
        raise ConfigError("robot_model", raw.get("robot_model"),
                          f"must be {ROBOT_MODEL!r}: this setting was tuned for another robot", source)
    for sec in ("robot", "pd", "erg"):
        if not isinstance(raw.get(sec), dict):
            raise ConfigError(sec, raw.get(sec), "must be a table", source)
    allowed = {"schema", "robot_model", "name", "robot", "pd", "erg", "units", "provenance"}
    for k in raw:
        if k not in allowed:
            raise ConfigError(k, raw[k], f"unknown key; allowed: {sorted(allowed)}", source)
    name = raw.get("name", pathlib.Path(source).stem)
    return settings_lib.validate(raw, source, name=name)


def provenance_of(path) -> dict:
    """The [provenance] table of a tuned file."""
    return files.parse_toml(pathlib.Path(path).read_text(), str(path)).get("provenance", {})
