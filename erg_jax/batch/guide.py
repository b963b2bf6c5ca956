"""The paper's eight tuning guidelines (Sec. 5.2) as one measured procedure: ``erg-jax guide``.

    erg-jax guide CONFIG [--people N] [--mismatch realistic|none] [--budget small|full]
                  [--prefer fast|balanced|soft|W] [--sensing-range R] [--out DIR] [--force]

Eight steps, in the paper's order; each is a measurement that fixes its knobs before the
next one starts (a :class:`Step`: name, knobs, candidates by budget, ``measure`` → a table
of one row per candidate, ``choose`` → the chosen candidate and the reason):

1. ``pd`` (guideline 1): K_P, K_D. Regulation without the ERG or any constraint: the PD+g
   loop alone on a step of ``pd_step`` rad of one joint at a time, on the config's plant;
   per candidate the worst joint's 5 % settling time and overshoot, and the stiffness a
   person meets at the flange (largest eigenvalue of (J_v K_P⁻¹ J_vᵀ)⁻¹ at q0, N/m).
   Candidates: the config's gains times s (K_D times √s, the same damping ratio), times a
   damping factor in ``full``. Feasible: every joint settles within the window with an
   overshoot ≤ :data:`MAX_OVERSHOOT`. Choice: among the feasible candidates on the front
   (settling time against stiffness), the smallest w·T̂ + (1 − w)·k̂, T̂ and k̂ scaled to
   [0, 1] over the front; ``--prefer`` gives w: fast = 1, soft = 0, balanced = 0.5 (the
   default), or a number in [0, 1].
2. ``horizon`` (guideline 2): n_pred × dt_pred, structural (compiled once per value).
   Per candidate: the falsifier's static worlds (:mod:`erg_jax.batch.falsify`, random
   method, nominal robot: a violation of a guarded limit there is the law's), sampled fast
   people (reach and intrusion only) with model error (contact rates, distance) and the
   single-instance controller's measured update time on this machine
   (:class:`erg_jax.deploy.controller.Controller`; median, p99 and max). Feasible: no
   falsifier violation and a median ≤ ``realtime_fraction`` × t_erg (:data:`REALTIME_FRACTION`). Choice: the shortest horizon whose
   robot-moving and any-contact counts with the fast people equal the best feasible ones
   (a longer one buys nothing measured here and costs compute).
3. ``eta`` (guideline 3): η. Obstacle-free joint steps with model error; q_v's chattering
   near q_r (within :data:`NEAR_REFERENCE` rad): the high-frequency share of q̇_v,
   ‖Δq̇_v‖_rms / (2 ‖q̇_v‖_rms + ε) (1 = an oscillation at the 50 Hz Nyquist rate, ~0 = a
   smooth motion), and q_v's convergence time to within :data:`CONVERGED` rad of q_r.
   Choice: the smallest η with no chattering (share ≤ :data:`CHATTER_MAX` on every
   scenario) and a finite convergence time.
4. ``eta_obstacles`` (guideline 4): η_w = η_s = η_c, the same measurement near obstacles
   (robot–person distance below :data:`NEAR_OBSTACLE` m) on the training people. Choice:
   the smallest value with no chattering.
5. ``kappa`` (guideline 5): every DSM gain times one factor c (their ratios are kept:
   "the DSMs of the active constraints have the same order of magnitude"), on the
   training people with model error. Feasible (as ``erg-jax tune``'s constraints,
   Deb's rules): no guarded plant violation, no non-finite rollout, no contact with the
   robot moving, none over the ISO/TS 15066 energy. Choice: the smallest feasible c whose
   mean tracking error is within :data:`NO_FURTHER_GAIN` of the best feasible one
   ("until no further performance increase is obtained").
6. ``e_term`` (guideline 6): obstacle-free steps with the sampled model error. Choice: the
   largest E_term such that it and every smaller candidate reach no fail-safe limit
   (torque, joint range and speed, Cartesian speeds) on any draw.
7. ``zeta`` (guideline 7): ζ_s = ζ_c on the training people; a candidate beyond the stated
   sensing range (``--sensing-range``, default :data:`SENSING_RANGE` m) is refused, not
   simulated. Choice: the feasible one with the smallest mean tracking error.
8. ``delta`` (guideline 8): δ_s = δ_c (below the chosen ζ) on the training people with
   model error. Choice: the smallest feasible δ.

Every step but ``horizon`` is one batched :func:`erg_jax.batch.evaluate.evaluate` call
(horizon: one per candidate and measurement, as each is its own compiled shape); all the
people measurements of one horizon share one compiled function (same experiment, same
drawn fields, same chunk, same :func:`guide_metrics`).

Validation: the guide's setting, the config's own (the paper's, for configs/exp6.toml)
and the guide's setting with each step's knobs put back to the config's value, on people
and model-error draws the procedure never saw (seeds :data:`VALIDATION_SEED`), and the
obstacle-free steps with unseen draws; rates with exact Clopper–Pearson intervals, means
with Student-t intervals, each knob's effect as the paired difference over the same people.

Outputs, in DIR: ``state.json`` (after every step: each finished step's table, choice
and reason, and the step in progress; an interrupted guide resumes at the step it was in),
``figures/<step>.png``, ``guide.html`` (one self-contained page: the summary, every step's
figure, table, choice and reason, the validation, provenance), ``tuned.toml`` (the
chosen controller, :mod:`erg_jax.deploy.export`, loadable by ``erg-jax drive --tuned``),
``validation.json``, ``manifest.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import time
import tomllib
from collections.abc import Callable

import numpy as np

from erg_jax import files
from erg_jax.errors import ErgJaxError, InputError

__all__ = ["Budget", "BUDGETS", "Step", "STEPS", "Context", "run", "add_guide_parser", "cmd_guide", "guide_metrics",
           "pd_responses", "flange_stiffness", "PREFER", "MAX_OVERSHOOT", "CHATTER_MAX", "NO_FURTHER_GAIN"]

#: largest overshoot of a joint's step response a PD candidate may have (fraction of the step): the paper
#: calls its own gains "moderately aggressive (e.g. including some overshoots)"
MAX_OVERSHOOT = 0.5
#: settling band of the step responses (fraction of the step)
SETTLING_BAND = 0.05
#: rad: "near q_r" (‖q_r − q_v‖ below this) for the attraction field's chattering
NEAR_REFERENCE = 0.1
#: m: "near an obstacle" (robot–person surface distance below this) for the repulsion field's chattering
NEAR_OBSTACLE = 0.3
#: rad: q_v has converged to q_r when within this
CONVERGED = 1e-3
#: largest high-frequency share of q̇_v that is not chattering: a monotone geometric approach
#: q̇_v,k+1 = r q̇_v,k (0 ≤ r ≤ 1) has share (1 − r)/2 ≤ 0.5; above 0.5 q̇_v reverses between
#: updates more than it decays (a pure period-2 oscillation has share 1)
CHATTER_MAX = 0.5
#: rad/s: ε of the high-frequency share (a q_v at rest is not chattering)
CHATTER_EPS = 1e-3
#: guideline 5's "no further performance increase": within this fraction of the best
NO_FURTHER_GAIN = 0.01
#: m: the default stated sensing range (how far away obstacles are seen)
SENSING_RANGE = 0.6
#: the real-time budget of one ERG update, as a fraction of t_erg (the rest: sensing, IK, I/O),
#: held by the median update time (the tail, p99, is reported: on a shared CPU it measures the
#: other loads more than the law)
REALTIME_FRACTION = 0.5
#: --prefer names → the weight w of settling time against stiffness (step 1)
PREFER = {"fast": 1.0, "balanced": 0.5, "soft": 0.0}
#: the seeds of the measurement (training) and validation sets
TRAIN_SEED, FAST_SEED, WORLD_SEED, VALIDATION_SEED = 1, 2, 3, 1001
#: the obstacle-free steps (paper Exp 1's first two references)
STEP_TARGETS = ([0.72, 0.21, 0.05, -2.47, -0.07, 2.69, 0.75], [0.18, 0.24, -0.85, -1.64, 0.14, 1.81, 0.85])
STATE_VERSION = 1
KAPPAS = ("kappa_tau", "kappa_q", "kappa_qd", "kappa_x", "kappa_w", "kappa_s", "kappa_c", "kappa_e")


@dataclasses.dataclass(frozen=True)
class Budget:
    """How much each step measures. Durations s; counts of rollouts."""

    name: str
    duration: float = 3.0  # people and obstacle-free rollouts
    people: int = 8  # training people (one model-error draw each)
    fast_people: int = 8
    worlds: int = 16  # falsifier worlds per horizon (0: not measured)
    draws: int = 4  # model-error draws of the obstacle-free steps
    validation_people: int = 16
    validation_draws: int = 8
    chunk: int = 16
    batch: int | None = None  # candidates per evaluate call, the last call padded (None: a step's all at once);
    #                           a fixed batch makes every call of a role one compiled shape (P is part of it)
    latency_repeats: int = 200  # 0: not measured (no real-time constraint applied)
    pd_step: float = 0.2
    pd_duration: float = 3.0
    pd_scales: tuple = (0.5, 0.7, 1.0, 1.4, 2.0)
    pd_damping: tuple = (1.0, 1.5)
    horizons: tuple = ((50, 0.002), (100, 0.002), (150, 0.002))
    etas: tuple = (0.005, 0.02, 0.05, 0.1)
    eta_obstacles: tuple = (1e-4, 1e-3, 1e-2)
    kappa_scales: tuple = (0.5, 1.0, 2.0)
    e_terms: tuple = (3.0, 6.0, 12.0, 24.0, 48.0)
    zetas: tuple = (0.25, 0.40, 0.55)
    deltas: tuple = (0.005, 0.01, 0.02)


BUDGETS = {
    "small": Budget("small"),
    "full": Budget("full", duration=8.0, people=128, fast_people=128, worlds=1024, draws=64, validation_people=1024,
                   validation_draws=256, chunk=1024, latency_repeats=2000, pd_scales=(0.35, 0.5, 0.7, 0.85, 1.0, 1.2,
                   1.4, 1.7, 2.0, 2.5), pd_damping=(0.7, 1.0, 1.4),
                   horizons=((25, 0.002), (50, 0.002), (75, 0.002), (100, 0.002), (150, 0.002), (200, 0.002)),
                   etas=(0.002, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15),
                   eta_obstacles=(1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2), kappa_scales=(0.25, 0.5, 0.75, 1.0, 1.5, 2.0,
                   3.0, 4.0), e_terms=(1.5, 3.0, 6.0, 9.0, 12.0, 16.0, 24.0, 32.0, 48.0, 64.0),
                   zetas=(0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6), deltas=(0.0025, 0.005, 0.01, 0.015,
                   0.02, 0.03, 0.04)),
}


# --------------------------------------------------------------------------- measurements shared by the steps


def guide_metrics(rec, world) -> dict:
    """The guide's reductions of one rollout, beside :func:`erg_jax.sim.metrics.summarize`
    (the ``extra`` of :func:`erg_jax.batch.evaluate.evaluate`):

    qv_chatter_reference / qv_chatter_obstacle: 1, the high-frequency share of q̇_v,
    ‖Δq̇_v‖_rms / (2 ‖q̇_v‖_rms + ε), over the updates near q_r (‖q_r − q_v‖ <
    :data:`NEAR_REFERENCE`) / near an obstacle (surface distance < :data:`NEAR_OBSTACLE`);
    0 where there is no such update. qv_converge_time: s, the longest over the reference
    steps of the time after which ‖q_r − q_v‖ stays below :data:`CONVERGED` (NaN if one
    never does)."""
    import jax.numpy as jnp

    from erg_jax.sim import metrics

    t_erg = rec.t[1] - rec.t[0]
    qdv = jnp.diff(rec.q_v, axis=0) / t_erg  # (T-1, 7)
    hf = jnp.diff(qdv, axis=0)  # (T-2, 7): a first-difference high-pass of q̇_v
    mid = qdv[1:]
    gap = jnp.linalg.norm(rec.q_r - rec.q_v, axis=-1)[1:-1]
    dist = jnp.concatenate([rec.sphere_dist, rec.capsule_dist, jnp.full(rec.t.shape + (1,), jnp.inf, rec.t.dtype)],
                           axis=-1).min(axis=-1)[1:-1]

    def share(mask):
        w = mask.astype(hf.dtype)
        n = jnp.maximum(jnp.sum(w), 1.0)
        hf_rms = jnp.sqrt(jnp.sum(w * jnp.sum(hf**2, axis=-1)) / n)
        v_rms = jnp.sqrt(jnp.sum(w * jnp.sum(mid**2, axis=-1)) / n)
        return hf_rms / (2.0 * v_rms + CHATTER_EPS)

    ttc = metrics.time_to_target(dataclasses.replace(rec, q=rec.q_v), world.ref_start, CONVERGED, t_erg)
    return {"qv_chatter_reference": share(gap < NEAR_REFERENCE), "qv_chatter_obstacle": share(dist < NEAR_OBSTACLE),
            "qv_converge_time": jnp.where(jnp.any(jnp.isnan(ttc)), jnp.nan, jnp.max(ttc))}


def pd_responses(plant, params, q0, kp, kd, step: float, n_steps: int):
    """Step responses of the PD+g loop alone (no ERG, no constraint): for every candidate
    c and joint j, the plant from rest at q0 driven by K_P,c (q0 + step·e_j − q) − K_D,c q̇ +
    g(q) (the controller's g), saturated by the plant's actuators, for ``n_steps`` plant steps.

    kp, kd: (C, 7). Returns (overshoot (C, 7) fraction of the step, settling (C, 7) s
    (NaN: outside the band at the end), finite (C,) bool)."""
    import jax.numpy as jnp

    key = (id(plant), int(n_steps), float(step))
    hit = _PD_FNS.get(key)
    if hit is None or hit[0] is not plant:
        hit = _PD_FNS[key] = (plant, _pd_fn(plant, float(step), int(n_steps)))
    over, settle, fin = hit[1](params, q0, jnp.asarray(kp, q0.dtype), jnp.asarray(kd, q0.dtype))
    return np.asarray(over), np.asarray(settle), np.asarray(fin).all(axis=1)


_PD_FNS: dict = {}  # (id(plant), n_steps, step) → (plant, jitted responses): compiled once per plant


def _pd_fn(plant, step: float, n_steps: int):
    import jax
    import jax.numpy as jnp

    from erg_jax.batch import evaluate
    from erg_jax.law import governor

    dt = plant.dt

    def one(params, q0, kp_c, kd_c, j):
        n = q0.shape[0]
        p = evaluate.set_params(params, {"kp": kp_c, "kd": kd_c})
        target = q0 + step * jax.nn.one_hot(j, n, dtype=q0.dtype)

        def body(st, _):
            tau = governor.pd_torque(p, st.q, st.qd, target)
            st2 = plant.step(st, tau)[0]
            return st2, st2.q[j]

        _, qj = jax.lax.scan(body, plant.init(q0), None, length=n_steps)
        err = (qj - target[j]) / step  # fraction of the step, > 0 past the target
        over = jnp.maximum(jnp.max(err), 0.0)
        idx = jnp.arange(n_steps)
        last_out = jnp.max(jnp.where(jnp.abs(err) > SETTLING_BAND, idx, -1))
        settle = jnp.where(last_out < n_steps - 1, (last_out + 1) * dt, jnp.nan)
        return over, settle, jnp.all(jnp.isfinite(qj))

    def all_(params, q0, kp, kd):
        per_joint = jax.vmap(one, in_axes=(None, None, None, None, 0))
        return jax.vmap(per_joint, in_axes=(None, None, 0, 0, None))(params, q0, kp, kd, jnp.arange(q0.shape[0]))

    return jax.jit(all_)


def flange_stiffness(model, q0, kp) -> np.ndarray:
    """(C,) N/m: the largest eigenvalue of the flange's translational stiffness
    (J_v K_P⁻¹ J_vᵀ)⁻¹ at q0 for each row of kp (C, 7): what a person pushing the flange
    meets in its stiffest direction."""
    from erg_jax.law import dynamics

    jv = np.asarray(dynamics.ee_jacobian(model, q0))[:3]
    out = []
    for k in np.asarray(kp, np.float64):
        compliance = jv @ np.diag(1.0 / k) @ jv.T
        out.append(float(np.max(np.linalg.eigvalsh(np.linalg.inv(compliance)))))
    return np.asarray(out)


def update_latency(settings, q0, q_r, obstacles, repeats: int) -> dict:
    """``Controller.update`` on one arm, as a robot loop calls it (numpy in, numpy out):
    p50, p99 and max over ``repeats`` calls after 20 warm-up calls, in s."""
    from erg_jax.deploy.controller import Controller

    ctl = Controller(settings)
    ctl.reset(q0)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    ctl.update(q0, np.zeros(7), q_r, obstacles)
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(repeats + 20):
        dq = 0.1 * rng.standard_normal(7)
        t = time.perf_counter()
        ctl.update(q0, dq, q_r, obstacles)
        if i >= 20:
            times.append(time.perf_counter() - t)
    t = np.asarray(times)
    return {"p50": float(np.percentile(t, 50)), "p99": float(np.percentile(t, 99)), "max": float(t.max()),
            "n": int(t.size), "compile_s": compile_s}


# --------------------------------------------------------------------------- the context: scenarios and evaluation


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
    return config.apply_overrides(tomllib.loads(path.read_text()), list(overrides), str(path))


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
        self.say = (lambda *a: None) if quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))  # noqa: E731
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
                from erg_jax.batch import falsify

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
        from erg_jax.batch import falsify

        ex = self.experiment("worlds", n_pred)
        rng, _ = falsify.load_ranges(None)
        layout = falsify.check_config(ex.config, rng)
        gen = falsify.generator(ex, rng, layout)
        u = falsify.unit_points(WORLD_SEED, range(self.budget.worlds), layout.dim)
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


# --------------------------------------------------------------------------- selection helpers


def _constraint_excess(m: dict, guarded: list[str]) -> np.ndarray:
    """(P,) total excess as ``erg-jax tune`` counts it (static = "guarded", no contact with the
    robot moving, none over the energy limit): 0 = feasible."""
    from types import SimpleNamespace

    from erg_jax.batch import tune

    pb = SimpleNamespace(static="guarded", max_robot_moving_rate=0.0, max_energy_rate=0.0,
                         objective="tracking_error_integral", maximize="")
    vals = {}
    _, excess, _ = tune._scores(pb, m, guarded, vals)
    return excess


def _guarded(ctx) -> list[str]:
    from erg_jax.batch.limits import guarded

    return guarded(ctx.cfg.erg["dsm"])


def _mean_ci(x) -> dict:
    from erg_jax.batch import stats

    return stats.mean(x)


# --------------------------------------------------------------------------- the steps


@dataclasses.dataclass(frozen=True)
class Step:
    """One guideline as a measurement.

    name: the step's id (state file, figures); guideline: the paper's number(s);
    knobs: the config keys it fixes; candidates(ctx) → list of {field: value};
    measure(ctx, candidates) → table {column: list, one entry per candidate};
    choose(ctx, candidates, table) → (index of the chosen candidate, reason);
    x: the table column plotted on the x axis, ys: (column, low column, high column, label) curves."""

    name: str
    guideline: str
    title: str
    knobs: tuple
    candidates: Callable
    measure: Callable
    choose: Callable
    x: str
    ys: tuple
    log_x: bool = False


def _pd_candidates(ctx) -> list[dict]:
    kp0, kd0 = np.asarray(ctx.paper("kp")), np.asarray(ctx.paper("kd"))
    return [{"kp": (s * kp0).tolist(), "kd": (d * math.sqrt(s) * kd0).tolist()}
            for s in ctx.budget.pd_scales for d in ctx.budget.pd_damping]


def _pd_measure(ctx, cands) -> dict:
    ex = ctx.experiment("free")
    kp = np.asarray([c["kp"] for c in cands])
    kd = np.asarray([c["kd"] for c in cands])
    b = ctx.budget
    plant = ex.world.plant
    over, settle, fin = pd_responses(plant, ex.params, ex.world.q0, kp, kd, b.pd_step,
                                     int(round(b.pd_duration / plant.dt)))
    kp0 = np.asarray(ctx.paper("kp"))
    return {"kp_scale": (kp[:, 0] / kp0[0]).tolist(), "kd_factor": (kd[:, 0] / (np.asarray(ctx.paper("kd"))[0]
                                                                            * np.sqrt(kp[:, 0] / kp0[0]))).tolist(),
            "settling_s": [float("inf") if np.isnan(r).any() else float(np.max(r)) for r in settle],
            "settling_mean_s": [float("inf") if np.isnan(r).any() else float(np.mean(r)) for r in settle],
            "overshoot": over.max(axis=1).tolist(), "finite": fin.tolist(),
            "stiffness_n_per_m": flange_stiffness(ex.params.model, ex.world.q0, kp).tolist()}


def pd_rule(table: dict, w: float) -> tuple[int, str]:
    """Step 1's selection rule (see the module docstring)."""
    t = np.asarray(table["settling_s"], float)
    k = np.asarray(table["stiffness_n_per_m"], float)
    feas = np.isfinite(t) & (np.asarray(table["overshoot"]) <= MAX_OVERSHOOT) & np.asarray(table["finite"], bool)
    idx = np.flatnonzero(feas)
    if idx.size == 0:
        i = int(np.argmin(np.asarray(table["overshoot"])))
        return i, "no candidate settles within the window with a small overshoot: the least overshooting is kept"
    front = [i for i in idx if not any((t[j] <= t[i]) & (k[j] <= k[i]) & ((t[j] < t[i]) | (k[j] < k[i])) for j in idx)]
    tf, kf = t[front], k[front]
    scale = lambda x: (x - x.min()) / (x.max() - x.min()) if x.max() > x.min() else np.zeros_like(x)  # noqa: E731
    score = w * scale(tf) + (1 - w) * scale(kf)
    i = int(front[int(np.argmin(score))])
    return i, (f"{len(front)} of {len(idx)} feasible candidates on the front (worst-joint settling time against flange "
               f"stiffness); with w = {w:g} (1 = fast, 0 = soft) the smallest w·T̂ + (1−w)·k̂ is K_P × "
               f"{table['kp_scale'][i]:.3g}: settling {t[i]:.3f} s, overshoot {100 * table['overshoot'][i]:.1f} %, "
               f"flange stiffness {k[i]:.0f} N/m")


def _pd_choose(ctx, cands, table):
    return pd_rule(table, ctx.prefer)


def _horizon_candidates(ctx) -> list[dict]:
    return [{"n_pred": int(n), "dt_pred": float(dt)} for n, dt in ctx.budget.horizons]


def _horizon_measure(ctx, cands) -> dict:
    b = ctx.budget
    guarded = _guarded(ctx)
    rows = {k: [] for k in ("horizon_s", "n_pred", "dt_pred", "world_violations", "worlds", "fast_robot_moving",
                            "fast_contacts", "fast_people", "fast_min_distance", "fast_min_distance_lo",
                            "fast_min_distance_hi", "tracking_error", "latency_p50_ms", "latency_p99_ms",
                            "latency_max_ms", "nonfinite")}
    for c in cands:
        n, dt = c["n_pred"], c["dt_pred"]
        ctx.say(f"    horizon {n} × {dt * 1e3:g} ms")
        rows["horizon_s"].append(n * dt)
        rows["n_pred"].append(n)
        rows["dt_pred"].append(dt)
        nonfinite = 0
        if b.worlds > 0:
            m = ctx.evaluate("worlds", [c], n_pred=n)
            viol = np.asarray(m["nonfinite"][0], bool).copy()
            for k in guarded:
                viol |= np.asarray(m[k][0]) > 0
            rows["world_violations"].append(int(viol.sum()))
            nonfinite += int(np.sum(m["nonfinite"]))
        else:
            rows["world_violations"].append(0)
        rows["worlds"].append(b.worlds)
        if ctx.has_people:
            m = ctx.evaluate("fast", [c], n_pred=n)
            rows["fast_robot_moving"].append(int(np.sum(m["contact_robot_moving"][0] > 0)))
            rows["fast_contacts"].append(int(np.sum(m["contact_count"][0] > 0)))
            rows["fast_people"].append(int(m["contact_count"].shape[1]))
            d = _mean_ci(m["min_distance"][0])
            rows["fast_min_distance"].append(d["mean"])
            rows["fast_min_distance_lo"].append(d["ci95"][0])
            rows["fast_min_distance_hi"].append(d["ci95"][1])
            rows["tracking_error"].append(float(np.mean(m["tracking_error_integral"][0])))
            nonfinite += int(np.sum(m["nonfinite"]))
        else:
            for k in ("fast_robot_moving", "fast_contacts", "fast_people"):
                rows[k].append(0)
            for k in ("fast_min_distance", "fast_min_distance_lo", "fast_min_distance_hi", "tracking_error"):
                rows[k].append(None)
        rows["nonfinite"].append(nonfinite)
        if b.latency_repeats > 0:
            lat = _latency(ctx, n, dt)
            rows["latency_p50_ms"].append(1e3 * lat["p50"])
            rows["latency_p99_ms"].append(1e3 * lat["p99"])
            rows["latency_max_ms"].append(1e3 * lat["max"])
        else:
            for k in ("latency_p50_ms", "latency_p99_ms", "latency_max_ms"):
                rows[k].append(None)
    return rows


def _latency(ctx, n_pred, dt_pred) -> dict:
    import jax

    values = {**ctx.fixed, "n_pred": n_pred, "dt_pred": dt_pred}
    settings = ctx.settings(values).controller
    ex = ctx.experiment("free")
    q0 = np.asarray(ex.world.q0, np.float64)
    obstacles = None
    if ctx.has_people:
        exp = ctx.experiment("people")
        obstacles = jax.tree.map(lambda x: np.asarray(x[0], np.float64), exp.world.obstacles)
    return update_latency(settings, q0, np.asarray(STEP_TARGETS[0]), obstacles, ctx.budget.latency_repeats)


def horizon_rule(table: dict, budget_ms: float | None) -> tuple[int, str]:
    """Step 2's selection rule (see the module docstring)."""
    n = len(table["n_pred"])
    lat = table["latency_p50_ms"]
    rt = [budget_ms is None or lat[i] is None or lat[i] <= budget_ms for i in range(n)]
    feas = [rt[i] and table["world_violations"][i] == 0 and table["nonfinite"][i] == 0 for i in range(n)]
    idx = [i for i in range(n) if feas[i]]
    if not idx:
        i = min(range(n), key=lambda i: (table["world_violations"][i] + table["nonfinite"][i], not rt[i],
                                         table["horizon_s"][i]))
        return i, "no horizon is both free of falsifier violations and within the real-time budget: the one with the " \
                  "fewest violations is kept (see the table)"
    best = min((table["fast_robot_moving"][i], table["fast_contacts"][i]) for i in idx)
    ties = [i for i in idx if (table["fast_robot_moving"][i], table["fast_contacts"][i]) == best]
    i = min(ties, key=lambda i: (table["horizon_s"][i], table["n_pred"][i]))
    why = (f"{len(idx)} of {n} horizons feasible (no falsifier violation in {table['worlds'][i]} worlds"
           + (f", median update ≤ {budget_ms:.2f} ms" if budget_ms is not None and lat[i] is not None else
              ", update time not measured") + f"); the fewest contacts with fast people ({best[0]} with the robot "
           f"moving, {best[1]} in all, of {table['fast_people'][i]}) are reached first at {table['horizon_s'][i]:.3g} s "
           f"({table['n_pred'][i]} × {1e3 * table['dt_pred'][i]:g} ms): a longer horizon buys nothing measured here "
           f"and costs compute")
    return i, why


def _horizon_choose(ctx, cands, table):
    budget = None if ctx.budget.latency_repeats <= 0 else 1e3 * ctx.realtime_fraction * ctx.cfg.erg["t_erg"]
    return horizon_rule(table, budget)


def _chatter_table(m: dict, values, column: str, key: str) -> dict:
    ch = np.asarray(m[column], float)  # (P, S)
    conv = np.asarray(m["qv_converge_time"], float)
    return {key: list(values), "chatter_max": ch.max(axis=1).tolist(), "chatter_mean": ch.mean(axis=1).tolist(),
            "chatter_min": ch.min(axis=1).tolist(),
            "converge_s": [float("inf") if np.isnan(r).any() else float(np.max(r)) for r in conv],
            "converge_mean_s": [float(np.mean(r)) if np.all(np.isfinite(r)) else float("inf") for r in conv],
            "tracking_error": np.asarray(m["tracking_error_integral"], float).mean(axis=1).tolist(),
            "nonfinite": np.asarray(m["nonfinite"]).sum(axis=1).astype(int).tolist()}


def smallest_quiet(values, chatter_max, converge=None, nonfinite=None) -> tuple[int, str]:
    """Steps 3–4's rule: the smallest value with no chattering (and, for η, a finite convergence time)."""
    order = np.argsort(values)
    for i in order:
        ok = chatter_max[i] <= CHATTER_MAX and (converge is None or np.isfinite(converge[i])) \
            and (nonfinite is None or nonfinite[i] == 0)
        if ok:
            return int(i), (f"the smallest value whose q̇_v high-frequency share stays ≤ {CHATTER_MAX:g} on every "
                            f"scenario ({chatter_max[i]:.3f})" + ("" if converge is None else
                                                                   f", q_v converging in {converge[i]:.2f} s"))
    i = int(order[-1])
    return i, f"every value chatters (share > {CHATTER_MAX:g}) or never converges: the largest, {values[i]:g}, is kept"


def _eta_candidates(ctx):
    return [{"eta": float(v)} for v in ctx.budget.etas]


def _eta_measure(ctx, cands):
    m = ctx.evaluate("free", cands)
    return _chatter_table(m, [c["eta"] for c in cands], "qv_chatter_reference", "eta")


def _eta_choose(ctx, cands, t):
    return smallest_quiet(t["eta"], t["chatter_max"], t["converge_s"], t["nonfinite"])


def _eta_obs_candidates(ctx):
    return [{"eta_w": float(v), "eta_s": float(v), "eta_c": float(v)} for v in ctx.budget.eta_obstacles]


def _eta_obs_measure(ctx, cands):
    m = ctx.evaluate("people", cands)
    t = _chatter_table(m, [c["eta_s"] for c in cands], "qv_chatter_obstacle", "eta_obstacles")
    t["converge_s"] = [None] * len(cands)  # a moving reference: no convergence to speak of
    t["converge_mean_s"] = [None] * len(cands)
    return t


def _eta_obs_choose(ctx, cands, t):
    return smallest_quiet(t["eta_obstacles"], t["chatter_max"], None, t["nonfinite"])


def _safety_table(ctx, m: dict, values, key: str) -> dict:
    from erg_jax.batch import stats

    excess = _constraint_excess(m, _guarded(ctx))
    te = np.asarray(m["tracking_error_integral"], float)
    rows = {key: list(values), "excess": excess.tolist(), "feasible": (excess <= 0).tolist()}
    for name, col in (("tracking_error", te), ("min_distance", np.asarray(m["min_distance"], float))):
        ms = [stats.mean(r) for r in col]
        rows[name] = [x["mean"] for x in ms]
        rows[name + "_lo"] = [x["ci95"][0] for x in ms]
        rows[name + "_hi"] = [x["ci95"][1] for x in ms]
    rows["robot_moving_contacts"] = np.sum(m["contact_robot_moving"] > 0, axis=1).astype(int).tolist()
    rows["contacts"] = np.sum(m["contact_count"] > 0, axis=1).astype(int).tolist()
    rows["standstill"] = np.asarray(m["standstill_fraction"], float).mean(axis=1).tolist()
    rows["scenarios"] = [int(te.shape[1])] * te.shape[0]
    return rows


def _kappa_candidates(ctx):
    return [{k: float(s * ctx.paper(k)) for k in KAPPAS} | {"_scale": float(s)} for s in ctx.budget.kappa_scales]


def _strip(cands):
    return [{k: v for k, v in c.items() if not k.startswith("_")} for c in cands]


def _kappa_measure(ctx, cands):
    m = ctx.evaluate("people", _strip(cands))
    return _safety_table(ctx, m, [c["_scale"] for c in cands], "kappa_scale")


def kappa_rule(scales, feasible, objective) -> tuple[int, str]:
    """Step 5's rule: the smallest feasible scale within :data:`NO_FURTHER_GAIN` of the best feasible objective."""
    idx = [i for i in np.argsort(scales) if feasible[i] and objective[i] is not None and np.isfinite(objective[i])]
    if not idx:
        i = int(np.argmin(scales))
        return i, "no scale is feasible: the smallest (the slowest, most cautious) is kept"
    best = min(objective[i] for i in idx)
    for i in idx:
        if objective[i] <= best + NO_FURTHER_GAIN * abs(best):
            return int(i), (f"raising every κ by the same factor: the smallest feasible factor whose mean tracking "
                            f"error ({objective[i]:.4f} rad·s) is within {100 * NO_FURTHER_GAIN:g} % of the best "
                            f"feasible one ({best:.4f}): no further performance increase beyond it")
    raise AssertionError("unreachable")


def _kappa_choose(ctx, cands, t):
    return kappa_rule(t["kappa_scale"], t["feasible"], t["tracking_error"])


def _eterm_candidates(ctx):
    return [{"e_term": float(v)} for v in ctx.budget.e_terms]


def _eterm_measure(ctx, cands):
    from erg_jax.batch.limits import FAIL_SAFE

    m = ctx.evaluate("free", cands)
    fs = np.zeros(m["nonfinite"].shape, int)
    for k in FAIL_SAFE:
        fs += np.asarray(m[k]) > 0
    fs += np.asarray(m["nonfinite"], bool)
    ttt = np.asarray(m["time_to_target"], float)
    per = np.asarray([[np.nan if np.isnan(x).any() else float(np.mean(x)) for x in row] for row in ttt])
    return {"e_term": [c["e_term"] for c in cands], "fail_safe_scenarios": (fs > 0).sum(axis=1).astype(int).tolist(),
            "scenarios": [int(fs.shape[1])] * len(cands),
            "time_to_target": [float(np.mean(r)) if np.all(np.isfinite(r)) else None for r in per],
            "worst_torque_excess": np.asarray(m["violation_torque"], float).max(axis=1).tolist()}


def eterm_rule(values, fail_safe) -> tuple[int, str]:
    """Step 6's rule: the largest E_term such that it and every smaller candidate hit no fail-safe limit."""
    order = np.argsort(values)
    chosen = None
    for i in order:
        if fail_safe[i] > 0:
            break
        chosen = int(i)
    if chosen is None:
        i = int(order[0])
        return i, f"even the smallest E_term ({values[i]:g} J) reaches a fail-safe limit: it is kept, flagged"
    stop = [values[i] for i in order if fail_safe[i] > 0]
    return chosen, ("increasing E_term, the largest with no fail-safe limit reached on any draw of the model error "
                    "(torque, joint range and speed, Cartesian speeds, 1 kHz plant)"
                    + (f"; the next, {stop[0]:g} J, reaches one" if stop else "; no candidate reached one"))


def _eterm_choose(ctx, cands, t):
    return eterm_rule(t["e_term"], t["fail_safe_scenarios"])


def _zeta_candidates(ctx):
    return [{"zeta_s": float(v), "zeta_c": float(v)} for v in ctx.budget.zetas]


def _in_range(ctx, cands, key):
    return [c[key] <= ctx.sensing_range and c[key] > max(ctx.fixed.get("delta_s", ctx.paper("delta_s")),
                                                          ctx.fixed.get("delta_c", ctx.paper("delta_c")))
            for c in cands]


def _zeta_measure(ctx, cands):
    ok = _in_range(ctx, cands, "zeta_s")
    sim = [c if ok[i] else {} for i, c in enumerate(cands)]  # a refused candidate is not simulated (its row: NaN)
    m = ctx.evaluate("people", sim)
    t = _safety_table(ctx, m, [c["zeta_s"] for c in cands], "zeta")
    t["within_sensing_range"] = ok
    for i, good in enumerate(ok):
        if not good:
            t["feasible"][i] = False
            for k in ("tracking_error", "tracking_error_lo", "tracking_error_hi", "min_distance", "min_distance_lo",
                      "min_distance_hi"):
                t[k][i] = None
    return t


def best_feasible(values, feasible, objective) -> tuple[int, str]:
    """Step 7's rule: the feasible candidate with the smallest mean objective (ties: the smaller value)."""
    idx = [i for i in range(len(values)) if feasible[i] and objective[i] is not None and np.isfinite(objective[i])]
    if not idx:
        i = int(np.argmax(values))
        return i, "no candidate is feasible: the largest (earliest repulsion) is kept, flagged"
    i = min(idx, key=lambda i: (objective[i], values[i]))
    return i, (f"{len(idx)} of {len(values)} feasible (within the sensing range, no guarded violation, no contact "
               f"with the robot moving or over the energy limit); the smallest mean tracking error ({objective[i]:.4f} "
               f"rad·s)")


def _zeta_choose(ctx, cands, t):
    i, why = best_feasible(t["zeta"], t["feasible"], t["tracking_error"])
    return i, why + f"; sensing range stated: {ctx.sensing_range:g} m"


def _delta_candidates(ctx):
    zeta = min(ctx.fixed.get("zeta_s", ctx.paper("zeta_s")), ctx.fixed.get("zeta_c", ctx.paper("zeta_c")))
    return [{"delta_s": float(v), "delta_c": float(v)} for v in ctx.budget.deltas if v < zeta]


def _delta_measure(ctx, cands):
    m = ctx.evaluate("people", cands)
    return _safety_table(ctx, m, [c["delta_s"] for c in cands], "delta")


def smallest_feasible(values, feasible, excess) -> tuple[int, str]:
    """Step 8's rule: the smallest strictly positive feasible δ (none: the least excess, then the largest)."""
    idx = [i for i in np.argsort(values) if feasible[i]]
    if idx:
        i = int(idx[0])
        return i, ("the smallest δ with no guarded violation, no contact with the robot moving and none over the "
                   "energy limit under the sampled model error")
    i = int(min(range(len(values)), key=lambda i: (excess[i], -values[i])))
    return i, "no δ is feasible: the one with the least constraint excess is kept, flagged"


def _delta_choose(ctx, cands, t):
    return smallest_feasible(t["delta"], t["feasible"], t["excess"])


STEPS: tuple[Step, ...] = (
    Step("pd", "1", "PD gains: regulation without constraints", ("pd.kp", "pd.kd"), _pd_candidates, _pd_measure,
         _pd_choose, "stiffness_n_per_m", (("settling_s", None, None, "worst-joint 5 % settling time (s)"),
                                           ("overshoot", None, None, "worst overshoot (fraction of the step)"))),
    Step("horizon", "2", "Prediction horizon n_pred × dt_pred", ("erg.n_pred", "erg.dt_pred"), _horizon_candidates,
         _horizon_measure, _horizon_choose, "horizon_s",
         (("fast_min_distance", "fast_min_distance_lo", "fast_min_distance_hi", "fast people: mean min distance (m)"),
          ("latency_p50_ms", "latency_p50_ms", "latency_p99_ms", "update time: median, bar to p99 (ms)"),
          ("world_violations", None, None, "falsifier worlds violated"))),
    Step("eta", "3", "Attraction smoothing η", ("erg.eta",), _eta_candidates, _eta_measure, _eta_choose, "eta",
         (("chatter_max", "chatter_min", "chatter_max", "q̇_v high-frequency share near q_r (min–max)"),
          ("converge_s", None, None, "q_v convergence time (s)")), log_x=True),
    Step("eta_obstacles", "4", "Repulsion smoothing η_w, η_s, η_c", ("erg.eta_w", "erg.eta_s", "erg.eta_c"),
         _eta_obs_candidates, _eta_obs_measure, _eta_obs_choose, "eta_obstacles",
         (("chatter_max", "chatter_min", "chatter_max", "q̇_v high-frequency share near obstacles (min–max)"),
          ("tracking_error", None, None, "mean tracking error (rad·s)")), log_x=True),
    Step("kappa", "5", "DSM gains κ (one common factor)", tuple(f"erg.{k}" for k in KAPPAS), _kappa_candidates,
         _kappa_measure, _kappa_choose, "kappa_scale",
         (("tracking_error", "tracking_error_lo", "tracking_error_hi", "mean tracking error (rad·s)"),
          ("excess", None, None, "constraint excess (0 = feasible)")), log_x=True),
    Step("e_term", "6", "Terminal energy E_term", ("erg.e_term",), _eterm_candidates, _eterm_measure, _eterm_choose,
         "e_term", (("fail_safe_scenarios", None, None, "draws reaching a fail-safe limit"),
                    ("time_to_target", None, None, "mean time to target (s)")), log_x=True),
    Step("zeta", "7", "Influence margins ζ_s, ζ_c", ("erg.zeta_s", "erg.zeta_c"), _zeta_candidates, _zeta_measure,
         _zeta_choose, "zeta", (("tracking_error", "tracking_error_lo", "tracking_error_hi",
                                 "mean tracking error (rad·s)"),
                                ("min_distance", "min_distance_lo", "min_distance_hi", "mean min distance (m)"))),
    Step("delta", "8", "Static safety margins δ_s, δ_c", ("erg.delta_s", "erg.delta_c"), _delta_candidates,
         _delta_measure, _delta_choose, "delta",
         (("min_distance", "min_distance_lo", "min_distance_hi", "mean min distance (m)"),
          ("excess", None, None, "constraint excess (0 = feasible)")), log_x=True),
)


def apply_choice(ctx: Context, step_name: str, choice: dict) -> None:
    """Fix a step's chosen values in the context (the next steps measure with them)."""
    if step_name == "horizon":
        ctx.horizon = (int(choice["n_pred"]), float(choice["dt_pred"]))
        ctx.fixed["dt_pred"] = float(choice["dt_pred"])
    else:
        ctx.fixed.update({k: v for k, v in choice.items() if not k.startswith("_")})


# --------------------------------------------------------------------------- validation


def _variants(ctx, results: dict) -> dict:
    """name → (values, n_pred): the config's setting, the guide's, and the guide's with each
    step's knobs put back to the config's values."""
    paper_n = int(ctx.cfg.erg["n_pred"])
    guide = ctx.chosen()
    out = {"config (paper)": ({}, paper_n), "guide": (guide, int(guide.get("n_pred", paper_n)))}
    for name, r in results.items():
        back = dict(guide)
        for k in r["choice"]:
            if k.startswith("_"):
                continue
            if k == "n_pred":
                back.pop("n_pred", None)
            else:
                back[k] = ctx.paper(k)
        out[f"guide, {name} at the config's value"] = (back, int(back.get("n_pred", paper_n)))
    return out


def validate(ctx: Context, results: dict) -> dict:
    """The variants (:func:`_variants`) on unseen people and draws (see the module docstring)."""
    from erg_jax.batch import stats
    from erg_jax.batch.limits import FAIL_SAFE

    variants = _variants(ctx, results)
    saved = dict(ctx.fixed), ctx.horizon
    people, free = {}, {}
    by_n: dict[int, list[str]] = {}
    for name, (_, n) in variants.items():
        by_n.setdefault(n, []).append(name)
    try:
        ctx.fixed = {}
        for n, names in by_n.items():
            cands = [{k: v for k, v in variants[nm][0].items() if k != "n_pred"} for nm in names]
            ctx.say(f"  validation: {len(names)} setting(s) at n_pred = {n}")
            if ctx.has_people:
                m = ctx.evaluate("validation", cands, n_pred=n)
                for j, nm in enumerate(names):
                    people[nm] = {k: np.asarray(v[j]) for k, v in m.items()}
            main = [nm for nm in names if nm in ("config (paper)", "guide")]
            if main:
                m = ctx.evaluate("validation_free", [cands[names.index(nm)] for nm in main], n_pred=n)
                for j, nm in enumerate(main):
                    free[nm] = {k: np.asarray(v[j]) for k, v in m.items()}
    finally:
        ctx.fixed, ctx.horizon = saved
    guarded = _guarded(ctx)
    out = {"people": ctx.scenario("validation").label if ctx.has_people else None,
           "free": ctx.scenario("validation_free").label, "variants": {}}
    for name in variants:
        row = {"values": {k: v for k, v in variants[name][0].items()}, "n_pred": variants[name][1]}
        if name in people:
            m = people[name]
            static = np.zeros(m["nonfinite"].shape, bool)
            for k in guarded:
                static |= m[k] > 0
            unsafe = static | (m["contact_robot_moving"] > 0) | (m["contact_energy_ratio_max"] > 1.0) | m["nonfinite"]
            row.update(tracking_error=stats.mean(m["tracking_error_integral"]), min_distance=stats.mean(m["min_distance"]),
                       static_violation=stats.rate_of(static), robot_moving_contact=stats.rate_of(
                           m["contact_robot_moving"] > 0), contact=stats.rate_of(m["contact_count"] > 0),
                       unsafe=stats.rate_of(unsafe), _te=m["tracking_error_integral"].tolist(),
                       _unsafe=unsafe.tolist())
        if name in free:
            m = free[name]
            fs = np.asarray(m["nonfinite"], bool).copy()
            for k in FAIL_SAFE:
                fs |= m[k] > 0
            ttt = np.asarray(m["time_to_target"], float)
            per = np.asarray([np.nan if np.isnan(x).any() else float(np.mean(x)) for x in ttt])
            row.update(fail_safe=stats.rate_of(fs), time_to_target=stats.mean(per))
        out["variants"][name] = row
    g = out["variants"]["guide"]
    for name, row in out["variants"].items():
        if name != "guide" and "_te" in row and "_te" in g:
            d = np.asarray(g["_te"]) - np.asarray(row["_te"])
            row["effect_tracking_error"] = stats.mean(d)  # guide − this variant, paired over the same people
            row["effect_unsafe"] = int(np.sum(g["_unsafe"])) - int(np.sum(row["_unsafe"]))
    for row in out["variants"].values():
        row.pop("_te", None)
        row.pop("_unsafe", None)
    return out


def summary_rows(ctx: Context, results: dict, validation: dict) -> list[dict]:
    """One row per step: knobs, the config's (paper's) value, the guide's, the measured effect on validation."""
    from erg_jax.batch import stats

    rows = []
    for step in STEPS:
        if step.name not in results:
            continue
        choice = {k: v for k, v in results[step.name]["choice"].items() if not k.startswith("_")}
        paper = {k: ctx.paper(k) for k in choice}
        v = validation["variants"].get(f"guide, {step.name} at the config's value", {})
        eff = v.get("effect_tracking_error")
        effect = "—" if eff is None else (f"tracking error {stats.format_mean(eff, 4)} rad·s; unsafe rollouts "
                                          f"{v['effect_unsafe']:+d}")
        rows.append({"step": step.name, "guideline": step.guideline, "knobs": ", ".join(step.knobs),
                     "paper": _fmt_values(paper), "guide": _fmt_values(choice), "effect": effect})
    return rows


def _fmt_values(values: dict) -> str:
    parts = []
    for k, v in values.items():
        if isinstance(v, (list, tuple)):
            parts.append(f"{k} = [" + ", ".join(f"{x:.3g}" for x in v) + "]")
        else:
            parts.append(f"{k} = {v:.4g}")
    seen, out = set(), []
    for p in parts:  # the κ's or ζ_s = ζ_c shown once if equal
        if p not in seen:
            seen.add(p)
            out.append(p)
    return "; ".join(out)


# --------------------------------------------------------------------------- running, state, resume


def _args_record(ctx: Context) -> dict:
    rec = {"config": str(ctx.path), "config_text": ctx.path.read_text(), "overrides": list(ctx.overrides),
           "budget": dataclasses.asdict(ctx.budget), "mismatch": ctx.mismatch_name, "prefer": ctx.prefer,
           "sensing_range": ctx.sensing_range, "realtime_fraction": ctx.realtime_fraction}
    return json.loads(json.dumps(_jsonable(rec)))  # as stored in state.json (tuples as lists)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def run(ctx: Context, out, *, force: bool = False, steps: tuple[Step, ...] = STEPS, validate_result: bool = True,
        on_step: Callable[[str], None] | None = None) -> dict:
    """Run the guide's steps into ``out`` (see the module docstring), resuming where
    ``out/state.json`` says; returns the state. ``on_step(name)`` is called as each step
    starts (tests use it to interrupt)."""
    from erg_jax import provenance

    out = pathlib.Path(out)
    state_path = out / "state.json"
    args = _args_record(ctx)
    state = None
    if state_path.is_file() and not force:
        state = json.loads(state_path.read_text())
        if state.get("version") != STATE_VERSION or state.get("args") != args:
            old = state.get("args", {})
            diff = sorted(k for k in set(old) | set(args) if old.get(k) != args.get(k))
            raise InputError("--out", str(out), f"holds a guide run with other arguments ({', '.join(diff)}); "
                             f"pass --force to start again there, or another --out")
    if state is None:
        state = {"version": STATE_VERSION, "args": args, "steps": {}, "current": None, "started": provenance.now_utc(),
                 "resumed": []}
    else:
        state["resumed"].append({"date": provenance.now_utc(), "at": state.get("current")})
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(exist_ok=True)
    t_all = time.perf_counter()
    for step in steps:  # the steps already done fix their knobs again, in order
        if step.name in state["steps"]:
            apply_choice(ctx, step.name, state["steps"][step.name]["choice"])
            continue
        state["current"] = step.name
        files.write_json(state_path, _jsonable(state))
        if on_step is not None:
            on_step(step.name)
        ctx.say(f"erg-jax guide: step {step.guideline} ({step.name}): {step.title}")
        t0 = time.perf_counter()
        cands = step.candidates(ctx)
        if not cands:
            raise ErgJaxError(f"step {step.name}: no candidate (budget {ctx.budget.name})")
        table = step.measure(ctx, cands)
        i, reason = step.choose(ctx, cands, table)
        choice = cands[i]
        apply_choice(ctx, step.name, choice)
        result = {"candidates": _jsonable(cands), "table": _jsonable(table), "index": int(i), "choice": _jsonable(choice),
                  "reason": reason, "seconds": time.perf_counter() - t0, "date": provenance.now_utc()}
        from erg_jax.batch import guide_page

        result["figure"] = guide_page.plot_step(step, result, out / "figures" / f"{step.name}.png")
        state["steps"][step.name] = result
        state["current"] = None
        files.write_json(state_path, _jsonable(state))
        ctx.say(f"  chose {_fmt_values({k: v for k, v in choice.items() if not k.startswith('_')})}: {reason} "
                f"({result['seconds']:.0f} s)")
    state["steps_seconds"] = time.perf_counter() - t_all
    if validate_result:
        _finish(ctx, out, state, {s.name: state["steps"][s.name] for s in steps})
    files.write_json(state_path, _jsonable(state))
    return state


def _finish(ctx, out, state, results) -> None:
    from erg_jax import provenance
    from erg_jax.batch import guide_page
    from erg_jax.deploy import export

    t0 = time.perf_counter()
    if "validation" not in state:
        ctx.say("erg-jax guide: validation on unseen people and model error")
        state["validation"] = _jsonable(validate(ctx, results))
        state["validation_seconds"] = time.perf_counter() - t0
        files.write_json(out / "state.json", _jsonable(state))
    summary = summary_rows(ctx, results, state["validation"])
    state["summary"] = summary
    tuned = ctx.settings()
    prov = {"command": "erg-jax guide", "config": str(ctx.path), "overrides": list(ctx.overrides),
            "budget": ctx.budget.name, "mismatch": ctx.mismatch_name, "prefer": ctx.prefer,
            "sensing_range": ctx.sensing_range,
            "choices": json.dumps({k: _jsonable(v["choice"]) for k, v in results.items()}),
            "validation": json.dumps({k: {kk: vv for kk, vv in v.items() if kk in ("tracking_error", "unsafe",
                                                                                     "fail_safe")}
                                      for k, v in state["validation"]["variants"].items()
                                      if k in ("guide", "config (paper)")}),
            "git": json.dumps(provenance.git_commit()), "date": provenance.now_utc()}
    export.export(tuned.controller, out / "tuned.toml", prov)
    files.write_json(out / "validation.json", state["validation"])
    manifest = {"command": "erg-jax guide", "args": state["args"], "versions": provenance.versions(),
                "git": provenance.git_commit(), "device": provenance.device_info(), "date": provenance.now_utc(),
                "steps_seconds": state.get("steps_seconds"), "validation_seconds": state.get("validation_seconds"),
                "resumed": state.get("resumed", [])}
    files.write_json(out / "manifest.json", manifest, default=str)
    state["manifest"] = manifest
    guide_page.write(out, state, ctx, results)


# --------------------------------------------------------------------------- command line


def _prefer(text: str) -> float:
    if text in PREFER:
        return PREFER[text]
    try:
        w = float(text)
    except ValueError:
        raise InputError("--prefer", text, f"must be one of {sorted(PREFER)} or a weight in [0, 1]") from None
    if not 0.0 <= w <= 1.0:
        raise InputError("--prefer", text, "a weight must be in [0, 1] (1 = fast, 0 = soft)")
    return w


def add_guide_parser(sub) -> argparse.ArgumentParser:
    """The ``guide`` sub-command of ``erg-jax`` (``sub``: the subparsers of cli.main)."""
    g = sub.add_parser("guide", help="the paper's eight tuning guidelines as measurements, in order: guide.html and "
                                     "tuned.toml (resumes an interrupted run in --out)")
    g.add_argument("config", help="scenario TOML, e.g. configs/exp6.toml (a [human] section for the obstacle steps)")
    g.add_argument("--people", type=int, default=None, help="training people per measurement (default: the budget's)")
    g.add_argument("--mismatch", default="realistic", help="model-error preset of the measurements and the validation: "
                                                          "realistic (erg_jax.sim.mismatch.REALISTIC) or none")
    g.add_argument("--budget", default="small", help="small (this CPU, ≤ 20 min) or full (a GPU)")
    g.add_argument("--prefer", default="balanced", help="step 1: fast, balanced (default), soft, or a weight w in "
                                                       "[0, 1] of settling time against flange stiffness")
    g.add_argument("--sensing-range", type=float, default=SENSING_RANGE,
                   help=f"step 7: the stated sensing range, m (default {SENSING_RANGE}): a larger ζ is refused")
    g.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value")
    g.add_argument("--out", help="results folder (default results/guide/<config name>-<budget>)")
    g.add_argument("--force", action="store_true", help="start again in a folder that holds another guide run")
    g.add_argument("--backend", choices=["auto", "jax", "mjx"], default=None)
    g.set_defaults(fn=cmd_guide)
    return g


def check_args(args) -> None:
    """Every command-line input checked before anything compiles (InputError: name, value, allowed)."""
    if args.budget not in BUDGETS:
        raise InputError("--budget", args.budget, f"allowed: {', '.join(BUDGETS)}")
    if args.mismatch not in ("realistic", "none"):
        raise InputError("--mismatch", args.mismatch, "allowed: realistic, none")
    if args.people is not None and (isinstance(args.people, bool) or args.people < 2):
        raise InputError("--people", args.people, "must be an integer ≥ 2 (intervals need two people)")
    if not (args.sensing_range > 0 and math.isfinite(args.sensing_range)):
        raise InputError("--sensing-range", args.sensing_range, "must be a positive distance in m")
    if not pathlib.Path(args.config).is_file():
        raise InputError("config", args.config, "must be an existing scenario TOML file")


def cmd_guide(args) -> int:
    check_args(args)
    w = _prefer(args.prefer)
    ctx = Context(args.config, BUDGETS[args.budget], overrides=args.set or [], mismatch=args.mismatch,
                  people=args.people, prefer=w, sensing_range=args.sensing_range, backend=args.backend)
    out = pathlib.Path(args.out) if args.out else pathlib.Path("results") / "guide" / f"{ctx.cfg.name}-{args.budget}"
    t0 = time.perf_counter()
    try:
        state = run(ctx, out, force=args.force)
    except KeyboardInterrupt:
        print(f"erg-jax guide: interrupted; run the same command again to resume at the step in {out}/state.json",
              file=sys.stderr)
        return 130
    print(f"erg-jax guide: {time.perf_counter() - t0:.0f} s; wrote {out}/guide.html, tuned.toml, state.json")
    for r in state["summary"]:
        print(f"  {r['guideline']} {r['step']}: {r['guide']}   (config: {r['paper']})   validation: {r['effect']}")
    return 0


def main(argv=None) -> int:
    from erg_jax.errors import ConfigError

    parser = argparse.ArgumentParser(prog="python -m erg_jax.batch.guide")
    sub = parser.add_subparsers(dest="cmd", required=True)
    add_guide_parser(sub)
    args = parser.parse_args(["guide", *(sys.argv[1:] if argv is None else argv)])
    try:
        return args.fn(args)
    except ConfigError as e:
        print(f"erg-jax: configuration error: {e}", file=sys.stderr)
        return 2
    except ErgJaxError as e:
        print(f"erg-jax: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
