"""What ``erg-jax guide``'s steps measure with: the scenarios of each role, and the knobs fixed so far.

A :class:`Context` holds the base config (and its overrides), the :class:`~erg_jax.batch.guide.budget.Budget`,
the model-error preset, the user's statements (``--prefer``, the stated sensing range, the
real-time fraction) and the knobs the finished steps fixed. It builds each role's
:class:`Scenario` once ("free": obstacle-free joint steps, "people", "fast" people,
"worlds": the falsifier's static worlds on the nominal robot, "validation",
"validation_free"; seeds :data:`TRAIN_SEED`, :data:`FAST_SEED`, :data:`WORLD_SEED`,
:data:`VALIDATION_SEED`) and evaluates candidates on a role's scenarios in one batched
:func:`erg_jax.batch.evaluate.evaluate` call per batch (with
:func:`erg_jax.batch.guide.measure.guide_metrics`). :func:`overrides_of` turns chosen values
back into a config's ``--set`` overrides.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from erg_jax.batch.guide.budget import Budget
from erg_jax.batch.guide.measure import guide_metrics
from erg_jax.errors import ErgJaxError, InputError
from erg_jax.output import printer

__all__ = ["Scenario", "Context", "obstacle_free", "config_key", "overrides_of", "SENSING_RANGE", "REALTIME_FRACTION",
           "TRAIN_SEED", "FAST_SEED", "WORLD_SEED", "VALIDATION_SEED", "STEP_TARGETS"]

#: m: the default stated sensing range (how far away obstacles are seen)
SENSING_RANGE = 0.6
#: the real-time budget of one ERG update, as a fraction of t_erg (the rest: sensing, IK, I/O),
#: held by the median update time (the tail, p99, is reported: on a shared CPU it measures the
#: other loads more than the law)
REALTIME_FRACTION = 0.5
#: the seeds of the measurement (training) and validation sets
TRAIN_SEED, FAST_SEED, WORLD_SEED, VALIDATION_SEED = 1, 2, 3, 1001
#: the obstacle-free steps (paper Exp 1's first two references)
STEP_TARGETS = ([0.72, 0.21, 0.05, -2.47, -0.07, 2.69, 0.75], [0.18, 0.24, -0.85, -1.64, 0.14, 1.81, 0.85])


@dataclasses.dataclass
class Scenario:
    """One measurement set: an experiment and its scenarios (tracks or worlds, keys, drawn model errors)."""

    ex: object
    tracks: object = None
    keys: object = None
    draws: dict | None = None
    worlds: dict | None = None
    label: str = ""


def _raw_config(path, overrides) -> dict:
    from erg_jax import config

    path = pathlib.Path(path)
    return config.raw(path.read_text(), list(overrides), str(path))


def obstacle_free(raw: dict, duration: float) -> dict:
    """The raw config as obstacle-free joint steps (:data:`STEP_TARGETS` at min(0.5 s, a
    tenth of the duration) and halfway through the rest): no person, no pose reference, no static obstacles; controller and plant kept."""
    import copy

    r = copy.deepcopy(raw)
    r.pop("human", None)
    r.pop("pose_reference", None)
    sc = r.setdefault("scenario", {})
    t1 = min(0.5, 0.1 * duration)
    sc.update(duration=float(duration), walls=[], spheres=[], capsules=[],
              references=[{"time": t1, "q": STEP_TARGETS[0]}, {"time": t1 + 0.5 * (duration - t1),
                                                                "q": STEP_TARGETS[1]}])
    return r


class Context:
    """What the steps measure with: the base config, the budget, the model error, and the
    knobs fixed so far (``fixed``: Params field → value, traced; ``horizon``: (n_pred,
    dt_pred) once step 2 has fixed it). Experiments are built once per role and n_pred
    (``n_pred`` is set on a built experiment's static structure: the same compiled law as a
    config with that n_pred, without rebuilding the plate reference's IK)."""

    def __init__(self, config_path, budget: Budget, *, overrides=(), mismatch: str = "realistic", people: int | None = None,
                 prefer: float = 0.5, sensing_range: float = SENSING_RANGE,
                 realtime_fraction: float = REALTIME_FRACTION, backend: str | None = None, quiet: bool = False):
        from erg_jax import config
        from erg_jax.fields import Checker
        from erg_jax.sim import mismatch as mismatch_lib

        self.path = pathlib.Path(config_path)
        self.overrides = tuple(overrides)
        self.cfg = config.load(self.path, list(self.overrides))  # named errors before anything compiles
        self.raw = _raw_config(self.path, self.overrides)
        self.budget = budget if people is None else dataclasses.replace(budget, people=people)
        self.prefer = prefer
        self.sensing_range = sensing_range
        self.realtime_fraction = realtime_fraction
        self.backend = backend
        self.say = printer(quiet)
        self.mismatch_name = mismatch
        self.mismatch = None if mismatch == "none" else mismatch_lib.MISMATCH.validate(
            {"preset": mismatch}, Checker("--mismatch"))
        if self.mismatch is not None:
            mismatch_lib.check_config(self.mismatch, self.cfg, Checker("--mismatch"))
        self.fixed: dict = {}
        self.horizon: tuple | None = None
        self._built: dict = {}
        self._scen: dict = {}
        self._people_ex: dict = {}
        self.roles: dict[str, str] = {}  # role → the role whose scenario it uses (tests map several to one)

    # -- the config's own values (the paper's, for configs/exp6.toml)
    def paper(self, field: str):
        if field in ("kp", "kd"):
            return [float(x) for x in self.cfg.pd[field]]
        return self.cfg.erg[field]

    @property
    def has_people(self) -> bool:
        return self.cfg.human is not None

    def guarded(self) -> list[str]:
        """The violation columns the config's DSM guards (:func:`erg_jax.batch.limits.guarded`)."""
        from erg_jax.batch.limits import guarded

        return guarded(self.cfg.erg["dsm"])

    def _base(self, kind: str):
        """The experiment of ``kind`` (obstacle-free / people / worlds) at the config's own n_pred."""
        from erg_jax import config

        if kind not in self._built:
            b = self.budget
            if kind == "people":
                if not self.has_people:
                    raise ErgJaxError(f"{self.path}: the guide's obstacle steps need a config with a [human] section")
                cfg = config.load(self.path, list(self.overrides) + [f"scenario.duration={b.duration!r}"])
            elif kind == "free":
                cfg = config.validate(obstacle_free(self.raw, b.duration), str(self.path))
            else:  # worlds: the falsifier's nominal robot on cleared worlds
                from erg_jax.batch.adversary import falsify

                r = obstacle_free(self.raw, b.duration)
                r["scenario"]["references"] = []
                cfg0 = config.validate(r, str(self.path))
                r = config.apply_overrides(r, falsify.nominal_overrides(cfg0), str(self.path))
                cfg = config.validate(r, str(self.path))
            self._built[kind] = config.build(cfg, backend=self.backend)
        return self._built[kind]

    def experiment(self, kind: str, n_pred: int | None = None):
        """The experiment of ``kind`` with the law's n_pred (static; dt_pred is a traced knob)."""
        ex = self._base(kind)
        n_pred = self._n_pred(n_pred)
        key = (kind, n_pred)
        if key not in self._built:
            st = dataclasses.replace(ex.shape.structure, n_pred=n_pred)
            self._built[key] = dataclasses.replace(ex, shape=dataclasses.replace(ex.shape, structure=st))
        return self._built[key]

    def _n_pred(self, n_pred) -> int:
        if n_pred is not None:
            return int(n_pred)
        return int(self.horizon[0] if self.horizon else self.cfg.erg["n_pred"])

    def scenario(self, role: str, n_pred: int | None = None) -> Scenario:
        """The scenarios of ``role``: "free" (obstacle-free steps, training draws), "people"
        (training people, one draw each), "fast" (fast people: reach and intrusion),
        "worlds" (falsifier worlds, nominal robot), "validation" (unseen people and
        draws), "validation_free" (obstacle-free steps, unseen draws)."""
        import jax
        import jax.numpy as jnp

        from erg_jax import config
        from erg_jax.sim import mismatch as mismatch_lib

        role = self.roles.get(role, role)
        n_pred = self._n_pred(n_pred)
        key = (role, n_pred)
        if key in self._scen:
            return self._scen[key]
        b = self.budget
        if role in ("free", "validation_free"):
            ex = self.experiment("free", n_pred)
            count, stream = (b.draws, TRAIN_SEED) if role == "free" else (b.validation_draws, VALIDATION_SEED)
            draws = None if self.mismatch is None else mismatch_lib.draw(self.mismatch, count, stream, ex.t_erg)
            keys = jax.vmap(jax.random.key)(jnp.arange(count)) if draws is not None else None
            sc = Scenario(ex, None, keys, draws, label=f"obstacle-free steps, {count if draws else 1} scenario(s)"
                          + ("" if draws is None else f" each with its draw of the {self.mismatch_name} model error"))
        elif role == "worlds":
            sc = self._worlds(n_pred)
        elif role in ("people", "fast", "validation"):
            weights = [0.5, 0.5, 0.0, 0.0] if role == "fast" else [0.5, 0.2, 0.15, 0.15]
            count, seed = {"people": (b.people, TRAIN_SEED), "fast": (b.fast_people, FAST_SEED),
                           "validation": (b.validation_people, VALIDATION_SEED)}[role]
            ex2, tracks, keys = config.sample_people(self.experiment("people", n_pred),
                                                     {"count": count, "seed": seed, "weights": weights})
            # every people set of one n_pred runs on one experiment object: one compiled function
            ex = self._people_ex.setdefault(n_pred, ex2)
            draws = None if self.mismatch is None else mismatch_lib.draw(self.mismatch, count, seed, ex.t_erg)
            sc = Scenario(ex, tracks, keys, draws, label=f"{count} {'fast ' if role == 'fast' else ''}sampled people "
                          f"(seed {seed})" + ("" if draws is None else f", each with its draw of the "
                                              f"{self.mismatch_name} model error"))
        else:
            raise InputError("role", role, "allowed: free, validation_free, worlds, people, fast, validation")
        self._scen[key] = sc
        return sc

    def use(self, role: str, scenario: Scenario, n_pred: int | None = None) -> None:
        """Measure ``role`` on the given scenarios (instead of those the budget samples):
        several roles given one Scenario share one compiled function (tests)."""
        self._scen[(role, self._n_pred(n_pred))] = scenario

    def _worlds(self, n_pred) -> Scenario:
        from erg_jax.batch import cube
        from erg_jax.batch.adversary import worlds as worlds_lib

        ex = self.experiment("worlds", n_pred)
        rng, _ = worlds_lib.load_ranges(None)
        layout = worlds_lib.check_config(ex.config, rng)
        gen = worlds_lib.generator(ex, rng, layout)
        u = cube.streams(WORLD_SEED, range(self.budget.worlds), layout.dim)
        w = gen(np.asarray(u))
        worlds = {k: w[k] for k in ("q0", "ref_q", "ref_start", "obstacles")}
        return Scenario(ex, None, None, None, worlds, label=f"{self.budget.worlds} falsifier worlds (nominal robot)")

    def params(self, ex, candidates: list[dict]):
        """A Params batch: the experiment's, with the knobs fixed so far, then each candidate's."""
        import jax
        import jax.numpy as jnp

        from erg_jax.batch import evaluate

        base = evaluate.set_params(ex.params, {k: np.asarray(v, np.float64) for k, v in self.fixed.items()
                                               if k not in ("n_pred",)})
        sets = [evaluate.set_params(base, {k: np.asarray(v, np.float64) for k, v in c.items() if k != "n_pred"})
                for c in candidates]
        return jax.tree.map(lambda *xs: jnp.stack(xs), *sets)

    def evaluate(self, role: str, candidates: list[dict], n_pred: int | None = None) -> dict:
        """Metrics [P, S] (with :func:`guide_metrics`) of the candidates on the role's scenarios:
        one batched evaluate call."""
        from erg_jax.batch import evaluate

        sc = self.scenario(role, n_pred)
        size = self.budget.batch or len(candidates)
        parts = []
        for start in range(0, len(candidates), size):
            part = candidates[start:start + size]
            padded = part + [part[-1]] * (size - len(part))  # one compiled shape: the batch's
            m = evaluate.evaluate(sc.ex, self.params(sc.ex, padded), sc.tracks, sc.keys, mismatch=sc.draws,
                                  worlds=sc.worlds, chunk=self.budget.chunk, extra=guide_metrics)
            parts.append({k: np.asarray(v)[:len(part)] for k, v in m.items()})
        return {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}

    def settings(self, values: dict | None = None):
        """The controller settings of the config with ``values`` (field → value; default the
        knobs fixed so far, with the horizon) as overrides."""
        from erg_jax import config

        return config.load(self.path, list(self.overrides) + overrides_of(values if values is not None
                                                                           else self.chosen()))

    def chosen(self) -> dict:
        out = dict(self.fixed)
        if self.horizon is not None:
            out["n_pred"], out["dt_pred"] = self.horizon
        return out


def config_key(field: str) -> str:
    return f"pd.{field}" if field in ("kp", "kd") else f"erg.{field}"


def overrides_of(values: dict) -> list[str]:
    """``--set`` overrides giving a config the values (Params field or n_pred → value)."""
    out = []
    for k, v in values.items():
        if k == "n_pred":
            out.append(f"erg.n_pred={int(v)}")
        elif isinstance(v, (list, tuple, np.ndarray)):
            out.append(f"{config_key(k)}={json.dumps([float(x) for x in v])}")
        else:
            out.append(f"{config_key(k)}={float(v)!r}")
    return out
