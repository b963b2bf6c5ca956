"""The person sampler as it was before its unit cube (``human.sample`` drew from nine subkeys of
its key): the reference the cube map is tested against (tests/sim/test_human.py).

Written apart from erg_jax.sim.human, from the formulas its docstrings state, in numpy (float64),
so that a fault in the module's motion helpers (the rest pose, the two-link elbow, the minimum-jerk
phase, the durations the speed caps set, the assembly of the tracks) is not repeated here. Only the
nine draws are JAX's (``jax.random`` of the key's subkeys): they are what "the same key gives the
same motion" means. Vectorised over a batch of keys.
"""

import jax
import jax.numpy as jnp
import numpy as np

#: the wrist at rest relative to its shoulder (m): in front (−x) and below
REST = np.array([-0.12, 0.0, -0.48])
#: the wrist is pulled in along the shoulder–wrist line beyond this fraction of full reach
MAX_STRETCH = 0.95
#: phase samples that bound a path's speed, and the share of the cap the bound may use
N_PHASE, CAP_SHARE = 1025, 0.97
#: peak slope of the minimum-jerk profile 10 s³ − 15 s⁴ + 6 s⁵ (at s = 1/2)
PEAK_SLOPE = 1.875


def _draws(keys, hp) -> dict:
    """The nine subkeys' draws of each key (K keys): numpy arrays."""
    dtype = hp.shoulder_center.dtype
    n_seg = hp.robot_points.shape[0] - 1

    def one(key):
        k = jax.random.split(key, 9)
        u = lambda kk, shape=(): jax.random.uniform(kk, shape, dtype)  # noqa: E731
        return {"shoulder": u(k[0], (3,)), "family": jax.random.categorical(k[1], jnp.log(hp.weights)),
                "target": u(k[2], (3,)), "segment": jax.random.randint(k[3], (), 0, n_seg), "along": u(k[4]),
                "peak": u(k[5]), "lean": u(k[6]), "start": u(k[7]), "dwell": u(k[8])}

    return {k: np.asarray(v) for k, v in jax.jit(jax.vmap(one))(keys).items()}


def min_jerk(s):
    s = np.clip(s, 0.0, 1.0)
    return 10.0 * s**3 - 15.0 * s**4 + 6.0 * s**5


def elbow(shoulder, wrist, upper, fore):
    """(elbow, wrist) (..., 3) of a two-link arm of lengths ``upper`` and ``fore``: the elbow on the
    circle of the two spheres' intersection, at its lowest point (its offset from the shoulder–wrist
    line along −z made perpendicular to that line; along +y where the line is vertical); the wrist
    pulled in to MAX_STRETCH of full reach (and kept 1 mm beyond |upper − fore|)."""
    d_vec = wrist - shoulder
    d = np.linalg.norm(d_vec, axis=-1, keepdims=True)
    u = d_vec / np.maximum(d, 1e-9)
    d = np.clip(d, abs(upper - fore) + 1e-3, MAX_STRETCH * (upper + fore))
    wrist = shoulder + d * u
    along = (upper**2 - fore**2 + d**2) / (2.0 * d)  # the law of cosines: the elbow's foot on the line
    height = np.sqrt(np.maximum(upper**2 - along**2, 0.0))
    down = np.array([0.0, 0.0, -1.0]) + u[..., 2:3] * u  # −z less its component along u, −u_z u
    side = np.array([0.0, 1.0, 0.0]) - u[..., 1:2] * u
    n = np.where(np.linalg.norm(down, axis=-1, keepdims=True) > 1e-3, down, side)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    return shoulder + along * u + height * n, wrist


def _duration(points, nominal, cap):
    """The shortest duration ≥ nominal at which points (K, N_PHASE, P, 3), a path sampled at the
    minimum-jerk phase of N_PHASE equally spaced s, moves no point faster than CAP_SHARE · cap."""
    ds = 1.0 / (N_PHASE - 1)
    peak = np.linalg.norm(np.diff(points, axis=1), axis=-1).max(axis=(1, 2)) / ds
    return np.maximum(nominal, peak / (CAP_SHARE * cap))


def _phase(t, start, duration, dwell):
    """Out (0 → 1), hold ``dwell``, back (1 → 0): (K, T)."""
    return min_jerk((t - start) / duration) - min_jerk((t - start - duration - dwell) / duration)


def draws_before_the_cube(keys, hp, n_steps: int, dt: float) -> dict:
    """What the sampler drew from each of ``keys`` (K,), as ``human.draws`` names it: shoulder,
    family, target (the reach target, or the intrusion's aim 10 cm beyond a point of a segment of
    robot_points), peak, lean, start, dwell (numpy, (K, ...))."""
    f = lambda x: np.asarray(x, np.float64)  # noqa: E731
    r = _draws(keys, hp)
    shoulder = f(hp.shoulder_center) + f(hp.shoulder_half) * (2.0 * r["shoulder"] - 1.0)
    rest = shoulder + REST
    family = r["family"]
    reach = f(hp.target_center) + f(hp.target_half) * (2.0 * r["target"] - 1.0)
    pts = f(hp.robot_points)
    lam = r["along"][:, None]
    aim = (1.0 - lam) * pts[r["segment"]] + lam * pts[r["segment"] + 1]
    away = aim - rest
    aim = aim + 0.1 * away / np.maximum(np.linalg.norm(away, axis=-1, keepdims=True), 1e-9)
    target = np.where((family == 1)[:, None], aim, reach)
    peak = float(hp.peak_speed_min) + (float(hp.peak_speed_max) - float(hp.peak_speed_min)) * r["peak"]
    peak = np.where(family == 1, np.maximum(peak, 1.0), peak)
    lean = np.array([-0.25, 0.0, 0.0]) * (0.5 + r["lean"][:, None])
    return {"shoulder": shoulder, "family": family, "target": target, "peak": peak, "lean": lean,
            "start": r["start"] * 0.5 * n_steps * dt, "dwell": 0.2 + 1.3 * r["dwell"]}


def sample_before_the_cube(keys, hp, n_steps: int, dt: float) -> dict:
    """The motions (the default body) of ``keys`` (K,), ``n_steps`` samples ``dt`` apart: head,
    shoulder, elbow, wrist (K, T, 3) and family (K,), numpy.

    Reach and intrusion: the wrist out from rest to the target and back along a straight line,
    at the minimum-jerk phase of a duration long enough that neither elbow nor wrist exceeds
    hand_speed_cap (nominal: PEAK_SLOPE · distance / peak speed); lean: the head out by ``lean``
    and back, its duration by body_speed_cap; idle: the wrist at rest with a 2 cm wobble
    (0.02 · (sin(π t + 3 t0), cos(0.8 π t), 0) m)."""
    f = lambda x: np.asarray(x, np.float64)  # noqa: E731
    d = draws_before_the_cube(keys, hp, n_steps, dt)
    upper, fore = float(hp.upper_arm), float(hp.forearm)
    shoulder, family, target, lean = d["shoulder"], d["family"], d["target"], d["lean"]
    rest = shoulder + REST
    m = min_jerk(np.linspace(0.0, 1.0, N_PHASE))[None, :, None]  # (1, N_PHASE, 1)
    e, w = elbow(shoulder[:, None], rest[:, None] + m * (target - rest)[:, None], upper, fore)
    arm = _duration(np.stack([e, w], axis=2), PEAK_SLOPE * np.linalg.norm(target - rest, axis=-1) / d["peak"],
                    float(hp.hand_speed_cap))
    head_path = (m * lean[:, None])[:, :, None]  # (K, N_PHASE, 1, 3)
    head = _duration(head_path, PEAK_SLOPE * np.linalg.norm(lean, axis=-1) / float(hp.body_speed_cap),
                     float(hp.body_speed_cap))

    t = (np.arange(n_steps) * dt)[None]
    start, dwell = d["start"][:, None], d["dwell"][:, None]
    moves = (family == 0) | (family == 1)
    s_arm = np.where(moves[:, None], _phase(t, start, arm[:, None], dwell), 0.0)
    s_head = np.where((family == 2)[:, None], _phase(t, start, head[:, None], dwell), 0.0)
    wobble = 0.02 * np.stack([np.sin(np.pi * t + 3.0 * start), np.cos(0.8 * np.pi * t) + 0.0 * start,
                              0.0 * t + 0.0 * start], axis=-1)
    wobble = np.where((family == 3)[:, None, None], wobble, 0.0)
    wrist_target = rest[:, None] + s_arm[..., None] * (target - rest)[:, None] + wobble
    e, w = elbow(shoulder[:, None], wrist_target, upper, fore)
    head_track = shoulder[:, None] + f(hp.head_offset) + s_head[..., None] * lean[:, None]
    return {"head": head_track, "shoulder": np.broadcast_to(shoulder[:, None], e.shape), "elbow": e, "wrist": w,
            "family": family}
