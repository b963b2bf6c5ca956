"""Rerun recordings of the worst rollouts of a sweep results folder (or a falsifier's:
``erg-jax falsify`` writes the same tables, its worlds' parameters as ``world.*`` columns).

``viz(folder, by, worst)`` ranks the rollouts of ``folder/metrics.parquet`` by
one metric, re-simulates each of the ``worst`` alone from its setting and seed
(:func:`erg_jax.batch.replay.replay`), checks the result against the stored metrics and
writes one ``.rrd`` per rollout plus ``index.json``:

- ``world/robot``: the arm as link capsules in a transform hierarchy driven by
  q (``link1/…/link7``, each a :class:`rerun.Transform3D` relative to its
  parent); ``world/applied`` (q_v) and ``world/target`` (q_r) the same,
  translucent; the payload at the flange; the target flange pose as axes.
- ``world/people``: spheres and capsules (moving tracks or static);
  ``world/sensed``: the same as the controller saw them under sensing delay or
  noise (wireframe); walls as
  translucent squares; ``world/closest``: the closest-point line from the arm
  to each obstacle, coloured by margin (red: contact, orange: inside δ,
  yellow: inside ζ, green: clear); ``world/contacts``: contact onsets with
  their ISO/TS 15066 energy ratio.
- ``plots``: q, q_v, q_r per joint; Δ, min(Δ_T, Δ_V) and each κ-scaled DSM
  term; distances to each obstacle; |τ|/τ_max per joint against 1. ``log``:
  which term sets Δ, each time that changes; contact onsets; a mismatch.
- ``summary``: the rollout's identity, its parameters and stored against
  re-computed metrics (a mismatch is said there and in ``log``).

One timeline, ``time``, in seconds. A blueprint lays the views out.
"""

from __future__ import annotations

import functools
import json
import math
import pathlib

import numpy as np

from erg_jax import files
from erg_jax.batch.results import report
from erg_jax.errors import ErgJaxError
from erg_jax.law import dynamics, geometry
from erg_jax.law.params import DSM_TERMS
from erg_jax.sim import metrics

__all__ = ["viz", "worst_rollouts", "record", "LOWEST", "TIMELINE"]

TIMELINE = "time"
#: Metrics for which the smallest value is the worst; the others rank highest first.
LOWEST = ("min_distance", "min_wall_distance", "min_dsm", "plant_margin", "guarded_margin", "harm_margin",
          "moving_contact_margin", "energy_margin")
#: Metrics for which "never" (NaN) is the worst value rather than no value.
NAN_IS_WORST = report.NAN_IS_WORST
#: Columns of metrics.parquet that identify a rollout rather than measure it.
_ID_COLUMNS = ("param_set", "scenario", "human_seed")

_ROBOTS = {  # entity, record field, RGBA
    "robot": ("q", (90, 110, 140, 255)),
    "applied": ("q_v", (60, 160, 230, 90)),
    "target": ("q_r", (240, 190, 60, 70)),
}
_MARGIN_COLORS = {"contact": (230, 30, 30, 255), "delta": (245, 130, 20, 255), "zeta": (235, 215, 40, 255),
                  "clear": (60, 190, 90, 255)}
_PERSON = (230, 80, 200, 120)  # the paper's magenta, translucent
_WALL = (150, 150, 160, 60)
_MIN_VISUAL_RADIUS = 0.012  # m: links of zero radius are drawn as thin capsules


def _metric_columns(cols: dict) -> list[str]:
    out = []
    for k, v in cols.items():
        # ids, swept knobs, a falsifier's world parameters and unit-cube points, search bookkeeping
        if k in _ID_COLUMNS or k.startswith(("erg.", "pd.", "robot.", "human.", "world.", "u.", "search.")):
            continue
        if len(v) and all(x is None or isinstance(x, (int, float, bool, np.integer, np.floating)) for x in v[:1]):
            out.append(k)
    return sorted(out)


def worst_rollouts(folder, by: str, worst: int) -> list[dict]:
    """The ``worst`` rollouts of a sweep folder by metric ``by``: dicts with rank,
    param_set, scenario and value, worst first."""
    import pyarrow.parquet as pq

    from erg_jax.batch.results import store

    folder = pathlib.Path(folder)
    if not isinstance(worst, int) or isinstance(worst, bool) or worst < 1:
        raise ErgJaxError(f"--worst = {worst!r}: must be an integer ≥ 1")
    path = folder / "metrics.parquet"
    store.manifest(folder, store.RESULTS)  # a sweep's (or falsifier's) folder, or a named error
    if not path.is_file():
        raise ErgJaxError(f"{folder}: the sweep is not complete (no metrics.parquet); run it again with --resume")
    cols = pq.read_table(path).to_pydict()
    allowed = _metric_columns(cols)
    if by not in allowed:
        raise ErgJaxError(f"--by = {by!r}: not a metric of {path}; allowed: {', '.join(allowed)}")
    x = np.array([np.nan if v is None else float(v) for v in cols[by]], np.float64)
    lowest = by in LOWEST
    key = x if lowest else -x
    if by in NAN_IS_WORST:
        key = np.where(np.isnan(x), -np.inf, key)
    else:
        key = np.where(np.isnan(x), np.inf, key)
    order = [i for i in np.argsort(key, kind="stable") if np.isfinite(key[i]) or (by in NAN_IS_WORST and np.isnan(x[i]))]
    if not order:
        raise ErgJaxError(f"--by = {by!r}: no rollout of {path} has a finite value of it (e.g. no people or walls)")
    return [{"rank": r + 1, "param_set": int(cols["param_set"][i]), "scenario": int(cols["scenario"][i]),
             "value": None if np.isnan(x[i]) else float(x[i]), "direction": "lowest" if lowest else "highest"}
            for r, i in enumerate(order[:worst])]


def _stored_metrics(folder: pathlib.Path, param_set: int, scenario: int) -> dict:
    import pyarrow.parquet as pq

    cols = pq.read_table(folder / "metrics.parquet").to_pydict()
    rows = [i for i in range(len(cols["param_set"]))
            if cols["param_set"][i] == param_set and cols["scenario"][i] == scenario]
    i = rows[0]
    return {k: cols[k][i] for k in _metric_columns(cols)}


def compare(stored: dict, recomputed: dict, rtol: float = 1e-6) -> list[str]:
    """Names (with both values) of the metrics that differ beyond ``rtol``."""
    bad = []
    for k, want in stored.items():
        if k not in recomputed:
            continue
        got = recomputed[k]
        # metrics.json writes non-finite values as null; compare them as "no finite value"
        w = None if want is None or not math.isfinite(float(want)) else float(want)
        g = None if got is None or not math.isfinite(float(got)) else float(got)
        if w is None and g is None:
            continue
        if w is None or g is None:
            bad.append(f"{k}: stored {want}, re-computed {got}")
        elif abs(w - g) > rtol * max(1.0, abs(w)):
            bad.append(f"{k}: stored {w:.9g}, re-computed {g:.9g}")
    return bad


# --------------------------------------------------------------------------- geometry of the scene


def arm_frames(model, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The controller's forward kinematics (:func:`erg_jax.law.dynamics.kinematics`) over
    time: (T, 8, 3) m joint points p1..p7 and the flange, (T, 7, 3, 3) link orientations
    in the base frame, at q (T, 7) rad."""
    import jax.numpy as jnp

    kin = _compiled().frames(model, jnp.asarray(q, np.asarray(model.joint_pos).dtype))
    return np.asarray(kin.points, np.float64), np.asarray(kin.rot, np.float64)


def local_rotations(rot: np.ndarray) -> np.ndarray:
    """(T, 7, 3, 3) rotation of link frame i relative to frame i−1 (R_{i−1}ᵀ R_i), from the
    base-frame orientations ``rot`` (T, 7, 3, 3) of :func:`arm_frames`."""
    parent = np.concatenate([np.broadcast_to(np.eye(3), rot[:, :1].shape), rot[:, :-1]], axis=1)
    return np.einsum("tjba,tjbc->tjac", parent, rot)


def quaternions_xyzw(v: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions taking +z onto each direction v (..., 3), in rerun's
    (x, y, z, w) order: :func:`erg_jax.law.geometry.quat_z_to` gives MuJoCo's
    (w, x, y, z), rolled by one."""
    import jax.numpy as jnp

    v = np.asarray(v, np.float64)
    flat = v.reshape(-1, 3)
    if flat.shape[0] == 0:
        return np.zeros(v.shape[:-1] + (4,))
    wxyz = np.asarray(_compiled().quaternions(jnp.asarray(flat)), np.float64)
    return np.roll(wxyz, -1, axis=-1).reshape(v.shape[:-1] + (4,))


def wall_lines(pts: np.ndarray, radii: np.ndarray, normal: np.ndarray, offset: np.ndarray):
    """For each time, the line from the arm's joint point nearest the wall c·x ≤ d (by
    surface distance: the point's radius is :func:`erg_jax.law.geometry.point_radii` of
    the link radii ``radii`` (7,), as in the DSM's wall margin) to its foot on the wall.

    pts: (T, 8, 3) m; normal c: (T, 3); offset d: (T,) m.
    Returns (lines (T, 2, 3), index of the point (T,)): on the admissible side a line's
    length minus that point's radius is the wall distance the rollout records.
    """
    import jax.numpy as jnp

    r_pt = np.asarray(geometry.point_radii(jnp.asarray(np.asarray(radii, np.float64))), np.float64)
    plane = offset[:, None] - np.einsum("tpa,ta->tp", pts, normal)  # (T, 8) m, point to wall
    i = np.argmin(plane - r_pt[None, :], axis=1)
    t = np.arange(pts.shape[0])
    start = pts[t, i]
    return np.stack([start, start + plane[t, i][:, None] * normal], axis=1), i


def closest_points(pts, radii, start, end) -> np.ndarray:
    """(T, K, 2, 3): for each time and obstacle segment ``start``–``end`` (T, K, 3) (a
    sphere: start = end), the closest points on the arm's nearest link (by surface
    distance, link radii ``radii`` (7,)) and on the obstacle's axis; ``pts`` (T, 8, 3)."""
    import jax.numpy as jnp

    if start.shape[1] == 0:
        return np.zeros(start.shape[:2] + (2, 3))
    f = _compiled().closest
    return np.asarray(f(jnp.asarray(pts), jnp.asarray(start), jnp.asarray(end), jnp.asarray(radii)), np.float64)


@functools.cache
def _compiled():
    """The scene's geometry functions, jitted once per process: a ``jax.jit`` of a fresh ``vmap``
    (or closure) is traced and compiled again at every call, and a recording calls these for
    each of its rollouts."""
    import types

    import jax
    import jax.numpy as jnp

    def one(p8, a, b, radii):
        _, _, pa, pb = jax.vmap(lambda s0, s1: geometry.closest_segment_segment(s0, s1, a, b))(p8[:-1], p8[1:])
        k = jnp.argmin(jnp.linalg.norm(pa - pb, axis=-1) - radii)
        return jnp.stack([pa[k], pb[k]])

    return types.SimpleNamespace(
        frames=jax.jit(jax.vmap(dynamics.kinematics, in_axes=(None, 0))),
        quaternions=jax.jit(jax.vmap(geometry.quat_z_to)),
        closest=jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0, None)), in_axes=(0, 0, 0, None))))


def _margin_color(d: float, zeta: float, delta: float):
    if d < 0:
        return _MARGIN_COLORS["contact"]
    if d < delta:
        return _MARGIN_COLORS["delta"]
    if d < zeta:
        return _MARGIN_COLORS["zeta"]
    return _MARGIN_COLORS["clear"]


def _obstacles_per_step(obstacles, n: int, moving: bool) -> dict:
    """numpy arrays with a leading (T,) axis, whether the scenario's obstacles move or not."""
    out = {}
    for k, v in vars(obstacles).items():
        a = np.asarray(v, np.float64)
        out[k] = a[:n] if moving else np.broadcast_to(a, (n,) + a.shape)
    return out


def _blueprint():
    import rerun.blueprint as rrb

    joints = [rrb.TimeSeriesView(origin=f"/plots/joint{j}", name=f"joint {j}: q, q_v, q_r (rad)") for j in range(1, 8)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="/world", name="robot, people, walls"),
                rrb.TextDocumentView(origin="/summary", name="summary"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.Tabs(*joints, name="joints"),
                rrb.TimeSeriesView(origin="/plots/dsm", name="Δ and its terms (κ-scaled)"),
                rrb.TimeSeriesView(origin="/plots/distance", name="distance to each obstacle (m)"),
                rrb.TimeSeriesView(origin="/plots/torque", name="|τ| / τ_max per joint"),
                rrb.TextLogView(origin="/log", name="events"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


# --------------------------------------------------------------------------- one recording


def record(path, ex, sc, rec, *, title: str, summary_md: str, mismatch: list[str], key=None,
           application_id="erg_jax") -> None:
    """Write one rollout (experiment ``ex``, scenario ``sc``, record ``rec``; ``key`` the
    rollout's key, for the sensed obstacles under sensing delay or noise) as ``path`` (.rrd)."""
    import jax
    import rerun as rr

    p = jax.tree.map(np.asarray, ex.params)
    r = {k: np.asarray(v, np.float64) for k, v in vars(rec).items()}
    t = r["t"]
    n = t.shape[0]
    model = p.model
    radii = np.asarray(ex.world.plant.link_radii, np.float64)  # the true robot's capsules, as the metrics
    stream = rr.RecordingStream(application_id, recording_id=pathlib.Path(path).stem)
    stream.set_log_time_enabled(False)  # one timeline: simulated time in seconds
    stream.set_log_tick_enabled(False)
    stream.save(str(path), default_blueprint=_blueprint())
    time = [rr.TimeColumn(TIMELINE, duration=t)]
    stream.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # the three arms: a transform hierarchy driven by q, q_v, q_r
    joint_pos = np.asarray(model.joint_pos, np.float64)
    flange = np.asarray(model.flange_pos, np.float64)
    frames = {field: arm_frames(model, r[field]) for field, _ in _ROBOTS.values()}  # (points, rotations)
    link_end = np.concatenate([joint_pos[1:], flange[None]])  # (7, 3): link i's far end in frame i
    link_quat = quaternions_xyzw(link_end)
    for name, (field, color) in _ROBOTS.items():
        local = local_rotations(frames[field][1])
        parent = f"/world/{name}"
        for i in range(7):
            ent = f"{parent}/link{i + 1}"
            stream.send_columns(ent, indexes=time, columns=rr.Transform3D.columns(
                translation=np.broadcast_to(joint_pos[i], (n, 3)), mat3x3=local[:, i]))
            stream.log(f"{ent}/shape", rr.Capsules3D(
                lengths=[float(np.linalg.norm(link_end[i]))], radii=[max(float(radii[i]), _MIN_VISUAL_RADIUS)],
                translations=[[0.0, 0.0, 0.0]], quaternions=[link_quat[i]], colors=[color],
                labels=[f"{name} link {i + 1}"]), static=True)
            parent = ent
        if name == "robot":
            pay = ex.config.robot["payload_mass"]
            if pay > 0:
                com = flange + np.asarray(ex.config.robot["payload_com"], np.float64)
                stream.log(f"{parent}/payload", rr.Ellipsoids3D(
                    centers=[com], half_sizes=[[0.05, 0.05, 0.05]], colors=[(200, 120, 60, 255)],
                    labels=[f"payload {pay:g} kg"], fill_mode="solid"), static=True)

    # the target flange pose and the flange's path
    pts_r, rot_r = frames["q_r"]
    stream.send_columns("/world/target_pose", indexes=time, columns=rr.Transform3D.columns(
        translation=pts_r[:, -1], mat3x3=rot_r[:, -1]))
    stream.log("/world/target_pose", rr.TransformAxes3D(0.12), static=True)
    stream.log("/world/flange_path", rr.LineStrips3D([r["ee_pos"]], colors=[(90, 110, 140, 255)], radii=[0.003]),
               static=True)

    # walls, people, closest-point lines, contacts
    moving = ex.shape.moving_obstacles
    obs = _obstacles_per_step(sc.obstacles, n, moving)
    n_wall, n_sph, n_cap = obs["wall_offset"].shape[1], obs["sphere_radius"].shape[1], obs["capsule_radius"].shape[1]
    pts_q = frames["q"][0]
    for j in range(n_wall):
        nrm, off = obs["wall_normal"][0, j], float(obs["wall_offset"][0, j])
        x = np.array([0.3, 0.0, 0.5])
        c = x - (nrm @ x - off) * nrm
        u = np.cross(nrm, [0.0, 0.0, 1.0] if abs(nrm[2]) < 0.9 else [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(nrm, u)
        h = 0.8
        quad = [c - h * u - h * v, c + h * u - h * v, c + h * u + h * v, c - h * u + h * v]
        stream.log(f"/world/walls/wall{j + 1}", rr.Mesh3D(vertex_positions=quad, triangle_indices=[[0, 1, 2], [0, 2, 3]],
                                                        albedo_factor=_WALL), static=True)
    zeta = {"wall": float(p.zeta_w), "sphere": float(p.zeta_s), "capsule": float(p.zeta_c)}
    delta = {"wall": float(p.delta_w), "sphere": float(p.delta_s), "capsule": float(p.delta_c)}
    body_mass = np.asarray(ex.body_mass, np.float64)
    energy_limit = np.asarray(ex.energy_limit, np.float64)
    dist = np.concatenate([r["sphere_dist"], r["capsule_dist"]], axis=1)
    v_towards = np.maximum(r["contact_speed"], 0.0)
    ratio = metrics.energy_ratio(v_towards, r["contact_mass"], body_mass[None, :], energy_limit[None, :])
    onset = r["contact_onsets"] > 0  # onsets at 1 kHz within each period (speed and mass at the first)

    sensed = None
    delay = int(np.asarray(sc.sensing_delay))
    noisy = float(np.asarray(sc.sensing_noise)) > 0 or delay > 0
    if moving and noisy and key is not None and n_sph + n_cap:
        import jax.numpy as jnp

        from erg_jax.sim import rollout as simulate

        seen = jax.vmap(lambda k: simulate.sensed(sc.obstacles, k, delay, sc.sensing_noise, key))(
            jnp.arange(n))
        sensed = {k: np.asarray(v, np.float64) for k, v in vars(seen).items()}

    cap_quat = {id(o): quaternions_xyzw(o["capsule_end"] - o["capsule_start"]) for o in (obs, sensed) if o is not None}

    def people(k, static, o=obs, root="/world/people", color=_PERSON, fill="solid"):
        if n_sph:
            stream.log(f"{root}/spheres", rr.Ellipsoids3D(
                centers=o["sphere_center"][k], half_sizes=np.repeat(o["sphere_radius"][k][:, None], 3, 1),
                colors=[color] * n_sph, fill_mode=fill), static=static)
        if n_cap:
            seg = o["capsule_end"][k] - o["capsule_start"][k]
            stream.log(f"{root}/capsules", rr.Capsules3D(
                lengths=np.linalg.norm(seg, axis=1), radii=o["capsule_radius"][k],
                translations=o["capsule_start"][k], quaternions=cap_quat[id(o)][k],
                colors=[color] * n_cap, fill_mode=fill), static=static)

    if not moving:
        people(0, True)
    near_sph = closest_points(pts_q, radii, obs["sphere_center"], obs["sphere_center"])
    near_cap = closest_points(pts_q, radii, obs["capsule_start"], obs["capsule_end"])
    near_wall = [wall_lines(pts_q, radii, obs["wall_normal"][:, j], obs["wall_offset"][:, j])[0] for j in range(n_wall)]
    for k in range(n):
        stream.set_time(TIMELINE, duration=float(t[k]))
        if moving:
            people(k, False)
        if sensed is not None:  # what the controller saw (delayed, noisy)
            people(k, False, sensed, "/world/sensed", (40, 40, 40, 255), "majorwireframe")
        strips, colors, labels = [], [], []
        for j in range(n_wall):
            strips.append(near_wall[j][k])
            colors.append(_margin_color(float(r["wall_dist"][k, j]), zeta["wall"], delta["wall"]))
            labels.append(f"wall {j + 1}: {r['wall_dist'][k, j]:.3f} m")
        for j in range(n_sph):
            strips.append(near_sph[k, j])
            colors.append(_margin_color(float(r["sphere_dist"][k, j]), zeta["sphere"], delta["sphere"]))
            labels.append(f"sphere {j + 1}: {r['sphere_dist'][k, j]:.3f} m")
        for j in range(n_cap):
            strips.append(near_cap[k, j])
            colors.append(_margin_color(float(r["capsule_dist"][k, j]), zeta["capsule"], delta["capsule"]))
            labels.append(f"capsule {j + 1}: {r['capsule_dist'][k, j]:.3f} m")
        if strips:
            stream.log("/world/closest", rr.LineStrips3D(strips, colors=colors, labels=labels, radii=[0.004]))
            if dist.shape[1] and onset[k].any():
                where = [strips[n_wall + j][1] for j in np.flatnonzero(onset[k])]
                text = [f"contact {'sphere' if j < n_sph else 'capsule'} {j + 1 if j < n_sph else j - n_sph + 1}: "
                        f"E/E_max = {ratio[k, j]:.3g}, v = {v_towards[k, j]:.3f} m/s" for j in np.flatnonzero(onset[k])]
                stream.log("/world/contacts", rr.Points3D(where, radii=[0.025], colors=[_MARGIN_COLORS["contact"]],
                                                          labels=text))
                for s in text:
                    stream.log("/log", rr.TextLog(f"t = {t[k]:.2f} s: {s}", level="WARN"))

    # time series
    for j in range(7):
        for field in ("q", "q_v", "q_r"):
            stream.send_columns(f"/plots/joint{j + 1}/{field}", indexes=time,
                                columns=rr.Scalars.columns(scalars=r[field][:, j]))
    stream.send_columns("/plots/dsm/applied", indexes=time, columns=rr.Scalars.columns(scalars=r["delta"]))
    stream.send_columns("/plots/dsm/raw", indexes=time, columns=rr.Scalars.columns(scalars=r["delta_raw"]))
    for i, name in enumerate(DSM_TERMS):
        col = r["dsm_terms"][:, i]
        if np.isfinite(col).any():  # a switched-off term is +inf throughout
            stream.send_columns(f"/plots/dsm/{name}", indexes=time, columns=rr.Scalars.columns(scalars=col))
    for field, label in (("wall_dist", "wall"), ("sphere_dist", "sphere"), ("capsule_dist", "capsule")):
        for j in range(r[field].shape[1]):
            stream.send_columns(f"/plots/distance/{label}{j + 1}", indexes=time,
                                columns=rr.Scalars.columns(scalars=r[field][:, j]))
    # which term sets Δ when: an event each time the smallest κ-scaled term changes
    terms = np.where(np.isfinite(r["dsm_terms"]), r["dsm_terms"], np.inf)
    if np.isfinite(terms).any():
        active = np.argmin(terms, axis=1)
        for k in np.flatnonzero(np.concatenate([[True], active[1:] != active[:-1]])):
            stream.set_time(TIMELINE, duration=float(t[k]))
            stream.log("/log", rr.TextLog(f"t = {t[k]:.2f} s: Δ set by the {DSM_TERMS[active[k]]} term "
                                          f"({terms[k, active[k]]:.3g})", level="DEBUG"))
    alld = np.concatenate([r["wall_dist"], dist], axis=1)
    if alld.shape[1]:
        stream.send_columns("/plots/distance/min", indexes=time, columns=rr.Scalars.columns(scalars=alld.min(axis=1)))
    tau_max = np.asarray(p.tau_max, np.float64)
    for j in range(7):
        stream.send_columns(f"/plots/torque/joint{j + 1}", indexes=time,
                            columns=rr.Scalars.columns(scalars=np.abs(r["tau_cmd"][:, j]) / tau_max[j]))
    stream.send_columns("/plots/torque/limit", indexes=time, columns=rr.Scalars.columns(scalars=np.ones(n)))
    stream.log("/plots/torque/limit", rr.SeriesLines(colors=[(230, 30, 30)], names=["limit"]), static=True)
    for field, style in (("q", 2.0), ("q_v", 1.0), ("q_r", 0.5)):
        for j in range(7):
            stream.log(f"/plots/joint{j + 1}/{field}", rr.SeriesLines(names=[field], widths=[style]), static=True)

    stream.log("/summary", rr.TextDocument(summary_md, media_type="text/markdown"), static=True)
    stream.set_time(TIMELINE, duration=0.0)
    if mismatch:
        stream.log("/log", rr.TextLog("re-simulated metrics differ from the stored ones: " + "; ".join(mismatch),
                                      level="ERROR"))
    else:
        stream.log("/log", rr.TextLog(f"{title}: re-simulated metrics equal the stored ones", level="INFO"))
    stream.flush()
    stream.disconnect()


def _summary_markdown(title, folder, entry, params, stored, recomputed, mismatch) -> str:
    lines = [f"# {title}", "", f"param set {entry['param_set']}, scenario {entry['scenario']}: "
             f"`erg-jax replay {folder} --param-set {entry['param_set']} --scenario {entry['scenario']}`", ""]
    if mismatch:
        lines += ["**The re-simulated metrics differ from the stored ones:**", ""] + [f"- {m}" for m in mismatch] + [""]
    else:
        lines += ["The re-simulated metrics equal the stored ones.", ""]
    if params:
        lines += ["| parameter | value |", "|---|---|"] + [f"| {k} | {v:.6g} |" for k, v in params.items()] + [""]
    lines += ["| metric | stored | re-computed |", "|---|---|---|"]
    fmt = lambda x: "null (non-finite)" if x is None else (f"{x:.6g}" if isinstance(x, float) else str(x))  # noqa: E731
    lines += [f"| {k} | {fmt(stored[k])} | {fmt(recomputed.get(k))} |" for k in sorted(stored)]
    return "\n".join(lines) + "\n"


def viz(folder, by: str, worst: int = 3, out=None, spawn: bool = False, quiet: bool = False) -> list[dict]:
    """Recordings of the ``worst`` rollouts of sweep ``folder`` by metric ``by``.

    Writes ``out`` (default ``folder/viz``)/``<by>-<rank>-p<P>-s<S>.rrd`` and
    ``index.json``; returns the index entries (with ``match``: whether the
    re-simulation reproduced the stored metrics). Recordings in ``folder/viz`` are linked
    from the folder's reports: its report.md and report.html, where they exist, are
    written again (:func:`erg_jax.app.page.refresh`)."""
    from erg_jax import provenance
    from erg_jax.batch import replay

    folder = pathlib.Path(folder)
    picks = worst_rollouts(folder, by, worst)  # validates before any compilation
    out = folder / "viz" if out is None else pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    man = json.loads((folder / "manifest.json").read_text())
    values = man["parameters"]
    entries = []
    for e in picks:
        ex, sc, key, rec, recomputed = replay.replay(folder, e["param_set"], e["scenario"])
        stored = _stored_metrics(folder, e["param_set"], e["scenario"])
        mismatch = compare(stored, recomputed)
        params = {k: float(v[e["param_set"]]) for k, v in values.items()}
        title = f"{pathlib.Path(man.get('sweep_file') or man['config']).stem}: worst {e['rank']} by {by} ({e['direction']}) = {'never' if e['value'] is None else format(e['value'], '.4g')}"
        path = out / f"{by}-{e['rank']}-p{e['param_set']}-s{e['scenario']}.rrd"
        record(path, ex, sc, rec, title=title, summary_md=_summary_markdown(title, folder, e, params, stored, recomputed, mismatch),
               mismatch=mismatch, key=key)
        entries.append({**e, "by": by, "file": path.name, "match": not mismatch, "mismatch": mismatch,
                        "parameters": params})
        if not quiet:
            print(f"{path}  ({by} = {e['value']}; {'matches the stored metrics' if not mismatch else 'MISMATCH: ' + '; '.join(mismatch)})",
                  flush=True)
    index_path = out / "index.json"
    old = json.loads(index_path.read_text())["recordings"] if index_path.is_file() else []
    names = {x["file"] for x in entries}
    index = {"folder": str(folder), "date": provenance.now_utc(),
             "recordings": [x for x in old if x["file"] not in names] + entries}
    files.write_json(index_path, index)
    if out.resolve() == (folder / "viz").resolve():  # the folder's reports link its recordings: written again
        from erg_jax.app import page

        for path in page.refresh(folder):
            if not quiet:
                print(f"refreshed {path}", flush=True)
    if spawn and entries:
        import shutil
        import subprocess

        exe = shutil.which("rerun")
        if exe is None:
            print("--spawn: no rerun viewer on this machine; open the files elsewhere with `rerun FILE.rrd`")
        else:
            subprocess.Popen([exe, *[str(out / x["file"]) for x in entries]], start_new_session=True)
    return entries
