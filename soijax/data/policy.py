"""The random data-collection policy: uniform in the step ball, feasible by rejection.

:func:`random_action` draws ``max_tries`` candidate actions at once, uniformly in the
weighted ball ``‖a·w‖ ≤ ε`` (``w = bounds.weights``: yaw counted as arc length at
``rot_radius``), and returns the first candidate that passes every check below. If
none passes it returns the zero action, which always passes from a feasible state.
Candidates are *rejected*, never projected, so the accepted actions are uniform over
the feasible part of the ball (up to the ``max_tries`` cap).

Checks (all on the state *after* the action; see :func:`feasible_mask`):

* step bound: ``‖a·w‖ ≤ ε`` (true by construction, re-checked in floating point);
* gripper distance: ``d_lb ≤ ‖p0 − p1‖ ≤ d_ub`` after the action. The lower bound is
  also checked along the straight-line motion (the distance is the root of a convex
  quadratic in the interpolation fraction, so the maximum along the path is at an end
  point but the minimum can lie inside it);
* floor clearance (the collision hook of :class:`PolicyConfig`): both grippers stay at
  or above ``z_min`` — and at or below ``z_max`` if that is set. The motion is linear,
  so the end points bound the whole path;
* an optional user ``check(grippers (2, 4), candidates (K, 8)) -> (K,) bool``, ANDed in
  (for extra collision checks).

Bounds are tightened by the same small relative margin (:data:`soijax.constraints.MARGIN`),
so that float32 rounding never lands outside them. A state that already sits on (or,
by rounding, just outside) a tightened bound only accepts actions that do not make that
violation worse; so the zero action is always accepted, and from a gripper distance of
exactly ``d_ub`` no action that increases the distance is ever chosen.

Everything is pure JAX with static shapes: ``jit`` and ``vmap`` freely.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from soijax.constraints import MARGIN, Bounds, distance_quadratic, relative_motion, sample_step_ball


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Settings of the random policy.

    Attributes:
      max_tries: candidates drawn (at once, vectorised) per action.
      z_min: floor clearance: lowest gripper height allowed after an action, m.
      z_max: highest gripper height allowed, m; ``None`` for no ceiling.
    """

    max_tries: int = 16
    z_min: float = 0.2
    z_max: Optional[float] = None

    def __post_init__(self):
        if self.max_tries < 1:
            raise ValueError(f"PolicyConfig.max_tries must be at least 1, got {self.max_tries}")
        if self.z_max is not None and not (self.z_max > self.z_min):
            raise ValueError(f"PolicyConfig.z_max must exceed z_min, got z_min={self.z_min}, z_max={self.z_max}")


def sample_ball(key: jax.Array, bounds: Bounds, n: int, dtype=jnp.float32) -> jax.Array:
    """(n, 8) actions uniform in the weighted ball ``‖a·w‖ ≤ ε·(1 − margin)``."""
    return sample_step_ball(key, bounds, (n,), 1 - MARGIN, dtype) / jnp.asarray(bounds.weights, dtype)


def _excess(x, lo, hi):
    """How far ``x`` lies outside ``[lo, hi]`` (0 inside)."""
    return jnp.maximum(jnp.maximum(x - hi, lo - x), 0.0)


def feasible_mask(
    bounds: Bounds,
    policy: PolicyConfig,
    grippers: jax.Array,
    candidates: jax.Array,
    check: Optional[Callable] = None,
) -> jax.Array:
    """(K,) bool: which of ``candidates`` (K, 8) pass every check from ``grippers`` (2, 4).

    See the module docstring for the checks. A check that the current state already
    fails (at a bound, up to rounding) passes for candidates that do not worsen it.
    """
    g = grippers.astype(candidates.dtype)
    a = candidates.reshape(-1, 2, 4)
    w = jnp.asarray(bounds.weights, candidates.dtype)

    # Step bound.
    ok = jnp.linalg.norm(candidates * w, axis=1) <= bounds.eps * (1 - MARGIN / 2)

    # Gripper distance at the end of the motion, and its minimum along the motion.
    lb, ub = bounds.d_lb * (1 + MARGIN), bounds.d_ub * (1 - MARGIN)
    r, v = relative_motion(g, candidates)  # (3,), (K, 3)
    c0, c1, c2 = distance_quadratic(r, v)
    d0 = jnp.sqrt(c0)
    d1 = jnp.linalg.norm(r + v, axis=1)
    s_min = jnp.clip(-c1 / (2.0 * jnp.maximum(c2, 1e-20)), 0.0, 1.0)
    d_path_min = jnp.sqrt(jnp.maximum(c0 + c1 * s_min + c2 * s_min**2, 0.0))
    ok &= _excess(d1, lb, ub) <= _excess(d0, lb, ub)
    ok &= jnp.maximum(lb - d_path_min, 0.0) <= jnp.maximum(lb - d0, 0.0)

    # Floor clearance (and optional ceiling) of both grippers.
    z_hi = jnp.inf if policy.z_max is None else policy.z_max
    z0 = g[:, 2]  # (2,)
    z1 = z0 + a[:, :, 2]  # (K, 2)
    ok &= jnp.all(_excess(z1, policy.z_min, z_hi) <= _excess(z0, policy.z_min, z_hi), axis=1)

    if check is not None:
        ok &= jnp.asarray(check(grippers, candidates), bool).reshape(ok.shape)
    return ok


def random_action(
    key: jax.Array,
    bounds: Bounds,
    grippers: jax.Array,
    max_tries: Optional[int] = None,
    *,
    policy: PolicyConfig = PolicyConfig(),
    check: Optional[Callable] = None,
) -> jax.Array:
    """A random feasible action (8,) for grippers at ``grippers`` (2, 4) ``(x, y, z, yaw)``.

    Draws ``max_tries`` (default ``policy.max_tries``) candidates uniformly in the
    weighted step ball and returns the first one that :func:`feasible_mask` accepts,
    or zeros if none does.

    Args:
      key: PRNG key.
      bounds: the step and distance bounds.
      grippers: (2, 4) current gripper poses.
      max_tries: number of candidates; overrides ``policy.max_tries``.
      policy: floor clearance ``z_min`` / ceiling ``z_max`` and the default ``max_tries``.
      check: optional extra check ``(grippers, candidates (K, 8)) -> (K,) bool``.
    """
    k = policy.max_tries if max_tries is None else int(max_tries)
    grippers = jnp.asarray(grippers)
    dtype = jnp.promote_types(grippers.dtype, jnp.float32)
    grippers = grippers.astype(dtype)
    cand = sample_ball(key, bounds, k, dtype)
    ok = feasible_mask(bounds, policy, grippers, cand, check)
    first = jnp.argmax(ok)  # first True (0 if none, then masked below)
    return jnp.where(ok[first], cand[first], jnp.zeros_like(cand[first]))


def episode_keys(seed, indices) -> jax.Array:
    """Keys of episodes ``indices``: ``fold_in(PRNGKey(seed), i)`` each.

    ``seed`` is an int or an already made base key (traceable then).
    """
    base = jax.random.PRNGKey(seed) if isinstance(seed, (int, np.integer)) else seed
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(indices, jnp.uint32))
