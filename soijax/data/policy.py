"""The random data-collection policy: uniform in the step ball, feasible by rejection.

:func:`random_action` draws ``max_tries`` candidates at once, uniformly in the weighted
ball ``‖a·w‖ ≤ ε``, and returns the first that :func:`feasible_mask` accepts, else the
zero action. Candidates are rejected, never projected, so that the accepted actions are
uniform over the feasible part of the ball.

The checks: the step bound; the gripper distance in ``[d_lb, d_ub]`` after the action,
and above ``d_lb`` along the straight-line motion too (its minimum can lie inside the
path, its maximum cannot); both grippers within ``[z_min, z_max]`` (a linear motion:
the end points bound the path); an optional user ``check``. Bounds are tightened by
:data:`soijax.constraints.MARGIN` against float32 rounding, and a state already on a
bound accepts the actions that do not worsen it, so the zero action always passes.
Pure JAX with static shapes.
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
    """(K,) bool: which of ``candidates`` (K, 8) pass every check (the module's) from ``grippers`` (2, 4)."""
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
    """A random feasible action (8,) from ``grippers`` (2, 4) ``(x, y, z, yaw)``, zeros if none is found.

    ``max_tries`` overrides ``policy.max_tries``; ``check(grippers, candidates (K, 8)) -> (K,) bool``
    is ANDed into :func:`feasible_mask`.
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
    """Keys of episodes ``indices``: ``fold_in(PRNGKey(seed), i)``; ``seed`` an int or a base key."""
    base = jax.random.PRNGKey(seed) if isinstance(seed, (int, np.integer)) else seed
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(indices, jnp.uint32))
