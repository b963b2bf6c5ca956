"""Sweepable knobs: the controller settings a sweep or a tuning problem may vary.

A knob is named as a key of a scenario config is on the command line
(``--set``, :func:`erg_jax.fields.parse_key`): ``erg.kappa_s`` (an ERG scalar) or
``pd.kp[3]`` (one joint's gain, indices from 0 as in the config's arrays and
its error messages). This module checks knob names and their ranges, maps the
unit cube onto ranges (linear or log), sets knobs in a raw config, reads them
from a validated one, and checks whole parameter sets with the base config's
own validation (ranges, ζ > δ, ...), so a sweep or a search never compiles an
illegal setting.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib

import numpy as np

from erg_jax.errors import ConfigError
from erg_jax.fields import Checker

__all__ = ["sweepable", "knob_field", "set_knob", "knob_value", "knob_overrides", "check_parameter", "check_range",
           "from_unit", "to_unit", "disallowed"]

_NOT_SWEPT = ("update_dt", "dt_pred")  # periods: they change the compiled discretisation, not a gain


def sweepable() -> tuple[str, ...]:
    """The knobs a sweep or a tuning problem may vary: ``erg.*`` keys whose value is
    one number and that are traced fields of Params, and each joint's PD gain,
    ``pd.kp[0]`` … ``pd.kd[6]``."""
    from erg_jax.law import params, settings

    fields = {f.name for f in dataclasses.fields(params.Params)}
    erg = [f"erg.{k}" for k, f in settings.ERG.fields.items()
           if f.kind == "number" and k in fields and k not in _NOT_SWEPT]
    pd = [f"pd.{g}[{j}]" for g in ("kp", "kd") for j in range(7)]
    return tuple(sorted(erg) + pd)


def knob_field(name: str) -> str:
    """The knob's key for :func:`erg_jax.batch.evaluate.stack_params`: ``erg.kappa_s`` → ``kappa_s``,
    ``pd.kp[3]`` → ``kp[3]``."""
    return name.split(".", 1)[1]


def set_knob(raw: dict, name: str, value: float) -> None:
    """Set knob ``name`` in a raw (unvalidated) config dict, in place (as ``--set name=value``
    does: :func:`erg_jax.config.schema.set_value`)."""
    from erg_jax.config import schema

    schema.set_value(raw, name, float(value))


def knob_value(cfg, name: str) -> float:
    """The knob's value in a validated config."""
    from erg_jax.fields import parse_key

    value = cfg.as_dict()
    for part in parse_key(name):
        value = value[part]
    return float(value)


def knob_overrides(cfg, values: dict) -> list[str]:
    """``--set`` overrides that give ``cfg`` the knob values ``values`` (name → number):
    ``name=value`` each (a joint's gain by its index, ``pd.kp[3]=…``)."""
    return [f"{name}={float(v)!r}" for name, v in values.items()]


def check_parameter(c: Checker, key: str, name: str) -> None:
    """``name`` must be a sweepable knob (the nearest one is suggested)."""
    allowed = sweepable()
    if name not in allowed:
        near = difflib.get_close_matches(name, allowed, n=1)
        c.fail(key, name, f"unknown parameter; {'did you mean %r? ' % near[0] if near else ''}sweepable: {list(allowed)}")


def check_range(c: Checker, key: str, spec, what: str) -> dict:
    """A ``{ min, max, scale = 'linear'|'log' }`` table: finite, non-empty, a log range
    needs min > 0. Returns it with ``scale`` filled in."""
    if not isinstance(spec, dict) or not set(spec) <= {"min", "max", "scale"} or "min" not in spec \
            or "max" not in spec:
        c.fail(key, spec, f"{what} need {{ min, max, scale = 'linear'|'log' }}")
    lo, hi, scale = spec["min"], spec["max"], spec.get("scale", "linear")
    for v in (lo, hi):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            c.fail(key, spec, f"min and max must be finite numbers, got {v!r}")
    if not lo < hi:
        c.fail(key, spec, f"empty range: min = {lo} must be < max = {hi}")
    if scale not in ("linear", "log"):
        c.fail(key, spec, "scale must be 'linear' or 'log'")
    if scale == "log" and lo <= 0:
        c.fail(key, spec, f"a log range needs min > 0, got {lo}")
    return {"min": float(lo), "max": float(hi), "scale": scale}


def from_unit(ranges: dict, u: np.ndarray) -> dict[str, np.ndarray]:
    """Unit-cube points ``u`` (n, d) → ``{name: (n,) values}`` over ``ranges`` (d checked
    ranges, in order): linear, or uniform in log for ``scale = 'log'``; u is clipped to [0, 1]."""
    out = {}
    for j, (name, spec) in enumerate(ranges.items()):
        lo, hi, x = float(spec["min"]), float(spec["max"]), np.clip(np.asarray(u, np.float64)[:, j], 0.0, 1.0)
        out[name] = np.exp(np.log(lo) + x * (np.log(hi) - np.log(lo))) if spec.get("scale") == "log" \
            else lo + x * (hi - lo)
    return out


def to_unit(ranges: dict, values: dict) -> np.ndarray:
    """The inverse of :func:`from_unit`: ``{name: (n,) values}`` → (n, d) unit-cube points."""
    cols = []
    for name, spec in ranges.items():
        lo, hi, v = float(spec["min"]), float(spec["max"]), np.asarray(values[name], np.float64)
        cols.append((np.log(v) - np.log(lo)) / (np.log(hi) - np.log(lo)) if spec.get("scale") == "log"
                    else (v - lo) / (hi - lo))
    return np.stack(cols, axis=-1)


def disallowed(raw_base: dict, values: dict, source: str | None = None) -> list[str | None]:
    """Per parameter set ``i`` of ``values`` ({name: (P,) values}): None if the base config
    (``raw_base``, overrides applied, unvalidated) with those knob values passes the
    config's own validation, else the message saying why not (e.g. ζ ≤ δ)."""
    from erg_jax import config

    n = len(next(iter(values.values())))
    out = []
    for i in range(n):
        r = copy.deepcopy(raw_base)
        for name, v in values.items():
            set_knob(r, name, v[i])
        try:
            config.validate(r, source)
            out.append(None)
        except ConfigError as e:
            out.append(str(e))
    return out


def tuned_overrides(path) -> list[str]:
    """``--set`` overrides that give a config the controller of the tuned file ``path``
    (``erg-jax export`` / ``tune``'s ``tuned.toml``): every value of its ``[robot]``, ``[pd]`` and
    ``[erg]``, checked by the tuned file's own loader first (a bad file is named)."""
    import json

    from erg_jax.deploy import export

    settings = export.load(path)
    return [f"{section}.{k}={json.dumps(v)}" for section in ("robot", "pd", "erg")
            for k, v in getattr(settings, section).items()]
