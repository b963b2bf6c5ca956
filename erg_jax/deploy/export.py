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
allowed.
"""

from __future__ import annotations

import json
import math
import pathlib

from erg_jax import config as config_lib
from erg_jax.errors import ConfigError, ErgJaxError

__all__ = ["SCHEMA", "ROBOT_MODEL", "UNITS", "export", "load", "dumps"]

SCHEMA = "erg_jax.tuned/1"
ROBOT_MODEL = "franka_panda/craig-dh/gaz2019"

UNITS = {
    "pd.kp": "N·m/rad", "pd.kd": "N·m·s/rad",
    "erg.dsm": "names", "erg.nf": "names", "erg.n_pred": "steps", "erg.obstacle_motion": "static|velocity",
    "erg.t_erg": "s", "erg.dt_pred": "s", "erg.update_dt": "s",
    "erg.eta": "1", "erg.eta_w": "m", "erg.eta_s": "m", "erg.eta_c": "m",
    "erg.zeta_q": "rad", "erg.delta_q": "rad", "erg.zeta_w": "m", "erg.delta_w": "m",
    "erg.zeta_s": "m", "erg.delta_s": "m", "erg.zeta_c": "m", "erg.delta_c": "m",
    "erg.kappa_tau": "rad/(s·N·m)", "erg.kappa_q": "1/s", "erg.kappa_qd": "1", "erg.kappa_x": "rad/m",
    "erg.kappa_w": "rad/(s·m)", "erg.kappa_s": "rad/(s·m)", "erg.kappa_c": "rad/(s·m)", "erg.kappa_e": "rad/(s·J)",
    "erg.e_term": "J", "erg.pinv_damping": "1", "erg.link_radii": "m", "erg.tau_max": "N·m",
    "erg.q_min": "rad", "erg.q_max": "rad", "erg.qd_max": "rad/s", "erg.v_max": "m/s", "erg.w_max": "rad/s",
    "robot.payload_mass": "kg", "robot.payload_com": "m (flange frame)",
    "robot.payload_inertia": "kg·m² (xx, yy, zz, xy, xz, yz about the CoM)", "robot.armature": "kg·m²",
    "robot.damping": "N·m·s/rad", "robot.friction_scale": "1",
}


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


def dumps(cfg: config_lib.Config, provenance: dict | None = None) -> str:
    """The tuned.toml text of the controller in ``cfg``."""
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


def export(cfg: config_lib.Config, path, provenance: dict | None = None) -> pathlib.Path:
    """Write ``cfg``'s controller to ``path`` (atomically) and check it loads back."""
    path = pathlib.Path(path)
    text = dumps(cfg, provenance)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    load(tmp)  # what is written must load
    tmp.replace(path)
    return path


def load(path) -> config_lib.Config:
    """A validated :class:`~erg_jax.config.Config` of the controller in a tuned file."""
    import tomllib

    path = pathlib.Path(path)
    if not path.is_file():
        raise ErgJaxError(f"{path}: no such tuned-controller file")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ErgJaxError(f"{path}: not valid TOML: {e}") from None
    src = str(path)
    if raw.get("schema") != SCHEMA:
        raise ConfigError("schema", raw.get("schema"), f"must be {SCHEMA!r} (this erg_jax reads that version)", src)
    if raw.get("robot_model") != ROBOT_MODEL:
        raise ConfigError("robot_model", raw.get("robot_model"),
                          f"must be {ROBOT_MODEL!r}: this setting was tuned for another robot", src)
    for sec in ("robot", "pd", "erg"):
        if not isinstance(raw.get(sec), dict):
            raise ConfigError(sec, raw.get(sec), "must be a table", src)
    allowed = {"schema", "robot_model", "name", "robot", "pd", "erg", "units", "provenance"}
    for k in raw:
        if k not in allowed:
            raise ConfigError(k, raw[k], f"unknown key; allowed: {sorted(allowed)}", src)
    cfg_raw = {"name": raw.get("name", path.stem), "robot": raw["robot"], "pd": raw["pd"], "erg": raw["erg"]}
    return config_lib.validate(cfg_raw, src)


def provenance_of(path) -> dict:
    """The [provenance] table of a tuned file."""
    import tomllib

    return tomllib.loads(pathlib.Path(path).read_text()).get("provenance", {})
