"""Small comparative studies that answer one question each with seeded data.

Rates carry exact Clopper–Pearson 95 % intervals and n (:mod:`erg_jax.batch.stats`).

``obstacle_motion``: does predicting each obstacle's motion from its tracked
velocity (erg.obstacle_motion = "velocity") give fewer or softer contacts
than holding obstacles still over the horizon (the paper), on the same
seeded fast intrusions?

``exp2_mismatch``: does Exp 2 cross the wall, as the paper's real robot did,
once the plant differs from the controller's model as a real Panda does
(:data:`erg_jax.sim.mismatch.REALISTIC`), and which factor does it?
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.errors import ErgJaxError

__all__ = ["obstacle_motion", "exp2_mismatch", "certification", "exp1_windows", "CERTIFICATION_VARIANTS",
           "HORIZON_VARIANTS", "VARIANT_SETS", "GAIN_LEVELS", "gains_variants", "TILT_FRACTION",
           "TILT_JOINTS", "tilt_variants", "exp1_q_v_path", "exp2_variants", "exp2_overrides", "EXP2_FACTORS", "EXP2_GEOMETRIES"]


#: what the controller may assume about the robot's thickness in a study (the plant's physical capsules judge)
CONTROLLER_RADII = ("zero", "physical")


def obstacle_motion(n: int = 32, seed: int = 0, duration: float = 5.0, controller_radii: str = "zero") -> dict:
    """Run the same ``n`` seeded intrusions under both DSM variants; return the table.

    The physical link capsules (``[plant.robot] link_radii`` default) judge every contact;
    ``controller_radii``: what the controller assumes, "zero" (the paper) or "physical"
    (``erg.link_radii`` = the same capsules)."""
    from erg_jax.errors import ErgJaxError
    from erg_jax.law import robot as robot_lib

    if controller_radii not in CONTROLLER_RADII:
        raise ErgJaxError(f"controller_radii = {controller_radii!r}: must be one of {CONTROLLER_RADII}")
    assumed = [0.0] * 7 if controller_radii == "zero" else robot_lib.SAFETY_SHIELD_RADII.tolist()
    from erg_jax import config as config_lib
    from erg_jax.batch import stats
    from erg_jax.law import dynamics
    from erg_jax.sim import human, metrics, rollout as simulate

    rows = {}
    keys = jax.random.split(jax.random.key(seed), n)
    for motion in ("static", "velocity"):
        raw = {
            "name": f"intrusions-{motion}",
            "scenario": {"duration": duration},
            "erg": {
                "dsm": ["torque", "joint", "joint_speed", "ee_speed", "sphere", "cylinder", "energy"],
                "nf": ["joint", "sphere", "cylinder"],
                "obstacle_motion": motion,
                "link_radii": assumed,
            },
            "plant": {"backend": "jax"},
        }
        ex = config_lib.build(config_lib.validate(raw), backend="jax")
        pts = dynamics.points(ex.params.model, ex.world.q0)
        hp = human.default_human(np.asarray(pts), ex.dtype)
        hp = dataclasses.replace(
            hp,
            shoulder_center=jnp.asarray([0.72, 0.0, 0.50], ex.dtype),
            shoulder_half=jnp.asarray([0.05, 0.25, 0.05], ex.dtype),
            weights=jnp.asarray([0.0, 1.0, 0.0, 0.0], ex.dtype),  # intrusions only
            peak_speed_min=jnp.asarray(1.5, ex.dtype),
        )
        n_up = ex.shape.n_updates
        motions = jax.vmap(lambda k: human.sample(k, hp, n_up, ex.t_erg))(keys)
        tracks = jax.vmap(lambda m: human.to_obstacles(m, hp))(motions)
        setup = dataclasses.replace(ex.shape, moving_obstacles=True)
        batch = dataclasses.replace(ex.world, obstacles=tracks)
        axes = dataclasses.replace(
            jax.tree.map(lambda _: None, ex.world), obstacles=jax.tree.map(lambda _: 0, tracks)
        )
        rec = jax.jit(jax.vmap(simulate.rollout, in_axes=(None, axes, None, None)), static_argnums=3)(
            ex.params, batch, jax.random.key(0), setup
        )
        dist = np.asarray(rec.contact_dist_min).min(axis=2)  # (n, T): the closest over each period, 1 kHz
        cm = jax.vmap(lambda r: metrics.contact_metrics(
            r, jnp.asarray(human.REGION_MASS, ex.dtype), jnp.asarray(human.REGION_ENERGY_LIMIT, ex.dtype),
            0.02))(rec)
        any_contact = np.asarray(cm["contact_count"]) > 0
        k = int(any_contact.sum())
        moving = np.asarray(cm["contact_robot_moving"]) > 0
        over = np.asarray(cm["contact_energy_ratio_max"]) > 1.0
        rows[motion] = {
            "rollouts": n,
            "contact": stats.rate(k, n),
            "robot_moving_contact": stats.rate_of(moving),
            "energy_over_limit": stats.rate_of(over),
            "energy_ratio_max": float(np.asarray(cm["contact_energy_ratio_max"]).max()),
            "min_distance_mean_m": float(dist.min(axis=1).mean()),
            "contact_time_mean_s": float(np.asarray(cm["contact_time"]).mean()),
            "speed_towards_person_at_onset_max_mps": float(np.asarray(cm["contact_speed_max"]).max()),
            "nonfinite": bool(np.asarray(rec.nonfinite).any()),
        }
    return {"seed": seed, "duration_s": duration, "geometry": config_lib.geometry(ex.config), "variants": rows}


#: Exp 2 (paper Sec. 5.4.1): the mismatch fields that apply to it and the [plant] key each one
#: sets (the sensing_* fields do not apply: Exp 2 has no person to sense).
EXP2_FACTORS = {
    "payload_mass": "plant.robot.payload_mass",
    "payload_com_x": "plant.robot.payload_com[0]",
    "payload_com_y": "plant.robot.payload_com[1]",
    "payload_com_z": "plant.robot.payload_com[2]",
    "friction_scale": "plant.robot.friction_scale",
    "damping": "plant.robot.damping (every joint)",
    "armature": "plant.robot.armature (every joint)",
    "control_latency": "plant.latency",
}

#: How the wall is judged: the paper's joint points and flange against c·p ≤ d, and the
#: physical Panda capsules (the [plant.robot] link_radii default).
EXP2_GEOMETRIES = {"points": [0.0] * 7, "physical": None}


def exp2_overrides(values: dict, base_com=(0.0, 0.0, 0.0)) -> list[str]:
    """The ``--set`` overrides that give the true robot of an Exp 2 config the mismatch
    ``values`` (field of :data:`EXP2_FACTORS` → value in its unit); ``base_com`` (3,) m is
    the config's plant.robot.payload_com, kept on the axes ``values`` does not name."""
    unknown = sorted(set(values) - set(EXP2_FACTORS))
    if unknown:
        raise ErgJaxError(f"mismatch field(s) {unknown} do not apply to Exp 2; allowed: {sorted(EXP2_FACTORS)}")
    out = []
    if "payload_mass" in values:
        out.append(f"plant.robot.payload_mass={float(values['payload_mass'])!r}")
    if any(f"payload_com_{a}" in values for a in "xyz"):
        com = [float(values.get(f"payload_com_{a}", c)) for a, c in zip("xyz", base_com)]
        out.append(f"plant.robot.payload_com={com}")
    if "friction_scale" in values:
        out.append(f"plant.robot.friction_scale={float(values['friction_scale'])!r}")
    for name in ("damping", "armature"):
        if name in values:
            out.append(f"plant.robot.{name}={[float(values[name])] * 7}")
    if "control_latency" in values:
        out.append(f"plant.latency={int(values['control_latency'])}")
    return out


def exp2_variants(ends: bool = True, corners: bool = True) -> dict[str, dict]:
    """The Exp 2 variants (name → the mismatch values of the true robot): ``paper`` (the
    plant is the controller's model), each factor alone at its :data:`~erg_jax.sim.mismatch.REALISTIC`
    nominal value, all of them together; with ``ends`` each factor alone at the low and
    high end of its range; with ``corners`` every corner of the ranges (named
    ``corner <i>``; 2⁷ of them: control_latency's range is the single value 1)."""
    import itertools

    from erg_jax.sim.mismatch import REALISTIC

    preset = {f: REALISTIC[f] for f in EXP2_FACTORS}
    out = {"paper": {}}
    out.update({f: {f: p["nominal"]} for f, p in preset.items()})
    out["all nominal"] = {f: p["nominal"] for f, p in preset.items()}
    if ends:
        for f, p in preset.items():
            if p["min"] != p["max"]:
                out[f"{f} = min"] = {f: p["min"]}
                out[f"{f} = max"] = {f: p["max"]}
    if corners:
        choices = [sorted({p["min"], p["max"]}) for p in preset.values()]
        for i, combo in enumerate(itertools.product(*choices)):
            out[f"corner {i}"] = dict(zip(preset, combo))
    return out


def _wall_row(rec, m: dict, arm, radii, walls, t_erg: float) -> dict:
    """One rollout's wall table row (numpy): ``rec`` its record, ``m`` its metrics (jnp)."""
    from erg_jax.law import dynamics
    from erg_jax.law.geometry import point_radii
    from erg_jax.law.robot import QD_MAX
    from erg_jax.sim import metrics

    wall_min = np.asarray(rec.wall_min).min(axis=1)  # (T,) m: the closest over each period's 1 kHz steps
    k = int(np.argmin(wall_min))
    crossed = np.flatnonzero(wall_min < 0.0)
    # which point is nearest, at the update instant of the period that holds the minimum
    pts = np.asarray(dynamics.points(arm, rec.q[k]))
    per_point = (np.asarray(walls.wall_offset)[:, None] - np.asarray(walls.wall_normal) @ pts.T
                 - np.asarray(point_radii(radii))[None, :]).min(axis=0)
    j = int(np.argmin(per_point))
    t = np.round(np.asarray(rec.t, np.float64), 6)  # k·t_erg, printed to the microsecond
    row = {
        "min_wall_distance_m": float(wall_min[k]),
        "crossing_depth_m": float(max(0.0, -wall_min[k])),
        "closest_period_start_s": float(t[k]),
        "closest_point": "flange" if j == 7 else f"p{j + 1}",
        "crossed_from_s": float(t[crossed[0]]) if crossed.size else None,
        "crossed_until_s": round(float(t[crossed[-1]] + t_erg), 6) if crossed.size else None,
        # 100 Hz samples of the plant state (violation_joint_speed is the 1 kHz excess over the limit)
        "max_joint_speed_ratio": float(np.max(np.abs(np.asarray(rec.qd)) / QD_MAX)),
    }
    js = metrics.to_json(m)
    row.update({name: js[name] for name in js if name.startswith("violation_")})
    row["nonfinite"] = js["nonfinite"]
    return row


def exp2_mismatch(config: str = "configs/exp2.toml", duration: float | None = None, ends: bool = True,
                  corners: bool = True) -> dict:
    """Exp 2 on the true robot: does a realistic model error make it cross the wall, as the
    paper's real robot did (Sec. 5.4.1, Fig. 7: almost 2 cm at t ≈ 4.3 s), and which factor?

    Every variant of :func:`exp2_variants` is one rollout of ``config`` (JAX plant, its dtype),
    judged twice (:data:`EXP2_GEOMETRIES`): the wall against the joint points and the flange
    (link radii 0, as the paper judged it) and against the physical capsules. The controller
    is the same in every variant (its [robot] model never changes); only the plant does.
    ``duration`` (s) shortens the rollouts (it must stay past the config's last reference).
    Returns the table: per variant its mismatch values, the ``--set`` overrides that
    reproduce it with ``erg-jax run`` (plus ``plant.robot.link_radii=[0,0,0,0,0,0,0]`` for
    the points), and one row per geometry (m, s). With ``corners``, ``worst corner`` is the
    corner nearest the wall judged by the points, and ``corner_search`` holds the range of
    the minimum over all corners and how many crossed, per geometry.
    """
    from erg_jax import config as config_lib
    from erg_jax.batch import stats
    from erg_jax.sim import metrics, rollout as simulate
    from erg_jax.sim.mismatch import REALISTIC

    base = ["plant.backend=jax"] + ([f"scenario.duration={float(duration)!r}"] if duration is not None else [])
    cfg0 = config_lib.load(config, base)
    base_com = tuple(cfg0.plant["robot"]["payload_com"])
    variants = exp2_variants(ends=ends, corners=corners)
    runs = []  # (variant, geometry, overrides, Experiment)
    for name, values in variants.items():
        over = exp2_overrides(values, base_com)
        for geo, radii in EXP2_GEOMETRIES.items():
            extra = [] if radii is None else [f"plant.robot.link_radii={radii}"]
            ex = config_lib.build(config_lib.load(config, base + over + extra), backend="jax")
            runs.append((name, geo, over + extra, ex))
    ex0 = runs[0][3]
    for _, _, over, ex in runs:  # one compiled shape, one controller: only the plant and the latency differ
        same_law = jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(a, b, equal_nan=True)), ex.params, ex0.params))
        if ex.shape != ex0.shape or not same_law:
            raise ErgJaxError(f"overrides {over} change the controller or the rollout's shape, not only the plant")
    worlds = jax.tree.map(lambda *xs: jnp.stack(xs), *(ex.world for *_, ex in runs))
    rec = jax.jit(jax.vmap(simulate.rollout, in_axes=(None, 0, None, None)), static_argnums=3)(
        ex0.params, worlds, jax.random.key(0), ex0.shape
    )
    cfg = ex0.config
    m = jax.vmap(lambda r: metrics.summarize(
        r, ex0.ref_start, cfg.metrics["target_tolerance"], ex0.t_erg, ex0.body_mass, ex0.energy_limit,
        cfg.metrics["moving_threshold"]))(rec)
    rows = {}
    for i, (name, geo, over, ex) in enumerate(runs):
        one = lambda x: x[i]  # noqa: E731
        row = _wall_row(jax.tree.map(one, rec), jax.tree.map(one, m), ex.world.plant.arm, ex.world.plant.link_radii,
                        ex.world.obstacles, ex.t_erg)
        entry = rows.setdefault(name, {"mismatch": variants[name], "overrides": exp2_overrides(variants[name], base_com)})
        entry[geo] = row
    table = {k: v for k, v in rows.items() if not k.startswith("corner ")}
    out = {
        "question": "Does Exp 2 cross the wall on a realistically mismatched robot, as the paper's did "
                    "(Sec. 5.4.1, Fig. 7: by almost 2 cm at t = 4.3 s), and which factor does it?",
        "config": str(config),
        "duration_s": cfg.scenario["duration"],
        "plant": {"backend": "jax", "dtype": cfg.plant["dtype"], "dt_s": cfg.plant["dt"]},
        "geometries": {"points": "joint points p1..p7 and the flange against c·p ≤ d (link radii 0, as the paper)",
                       "physical": "the Panda's capsules, plant.robot.link_radii = "
                                   f"{list(cfg0.plant['robot']['link_radii'])} m"},
        "times": "closest_period_start_s: the start of the 10 ms ERG period holding the 1 kHz minimum; "
                 "crossed_from/until_s: the first/last such period with the wall crossed",
        "preset": {f: REALISTIC[f] for f in EXP2_FACTORS},
        "variants": table,
    }
    cs = {k: v for k, v in rows.items() if k.startswith("corner ")}
    if cs:
        search = {"corners": len(cs)}
        for geo in EXP2_GEOMETRIES:
            worst = min(cs, key=lambda k: cs[k][geo]["min_wall_distance_m"])
            best = max(cs, key=lambda k: cs[k][geo]["min_wall_distance_m"])
            search[geo] = {"worst": worst, "worst_mismatch": cs[worst]["mismatch"],
                           "min_wall_distance_m": [cs[worst][geo]["min_wall_distance_m"],
                                                   cs[best][geo]["min_wall_distance_m"]],
                           "crossing": stats.rate(sum(cs[k][geo]["min_wall_distance_m"] < 0.0 for k in cs), len(cs))}
        worst = search["points"]["worst"]
        table["worst corner"] = cs[worst]
        out["corner_search"] = search
    return out


#: The variants of the certification study: overrides on each experiment's config.
CERTIFICATION_VARIANTS = {
    "paper": [],
    "certified": ["erg.terminal='certified'"],
    "certified + step check": ["erg.terminal='certified'", "erg.step_check=true"],
    "certified + step check + sample margin": ["erg.terminal='certified'", "erg.step_check=true",
                                               "erg.sample_margin=true"],
}

#: The horizon as the lever (docs/certified.md): the terminal set only has to hold at the prediction's end, so
#: a longer horizon may let the arm move faster and still arrive there slowly. Horizons of 0.2 (the
#: paper's), 0.4 and 0.6 s at the paper's 2 ms samples, and 0.6 s at 6 ms samples (the horizon's
#: length and the prediction's step as separate knobs: a third of the samples).
HORIZONS = (("0.2 s = 100 x 2 ms", 100, 0.002), ("0.4 s = 200 x 2 ms", 200, 0.002),
            ("0.6 s = 300 x 2 ms", 300, 0.002), ("0.6 s = 100 x 6 ms", 100, 0.006))
HORIZON_VARIANTS = {"paper": [], **{
    f"{name}, horizon {label}": [*over, f"erg.n_pred={n}", f"erg.dt_pred={dt}"]
    for label, n, dt in HORIZONS
    for name, over in (("certified", CERTIFICATION_VARIANTS["certified"]),
                       ("certified + step check", CERTIFICATION_VARIANTS["certified + step check"]))}}

#: Lower damping as the lever (docs/certified.md), Exp 1 with other gains: the torque level that K_D's
#: damping term caps (joints 5 and 6 near 0.12 J with the paper's K_D), raised to each of these by
#: lowering K_D alone.
GAIN_LEVELS = (0.2, 0.3)


def exp1_q_v_path(config, per_segment: int = 101) -> np.ndarray:
    """(n, 7) held references along Exp 1's straight joint-space steps q0 → r1 → r2 → r3, the q_v
    the ERG moves through (its navigation field is the straight attraction away from the joint
    limits' influence, ζ_q): where :func:`gains_variants` asks the torque level to hold."""
    pts = [np.asarray(config.scenario["q0"], np.float64)]
    pts += [np.asarray(r["q"], np.float64) for r in config.scenario["references"]]
    s = np.linspace(0.0, 1.0, per_segment)[:, None]
    return np.concatenate([a + (b - a) * s for a, b in zip(pts[:-1], pts[1:])])


def gains_variants(levels=GAIN_LEVELS) -> dict[str, list[str]]:
    """The paper's law, certified + step check at 0.2 s and at 0.6 s, each with the paper's gains
    and with the K_D of :func:`erg_jax.law.certificate.damping_for_level` for each level of
    ``levels`` along Exp 1's path (K_P unchanged): what lower damping buys the certified law, and
    what it costs the paper's behaviour, side by side (docs/certified.md, lower damping)."""
    import math
    import warnings

    from erg_jax import config as config_lib
    from erg_jax.errors import ErgJaxWarning
    from erg_jax.law import certificate

    with warnings.catch_warnings():  # certified without the step check: the point of the study, not a slip
        warnings.simplefilter("ignore", ErgJaxWarning)
        base = config_lib.load("configs/exp1.toml", CERTIFICATION_VARIANTS["certified"])
        params = config_lib.build(base, backend="jax").params  # the experiment's own (float64, as the config says)
    path = exp1_q_v_path(base)
    laws = {"paper": [], "certified + step check, horizon 0.2 s": CERTIFICATION_VARIANTS["certified + step check"],
            "certified + step check, horizon 0.6 s": [*CERTIFICATION_VARIANTS["certified + step check"], "erg.n_pred=300"]}
    out = {}
    for level in (None, *levels):
        if level is None:
            gains, tag = [], "paper K_D"
        else:
            kd = certificate.damping_for_level(params, path, level)
            # floored to 0.1 mN·m·s/rad: a printed K_D never above the one that holds the level
            gains, tag = [f"pd.kd={[math.floor(float(x) * 1e4) / 1e4 for x in kd]!r}"], f"K_D for {level:g} J"
        for name, over in laws.items():
            out[f"{name}, {tag}"] = [*over, *gains]
    return out


#: The tilted set as the lever (docs/certified.md, a tilted set), W = V − eᵀ diag(ε) M q̇:
#: ε = TILT_FRACTION · K_P,i/K_D,i on the wrist joints 5–7 (0 elsewhere), the fraction of the torque
#: strip's slope that the paper's gains allow. Measured with :func:`erg_jax.law.certificate.tilt_constants`
#: on Exp 1's path: 0.3 gives θ = 0.12, the invariance level 2.9 J and the smallest level along the path
#: 0.127 J against V's 0.116; 0.35 drops the invariance level to 0.11 J (the Coriolis term), and tilting joint 4 too (0.25 of its slope) breaks Ẇ ≤ 0 at e = 0.
TILT_FRACTION = 0.3
TILT_JOINTS = (4, 5, 6)


def tilt_variants(fraction: float = TILT_FRACTION) -> dict[str, list[str]]:
    """Certified + step check at 0.2 s with V's set (the reference: its rows must repeat the gains
    study's), and at 0.2 s and 0.6 s with the tilted set, the paper's gains (docs/certified.md, a tilted set)."""
    from erg_jax.law import settings as settings_lib

    pd = settings_lib.PD
    kp, kd = np.asarray(pd["kp"].default), np.asarray(pd["kd"].default)
    tilt = [round(float(fraction * kp[i] / kd[i]), 4) if i in TILT_JOINTS else 0.0 for i in range(len(kp))]
    check = CERTIFICATION_VARIANTS["certified + step check"]
    return {"certified + step check, horizon 0.2 s": check,
            "certified + step check, horizon 0.2 s, tilted": [*check, f"erg.tilt={tilt!r}"],
            "certified + step check, horizon 0.6 s, tilted": [*check, "erg.n_pred=300", f"erg.tilt={tilt!r}"]}


#: ``erg-jax study certification --variants NAME`` (coarse: the horizon variants at 6 ms samples
#: alone; gains: :func:`gains_variants`, computed when asked for; tilt: :func:`tilt_variants`)
VARIANT_SETS = {"default": CERTIFICATION_VARIANTS, "horizon": HORIZON_VARIANTS,
                "coarse": {k: v for k, v in HORIZON_VARIANTS.items() if "6 ms" in k}, "gains": gains_variants,
                "tilt": tilt_variants}


def exp1_windows(config, window: float) -> list[str]:
    """Overrides that give each of Exp 1's references ``window`` seconds (the paper: 3 s), so a
    slow variant's time to each step is measured whatever it is, up to ``window``."""
    refs = [{"time": 0.5 + i * window, "q": [float(x) for x in r["q"]]} for i, r in enumerate(config.scenario["references"])]
    text = ", ".join(f"{{time = {r['time']!r}, q = {r['q']!r}}}" for r in refs)
    return [f"scenario.references=[{text}]", f"scenario.duration={0.5 + len(refs) * window!r}"]


def _segments(ref_start: np.ndarray, n: int) -> list[tuple[int, int]]:
    """(first, last) update index of each reference's segment."""
    starts = [int(s) for s in ref_start]
    return [(s, (starts[i + 1] if i + 1 < len(starts) else n) - 1) for i, s in enumerate(starts)]


def certification(people: int = 16, seed: int = 5001, variants: dict | None = None,
                  exp1_window: float | None = None, done: dict | None = None, on_variant=None) -> dict:
    """What the certified terminal set and the discrete-time safeguards cost, per variant of
    :data:`CERTIFICATION_VARIANTS`, on the paper's scenarios (JAX plant, the configs' dtype,
    the true robot's capsules judging as everywhere):

    * Exp 1: time to each target (s; None: not within its segment) and the worst violation;
    * Exp 3: the reference gap ‖q_v − q_r‖ (rad) at the end of each segment (the second
      target is behind the wall: the gap is the admissible approximation's distance) and
      the smallest wall distance (m);
    * Exp 6: the tracking error integral (rad·s, mean with its t-interval) and the contact
      rate (k/n, Clopper–Pearson) over ``people`` sampled people (``seed``).

    ``exp1_window``: each Exp 1 reference held that many seconds (:func:`exp1_windows`; None:
    the paper's 3 s). ``done``: rows of variants already measured (an interrupted run's, by
    name), kept where their overrides are the variant's; ``on_variant(table)`` is called after
    each variant (the CLI saves there, so an interrupted study loses one variant at most).
    """
    from erg_jax import config as config_lib
    from erg_jax.sim import rollout as simulate

    variants = CERTIFICATION_VARIANTS if variants is None else variants
    out = {"question": "What do the certified terminal set, the step check and the sample margin cost in "
                       "performance on the paper's scenarios, and do they remove the violations?",
           "plant": "jax", "people": {"count": people, "seed": seed}, "exp1_window_s": exp1_window or 3.0,
           "variants": {}}
    windows = [] if exp1_window is None else exp1_windows(config_lib.load("configs/exp1.toml"), exp1_window)
    run = jax.jit(simulate.rollout, static_argnums=3)
    for name, over in variants.items():
        if done and name in done and done[name].get("overrides") == list(over):
            out["variants"][name] = done[name]
            continue
        out["variants"][name] = _certification_row(over, windows, people, seed, run)
        if on_variant is not None:
            on_variant(out)
    return out


def _certification_row(over, windows: list, people: int, seed: int, run) -> dict:
    """One variant of :func:`certification` (its overrides ``over``) measured: its row. ``run``:
    the jitted rollout the variants share."""
    import warnings

    from erg_jax import config as config_lib
    from erg_jax.batch import evaluate, stats
    from erg_jax.errors import ErgJaxWarning
    from erg_jax.sim import metrics

    row = {"overrides": list(over)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ErgJaxWarning)  # the certified-without-check warning is the point here
        cfgs = {e: config_lib.load(f"configs/{e}.toml", ["plant.backend=jax", *(windows if e == "exp1" else []),
                                                          *over]) for e in ("exp1", "exp3", "exp6")}
    for e in ("exp1", "exp3"):
        ex = config_lib.build(cfgs[e], backend="jax")
        rec = run(ex.params, ex.world, jax.random.key(0), ex.shape)
        m = metrics.to_json(metrics.summarize(rec, ex.ref_start, cfgs[e].metrics["target_tolerance"], ex.t_erg,
                                              ex.body_mass, ex.energy_limit, cfgs[e].metrics["moving_threshold"]))
        worst = {k: m[k] for k in m if k.startswith("violation_") and m[k] > 0}
        if e == "exp1":
            row["exp1"] = {"time_to_target_s": m["time_to_target"], "violations": worst,
                           "tracking_error_integral": m["tracking_error_integral"], "nonfinite": m["nonfinite"]}
        else:
            q_v, q_r = np.asarray(rec.q_v), np.asarray(rec.q_r)
            gaps = [float(np.linalg.norm(q_v[b] - q_r[b])) for _, b in _segments(ex.ref_start, q_v.shape[0])]
            row["exp3"] = {"reference_gap_rad": gaps, "min_wall_distance_m": float(np.asarray(rec.wall_min).min()),
                           "violations": worst, "nonfinite": m["nonfinite"]}
    ex = config_lib.build(cfgs["exp6"], backend="jax")
    ex, tracks, keys = config_lib.sample_people(ex, {"count": people, "seed": seed,
                                                     "weights": [0.5, 0.2, 0.15, 0.15]})
    params = jax.tree.map(lambda x: x[None], ex.params)
    res = evaluate.evaluate(ex, params, tracks, keys, chunk=min(people, 16))
    track = np.asarray(res["tracking_error_integral"])[0]
    contact = np.asarray(res["contact_time"])[0] > 0
    row["exp6"] = {"tracking_error_integral": stats.mean(track), "contact": stats.rate(int(contact.sum()), people),
                   "nonfinite": stats.rate(int(np.asarray(res["nonfinite"])[0].sum()), people),
                   "violations": {k: float(np.asarray(v).max()) for k, v in res.items()
                                  if k.startswith("violation_") and float(np.asarray(v).max()) > 0}}
    return row
