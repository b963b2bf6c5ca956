"""People and model error as points of one unit cube, and the harms judged there.

A scenario of a config with sampled people is a point u = (person, model error) of
[0, 1]^d: the person's 13 coordinates (:data:`erg_jax.sim.human.COORDINATES`, mapped by
:func:`erg_jax.sim.human.from_unit`) and one coordinate per model-error field that the
``[mismatch]`` spec draws from a range (:func:`erg_jax.sim.mismatch.from_unit`; a fixed
field keeps its value and takes no coordinate). Uniform points give the distribution the
sweeps and the tuner sample: a sampled set's own points (:meth:`Space.points`) reproduce
its motions (to 1e-12) and its draws (exactly). The people falsifier
(``erg-jax falsify --people``), the rare-event estimator (``erg-jax estimate``) and the
tuner's adversary all search or sample this one space.

Each harm has a continuous score, < 0 exactly where the harm happened (:data:`EVENTS`):

  robot_moving_contact  ``moving_contact_margin`` (m): a contact onset with the robot moving
                        towards the person faster than ``metrics.moving_threshold``
                        (``contact_robot_moving`` > 0; :func:`erg_jax.sim.rollout.moving_margins`)
  robot_moving_first_contact
                        ``first_contact_moving_margin`` (m): the same at the first onset only
                        (``first_contact_robot_moving`` > 0), which is decided before any contact
                        force acts and so is the same on both plants; later onsets depend on the
                        plant (docs/evidence.md, which plant a rate is measured on)
  energy                ``energy_margin`` (1): an onset's ISO/TS 15066 energy over its limit
  static                ``guarded_margin`` (1): any limit the DSM guards exceeded on the plant
                        (contact with a person included where spheres or capsules are guarded),
                        the smallest scaled plant margin of those classes

A non-finite rollout scores −inf: the worst, and a harm.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from erg_jax.errors import InputError
from erg_jax.memo import Memo

__all__ = ["Space", "space", "pool", "mismatch_spec", "EVENTS", "scores", "harmed", "MISMATCH_CHOICES"]

#: harm → the metric that scores it (< 0: the harm) and what the harm is
EVENTS = {
    "robot_moving_contact": ("moving_contact_margin", "a contact onset with the robot moving towards the person faster "
                                                      "than metrics.moving_threshold (contact_robot_moving > 0)"),
    "robot_moving_first_contact": ("first_contact_moving_margin", "the first contact onset with the robot moving "
                                   "towards the person faster than metrics.moving_threshold "
                                   "(first_contact_robot_moving > 0: the same on the JAX and MJX plants)"),
    "energy": ("energy_margin", "a contact onset whose ISO/TS 15066 energy is over its body region's limit "
                                "(contact_energy_ratio_max > 1)"),
    "static": ("guarded_margin", "a limit the config's DSM guards exceeded at a 1 kHz plant step (contact with a "
                                 "person included where spheres or capsules are guarded), or a non-finite rollout"),
}
#: what --mismatch may name
MISMATCH_CHOICES = ("realistic", "none")


def scores(m: dict, event: str, guarded: list[str]) -> np.ndarray:
    """(...,) the harm score of ``event`` of metrics ``m`` (arrays of any leading shape):
    < 0 exactly where the harm happened; −inf for a non-finite rollout."""
    from erg_jax.sim.rollout import VIOLATIONS

    if event == "static":
        idx = [VIOLATIONS.index(k) for k in guarded]
        s = np.min(np.asarray(m["plant_margins"], np.float64)[..., idx], axis=-1)
    else:
        s = np.asarray(m[EVENTS[event][0]], np.float64).copy()
    bad = np.asarray(m["nonfinite"], bool) | np.isnan(s)
    return np.where(bad, -np.inf, s)


def harmed(m: dict, event: str, guarded: list[str]) -> np.ndarray:
    """(...,) bool: the harm, from the counts themselves (not from the score): robot-moving
    onsets, onsets over the energy limit, guarded violations; a non-finite rollout too."""
    bad = np.asarray(m["nonfinite"], bool).copy()
    if event == "robot_moving_contact":
        return bad | (np.asarray(m["contact_robot_moving"]) > 0)
    if event == "robot_moving_first_contact":
        return bad | (np.asarray(m["first_contact_robot_moving"]) > 0)
    if event == "energy":
        return bad | (np.asarray(m["contact_energy_ratio_max"]) > 1.0)
    for k in guarded:
        bad |= np.asarray(m[k]) > 0
    return bad


@dataclasses.dataclass(frozen=True)
class Space:
    """People × model error of one config as a unit cube (the module docstring).

    base: the config's experiment; ex: the same with sampled people (what evaluate runs);
    hp: the people's HumanParams (the motion families' weights among them); mismatch: the
    checked ``[mismatch]`` spec or None; varying: the spec's fields with a range, in its order
    (each a coordinate after the person's)."""

    base: Any
    ex: Any
    hp: Any
    mismatch: dict | None
    varying: tuple[str, ...]
    weights: tuple[float, ...]

    @property
    def dim(self) -> int:
        from erg_jax.sim import human

        return human.DIM + len(self.varying)

    @property
    def coordinates(self) -> list[str]:
        """The name of each coordinate, in order."""
        from erg_jax.sim import human

        names = []
        for name, (_, count, _) in human.COORDINATES.items():
            names += [f"person.{name}"] if count == 1 else [f"person.{name}[{i}]" for i in range(count)]
        return names + [f"mismatch.{k}" for k in self.varying]

    def tracks(self, u: np.ndarray):
        """Obstacle tracks (S, T, ...) of the people of points ``u`` (S, dim)."""
        import jax.numpy as jnp

        from erg_jax import config
        from erg_jax.sim import human

        u = jnp.asarray(np.asarray(u, np.float64)[:, :human.DIM], self.ex.dtype)
        return config.people_at(self.base, u, self.hp)[1]

    def values(self, u: np.ndarray) -> dict[str, np.ndarray] | None:
        """The model error of points ``u`` (S, dim): field → (S,) values (fixed fields as
        themselves), or None without a spec."""
        from erg_jax.sim import human, mismatch as mismatch_lib

        if self.mismatch is None:
            return None
        u = np.asarray(u, np.float64)
        full = np.zeros((u.shape[0], len(mismatch_lib.drawn(self.mismatch))))
        names = mismatch_lib.drawn(self.mismatch)
        for j, k in enumerate(self.varying):
            full[:, names.index(k)] = u[:, human.DIM + j]
        return mismatch_lib.from_unit(self.mismatch, full, self.ex.t_erg)

    def points(self, count: int, seed: int) -> np.ndarray:
        """(count, dim) the points of the people a sweep or tuning problem samples with
        ``{count, seed}`` and these weights, with their model-error draws (stream: the seed):
        :meth:`tracks` and :meth:`values` of them are that set's."""
        import jax

        from erg_jax.sim import human, mismatch as mismatch_lib

        keys = jax.random.split(jax.random.key(seed), count)
        person = np.asarray(jax.jit(jax.vmap(lambda k: human.point(k, self.hp)))(keys), np.float64)
        if self.mismatch is None or not self.varying:
            return person
        drawn = mismatch_lib.unit(self.mismatch, count, seed)
        names = mismatch_lib.drawn(self.mismatch)
        return np.concatenate([person, drawn[:, [names.index(k) for k in self.varying]]], axis=1)

    def columns(self, u: np.ndarray) -> dict[str, np.ndarray]:
        """What a points' table records of them: each coordinate (``u.<name>``) and each drawn
        model error's value (``mismatch.<name>``)."""
        u = np.asarray(u, np.float64)
        out = {f"u.{name}": u[:, j] for j, name in enumerate(self.coordinates)}
        values = self.values(u)
        if values:
            out.update({f"mismatch.{k}": np.asarray(v) for k, v in values.items()})
        return out

    def evaluate(self, params, u: np.ndarray, idx=None, chunk: int | None = None, keys=None) -> dict:
        """Metrics [P, S] of the parameter sets ``params`` (a leading axis P) on the scenarios
        of points ``u`` (S, dim): one batched :func:`erg_jax.batch.evaluate.evaluate` call;
        ``idx`` (S,) the scenarios' global indices (their rollout keys: ``key(i)``), or the
        ``keys`` themselves (a sampled set's: ``split(key(seed), count)``)."""
        import jax
        import jax.numpy as jnp

        from erg_jax.batch import evaluate

        if keys is None:
            keys = jax.vmap(jax.random.key)(jnp.asarray(np.asarray(idx, np.int64)))
        return evaluate.evaluate(self.ex, params, self.tracks(u), keys, mismatch=self.values(u), chunk=chunk)


def pool(space: "Space", u: np.ndarray, keys):
    """A fixed pool of scenarios (points ``u`` (S, dim), their rollout ``keys``) of which any
    (parameter set, scenario) pairs are evaluated by one compiled function: a function
    ``(params, p_idx, s_idx, chunk)`` → metrics (n, ...) (:func:`erg_jax.batch.evaluate.evaluate_pairs`)."""
    from erg_jax.batch import evaluate

    tracks, values = space.tracks(u), space.values(u)

    def pairs(params, p_idx, s_idx, chunk=None):
        return evaluate.evaluate_pairs(space.ex, params, tracks, keys, p_idx, s_idx, mismatch=values, chunk=chunk)

    return pairs


def mismatch_spec(which: str | dict | None, seed: int = 0) -> dict | None:
    """A checked ``[mismatch]`` spec: the ``realistic`` preset (``REALISTIC``, draws from
    ``seed``), ``none`` (None), or a spec dict as a file gives it."""
    from erg_jax.fields import Checker
    from erg_jax.sim import mismatch as mismatch_lib

    if isinstance(which, dict):
        return which
    if which in (None, "none"):
        return None
    if which != "realistic":
        raise InputError("--mismatch", which, f"must be one of {list(MISMATCH_CHOICES)}")
    return mismatch_lib.MISMATCH.validate({"preset": "realistic", "seed": seed}, Checker("--mismatch realistic"))


def space(cfg, *, weights=None, mismatch: str | dict | None = "realistic", mismatch_seed: int = 0,
          backend: str | None = None) -> Space:
    """The people × model-error cube of the config ``cfg`` (its scripted ``[human]``, if any,
    is replaced by sampled people, as sweeps do): ``weights`` (4,) of the motion families
    (default 0.5, 0.2, 0.15, 0.15), ``mismatch`` a spec, ``"realistic"`` or ``"none"``. The
    experiments are the cached ones (:func:`erg_jax.config.experiment`): nothing compiles twice."""
    from erg_jax import config
    from erg_jax.batch import sections
    from erg_jax.fields import Checker
    from erg_jax.sim import mismatch as mismatch_lib

    spec = mismatch_spec(mismatch, mismatch_seed)
    if spec is not None:
        mismatch_lib.check_config(spec, cfg, Checker(cfg.source))
    w = [sections.DEFAULT_WEIGHTS[k] for k in sections.FAMILY_NAMES] if weights is None else [float(x) for x in weights]
    if len(w) != len(sections.FAMILY_NAMES) or min(w) < 0 or sum(w) <= 0:
        raise InputError("weights", w, f"must be {len(sections.FAMILY_NAMES)} weights >= 0 of {sections.FAMILY_NAMES}, "
                         "not all 0")
    base = config.experiment(cfg, backend)
    hp = config.people_params(base, w)
    ex = _with_people(base, hp)
    varying = () if spec is None else tuple(k for k in mismatch_lib.drawn(spec)
                                             if spec["ranges"][k][0] != spec["ranges"][k][1])
    return Space(base=base, ex=ex, hp=hp, mismatch=spec, varying=varying, weights=tuple(w))


_PEOPLE_EX = Memo(8)  # id(base), weights → the experiment with people


def _with_people(base, hp):
    """The base experiment with sampled people (its shape and body regions), made once per
    experiment and weights: the evaluator's compiled functions are per experiment object."""
    from erg_jax import config
    from erg_jax.sim import human

    key = (id(base), tuple(np.asarray(hp.weights, np.float64).tolist()))
    return _PEOPLE_EX.get(key, lambda: config.people_at(base, np.full((1, human.DIM), 0.5, np.dtype(base.dtype)),
                                                        hp)[0], base)
