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

A key is written as in messages and on the command line: dotted names, each optionally
followed by indices, ``erg.kappa_q``, ``pd.kp[0]``, ``scenario.references[1].time``
(:func:`parse_key`).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import re
from collections.abc import Callable, Sequence
from typing import Any

from erg_jax.errors import ConfigError

__all__ = ["Checker", "Field", "Section", "REQUIRED", "parse_key", "format_key", "parse_override", "set_value",
           "bounds_text", "number", "integer", "vector", "flag", "choice", "names",
           "text", "strings", "table", "section", "rows"]


_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_PART = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[[0-9]+\])*)")


def parse_key(key: str, source: str | None = None) -> list[str | int]:
    """The parts of a key: names and indices, ``"pd.kp[0]"`` → ``["pd", "kp", 0]``,
    ``"scenario.references[1].time"`` → ``["scenario", "references", 1, "time"]``. A
    malformed key raises :class:`ConfigError` naming it and the syntax allowed."""
    parts: list[str | int] = []
    for piece in str(key).strip().split("."):
        m = _PART.fullmatch(piece)
        if m is None:
            raise ConfigError("key", key, "must be dotted names, each optionally with an index from 0, e.g. "
                              "erg.kappa_q or pd.kp[0]", source)
        parts.append(m[1])
        parts += [int(i) for i in re.findall(r"\[([0-9]+)\]", m[2])]
    return parts


def format_key(parts) -> str:
    """The inverse of :func:`parse_key`: ``["pd", "kp", 0]`` → ``"pd.kp[0]"``."""
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def parse_override(item, source: str | None = None) -> tuple[str, Any]:
    """``"KEY=VALUE"`` (``--set``) → (key, value): the value in TOML syntax (``100``, ``[1, 2]``,
    ``true``, ``"a"``; a bare word is a string), the key as :func:`parse_key` reads it; a
    malformed item raises :class:`ConfigError` naming it and the syntax allowed."""
    import tomllib

    if not isinstance(item, str) or "=" not in item:
        raise ConfigError("--set", item, "must look like section.key=value (value in TOML syntax; an index sets one "
                          "element of a vector: pd.kp[0]=500)", source)
    key, text_ = item.split("=", 1)
    try:
        parse_key(key)
    except ConfigError:
        raise ConfigError("--set", item, "key must be dotted names, each optionally with an index from 0, e.g. "
                          "erg.kappa_q=100 or pd.kp[0]=500", source) from None
    try:
        value = tomllib.loads(f"v = {text_.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text_.strip()
    return key.strip(), value


def set_value(top: Section, raw: dict, key: str, value, source: str | None = None, start=None) -> None:
    """Set ``key`` to ``value`` in ``raw``, an unvalidated table of ``top``, in place. ``key``:
    dotted names, each optionally indexed (:func:`parse_key`): ``erg.kappa_q``, ``pd.kp[0]``
    (one element of a vector; a vector the table leaves out starts from its row's default, or
    from ``start(raw, path)`` where that is not None), ``scenario.references[1].time``. An
    unknown name (with the nearest known one), an index out of range or an index into a value
    that has none raises :class:`ConfigError` naming the key, the value and what is allowed;
    values themselves are checked when the table is validated."""
    parts = parse_key(key, source)
    c = Checker(source)
    node, sec, path = raw, top, []
    for i, p in enumerate(parts):
        last = i == len(parts) - 1
        indexed = not last and isinstance(parts[i + 1], int)
        if isinstance(p, str):
            if isinstance(node, list):
                c.fail(format_key(path), node, f"is a list: give an index, e.g. {format_key(path)}[0]")
            field = None
            if sec is not None:
                c.keys(format_key(path), {p: value} if p not in sec.fields else {}, sec.fields)  # unknown: named
                field = sec.fields[p]
            path.append(p)
            if last:
                node[p] = value
                return
            if indexed and field is not None and field.kind not in ("vector", "rows", "strings", "names"):
                c.fail(format_key(parts), value, f"{format_key(path)} is not a vector, so it has no index")
            if p not in node:
                first = None if start is None or not indexed else start(raw, path)
                if first is None and indexed and field is not None:
                    first = (list(field.default) if field.kind == "vector" and isinstance(field.default, list)
                             else [] if field.kind == "rows" else None)
                if first is None and indexed:
                    c.fail(format_key(path), None, "has no default to index: set the whole value, e.g. "
                           f"{format_key(path)}=[...]")
                node[p] = first if indexed else {}
            node = node[p]
            if indexed and not isinstance(node, list):
                c.fail(format_key(path), node, "is not a list, so it has no index")
            if not indexed and not isinstance(node, dict):
                c.fail(format_key(parts), value, f"{format_key(path)} is not a table, so it has no keys")
            sec = field.sub if field is not None and field.kind in ("section", "rows") else None
        else:
            if p >= len(node):
                c.fail(format_key(path + [p]), value, f"index out of range: {format_key(path)} has {len(node)} "
                       f"entries" + (f" (indices 0..{len(node) - 1})" if node else ""))
            path.append(p)
            if last:
                node[p] = value
                return
            node = node[p]
            if not indexed and not isinstance(node, dict):
                c.fail(format_key(path), node, "is not a table, so it has no keys")


def bounds_text(f: Field) -> str:
    """What values a row allows, in words: ``> 0``, ``>= 0, <= 1``, ``one of a, b``, ``7 numbers``."""
    sym = {"gt": ">", "ge": ">=", "le": "<=", "lt": "<"}
    b = ", ".join(f"{sym[k]} {v:g}" for k, v in f.bounds.items())
    if f.kind == "vector":
        return f"{f.size} numbers" + (f", each {b}" if b else "")
    if f.kind == "integer":
        return "an integer" + (f" {b}" if b else "")
    if f.kind == "number":
        return b or "a number"
    if f.kind == "choice":
        return "one of " + ", ".join(f.choices)
    if f.kind == "names":
        return "names from " + ", ".join(f.choices)
    if f.kind == "flag":
        return "true or false"
    if f.kind == "strings":
        return "a list of strings"
    if f.kind == "table":
        return "a table"
    return "a string" if f.kind == "text" else ""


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

    def rows(self, prefix: str | None = None) -> list[tuple[str, Field]]:
        """``(key, row)`` of every key, nested sections' too (a list of tables' rows as ``key[].field``)."""
        prefix = self.name if prefix is None else prefix
        out = []
        for k, f in self.fields.items():
            key = f"{prefix}.{k}" if prefix else k
            if f.kind in ("section", "rows"):
                out += f.sub.rows(key if f.kind == "section" else f"{key}[]")
            else:
                out.append((key, f))
        return out

    def describe(self, prefix: str | None = None) -> list[str]:
        """One line per key: ``section.key = default [unit] (allowed): doc`` (for docs,
        ``erg-jax describe`` and ``--help``)."""
        lines = []
        for key, f in self.rows(prefix):
            unit = f" [{f.unit}]" if f.unit and f.unit != "names" else ""
            allowed = bounds_text(f)
            lines.append(f"{key} = {f.default!r}{unit}" + (f" ({allowed})" if allowed else "")
                         + (f": {f.doc}" if f.doc else ""))
        return lines
