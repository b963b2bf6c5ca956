"""Tuning problems: the file format of ``erg-jax tune PROBLEM.toml`` and its validation.

The format (every key a row of :mod:`erg_jax.fields` tables; the header and the sampled-people
tables are :mod:`erg_jax.batch.sections`'), and what each part means, is in
:mod:`erg_jax.batch.search.tune`'s docstring. :func:`loads` checks every value, both ends of every
free range against the base config's own checks, and the ``[mismatch]`` table against the
people it is drawn for, before anything compiles.
"""

from __future__ import annotations

import dataclasses
import pathlib

from erg_jax.batch import knobs, ranking, sections
from erg_jax.batch.limits import FAIL_SAFE, STATIC
from erg_jax.errors import ErgJaxError
from erg_jax.fields import Checker, Field, Section, choice, flag, integer, number, section, table, text
from erg_jax.sim import mismatch as mismatch_lib

__all__ = ["Problem", "load", "loads", "raw_base", "STATIC_SETS", "TRAIN", "OBJECTIVE", "CONSTRAINTS", "SEARCH"]

#: constraints.static: which plant-measured limits a candidate must never exceed
STATIC_SETS = ("guarded", "fail_safe", "all")
_STATIC_ALLOWED = ("must be 'guarded' (limits the DSM guards), 'fail_safe' (the robot's reflex limits: torque, joint "
                   "range, joint speed, Cartesian speeds) or 'all'")
TRAIN = "train"  # validation = "train": validate on the training motions, labelled as such


def _metric_choices() -> list[str]:
    from erg_jax.sim import metrics

    return sorted(set(metrics.METRIC_UNITS) | {"time_to_target_mean"})


def _check_objective(o: dict, c: Checker, prefix: str) -> None:
    if o["metric"] is not None and o["maximize"] is not None:
        c.fail(prefix, {k: v for k, v in o.items() if v is not None},
               "a table with either metric = METRIC (minimised) or maximize = FREE_PARAMETER")
    if o["metric"] is not None and o["metric"] not in _metric_choices():
        c.fail(f"{prefix}.metric", o["metric"], f"must be one of {_metric_choices()}")


def _check_constraints(o: dict, c: Checker, prefix: str) -> None:
    if o["static"] not in STATIC_SETS:
        c.fail(f"{prefix}.static", o["static"], _STATIC_ALLOWED)


def _check_search(o: dict, c: Checker, prefix: str) -> None:
    if o["method"] not in ("cmaes", "sobol"):
        c.fail(f"{prefix}.method", o["method"], "must be 'cmaes' or 'sobol'")
    from erg_jax.batch.adversary import people

    if o["adversary_event"] not in people.EVENTS:
        c.fail(f"{prefix}.adversary_event", o["adversary_event"], f"must be one of {list(people.EVENTS)}")
    if o["adversary"] and not o["racing"]:
        c.fail(f"{prefix}.adversary", o["adversary"], "needs racing = true (the adversary's people are the race's "
               "hard scenarios)")
    if o["rounds"] > 1 and not o["adversary"]:
        c.fail(f"{prefix}.rounds", o["rounds"], "needs adversary > 0 (a round's harmful people are what the next "
               "round trains on)")
    if o["adversary"] and o["adversary"] < 4:
        c.fail(f"{prefix}.adversary", o["adversary"], "must be 0 (none) or at least 4 rollouts (one CMA-ES generation)")


def _check_estimate(o: dict, c: Checker, prefix: str) -> None:
    from erg_jax.batch.adversary import people

    if o["event"] not in people.EVENTS:
        c.fail(f"{prefix}.event", o["event"], f"must be one of {list(people.EVENTS)}")


OBJECTIVE = Section("objective", "what the search minimises (a mean over the training motions)", [
    text("metric", None, "the metric minimised (default tracking_error_integral)"),
    text("maximize", None, "a free parameter maximised instead (guideline 6)"),
], check=_check_objective)

CONSTRAINTS = Section("constraints", "what makes a candidate feasible (Deb's rules: feasible first)", [
    text("static", "guarded", "guarded: the limits the DSM guards; fail_safe: the robot's reflex limits; all"),
    number("max_robot_moving_rate", 0.0, "1", "largest allowed rate of contacts with the robot moving", ge=0.0, le=1.0),
    choice("robot_moving", "first_contact", tuple(ranking.ROBOT_MOVING),
           "what counts as a robot-moving contact: first_contact (the default: first_contact_robot_moving, the "
           "first onset only, which a real Panda's collision reflex ends, the same on both plants) or every_onset "
           "(contact_robot_moving: any onset, re-contacts after the person pushed the arm on the MJX plant "
           "included); docs/evidence.md"),
    number("max_energy_over_limit_rate", 0.0, "1", "largest allowed rate of contacts over the ISO/TS 15066 energy",
           ge=0.0, le=1.0),
    number("max_static_rate", 0.0, "1", "with racing: largest allowed rate of scenarios with a static violation",
           ge=0.0, le=1.0),
], check=_check_constraints)

SEARCH = Section("search", "how the free parameters are searched", [
    text("method", "cmaes", "cmaes (CMA-ES) or sobol (space-filling baseline)"),
    integer("population", 16, "candidates", "candidates per generation (CMA-ES: at least 4)", ge=4),
    integer("generations", 8, "", "generations", ge=1),
    number("max_seconds", 0.0, "s", "stop after the first generation that ends past this many seconds of this "
           "call's search (0: no limit); best.json says where it stopped, and the checkpoint stays so that --resume "
           "searches on", ge=0.0),
    integer("seed", 0, "", "seed of the search", ge=0),
    number("sigma0", 0.25, "unit-cube units", "CMA-ES: the initial step of each round's search", gt=0.0, le=1.0),
    table("start", None, "CMA-ES: the first round's mean, free knob → value inside its range (absent: the base "
          "config's values; a knob not named keeps its base value)"),
    integer("refine_steps", 0, "steps", "Adam steps on the gradient from the best feasible candidate", ge=0),
    number("refine_lr", 0.02, "unit-cube units", "Adam step size", gt=0.0, le=1.0),
    flag("racing", False, "race each generation over the training people (erg_jax.batch.search.racing): the constraints' "
         "rates bounded by their exact upper 95 % bounds, evidence added only to candidates still in contention"),
    integer("race_start", 8, "scenarios", "racing: the training scenarios of the first round (then doubled)", ge=2),
    integer("rounds", 1, "rounds", "racing: the round limit; a round is a search of `generations` on the "
            "training people and the harmful people found so far, then the adversary against its best, whose "
            "harmful people join the next round; the rounds end when the adversary finds none", ge=1),
    integer("adversary", 0, "rollouts", "racing: a people adversary's budget after each round against its best "
            "(erg_jax.batch.adversary.searchers.PEOPLE on the people x model-error cube); 0: none", ge=0),
    integer("adversary_keep", 0, "people", "racing: at most this many of a round's harmful people, the lowest "
            "scores first, join the hard scenarios (never to be harmed); 0: every one", ge=0),
    text("adversary_event", "robot_moving_first_contact", "racing: the harm the adversary searches for"),
], check=_check_search)

ESTIMATE = Section("estimate", "the chosen setting's harm rate estimated (erg-jax estimate's importance sampling)", [
    text("event", "robot_moving_first_contact", "the harm"),
    integer("n", 256, "rollouts", "points per stage", ge=20),
    integer("stages", 4, "stages", "adaptation stages at most", ge=0),
    integer("seed", 0, "", "seed of the estimate's points", ge=0),
], check=_check_estimate)


@dataclasses.dataclass(frozen=True)
class _PeopleOrTrain(Field):
    """``[validation]``: a sampled-people table, or the string ``"train"``; required."""

    def check(self, c: Checker, key: str, value):
        if value == TRAIN:
            return TRAIN
        if not isinstance(value, dict):
            c.fail(key, value, f"must be a table of sampled people {{count, seed, weights}} or {TRAIN!r}")
        return sections.PEOPLE.validate(value, c, prefix=key)


def _top() -> Section:
    return Section("", "a tuning problem", sections.HEADER + [
        table("free", None, "knob → { min, max, scale = 'linear'|'log' }: the searched parameters"),
        Field("objective", {}, "section", "", OBJECTIVE.doc, sub=OBJECTIVE),
        Field("constraints", {}, "section", "", CONSTRAINTS.doc, sub=CONSTRAINTS),
        sections.people("train", "the training motions (absent: the base config's own scenario)"),
        _PeopleOrTrain("validation", None, "table", "", "the validation motions, never seen by the search"),
        section(mismatch_lib.MISMATCH, "model error, one draw per motion (absent: the base config's plant and sensing)"),
        Field("search", {}, "section", "", SEARCH.doc, sub=SEARCH),
        Field("estimate", None, "section", "", ESTIMATE.doc + " (absent: not run)", sub=ESTIMATE),
        Field("run", {}, "section", "", sections.RUN.doc, sub=sections.RUN),
    ])


@dataclasses.dataclass(frozen=True)
class Problem:
    name: str
    source: str
    text: str
    base: pathlib.Path
    overrides: tuple
    free: dict
    objective: str
    static: str
    max_robot_moving_rate: float
    max_energy_rate: float
    train: dict | None
    validation: dict | str | None  # people, or "train" (validated on the training motions)
    method: str
    population: int
    generations: int
    seed: int
    refine_steps: int = 0
    refine_lr: float = 0.02
    maximize: str = ""  # a free parameter to maximise instead of a metric to minimise (guideline 6)
    mismatch: dict | None = None  # checked [mismatch] spec (mismatch.MISMATCH), or None
    chunk: int | None = None  # [run] chunk: rollouts per compiled call (None: as many as fit)
    max_static_rate: float = 0.0  # with racing: the largest allowed rate of scenarios with a static violation
    racing: bool = False  # [search] racing (erg_jax.batch.search.racing)
    race_start: int = 8
    adversary: int = 0  # [search] adversary: rollouts of a people adversary after each round (racing)
    adversary_keep: int = 0  # at most this many harmful people join per round (0: every one)
    adversary_event: str = "robot_moving_first_contact"
    max_seconds: float = 0.0  # [search] max_seconds: each call's search time limit (0: none)
    robot_moving: str = "first_contact"  # [constraints] robot_moving: which onsets the robot-moving rate counts
    rounds: int = 1  # [search] rounds: the round limit of search → adversary → harmful people added
    estimate: dict | None = None  # [estimate]: the chosen setting's harm rate by importance sampling, or None
    start: dict | None = None  # [search] start: the first round's CMA-ES mean (knob → value), or None (the base's)
    sigma0: float = 0.25  # [search] sigma0: CMA-ES's initial step (unit cube)

    @property
    def validation_people(self) -> dict | None:
        """The people the chosen setting is validated on."""
        return self.train if self.validation == TRAIN else self.validation

    def constraints(self, guarded: list[str]) -> ranking.Constraints:
        """The problem's constraints, ``guarded`` being the limits its base config's DSM guards."""
        static = {"all": list(STATIC), "fail_safe": list(FAIL_SAFE)}.get(self.static, guarded)
        return ranking.Constraints(tuple(static), self.max_robot_moving_rate, self.max_energy_rate,
                                   ranking.ROBOT_MOVING[self.robot_moving])

    def rates(self, guarded: list[str]):
        """The racing constraints: each harm's largest allowed rate (bounded by exact upper 95 % bounds)."""
        from erg_jax.batch.search import racing

        return racing.Rates(self.constraints(guarded).static, self.max_static_rate, self.max_robot_moving_rate,
                            self.max_energy_rate, ranking.ROBOT_MOVING[self.robot_moving])


def raw_base(base, overrides) -> dict:
    """The base config's raw table with the overrides applied (what the knobs' checks read)."""
    from erg_jax import config

    return config.raw(pathlib.Path(base).read_text(), list(overrides), str(base))


def loads(text_: str, source: str = "<problem>", overrides=()) -> Problem:
    """Validate a tuning problem's text (paths relative to ``source``); ``overrides``: ``--set``
    strings applied to the base config after the problem's own ``overrides``."""
    from erg_jax import config

    v, base, overrides = sections.read_header(text_, source, _top(), overrides)
    c = Checker(source)
    overrides = tuple(overrides)
    cfg = config.load(base, list(overrides))
    free = v["free"]
    if not free:
        c.fail("free", free, "must name at least one parameter with { min, max, scale }")
    checked = {}
    raw = raw_base(base, overrides)
    for name, spec in free.items():
        key = f"free.{name!r}"
        knobs.check_parameter(c, key, name)
        checked[name] = knobs.check_range(c, key, spec, "free parameters")
        for end in (checked[name]["min"], checked[name]["max"]):  # both ends allowed by the config's own checks
            why = knobs.disallowed(raw, {name: [end]}, str(base))[0]
            if why is not None:
                c.fail(key, spec, f"the end {end} is not allowed: {why}")
    obj = v["objective"]
    maximize = obj["maximize"] or ""
    if maximize and maximize not in checked:
        c.fail("objective.maximize", maximize, f"must be one of the free parameters {sorted(checked)}")
    metric = f"-{maximize}" if maximize else (obj["metric"] or "tracking_error_integral")
    if metric == "time_to_target_mean" and cfg.pose_reference is not None and cfg.pose_reference["kind"] == "plate":
        c.fail("objective.metric", metric, "a moving plate reference has no steps: use tracking_error_integral")
    if v["validation"] is None:
        c.fail("validation", None, "missing: give [validation] (count, seed, weights: people the search never sees) "
               f"or validation = {TRAIN!r} to validate on the training motions (said as such in the results)")
    people = {"train": v["train"]}
    if v["validation"] != TRAIN:
        people["validation"] = v["validation"]
    sections.check_mismatch(v["mismatch"], people, cfg, c)
    con, search = v["constraints"], v["search"]
    start = dict(search["start"] or {})
    for name, value in start.items():
        key = f"search.start.{name!r}"
        if name not in checked:
            c.fail(key, value, f"must name one of the free parameters {sorted(checked)}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not \
                checked[name]["min"] <= value <= checked[name]["max"]:
            c.fail(key, value, f"must be a number in its range [{checked[name]['min']}, {checked[name]['max']}]")
    if search["racing"] and v["train"] is None:
        c.fail("search.racing", True, "needs [train] people: racing adds training scenarios to the candidates still "
               "in contention")
    if search["racing"] and maximize:
        c.fail("search.racing", True, "not with objective.maximize: a knob's own value needs no scenarios to race on")
    if search["racing"] and search["race_start"] > v["train"]["count"]:
        c.fail("search.race_start", search["race_start"], f"must be at most train.count = {v['train']['count']}")
    if v["estimate"] is not None and v["train"] is None:
        c.fail("estimate", v["estimate"], "needs [train] people (the estimate is over people and model error)")
    return Problem(
        name=v["name"], source=source, text=text_, base=base, overrides=overrides, free=checked, objective=metric,
        static=con["static"], max_robot_moving_rate=con["max_robot_moving_rate"],
        max_energy_rate=con["max_energy_over_limit_rate"], train=v["train"], validation=v["validation"],
        method=search["method"], population=search["population"], generations=search["generations"],
        seed=search["seed"], refine_steps=search["refine_steps"], refine_lr=search["refine_lr"], maximize=maximize,
        mismatch=v["mismatch"], chunk=v["run"]["chunk"], max_static_rate=con["max_static_rate"],
        racing=search["racing"], race_start=search["race_start"], adversary=search["adversary"],
        adversary_keep=search["adversary_keep"], adversary_event=search["adversary_event"], estimate=v["estimate"],
        max_seconds=search["max_seconds"], robot_moving=con["robot_moving"], rounds=search["rounds"],
        start={k: float(x) for k, x in start.items()} or None, sigma0=search["sigma0"],
    )


def load(path, overrides=()) -> Problem:
    path = pathlib.Path(path)
    if not path.is_file():
        raise ErgJaxError(f"{path}: no such tuning problem")
    return loads(path.read_text(), str(path), overrides)
