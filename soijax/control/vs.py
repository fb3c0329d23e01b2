"""Model-free visual servoing with an online deformation Jacobian (after Lagneau, Krupa & Marchal, ICRA 2020).

The controller knows no model of the loop: it servoes features ``s`` of the observed loop
to the target's ``s*`` through a deformation Jacobian ``J`` (F × 8), ``Δs ≈ J Δa``,
estimated online from the motions it observes (the ADVISEd scheme, as recalled from the
paper). Pure functions of arrays; :class:`VisualServo` wraps them, jitted, in the protocol
of :class:`soijax.control.mpc.ClosedLoopController`.

* Features: K keypoints, each defined by a direction, since the particles are unordered:
  keypoint ``j`` is the point at angle ``-π + 2πj/K`` of the closed polygon through the
  particles sorted by angle about their centroid (the correspondence-free stand-in for
  the paper's tracked points). Angles are about the vertical by default: the presets'
  loops are near horizontal, where :func:`~soijax.models.ring.plane_frame`'s origin axis
  flips between frames and would turn the keypoints by a quarter turn.
* Estimate: weighted least squares over a window of motions along its confident
  eigen-directions only (the paper's eigenvalue criterion; :func:`window_update`), or
  Broyden's secant update, both in the step bound's weighted coordinates (metres and
  radians not mixed) and on the grippers' measured motion. Motions under ``min_motion``
  (mostly noise) are skipped; ``J`` is reset to the prior when ill-conditioned, not finite
  or stalled (a wrong estimate can believe it sits at a minimum, where its tiny motions
  teach it nothing).
* Prior: rigid, from the current observation, so no step is spent exploring; its yaw is
  scaled by ``prior_yaw`` since the loop twists near the handle rather than swinging
  (``benchmarks/RESULTS.md``). Control: damped least squares (:func:`control`), the
  one-step form of the paper's ``v = −λ J⁺ e``, made feasible with the MPC's bounds.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from soijax import constraints as cons
from soijax.models.gnn import DynState
from soijax.models.ring import ring_nodes
from soijax.planning.mpc import PlanResult

ESTIMATORS = ("window", "broyden")
FRAMES = ("vertical", "plane")


@dataclasses.dataclass(frozen=True)
class VSConfig:
    """Visual-servoing settings (lengths in metres; the module docstring gives each role).

    Attributes:
      keypoints: ``K``, keypoints of the feature vector (``F = 3K``).
      frame: ``"vertical"`` (angles about the vertical, from ``+x``) or ``"plane"``.
      gain: ``λ`` of the control law, the fraction of the Gauss-Newton step taken.
      damping: ``μ`` relative to the mean eigenvalue of ``J_wᵀ J_w``.
      estimator: ``"window"`` or ``"broyden"``.
      rate: ``α``, the fraction of each estimate update applied.
      window: motions the least-squares window holds.
      forget: weight of a motion one step older than the next (``ω_i = forget^i``).
      confidence: an eigen-direction counts once its weighted motion ``√λ`` exceeds this, m.
      min_motion: motions shorter than this (weighted norm) are not learned from, m.
      max_update: one update changes the weighted ``J`` by at most ``max_update·√K``.
      min_condition: reset below this ``σ_min/σ_max`` of the weighted ``J``.
      patience: reset after the error has not improved this many consecutive steps.
      progress: an error that fell by less than this fraction did not improve.
      prior_yaw: scale of the rigid prior's yaw columns.
      tol: converged when the RMS keypoint error is below this, m.
    """

    keypoints: int = 16
    frame: str = "vertical"
    gain: float = 0.8
    damping: float = 0.01
    estimator: str = "window"
    rate: float = 1.0
    window: int = 8
    forget: float = 0.8
    confidence: float = 0.004
    min_motion: float = 5e-4
    max_update: float = 2.0
    min_condition: float = 1e-4
    patience: int = 3
    progress: float = 0.02
    prior_yaw: float = 0.25
    tol: float = 0.005

    def __post_init__(self):
        if self.keypoints < 3:
            raise ValueError(f"VSConfig.keypoints must be >= 3, got {self.keypoints}")
        if self.frame not in FRAMES:
            raise ValueError(f"VSConfig.frame must be one of {FRAMES}, got {self.frame!r}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"VSConfig.estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        if not 0 < self.gain <= 2:
            raise ValueError(f"VSConfig.gain must lie in (0, 2], got {self.gain}")
        if not self.damping >= 0:
            raise ValueError(f"VSConfig.damping must be >= 0, got {self.damping}")
        if not 0 < self.rate <= 1:
            raise ValueError(f"VSConfig.rate must lie in (0, 1], got {self.rate}")
        if self.window < 1:
            raise ValueError(f"VSConfig.window must be >= 1, got {self.window}")
        if not 0 < self.forget <= 1:
            raise ValueError(f"VSConfig.forget must lie in (0, 1], got {self.forget}")
        for name in ("confidence", "max_update", "tol"):
            if not getattr(self, name) > 0:
                raise ValueError(f"VSConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("min_motion", "prior_yaw"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"VSConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.min_condition < 1:
            raise ValueError(f"VSConfig.min_condition must lie in [0, 1), got {self.min_condition}")
        if not 0 <= self.progress < 1:
            raise ValueError(f"VSConfig.progress must lie in [0, 1), got {self.progress}")
        if self.patience < 1:
            raise ValueError(f"VSConfig.patience must be >= 1, got {self.patience}")

    @property
    def n_features(self) -> int:
        return 3 * self.keypoints


class VSMemory(NamedTuple):
    """What the controller carries from one step to the next, for one scene.

    Attributes:
      J: (F, 8) deformation Jacobian estimate, feature metres per action unit.
      f_prev, g_prev, err_prev: (F,) features, (2, 4) gripper poses, () ``‖e‖`` of the
        previous step.
      grow: () int32, consecutive steps the error has not improved.
      step: () int32, steps taken (0: nothing observed yet, the prior is built).
      dS, dV, valid: the window, newest first: (W, F) feature motions, (W, 8) the weighted
        gripper motions that caused them, (W,) 1 where a slot holds one.
    """

    J: jax.Array
    f_prev: jax.Array
    g_prev: jax.Array
    err_prev: jax.Array
    grow: jax.Array
    step: jax.Array
    dS: jax.Array
    dV: jax.Array
    valid: jax.Array


class VSInfo(NamedTuple):
    """Diagnostics of one step (all scalars).

    Attributes:
      error: ``‖e‖`` before the action, m.
      rms: RMS keypoint error ``‖e‖/√K``, m.
      predicted: ``‖e + J a‖²`` after the returned action under the estimate, m².
      grad_norm: ``‖J_wᵀ e‖``, the gradient of ``½‖e‖²`` in weighted action coordinates.
      updated: the estimate learned from the latest motion.
      reset: the estimate was (re)set to the rigid prior this step.
      condition: ``σ_min/σ_max`` of the weighted ``J`` used.
    """

    error: jax.Array
    rms: jax.Array
    predicted: jax.Array
    grad_norm: jax.Array
    updated: jax.Array
    reset: jax.Array
    condition: jax.Array


# ----------------------------------------------------------------------------- features


def _polar_nodes(points: jax.Array, angles: jax.Array, m: int) -> jax.Array:
    """(m, 3) points of the closed polygon through ``points`` (n, 3) sorted by ``angles`` (n,),
    at angles ``-π + 2πj/m``, interpolated linearly in angle (as :func:`ring_nodes`)."""
    order = jnp.argsort(angles)
    a, p = angles[order], points[order]
    a_ext = jnp.concatenate([a[-1:] - 2 * jnp.pi, a, a[:1] + 2 * jnp.pi])
    p_ext = jnp.concatenate([p[-1:], p, p[:1]], axis=0)
    theta = -jnp.pi + 2 * jnp.pi * jnp.arange(m, dtype=points.dtype) / m
    i = jnp.clip(jnp.searchsorted(a_ext, theta, side="right") - 1, 0, a_ext.shape[0] - 2)
    t = (theta - a_ext[i]) / jnp.maximum(a_ext[i + 1] - a_ext[i], 1e-9)
    return p_ext[i] + t[:, None] * (p_ext[i + 1] - p_ext[i])


def keypoints(config: VSConfig, particles: jax.Array) -> jax.Array:
    """(K, 3) keypoints of unordered ``particles`` (n, 3) in ``config.frame``."""
    if config.frame == "plane":
        return ring_nodes(particles, config.keypoints)
    d = particles - jnp.mean(particles, axis=0)
    return _polar_nodes(particles, jnp.arctan2(d[:, 1], d[:, 0]), config.keypoints)


def features(config: VSConfig, particles: jax.Array) -> jax.Array:
    """(F,) feature vector ``s`` of ``particles`` (n, 3): the keypoints, flattened."""
    return keypoints(config, particles).reshape(-1)


def rigid_prior(config: VSConfig, particles: jax.Array, grippers: jax.Array) -> jax.Array:
    """(F, 8) prior Jacobian at ``particles`` (n, 3) held by ``grippers`` (2, 4).

    Keypoint ``k`` moves with gripper ``i``'s translation times ``w_i`` (``w_0 = d_1/(d_0 +
    d_1)``, ``d_i`` its distance to gripper ``i``) and turns about the gripper's vertical
    axis with its yaw, times ``w_i · prior_yaw``.
    """
    nodes = keypoints(config, particles)
    g = grippers[:, :3]
    d = jnp.linalg.norm(nodes[:, None, :] - g[None], axis=-1)  # (K, 2)
    w0 = d[:, 1] / jnp.maximum(d[:, 0] + d[:, 1], 1e-9)
    w = jnp.stack([w0, 1 - w0], axis=1)  # (K, 2)
    rel = nodes[:, None, :] - g[None]  # (K, 2, 3)
    turn = jnp.stack([-rel[..., 1], rel[..., 0], jnp.zeros_like(rel[..., 0])], axis=-1)  # e_z × r
    eye = jnp.eye(3, dtype=particles.dtype)
    trans = w[:, None, :, None] * eye[None, :, None, :]  # (K, 3, 2, 3)
    yaw = (config.prior_yaw * w[..., None] * turn).transpose(0, 2, 1)[..., None]  # (K, 3, 2, 1)
    return jnp.concatenate([trans, yaw], axis=-1).reshape(3 * config.keypoints, 8)


# ----------------------------------------------------------------------------- estimation


def _weights(bounds: cons.Bounds, dtype=jnp.float32) -> jax.Array:
    return jnp.asarray(bounds.weights, dtype)


def _cap(config: VSConfig, correction: jax.Array) -> jax.Array:
    """``correction`` (F, 8), weighted coordinates, scaled down to Frobenius norm ``max_update·√K``."""
    limit = config.max_update * math.sqrt(config.keypoints)
    norm = jnp.sqrt(jnp.sum(correction * correction))
    return correction * jnp.minimum(1.0, limit / jnp.maximum(norm, 1e-12))


def broyden_update(config: VSConfig, bounds: cons.Bounds, J: jax.Array, ds: jax.Array, da: jax.Array):
    """Rank-one secant update of ``J`` (F, 8) from one observed motion ``da`` (8,) -> ``ds`` (F,).

    ``J ← J + rate·(ds − J da) vᵀ W / (vᵀ v)`` with ``v = da·w`` (weighted coordinates;
    with ``rate`` 1 and no cap, ``J_new da = ds`` exactly). Skipped when ``‖v‖ <
    min_motion``. Returns ``(J_new (F, 8), updated ())``.
    """
    w = _weights(bounds, J.dtype)
    v = da * w
    vv = jnp.sum(v * v)
    ok = jnp.sqrt(vv) > config.min_motion
    innov = ds - J @ da
    corr = _cap(config, config.rate * innov[:, None] * v[None, :] / jnp.maximum(vv, 1e-30))
    return jnp.where(ok, J + corr * w, J), ok  # back from weighted coordinates: J = J_w · w


def window_push(memory: VSMemory, ds: jax.Array, dv: jax.Array, ok: jax.Array) -> VSMemory:
    """``memory`` with the motion ``(ds (F,), dv (8,) weighted)`` added at the front of the window
    when ``ok``; the oldest drops out."""
    dS = jnp.concatenate([ds[None], memory.dS[:-1]], axis=0)
    dV = jnp.concatenate([dv[None], memory.dV[:-1]], axis=0)
    valid = jnp.concatenate([jnp.ones((1,), memory.valid.dtype), memory.valid[:-1]])
    return memory._replace(
        dS=jnp.where(ok, dS, memory.dS), dV=jnp.where(ok, dV, memory.dV), valid=jnp.where(ok, valid, memory.valid)
    )


def window_update(config: VSConfig, bounds: cons.Bounds, J: jax.Array, dS: jax.Array, dV: jax.Array, valid: jax.Array):
    """Weighted least-squares ``J`` (F, 8) over the window, along its confident directions only.

    ``dS`` (W, F), ``dV`` (W, 8) weighted motions, newest first; ``valid`` (W,). With
    ``ω_i = forget^i·valid_i``, ``G = Σ ω_i v_i v_iᵀ``, ``C = Σ ω_i Δs_i v_iᵀ`` and ``P``
    the pseudo-inverse of ``G`` on its eigen-directions with eigenvalue ``> confidence²``:
    ``J_w ← J_w + rate·(C − J_w G) P``. Returns ``(J_new (F, 8), confident directions ())``.
    """
    w = _weights(bounds, J.dtype)
    Jw = J / w
    omega = config.forget ** jnp.arange(dS.shape[0], dtype=J.dtype) * valid
    G = jnp.einsum("i,ij,ik->jk", omega, dV, dV)
    C = jnp.einsum("i,ij,ik->jk", omega, dS, dV)
    lam, U = jnp.linalg.eigh(G)
    sure = lam > config.confidence**2
    P = (U * jnp.where(sure, 1.0 / jnp.where(sure, lam, 1.0), 0.0)) @ U.T
    corr = _cap(config, config.rate * (C - Jw @ G) @ P)
    return (Jw + corr) * w, jnp.sum(sure)


def condition(bounds: cons.Bounds, J: jax.Array) -> jax.Array:
    """``σ_min/σ_max`` of the weighted ``J`` (F, 8) (0 when not finite)."""
    sv = jnp.linalg.svd(J / _weights(bounds, J.dtype), compute_uv=False)
    c = sv[-1] / jnp.maximum(sv[0], 1e-30)
    return jnp.where(jnp.isfinite(c), c, 0.0)


# ----------------------------------------------------------------------------- control


def control(config: VSConfig, bounds: cons.Bounds, J: jax.Array, e: jax.Array, grippers: jax.Array):
    """Feasible action for error ``e`` (F,) under ``J`` (F, 8) from ``grippers`` (2, 4).

    ``v = −gain·(J_wᵀJ_w + μI)⁻¹ J_wᵀ e`` with ``μ = damping·tr(J_wᵀJ_w)/8``, ``a = v / w``,
    clipped into the step ball and projected onto the gripper-distance bounds. Returns
    ``(action (8,), grippers after (2, 4))``.
    """
    w = _weights(bounds, J.dtype)
    Jw = J / w
    H = Jw.T @ Jw
    mu = config.damping * jnp.trace(H) / 8 + 1e-12
    v = -config.gain * jnp.linalg.solve(H + mu * jnp.eye(8, dtype=J.dtype), Jw.T @ e)
    a = cons.clip_norm(bounds, v / w)
    a = jnp.where(jnp.all(jnp.isfinite(a)), a, jnp.zeros_like(a))
    acts, grips = cons.project_sequence(bounds, grippers, a[None])
    return acts[0], grips[0]


def initial_memory(config: VSConfig) -> VSMemory:
    """A scene's memory before its first observation (the prior is built at the first step)."""
    f, w = config.n_features, config.window
    z = jnp.zeros
    return VSMemory(
        z((f, 8), jnp.float32),
        z((f,), jnp.float32),
        z((2, 4), jnp.float32),
        z((), jnp.float32),
        z((), jnp.int32),
        z((), jnp.int32),
        z((w, f), jnp.float32),
        z((w, 8), jnp.float32),
        z((w,), jnp.float32),
    )


def feature_step(
    config: VSConfig,
    bounds: cons.Bounds,
    s: jax.Array,
    s_star: jax.Array,
    grippers: jax.Array,
    memory: VSMemory,
    prior: jax.Array,
):
    """One servo step in feature space: learn from the last motion, reset if needed, act.

    ``s``, ``s_star`` (F,) current and target features; ``grippers`` (2, 4) now; ``prior``
    (F, 8) the Jacobian to start from (and to reset to). Returns ``(action (8,), memory,
    VSInfo, grippers after (2, 4))``.
    """
    w = _weights(bounds, s.dtype)
    first = memory.step == 0
    ds = s - memory.f_prev
    da = (grippers - memory.g_prev).reshape(8)
    ok = (~first) & (jnp.linalg.norm(da * w) > config.min_motion)
    ok = ok & jnp.all(jnp.isfinite(ds))
    if config.estimator == "broyden":
        J, learned = broyden_update(config, bounds, memory.J, ds, da)
        mem = memory
    else:
        mem = window_push(memory, ds, da * w, ok)
        J, _ = window_update(config, bounds, memory.J, mem.dS, mem.dV, mem.valid)
        learned = ok
    learned = learned & ok
    J = jnp.where(ok, J, memory.J)

    e = s - s_star
    err = jnp.linalg.norm(e)
    # stalled counts as growing: a wrong estimate can predict no progress where there is some,
    # and the tiny motions it then commands carry no information to correct it
    rms = err / math.sqrt(config.keypoints)
    stalled = (err > (1 - config.progress) * memory.err_prev) & (rms > config.tol)
    grow = jnp.where((~first) & stalled, memory.grow + 1, 0)
    cond = condition(bounds, J)
    reset = first | (grow >= config.patience) | (cond < config.min_condition) | ~jnp.all(jnp.isfinite(J))
    J = jnp.where(reset, prior, J)
    grow = jnp.where(reset, 0, grow)
    valid = jnp.where(reset, jnp.zeros_like(mem.valid), mem.valid)
    cond = jnp.where(reset, condition(bounds, J), cond)

    action, after = control(config, bounds, J, e, grippers)
    pred = e + J @ action
    info = VSInfo(err, rms, jnp.sum(pred * pred), jnp.linalg.norm((J / w).T @ e), learned & ~reset, reset, cond)
    memory = VSMemory(J, s, grippers, err, grow.astype(jnp.int32), memory.step + 1, mem.dS, mem.dV, valid)
    return action, memory, info, after


def servo_step(config: VSConfig, bounds: cons.Bounds, obs: DynState, target: jax.Array, memory: VSMemory):
    """One control step from an observation ``obs`` (particles (h, n, 3), grippers (2, 4)) towards
    ``target`` (m, 3) particles. Returns ``(action (8,), memory, VSInfo)``."""
    particles = obs.particles[-1]
    s = features(config, particles)
    s_star = features(config, target.astype(particles.dtype))
    prior = rigid_prior(config, particles, obs.grippers)
    action, memory, info, _ = feature_step(config, bounds, s, s_star, obs.grippers, memory, prior)
    return action, memory, info


def plan_result(config: VSConfig, action: jax.Array, after: jax.Array, info: VSInfo) -> PlanResult:
    """The step as a :class:`~soijax.planning.mpc.PlanResult` (horizon 1): ``cost`` and
    ``shooting_cost`` are ``‖e‖²`` now, ``refined_costs`` the predicted ``‖e + J a‖²``."""
    cost = info.error**2
    return PlanResult(
        action[None], cost, cost, after[None], info.rms < config.tol, info.grad_norm, info.predicted[None]
    )


class VisualServo:
    """The closed-loop controller protocol around :func:`servo_step`, jitted once.

    ``act(obs, target, key, memory) -> (PlanResult, memory)`` for one scene,
    ``act_batch`` for ``B`` scenes (a ``vmap``; every argument with a leading axis ``B``).
    The key is unused: the controller is deterministic. ``traces`` counts the times the
    step was traced (once per shape and per entry point).
    """

    def __init__(self, config: VSConfig = VSConfig(), bounds: cons.Bounds = cons.Bounds(), n_particles: int = 64):
        self.config, self.bounds, self.n_particles = config, bounds, n_particles
        self.traces = 0

        def _act(obs, target, key, memory):
            del key
            self.traces += 1  # runs only while tracing
            particles = obs.particles[-1]
            s = features(config, particles)
            s_star = features(config, target.astype(particles.dtype))
            prior = rigid_prior(config, particles, obs.grippers)
            action, memory, info, after = feature_step(config, bounds, s, s_star, obs.grippers, memory, prior)
            return plan_result(config, action, after, info), memory

        self._act = jax.jit(_act)
        self._act_batch = jax.jit(jax.vmap(_act))

    @property
    def history(self) -> int:
        return 1

    @property
    def horizon(self) -> int:
        return 1

    def initial_memory(self) -> VSMemory:
        return initial_memory(self.config)

    def act(self, obs: DynState, target: jax.Array, key: jax.Array, memory: VSMemory):
        return self._act(obs, target, key, memory)

    def act_batch(self, obs: DynState, targets: jax.Array, keys: jax.Array, memory: VSMemory):
        return self._act_batch(obs, targets, keys, memory)


__all__ = [
    "ESTIMATORS",
    "FRAMES",
    "VSConfig",
    "VSInfo",
    "VSMemory",
    "VisualServo",
    "broyden_update",
    "condition",
    "control",
    "feature_step",
    "features",
    "initial_memory",
    "keypoints",
    "plan_result",
    "rigid_prior",
    "servo_step",
    "window_push",
    "window_update",
]
