"""A terminal set that provably lies inside the constraints: Γ(q_v) (``erg.terminal = "certified"``).

The DSM's terminal term asks the predicted state at t + T to lie in the sublevel
set S(Γ) = {(q, q̇) : V(q, q̇; q_v) ≤ Γ} of the Lyapunov function
V = ½ q̇ᵀ M(q) q̇ + ½ eᵀ K_P e, e = q_v − q. With q_v held, PD + exact gravity
compensation and no saturation, V̇ = −q̇ᵀ K_D q̇ ≤ 0, so S(Γ) is invariant: a
trajectory that reaches it stays in it. The paper takes Γ = E_term (12 J), which
is invariant but not inside the constraints (a 12 J set allows 0.45 rad on
joint 1). Here Γ(q_v) = min(E_term, Γ^q, Γ^q̇, Γ^x, Γ^τ, Γ^w, Γ^s, Γ^c), each the
largest level whose sublevel set at the held q_v satisfies one constraint class
(derivations on each function). Every state in S(Γ) has

* ``½ eᵀ K_P e ≤ Γ``, so ``|e_i| ≤ √(2Γ/K_P,i)`` and ``u = √(eᵀK_P e) ≤ √(2Γ)``;
* ``½ q̇ᵀ M q̇ ≤ Γ``, so ``|q̇_i| ≤ √(2Γ (M⁻¹)_ii)`` and, for a linear map A,
  ``‖A q̇‖² ≤ λ_max(A M⁻¹ Aᵀ) · 2Γ``;
* for every point p_k (joint points and flange), along the straight path from
  q_v to q (inside the set: its q-projection is an ellipsoid),
  ``‖p_k(q) − p_k(q_v)‖ ≤ Σ_j ℓ_jk |e_j| ≤ L_k √(2Γ)``, ``L_k = √(Σ_j ℓ_jk²/K_P,j)``
  (Cauchy–Schwarz), with ℓ_jk ≥ the distance of p_k from joint axis j in every
  configuration (:func:`reach`, from the model's fixed transforms).

Assumptions, and what covers each in discrete time:

* the controller's gravity model is the plant's and no torque saturates inside
  S(Γ): Γ^τ makes every torque in the set feasible, so the second holds by
  construction; the first is the nominal case (model error is measured by the
  sampled mismatch, not certified);
* continuous time: the ERG's discrete update can cross the set (one step moves
  q_v by h·ρ·Δ): ``erg.step_check`` accepts a step only where Δ at the new q_v
  stays ≥ 0, and the config check warns where h·κ^τ·K_P > 1
  (:func:`erg_jax.law.settings.discrete_update_ratio`);
* the prediction is sampled every dt_pred: ``erg.sample_margin`` tightens each
  sampled margin by its first-order change over half a step (:mod:`erg_jax.law.dsm`);
* sup (M⁻¹)_ii, sup |∂g_i/∂q_j| and sup λ_max(J M⁻¹ Jᵀ) over the joint box are
  estimated by sampling (:func:`constants`, ``SAMPLES`` configurations) and
  multiplied by ``SAFETY``; tests/law/test_certificate.py searches densely (and by
  gradient ascent) for a configuration above them.

The model constants are a :class:`Certificate` in :class:`~erg_jax.law.params.Params`
(traced, computed once per robot model by :func:`constants`); the levels are
computed per update from q_v (:func:`levels`).

**The tilted set** (``erg.tilt`` = ε ≠ 0, E = diag(ε); docs/certified.md, a tilted set). W = V − eᵀE M q̇
= ½ vᵀM v + ½ eᵀ(K_P − E M E) e with v = q̇ − E e leans V's ellipse along the torque
strip (q̇_i = (K_P,i/K_D,i) e_i, where K_P,i e_i − K_D,i q̇_i = 0): with ε_i = K_P,i/K_D,i
joint i's PD torque −K_D,i v_i + (K_P,i − ε_i K_D,i) e_i loses its stiffness part. Proof
of its conditions (q_v held, PD + exact gravity, Ṁ = C + Cᵀ, ė = −q̇):

* *positive definite*: E M E ⪯ θ K_P with θ = sup_q λ_max(S M S), S = E K_P^-½, so
  W ≥ ½ (1 − θ) u² + ½ w_v², u = √(eᵀK_P e), w_v = √(vᵀM v); θ < 1 is required;
* *invariant*: Ẇ = −q̇ᵀ(K_D − sym(EM)) q̇ − eᵀE K_P e + eᵀE K_D q̇ − ½ Σ_j ε_j e_j q̇ᵀ ∂M/∂q_j q̇
  (the last term is q̇ᵀC(q, q̇)Ee, from the Christoffel symbols). Completing the square in e
  (Schur complement of E K_P) leaves Ẇ ≤ −q̇ᵀ(D − sym(EM) − ½ Σ_j ε_j e_j ∂_jM) q̇ with
  D = diag(K_D,i (1 − ε_i K_D,i / (4 K_P,i))), so Ẇ ≤ 0 wherever that matrix is ⪰ 0. In
  the set |e_j| ≤ ē_j = √(2c/((1 − θ) K_P,j)); the matrix is affine in e, so its least
  eigenvalue over the box of e is at a vertex: the *invariance level* c_inv is the largest c
  with λ_max(D^-½ (sym(EM) + ½ Σ_j s_j ε_j ē_j ∂_jM) D^-½) ≤ 1 at every sampled q and sign
  vector s (:func:`tilt_constants`, bisection, suprema × SAFETY). Γ_W ≤ c_inv.
* *the levels* in W's geometry: (1 − θ) u² + w_v² ≤ 2c, and each class bounds a linear
  form α w_v + β u, whose largest value there is √(2c (α² + β²/(1 − θ))): joint ranges
  and obstacle distances (β only) get the factor 1 − θ; torque τ_i = g_i(q) +
  (K_P,i − ε_i K_D,i) e_i − K_D,i v_i gives α = K_D,i √sup(M⁻¹)_ii, β = |K_P,i − ε_i K_D,i|/√K_P,i
  + the gravity change; joint speed q̇_i = v_i + ε_i e_i gives α = √sup(M⁻¹)_ii, β = ε_i/√K_P,i;
  the flange's linear (angular) speed adds β = √(Σ_j ℓ_j,flange² ε_j²/K_P,j) (√(Σ_j ε_j²/K_P,j)).

θ and c_inv depend on the gains, so they are computed for the configured K_P, K_D and ε
(:func:`tilt_constants`, once, before any compilation) and a tilted law refuses knobs over
pd.kp or pd.kd (:func:`check_knobs`). The Panda's wrist couples to the shoulder through M
(|M_5j|, |M_6j| up to 0.44 kg·m² for shoulder joints j), which caps ε: docs/certified.md
(a tilted set) measures what the tilt buys.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.errors import ConfigError
from erg_jax.law import dynamics, geometry
from erg_jax.memo import Memo
from erg_jax.law import robot as robot_lib

__all__ = ["Certificate", "LEVELS", "CLASSES", "SAFETY", "SAMPLES", "reach", "constants", "unknown", "tilt_constants",
           "with_tilt", "check_knobs", "terminal_function", "point_gains", "levels", "level", "torque_levels",
           "damping_for_level"]

#: Order of the components of :func:`levels`: the cap, the constraint classes, W's invariance level.
LEVELS = ("e_term", "joint", "joint_speed", "ee_speed", "torque", "wall", "sphere", "cylinder", "invariance")
#: The constraint classes among :data:`LEVELS` (each the largest level whose set keeps that class).
CLASSES = LEVELS[1:-1]
#: Factor on every sampled supremum (M⁻¹ diagonal, gravity Jacobian, flange gains).
SAFETY = 1.25
#: Configurations sampled (uniformly in the joint box, seed 0) for the suprema.
SAMPLES = 4096


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Certificate:
    """Model constants of the certified terminal set.

    reach: (7, 8) m, ℓ_jk: an upper bound, over every configuration, of the
      distance of point k (p_1..p_7, flange) from joint axis j; 0 where joint j
      does not move point k.
    minv: (7,) 1/(kg·m²), SAFETY × sup_q (M(q)⁻¹)_ii.
    dgrav: (7, 7) N·m/rad, SAFETY × sup_q |∂g_i/∂q_j|.
    ee_gain: (2,) SAFETY × sup_q λ_max(J_v M⁻¹ J_vᵀ) (m²/(kg·m²)) and
      λ_max(J_ω M⁻¹ J_ωᵀ) (1/(kg·m²)), J_v, J_ω the flange's linear and angular rows.
    theta: (), the tilted set's θ = SAFETY × sup_q λ_max(E K_P^-½ M E K_P^-½) < 1.
    inv_level: (), J, the tilted set's invariance level c_inv (module docstring).
    Dynamic constants are NaN where the law does not need them (terminal = "paper",
    no sample margin; theta and inv_level without a tilt): a use by mistake shows as
    NaN, never as a silent bound.
    """

    reach: jax.Array
    minv: jax.Array
    dgrav: jax.Array
    ee_gain: jax.Array
    theta: jax.Array
    inv_level: jax.Array


def reach(joint_pos: np.ndarray, flange_pos: np.ndarray) -> np.ndarray:
    """(7, 8) ℓ_jk from the fixed transforms (frame i's origin in frame i−1, the flange in frame 7).

    p_k − o_j = R_j t_{j+1} + Σ_{i=j+2..k} R_{i−1} t_i: the first translation is fixed
    in frame j (whose z is axis j), so only its part normal to the axis counts; every
    later one is rotated by later joints and counts with its full length (triangle
    inequality). Point k is moved by joints j < k (point 0 = p_1 by none).
    """
    t = [np.asarray(x, np.float64) for x in joint_pos] + [np.asarray(flange_pos, np.float64)]  # t[i]: origin i in i−1
    out = np.zeros((robot_lib.N_JOINTS, robot_lib.N_POINTS))
    for k in range(robot_lib.N_POINTS):
        for j in range(k):
            out[j, k] = np.hypot(*t[j + 1][:2]) + sum(np.linalg.norm(t[i]) for i in range(j + 2, k + 1))
    return out


def unknown(model: dynamics.ArmModel, dtype) -> Certificate:
    """The geometric constants only (dynamic ones NaN): what a law that needs none gets."""
    nan = lambda *s: jnp.full(s, jnp.nan, dtype)  # noqa: E731
    r = reach(np.asarray(model.joint_pos), np.asarray(model.flange_pos))
    return Certificate(reach=jnp.asarray(r, dtype), minv=nan(7), dgrav=nan(7, 7), ee_gain=nan(2), theta=nan(),
                       inv_level=nan())


@functools.cache
def _sampler():
    def one(model, q):
        mass = dynamics.mass_matrix(model, q)
        minv = jnp.linalg.inv(mass)
        minv = 0.5 * (minv + minv.T)
        dgrav = jax.jacfwd(lambda x: dynamics.gravity(model, x))(q)
        jac = dynamics.ee_jacobian(model, q)
        a = jac @ minv @ jac.T
        ev = jnp.linalg.eigvalsh(a[:3, :3])[-1]
        ew = jnp.linalg.eigvalsh(a[3:, 3:])[-1]
        return jnp.diag(minv), jnp.abs(dgrav), jnp.stack([ev, ew])

    def sup(model, qs):
        return tuple(jnp.max(x, 0) for x in jax.vmap(one, in_axes=(None, 0))(model, qs))

    return jax.jit(sup)


#: (dtype, model, joint box) → the constants' arrays; (model, box, gains, tilt) → (θ, c_inv): the
#: most recent kept (small values, seconds each to make)
_CONSTANTS = Memo(256)
_TILTS = Memo(256)
_PER_CALL = 128  # configurations per call of the sampler


def constants(model: dynamics.ArmModel, q_lo, q_hi, dtype) -> Certificate:
    """Every constant of ``model`` over the joint box [q_lo, q_hi] (sampled suprema × SAFETY).

    Cached per model and box (a few seconds the first time: one compilation and
    SAMPLES configurations)."""
    leaves = [np.asarray(x, np.float64) for x in jax.tree.leaves(model)]
    key = (str(np.dtype(dtype)), tuple(x.tobytes() for x in leaves),
           np.asarray(q_lo, np.float64).tobytes(), np.asarray(q_hi, np.float64).tobytes())

    def make():
        rng = np.random.default_rng(0)
        qs = rng.uniform(np.asarray(q_lo, np.float64), np.asarray(q_hi, np.float64), size=(SAMPLES, 7))
        fn, m = _sampler(), jax.tree.map(lambda x: jnp.asarray(x, dtype), model)
        # in blocks, each fetched before the next: 2,000 configurations' batched 7x7 inverses in one call
        # wait forever on jaxlib 0.10.2's CPU runtime (measured on this project's machine; 512 do not)
        parts = [[np.asarray(x) for x in fn(m, jnp.asarray(qs[i:i + _PER_CALL], dtype))]
                 for i in range(0, SAMPLES, _PER_CALL)]
        sups = [np.max(np.stack(xs), axis=0) for xs in zip(*parts)]
        r = reach(np.asarray(model.joint_pos), np.asarray(model.flange_pos))
        return (r, *(SAFETY * np.asarray(x, np.float64) for x in sups))

    r, minv, dgrav, ee = (jnp.asarray(x, dtype) for x in _CONSTANTS.get(key, make))
    nan = jnp.asarray(jnp.nan, dtype)
    return Certificate(reach=r, minv=minv, dgrav=dgrav, ee_gain=ee, theta=nan, inv_level=nan)


@functools.cache
def _mass_sampler():
    def one(model, q):
        mass = dynamics.mass_matrix(model, q)
        dmass = jax.jacfwd(lambda x: dynamics.mass_matrix(model, x))(q)  # (7, 7, 7): [i, k, j] = ∂M_ik/∂q_j
        return mass, jnp.moveaxis(dmass, -1, 0)

    return jax.jit(jax.vmap(one, in_axes=(None, 0)))


def _lam_max(a: np.ndarray) -> float:
    """The largest eigenvalue over a stack of symmetric matrices."""
    return float(np.max(np.linalg.eigvalsh(0.5 * (a + np.swapaxes(a, -1, -2)))[..., -1]))


def tilt_constants(model: dynamics.ArmModel, q_lo, q_hi, kp, kd, tilt) -> tuple[float, float]:
    """(θ, c_inv) of the tilted set W = V − eᵀ diag(tilt) M q̇ for these gains over the joint
    box (module docstring): sampled on the SAMPLES configurations of :func:`constants`, each
    supremum × SAFETY, c_inv by bisection on √c over the sign vertices of the tilted joints.

    Raises ConfigError (key ``erg.tilt``) where W is not a certificate for these gains: a
    tilt_i ≥ 4 K_P,i/K_D,i, θ ≥ 1 (W not positive definite), or Ẇ ≤ 0 failing even at
    e = 0 (the tilt's q̇ᵀ sym(EM) q̇ exceeds the damping)."""
    kp, kd, eps = (np.asarray(x, np.float64) for x in (kp, kd, tilt))
    leaves = [np.asarray(x, np.float64) for x in jax.tree.leaves(model)]
    key = (tuple(x.tobytes() for x in leaves), np.asarray(q_lo, np.float64).tobytes(),
           np.asarray(q_hi, np.float64).tobytes(), kp.tobytes(), kd.tobytes(), eps.tobytes())
    return _TILTS.get(key, lambda: _tilt_constants(model, q_lo, q_hi, kp, kd, eps))


def _tilt_constants(model, q_lo, q_hi, kp, kd, eps) -> tuple[float, float]:
    """:func:`tilt_constants`, computed (float64 gains and tilt)."""
    listed = [round(float(x), 6) for x in eps]
    cap = 4.0 * kp / kd
    if (eps >= cap).any():
        i = int(np.argmax(eps >= cap))
        raise ConfigError("erg.tilt", listed, f"tilt[{i}] must be < 4·pd.kp[{i}]/pd.kd[{i}] = {cap[i]:.4g} 1/s "
                                              f"(the damping left after the tilt's cross term)")
    rng = np.random.default_rng(0)  # the configurations of constants()
    qs = rng.uniform(np.asarray(q_lo, np.float64), np.asarray(q_hi, np.float64), size=(SAMPLES, 7))
    fn, dt = _mass_sampler(), jax.tree.leaves(model)[0].dtype
    parts = [[np.asarray(x, np.float64) for x in fn(model, jnp.asarray(qs[i:i + _PER_CALL], dt))]
             for i in range(0, SAMPLES, _PER_CALL)]
    mass, dmass = (np.concatenate(xs) for xs in zip(*parts))  # (S, 7, 7), (S, 7 [j], 7, 7)
    sc = eps / np.sqrt(kp)
    theta = SAFETY * _lam_max(sc[None, :, None] * mass * sc[None, None, :])
    if not theta < 1.0:
        raise ConfigError("erg.tilt", listed, f"W is not positive definite over the joint box: SAFETY·sup λ_max("
                                              f"E K_P^-1/2 M E K_P^-1/2) = {theta:.3g} must be < 1; lower the tilt")
    dm = 1.0 / np.sqrt(kd * (1.0 - eps * kd / (4.0 * kp)))
    p0 = dm[None, :, None] * (0.5 * (eps[None, :, None] + eps[None, None, :]) * mass) * dm[None, None, :]
    r0 = SAFETY * _lam_max(p0)
    if not r0 < 1.0:
        raise ConfigError("erg.tilt", listed, f"Ẇ ≤ 0 fails even at e = 0 over the joint box: SAFETY·sup λ_max(D^-1/2 "
                                              f"sym(E M) D^-1/2) = {r0:.3g} must be < 1 (the tilt's q̇ᵀ sym(E M) q̇ "
                                              f"exceeds the damping); lower the tilt or raise pd.kd")
    on = np.flatnonzero(eps > 0)
    per = eps * np.sqrt(2.0 / ((1.0 - theta) * kp))  # ē_j ε_j per √J
    p1s = [dm[None, :, None] * (0.5 * np.einsum("j,sjik->sik", np.where(eps > 0, per, 0.0) * _signs(s, on), dmass))
           * dm[None, None, :] for s in itertools.product((-1.0, 1.0), repeat=len(on))]

    def ok(t):
        return all(SAFETY * _lam_max(p0 + t * p1) <= 1.0 for p1 in p1s)

    lo, hi = 0.0, 1.0
    while ok(hi) and hi < 1e4:
        lo, hi = hi, 2.0 * hi
    if hi >= 1e4:
        out = (theta, float("inf"))
    else:
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        out = (theta, lo * lo)
    return out


def _signs(s, on) -> np.ndarray:
    out = np.zeros(7)
    out[on] = s
    return out


def with_tilt(cert: Certificate, model, q_lo, q_hi, kp, kd, tilt, dtype) -> Certificate:
    """``cert`` with the tilted set's θ and c_inv for these gains (:func:`tilt_constants`)."""
    theta, inv = tilt_constants(model, q_lo, q_hi, kp, kd, tilt)
    return dataclasses.replace(cert, theta=jnp.asarray(theta, dtype), inv_level=jnp.asarray(inv, dtype))


def check_knobs(base, names) -> None:
    """Refuse knobs over pd.kp / pd.kd of a tilted law (``base``: Params): its θ and c_inv were
    computed for the configured gains, so a batch that varied them would carry a stale proof.
    Checked where ``base`` is concrete (every batch a sweep, tuner or guide builds before it
    compiles); a traced ``base`` (set inside a differentiated rollout) is the caller's."""
    try:
        theta = np.asarray(base.certificate.theta)
    except jax.errors.TracerArrayConversionError:
        return
    if not np.isfinite(theta).all():
        return
    for name in names:
        if name.split("[")[0] in ("kp", "kd"):
            from erg_jax.errors import ErgJaxError

            raise ErgJaxError(f"knob {name!r}: the tilted terminal set (erg.tilt) is certified for the configured "
                              f"pd.kp and pd.kd (its θ and invariance level are computed for them before "
                              f"compiling); vary the gains as separate configs (--set pd.kd=[...]), or set "
                              f"erg.tilt to zeros")


def terminal_function(params, q_v, q, qd, mass, tilted: bool) -> jax.Array:
    """J: V = ½ q̇ᵀM q̇ + ½ eᵀK_P e (e = q_v − q), or W = V − eᵀ diag(tilt) M q̇ where ``tilted``
    (``mass``: M(q))."""
    err = q_v - q
    mqd = mass @ qd
    v = 0.5 * qd @ mqd + 0.5 * jnp.sum(params.kp * err * err)
    return v - jnp.sum(params.tilt * err * mqd) if tilted else v


def _sq_over(gap, gain):
    """gap₊² / (2 gain²), with gain = 0 meaning the distance cannot change: +inf if gap ≥ 0, else 0."""
    inf = jnp.asarray(jnp.inf, gap.dtype)
    safe = jnp.where(gain > 0, gain, 1.0)
    return jnp.where(gain > 0, jnp.square(jnp.maximum(gap, 0.0)) / (2.0 * jnp.square(safe)),
                     jnp.where(gap >= 0, inf, 0.0))


def point_gains(params) -> jax.Array:
    """(8,) L_k = √(Σ_j ℓ_jk² / K_P,j): m of point displacement per √J of V."""
    return jnp.sqrt(jnp.sum(jnp.square(params.certificate.reach) / params.kp[:, None], axis=0))


def torque_levels(params, q_v: jax.Array, tilted: bool = False) -> jax.Array:
    """(7,) J: per joint, the largest Γ with every torque in S(Γ) within ±τ_max,i.

    |τ_i| ≤ |g_i(q_v)| + a_i u + b_i w with u = √(eᵀK_P e), w = √(q̇ᵀMq̇), u² + w² ≤ 2Γ,
    a_i = √K_P,i + √(Σ_j sup|∂g_i/∂q_j|²/K_P,j) (K_P,i|e_i| ≤ √K_P,i u; the gravity
    change along the path from q_v), b_i = K_D,i √sup(M⁻¹)_ii (|q̇_i| ≤ √((M⁻¹)_ii) w).
    By Cauchy–Schwarz |τ_i| ≤ |g_i(q_v)| + √(a_i² + b_i²) √(2Γ) ≤ τ_max,i.
    ``tilted``: the same for W's set (module docstring): a_i's stiffness part is
    |K_P,i − ε_i K_D,i|/√K_P,i, w = √(vᵀMv), (1 − θ) u² + w² ≤ 2Γ, so a_i² counts /(1 − θ).

    M⁻¹'s supremum over the whole joint box, not near q_v: a local value plus a sampled
    Lipschitz bound of (M⁻¹)_ii gave levels 50 % higher, but its slopes are heavy-tailed
    (a denser search found twice the sampled supremum), so it was not a bound.
    """
    cert = params.certificate
    grav = dynamics.gravity(params.model, q_v)
    dg = jnp.sqrt(jnp.sum(jnp.square(cert.dgrav) / params.kp[None, :], axis=1))
    b = params.kd * jnp.sqrt(cert.minv)
    if not tilted:
        a = jnp.sqrt(params.kp) + dg
        return _sq_over(params.tau_max - jnp.abs(grav), jnp.sqrt(a * a + b * b))
    a = jnp.abs(params.kp - params.tilt * params.kd) / jnp.sqrt(params.kp) + dg
    return _sq_over(params.tau_max - jnp.abs(grav), jnp.sqrt(a * a / (1.0 - cert.theta) + b * b))


def damping_for_level(params, q_vs, gamma: float) -> np.ndarray:
    """(7,) N·m·s/rad: per joint, the largest K_D,i ≤ the params' own with every torque level
    (:func:`torque_levels`) ≥ ``gamma`` J at each held q_v of ``q_vs`` (n, 7); 0 where no damping
    gives it (the stiffness and gravity terms alone already exceed the torque room).

    Inverted from :func:`torque_levels`: the level is room²/(2(a_i² + b_i²)) with
    b_i = K_D,i √sup(M⁻¹)_ii and a_i, sup(M⁻¹)_ii independent of K_D, so the level ≥ γ at
    every q_v exactly where b_i ≤ √(room_min²/(2γ) − a_i²), room_min the smallest
    τ_max,i − |g_i(q_v)| over ``q_vs``. Lower damping slows the decay of V (V̇ = −q̇ᵀK_D q̇)
    but leaves the set invariant (V̇ ≤ 0 for any K_D ⪰ 0): what it buys is torque room, what it
    costs is settling, which the DSM's prediction sees (docs/certified.md, lower damping)."""
    if not gamma > 0:
        raise ValueError(f"gamma = {gamma!r}: the level must be a positive number of joules")
    cert = params.certificate
    kp, kd = np.asarray(params.kp, np.float64), np.asarray(params.kd, np.float64)
    grav = np.asarray(jax.vmap(lambda q: dynamics.gravity(params.model, q))(jnp.asarray(q_vs, params.kp.dtype)))
    room = np.min(np.asarray(params.tau_max, np.float64)[None] - np.abs(grav), axis=0)
    dgrav = np.asarray(cert.dgrav, np.float64)
    a = np.sqrt(kp) + np.sqrt(np.sum(np.square(dgrav) / kp[None, :], axis=1))
    b2 = np.square(np.maximum(room, 0.0)) / (2.0 * gamma) - np.square(a)
    return np.minimum(kd, np.sqrt(np.maximum(b2, 0.0) / np.asarray(cert.minv, np.float64)))


def levels(params, structure, q_v: jax.Array, obstacles) -> jax.Array:
    """(9,) J: the level of each class (order :data:`LEVELS`) at the held q_v; +inf for a
    class the DSM does not guard (torque is always certified: invariance needs no saturation).
    Joint and flange speeds count only with ``terminal = "certified_all"``: on the Panda's
    light wrist (M₇₇ ≈ 0.005 kg·m²) 0.01 J of kinetic energy is already joint 7's speed
    limit, a level that leaves the arm barely moving (docs/certified.md);
    "certified" leaves the speeds to the horizon's prediction, as the paper does.

    * joints: |e_i| ≤ √(2Γ/K_P,i) ≤ distance of q_v,i to its nearer limit;
    * joint speeds: √(2Γ sup(M⁻¹)_ii) ≤ q̇_max,i;
    * flange speeds: √(2Γ sup λ_max(J M⁻¹ Jᵀ)) ≤ v_max (linear rows), w_max (angular);
    * torque: :func:`torque_levels`;
    * walls: each point's signed distance at q_v minus L_k √(2Γ) ≥ 0;
    * spheres, capsules: each link segment's distance at q_v (surface to surface)
      minus the larger endpoint bound max(L_k, L_k+1) √(2Γ) ≥ 0 (every point of the
      moved segment is within it of the held one);
    * invariance: +inf for V (V̇ ≤ 0 everywhere); for the tilted W, c_inv and the joint-range
      level (its constants are suprema over the joint box, so its set must stay inside it).

    With ``structure.tilted`` every level is W's (module docstring): u ≤ √(2Γ/(1 − θ)), so
    joints and obstacles get the factor 1 − θ, the speeds and torques their β terms.
    """

    cert = params.certificate
    dtype = q_v.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    tilted = structure.tilted
    shrink = (1.0 - cert.theta) if tilted else 1.0  # u² ≤ 2Γ / shrink
    out = {name: inf for name in LEVELS}
    out["e_term"] = params.e_term
    room = jnp.minimum(q_v - params.q_min, params.q_max - q_v)
    joint = shrink * jnp.min(0.5 * params.kp * jnp.square(jnp.maximum(room, 0.0)))
    if tilted:  # W's constants hold over the joint box: its set stays inside it whether or not the DSM guards joints
        out["invariance"] = jnp.minimum(cert.inv_level, joint)
    if structure.has("joint"):
        out["joint"] = joint
    speeds = structure.terminal == "certified_all"
    if speeds and structure.has("joint_speed"):
        if tilted:
            out["joint_speed"] = jnp.min(jnp.square(params.qd_max) / (
                2.0 * (cert.minv + jnp.square(params.tilt) / (shrink * params.kp))))
        else:
            out["joint_speed"] = jnp.min(jnp.square(params.qd_max) / (2.0 * cert.minv))
    if speeds and structure.has("ee_speed"):
        if tilted:
            lin = jnp.sum(jnp.square(cert.reach[:, -1] * params.tilt) / params.kp) / shrink
            ang = jnp.sum(jnp.square(params.tilt) / params.kp) / shrink
        else:
            lin = ang = 0.0
        out["ee_speed"] = jnp.minimum(jnp.square(params.v_max) / (2.0 * (cert.ee_gain[0] + lin)),
                                      jnp.square(params.w_max) / (2.0 * (cert.ee_gain[1] + ang)))
    out["torque"] = jnp.min(torque_levels(params, q_v, tilted))
    n_wall, n_sphere, n_capsule = obstacles.counts
    guards = {"wall": n_wall, "sphere": n_sphere, "cylinder": n_capsule}
    if any(structure.has(k) and n for k, n in guards.items()):
        pts = dynamics.points(params.model, q_v)
        gain = point_gains(params)  # (8,)
        if structure.has("wall") and n_wall:
            gap = obstacles.wall_offset[:, None] - obstacles.wall_normal @ pts.T - geometry.point_radii(params.link_radii)[None]
            out["wall"] = shrink * jnp.min(_sq_over(gap, gain[None, :]))
        seg_gain = jnp.maximum(gain[:-1], gain[1:])  # (7,)

        def seg_level(dist_fn, radius):
            d = jax.vmap(dist_fn)(pts[:-1], pts[1:]) - params.link_radii - radius
            return jnp.min(_sq_over(d, seg_gain))

        if structure.has("sphere") and n_sphere:
            out["sphere"] = shrink * jnp.min(jax.vmap(
                lambda c, r: seg_level(lambda a_, b_: geometry.point_segment_distance(c, a_, b_)[0], r)
            )(obstacles.sphere_center, obstacles.sphere_radius))
        if structure.has("cylinder") and n_capsule:
            out["cylinder"] = shrink * jnp.min(jax.vmap(
                lambda s, e, r: seg_level(lambda a_, b_: geometry.segment_segment_distance(a_, b_, s, e)[0], r)
            )(obstacles.capsule_start, obstacles.capsule_end, obstacles.capsule_radius))
    return jnp.stack([jnp.asarray(out[k], dtype) for k in LEVELS])


def level(params, structure, q_v: jax.Array, obstacles) -> jax.Array:
    """Γ(q_v), J: the smallest of :func:`levels`."""
    return jnp.min(levels(params, structure, q_v, obstacles))
