"""The sections that sweep files, tuning problems and falsifier runs share: the header
(name, description, base, overrides), sampled people, the ``[run]`` table, and the
cross-checks of a ``[mismatch]`` table with the people it is drawn for.

Every key is a row of a table (:mod:`erg_jax.fields`): default, bounds, unit, doc.
"""

from __future__ import annotations

import pathlib

from erg_jax import files
from erg_jax.fields import Checker, Field, Section, integer, number, section, strings, text
from erg_jax.sim import mismatch as mismatch_lib

__all__ = ["HEADER", "PEOPLE", "WEIGHTS", "RUN", "FAMILY_NAMES", "DEFAULT_WEIGHTS", "people", "positive",
           "read_header", "check_mismatch", "mismatch_draws"]

FAMILY_NAMES = ("reach", "intrusion", "lean", "idle")
DEFAULT_WEIGHTS = {"reach": 0.5, "intrusion": 0.2, "lean": 0.15, "idle": 0.15}


def positive(c: Checker, key: str, v) -> None:
    """Fail ``key`` unless ``v`` is a positive integer."""
    if v is None or isinstance(v, bool) or not isinstance(v, int) or v < 1:
        c.fail(key, v, "must be a positive integer")


#: name, description, base, overrides: the header of a sweep file and of a tuning problem
HEADER = [
    text("name", None, "names the results folder (results/sweeps/<name>, results/tune/<name>)"),
    text("description", "", "one line: the question the file asks"),
    text("base", None, "the base scenario config, relative to this file"),
    strings("overrides", [], "'section.key=value' overrides of the base config, as for --set"),
]

WEIGHTS = Section("weights", "relative weights of the motion families (absent: 0.5, 0.2, 0.15, 0.15)", [
    number(f, 0.0, "1", f"weight of {f} motions", ge=0.0) for f in FAMILY_NAMES])


def _check_people(p: dict, c: Checker, prefix: str) -> None:
    positive(c, f"{prefix}.count", p["count"])
    w = DEFAULT_WEIGHTS if p["weights"] is None else p["weights"]
    if sum(w.values()) <= 0:
        c.fail(f"{prefix}.weights", w, "at least one weight must be > 0")
    p["weights"] = [float(w[k]) for k in FAMILY_NAMES]  # (4,), erg_jax.sim.human's family order


#: sampled people: {count, seed, weights} → {count, seed, weights (4,)} (config.sample_people)
PEOPLE = Section("people", "people sampled from the motion families of erg_jax.sim.human", [
    integer("count", None, "people", "how many (one rollout each per parameter set)"),
    integer("seed", 0, "", "seed of the sampled motions", ge=0),
    section(WEIGHTS),
], check=_check_people)


def people(name: str, doc: str) -> Field:
    """A top-level sampled-people table called ``name`` (absent: None)."""
    return Field(name, None, "section", "", doc, sub=PEOPLE)


RUN = Section("run", "how the rollouts are cut", [
    integer("chunk", None, "rollouts", "rollouts per compiled call (lowered to fit the memory budget)"),
], check=lambda r, c, prefix: r["chunk"] is None or positive(c, f"{prefix}.chunk", r["chunk"]))


def read_header(text_: str, source: str, top: Section, overrides=(), edit=None) -> tuple[dict, pathlib.Path, list]:
    """Parse and validate a sweep or tuning-problem file against ``top``: (validated
    table, base config path, overrides: the file's, then ``overrides``, e.g. the command
    line's ``--set``); the base config must be valid with them. ``edit(raw)``: a change of the
    file's own table before it is validated (the command line's ``--people``)."""
    from erg_jax import config

    raw = files.parse_toml(text_, source)
    if edit is not None:
        edit(raw)
    c = Checker(source)
    v = top.validate(raw, c)
    for k in ("name", "base"):
        if not v[k]:
            c.fail(k, v[k], "must be a non-empty string")
    base = pathlib.Path(v["base"])
    if not base.is_absolute():
        base = pathlib.Path(source).parent / base
    if not base.is_file():
        c.fail("base", v["base"], f"must name an existing config file (looked for {base})")
    overrides = list(v["overrides"]) + list(overrides)
    config.load(base, overrides)
    return v, base, overrides


def check_mismatch(spec: dict | None, people: dict[str, dict | None], cfg, c: Checker) -> None:
    """Cross-check a ``[mismatch]`` spec before compiling: against the base config
    (:func:`erg_jax.sim.mismatch.check_config`), and its ``count`` against each
    sampled-people table it is drawn for (``people``: table name → spec or None):
    with people there is one draw per person, so a given count must equal theirs;
    without people the count is required."""
    if spec is None:
        return
    mismatch_lib.check_config(spec, cfg, c)
    for name, p in people.items():
        if p is None and spec["count"] is None:
            c.fail("mismatch.count", None, f"required without [{name}] (sampled people): how many draws of the base "
                   f"scenario; with people there is one draw per person")
        if p is not None and spec["count"] is not None and spec["count"] != p["count"]:
            c.fail("mismatch.count", spec["count"], f"must equal {name}.count = {p['count']} (one draw per person) "
                   f"or be left out")


def mismatch_draws(spec: dict | None, people: dict | None, t_erg: float) -> dict | None:
    """``{name: (S,) values}`` of a checked spec: one draw per person of ``people``
    (stream: their seed), else ``spec["count"]`` draws (stream 0); None without a spec."""
    if spec is None:
        return None
    if people is None:
        return mismatch_lib.draw(spec, spec["count"], 0, t_erg)
    return mismatch_lib.draw(spec, people["count"], people["seed"], t_erg)
