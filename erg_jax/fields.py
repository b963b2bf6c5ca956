"""Declarative tables of settings: one row per key with its default, bounds, unit and doc.

Every file erg_jax reads (scenario configs, tuned controller files, sweep
files, tuning problems) is a TOML table of sections, and each section is a
:class:`Section` of :class:`Field` rows. The row is the single place a key is
defined: its default (the paper's value where there is one), what values are
allowed, its unit and one line of documentation. Validation walks the rows:
unknown keys (with the nearest known one suggested), wrong types, vector
lengths, bounds and choices all raise :class:`~erg_jax.errors.ConfigError`
naming the key, the value and what is allowed, before anything is compiled.
Checks that tie several keys together (ζ > δ, q_min < q_max, ...) are plain
code after the rows, in the module that owns the section.

    KNOBS = Section("erg", "the governor", [
        number("kappa_q", 115.0, "1/s", "DSM gain of the joint-range term", gt=0.0),
        vector("q_min", Q_MIN, 7, "rad", "lower joint limits"),
    ])
    erg = KNOBS.validate(raw.get("erg", {}), Checker("exp1.toml"))
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
from collections.abc import Callable, Sequence
from typing import Any

from erg_jax.errors import ConfigError

__all__ = ["Checker", "Field", "Section", "REQUIRED", "number", "integer", "vector", "flag", "choice", "names",
           "text", "strings", "table", "section", "rows"]


class _Required:
    def __repr__(self):
        return "REQUIRED"


#: The default of a key that must be given.
REQUIRED = _Required()


class Checker:
    """Raises :class:`ConfigError` for one source file; also checks single values."""

    def __init__(self, source: str | None = None):
        self.source = source

    def fail(self, key: str, value, allowed: str):
        raise ConfigError(key, value, allowed, self.source)

    def number(self, key, value, *, gt=None, ge=None, le=None, lt=None) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, value, "must be a number")
        v = float(value)
        if not math.isfinite(v):
            self.fail(key, value, "must be a finite number")
        if gt is not None and not v > gt:
            self.fail(key, value, f"must be > {gt}")
        if ge is not None and not v >= ge:
            self.fail(key, value, f"must be >= {ge}")
        if le is not None and not v <= le:
            self.fail(key, value, f"must be <= {le}")
        if lt is not None and not v < lt:
            self.fail(key, value, f"must be < {lt}")
        return v

    def integer(self, key, value, *, ge=None, le=None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, value, "must be an integer")
        if ge is not None and value < ge:
            self.fail(key, value, f"must be an integer >= {ge}")
        if le is not None and value > le:
            self.fail(key, value, f"must be an integer <= {le}")
        return int(value)

    def vector(self, key, value, n, **bounds) -> list[float]:
        if not isinstance(value, (list, tuple)):
            self.fail(key, value, f"must be a list of {n} numbers")
        if len(value) != n:
            self.fail(key, value, f"must have exactly {n} entries, got {len(value)}")
        return [self.number(f"{key}[{i}]", x, **bounds) for i, x in enumerate(value)]

    def boolean(self, key, value) -> bool:
        if not isinstance(value, bool):
            self.fail(key, value, "must be true or false")
        return value

    def string(self, key, value, choices: Sequence[str] | None = None, *, nonempty: bool = False) -> str:
        if choices is not None:
            if not isinstance(value, str) or value not in choices:
                self.fail(key, value, f"must be one of {list(choices)}")
        elif not isinstance(value, str) or (nonempty and not value):
            self.fail(key, value, "must be a non-empty string" if nonempty else "must be a string")
        return value

    def names(self, key, value, choices: Sequence[str], *, nonempty: str = "", item: str = "name") -> list[str]:
        """A list of distinct names from ``choices``, returned in the order of ``choices``;
        ``nonempty``: if set, the message for an empty list."""
        if not isinstance(value, list) or not all(isinstance(t, str) for t in value):
            self.fail(key, value, f"must be a list of names from {list(choices)}")
        for t in value:
            if t not in choices:
                self.fail(key, value, f"unknown {item} {t!r}; allowed: {list(choices)}")
        if len(set(value)) != len(value):
            self.fail(key, value, "names must not repeat")
        if nonempty and not value:
            self.fail(key, value, nonempty)
        return [t for t in choices if t in value]

    def keys(self, key: str, value, allowed) -> dict:
        """``value`` is a table whose keys are all in ``allowed`` (the nearest one is suggested)."""
        if not isinstance(value, dict):
            self.fail(key, value, "must be a table")
        allowed = [str(a) for a in allowed]
        for k in value:
            if k not in allowed:
                near = difflib.get_close_matches(str(k), allowed, n=1)
                hint = f"did you mean {near[0]!r}? " if near else ""
                self.fail(f"{key}.{k}" if key else k, value[k], f"unknown key; {hint}allowed keys: {sorted(allowed)}")
        return value

    def list_of_tables(self, key, value) -> list:
        if not isinstance(value, list) or not all(isinstance(x, dict) for x in value):
            self.fail(key, value, "must be a list of tables")
        return value


@dataclasses.dataclass(frozen=True)
class Field:
    """One key of a section: its default, what is allowed, its unit and what it does.

    kind: "number", "integer", "vector" (``size`` numbers), "flag", "choice" (one of
    ``choices``), "names" (distinct names from ``choices``), "text", "strings" (a list
    of strings), "table" (free-form, checked by the owner's code) or "section" (a
    nested :class:`Section`, ``default`` None = absent unless given).
    bounds: dict of gt/ge/le/lt (numbers, each element of a vector, integers' ge/le).
    """

    name: str
    default: Any
    kind: str
    unit: str = ""
    doc: str = ""
    bounds: dict = dataclasses.field(default_factory=dict)
    size: int | None = None
    choices: tuple = ()
    nonempty: bool | str = False  # text: must not be empty; names: the message for an empty list
    item: str = "name"  # names: what one name is called in messages
    sub: Section | None = None

    def check(self, c: Checker, key: str, value):
        k = self.kind
        if k == "number":
            return c.number(key, value, **self.bounds)
        if k == "integer":
            return c.integer(key, value, **self.bounds)
        if k == "vector":
            return c.vector(key, value, self.size, **self.bounds)
        if k == "flag":
            return c.boolean(key, value)
        if k == "choice":
            return c.string(key, value, self.choices)
        if k == "names":
            return c.names(key, value, self.choices, nonempty=self.nonempty or "", item=self.item)
        if k == "text":
            return c.string(key, value, nonempty=self.nonempty)
        if k == "strings":
            if not isinstance(value, list) or not all(isinstance(s, str) for s in value):
                c.fail(key, value, "must be a list of strings")
            return list(value)
        if k == "table":
            if not isinstance(value, dict):
                c.fail(key, value, "must be a table")
            return copy.deepcopy(value)
        if k == "section":
            return self.sub.validate(value, c, prefix=key)
        if k == "rows":
            if not isinstance(value, list):
                c.fail(key, value, "must be a list of tables")
            return [self.sub.validate(row, c, prefix=f"{key}[{i}]") for i, row in enumerate(value)]
        raise AssertionError(f"unknown field kind {k!r}")


def number(name, default, unit="", doc="", **bounds) -> Field:
    return Field(name, default, "number", unit, doc, bounds)


def integer(name, default, unit="", doc="", **bounds) -> Field:
    return Field(name, default, "integer", unit, doc, bounds)


def vector(name, default, size: int, unit="", doc="", **bounds) -> Field:
    """``size`` numbers; ``default`` a sequence, :data:`REQUIRED` or None (absent unless given)."""
    if default is not REQUIRED and default is not None:
        default = [float(x) for x in default]
    return Field(name, default, "vector", unit, doc, bounds, size=size)


def flag(name, default: bool, doc="") -> Field:
    return Field(name, default, "flag", "", doc)


def choice(name, default: str, choices: Sequence[str], doc="") -> Field:
    return Field(name, default, "choice", "", doc, choices=tuple(choices))


def names(name, default: Sequence[str], choices: Sequence[str], doc="", nonempty: str = "", item="name") -> Field:
    """Distinct names from ``choices``; ``nonempty``: the message if the list may not be empty."""
    return Field(name, list(default), "names", "names", doc, choices=tuple(choices), nonempty=nonempty, item=item)


def text(name, default: str = "", doc="", nonempty=False) -> Field:
    return Field(name, default, "text", "", doc, nonempty=nonempty)


def strings(name, default=(), doc="") -> Field:
    return Field(name, list(default), "strings", "", doc)


def table(name, default=None, doc="") -> Field:
    return Field(name, default, "table", "", doc)


def rows(name, sub: Section, doc="") -> Field:
    """A list of tables, each a ``sub`` section (``key[i].field`` in messages); default empty."""
    return Field(name, [], "rows", "", doc or sub.doc, sub=sub)


def section(sub: Section, doc="", required: bool = False) -> Field:
    """A nested section; absent means None unless ``required`` (then its defaults)."""
    return Field(sub.name, {} if required else None, "section", "", doc or sub.doc, sub=sub)


class Section:
    """A TOML table: an ordered set of :class:`Field` rows.

    ``check``: optional ``check(values, checker, prefix)`` run after the rows, for
    rules that tie several keys together; it may change ``values`` in place.
    """

    def __init__(self, name: str, doc: str, fields: Sequence[Field],
                 check: Callable[[dict, Checker, str], None] | None = None):
        self.name, self.doc, self.check = name, doc, check
        self.fields = {f.name: f for f in fields}
        if len(self.fields) != len(fields):
            raise AssertionError(f"section {name!r}: a key is defined twice")

    def __getitem__(self, key: str) -> Field:
        return self.fields[key]

    def defaults(self) -> dict:
        """Every key with its default (nested sections that default to absent are None;
        required keys are :data:`REQUIRED`)."""
        return {k: (f.sub.defaults() if f.kind == "section" and f.default is not None
                    else f.default if f.default is REQUIRED else copy.deepcopy(f.default))
                for k, f in self.fields.items()}

    def validate(self, raw, c: Checker, prefix: str | None = None, defaults: dict | None = None) -> dict:
        """The section filled with its defaults (or ``defaults``), every given value checked."""
        prefix = self.name if prefix is None else prefix
        raw = {} if raw is None else raw
        c.keys(prefix, raw, self.fields)
        base = self.defaults() if defaults is None else copy.deepcopy(defaults)
        out = {}
        for k, f in self.fields.items():
            key = f"{prefix}.{k}" if prefix else k
            if k in raw:
                out[k] = f.check(c, key, raw[k])
            elif f.default is REQUIRED:
                c.fail(prefix, raw, f"needs {k!r}" + (f" ({f.unit})" if f.unit else "") + (f": {f.doc}" if f.doc else ""))
            elif f.kind == "section" and base.get(k) is not None:
                out[k] = f.sub.validate({}, c, prefix=key, defaults=base[k])
            else:
                out[k] = base[k]
        if self.check is not None:
            self.check(out, c, prefix)
        return out

    def units(self, prefix: str | None = None) -> dict[str, str]:
        """``{"section.key": unit}`` of every row that has a unit (nested sections too)."""
        prefix = self.name if prefix is None else prefix
        out = {}
        for k, f in self.fields.items():
            key = f"{prefix}.{k}" if prefix else k
            if f.kind in ("section", "rows"):
                out.update(f.sub.units(key if f.kind == "section" else f"{key}[]"))
            elif f.unit:
                out[key] = f.unit
        return out

    def describe(self, prefix: str | None = None) -> list[str]:
        """One line per key: ``section.key = default  # unit: doc`` (for docs and ``--help``)."""
        prefix = self.name if prefix is None else prefix
        lines = []
        for k, f in self.fields.items():
            key = f"{prefix}.{k}" if prefix else k
            if f.kind in ("section", "rows"):
                lines += f.sub.describe(key if f.kind == "section" else f"{key}[]")
                continue
            unit = f" [{f.unit}]" if f.unit and f.unit != "names" else ""
            lines.append(f"{key} = {f.default!r}{unit}: {f.doc}".rstrip(": "))
        return lines
