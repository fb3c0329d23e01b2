"""The bimanual constraints: step bound ``‖a_t‖ ≤ ε`` and ``d_lb ≤ ‖R0 − R1‖ ≤ d_ub``.

The data-collection policy and the planner honour them by construction: :func:`project`
maps any action to a feasible one, and the bounds are tightened by a small margin inside
so that float rounding never lands outside. The action norm counts yaw as the arc it
sweeps at ``rot_radius``, so metres and radians mix: ``‖a‖² = Σ_arms ‖Δp‖² +
(rot_radius·Δrz)²``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from soijax.costs import safe_sqrt


@dataclasses.dataclass(frozen=True)
class Bounds:
    """The constraint set.

    Attributes:
      eps: bound on the (weighted) norm of one bimanual action, m.
      d_lb, d_ub: bounds on the distance between the two grippers, m.
      rot_radius: length that converts yaw to arc length in the action norm, m.
    """

    eps: float = 0.03
    d_lb: float = 0.12
    d_ub: float = 0.36
    rot_radius: float = 0.1

    def __post_init__(self):
        if not (self.eps > 0):
            raise ValueError(f"Bounds.eps must be positive, got {self.eps}")
        if not (0 <= self.d_lb < self.d_ub):
            raise ValueError(
                f"Bounds.d_lb and Bounds.d_ub need 0 <= d_lb < d_ub, got d_lb={self.d_lb}, d_ub={self.d_ub}"
            )
        if not (self.rot_radius > 0):
            raise ValueError(f"Bounds.rot_radius must be positive, got {self.rot_radius}")

    @property
    def weights(self) -> np.ndarray:
        return np.array([1.0, 1.0, 1.0, self.rot_radius] * 2)


MARGIN = 1e-4  # relative tightening of every bound, so that float32 rounding never lands outside


def action_norm(bounds: Bounds, action: jax.Array) -> jax.Array:
    """Weighted norm of one action (8,); its gradient is finite at zero."""
    v = action * jnp.asarray(bounds.weights, action.dtype)
    return jnp.sqrt(jnp.sum(v * v) + 1e-30)


def gripper_distance(grippers: jax.Array) -> jax.Array:
    """Distance between the two gripper positions of ``grippers`` (2, 4)."""
    return jnp.linalg.norm(grippers[0, :3] - grippers[1, :3])


def relative_motion(grippers: jax.Array, actions: jax.Array):
    """``r = p0 − p1`` (3,) of ``grippers`` (2, 4) and how ``actions`` (..., 8) move it, ``v = Δp0 − Δp1`` (..., 3)."""
    a = actions.reshape(actions.shape[:-1] + (2, 4))
    return grippers[0, :3] - grippers[1, :3], a[..., 0, :3] - a[..., 1, :3]


def distance_quadratic(r: jax.Array, v: jax.Array):
    """``(c0, c1, c2)`` with ``‖r + s·v‖² = c0 + c1·s + c2·s²``: the squared gripper distance along the motion.

    r: (3,), v: (..., 3) from :func:`relative_motion` -> c0 (), c1 (...), c2 (...).
    """
    return r @ r, 2 * (v @ r), jnp.sum(v * v, axis=-1)


def sample_step_ball(key: jax.Array, bounds: Bounds, shape: tuple, fraction: float, dtype=jnp.float32) -> jax.Array:
    """Uniform samples ``v = a·w`` (*shape, 8) of the weighted step ball ``‖a·w‖ ≤ fraction·ε``.

    Weighted coordinates (``v / bounds.weights`` are the actions), so that the planner maps
    ``v`` to its unconstrained variable directly. A uniform direction times a radius
    ``fraction·ε·U^(1/8)``: uniform density in 8 dimensions.
    """
    shape = tuple(shape)
    k_dir, k_rad = jax.random.split(key)
    u = jax.random.normal(k_dir, shape + (8,), dtype)
    # no guard against an all-zero draw (probability ~0; its NaN sample is rejected by
    # feasible_mask's comparisons and ranked last by the planner's isfinite): a guard
    # would stop XLA from turning the division into a multiply by rsqrt, and so change
    # the planner's samples in their last bits
    u = u / jnp.linalg.norm(u, axis=-1, keepdims=True)
    radius = fraction * bounds.eps * jax.random.uniform(k_rad, shape + (1,), dtype) ** (1 / 8)
    return u * radius


def clip_norm(bounds: Bounds, action: jax.Array) -> jax.Array:
    """Scale ``action`` (8,) down onto the ball ``‖a‖ ≤ ε`` if it lies outside."""
    n = action_norm(bounds, action)
    eps = bounds.eps * (1 - MARGIN)
    return action * jnp.minimum(1.0, eps / jnp.maximum(n, 1e-12))


def _safe_div(num, den, ok):
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 2.0)


# Below these, a motion is far too small to move the distance by the margin, so
# treating it as "no crossing" is safe; above them the divisions and their
# gradients stay finite.
_TINY_DEN = 1e-12
_TINY_C2 = 1e-16


def _exit_upper(c0, c1, c2, r2):
    """Smallest s in (0, 1] where q(s) = c0 + c1 s + c2 s² rises through r2 > c0, else 1.

    The larger root of q = r2 without cancellation for either sign of ``c1`` (the textbook
    formula loses the root next to 0 in float32 when the grippers sit at the bound, where
    projected actions leave them); divisions and roots are guarded on both sides of their
    ``where`` so that the untaken branch's gradient stays finite.
    """
    sq = safe_sqrt(c1 * c1 + 4 * c2 * (r2 - c0))  # disc >= c1^2 since r2 > c0
    den = c1 + sq
    root_pos = _safe_div(2 * (r2 - c0), den, den > _TINY_DEN)  # c1 >= 0
    root_neg = _safe_div(sq - c1, 2 * c2, c2 > _TINY_C2)  # c1 < 0
    return jnp.minimum(1.0, jnp.where(c1 >= 0, root_pos, root_neg))


def _exit_lower(c0, c1, c2, r2):
    """Smallest s in (0, 1] where q(s) falls through r2 < c0, else 1 (the smaller root, stably)."""
    disc = c1 * c1 - 4 * c2 * (c0 - r2)
    den = safe_sqrt(disc) - c1
    ok = (c1 < 0) & (disc >= 0) & (den > _TINY_DEN)
    return jnp.minimum(1.0, _safe_div(2 * (c0 - r2), den, ok))


def feasible_fraction(bounds: Bounds, grippers: jax.Array, action: jax.Array) -> jax.Array:
    """Largest ``s ∈ [0, 1]`` such that the motion ``s·a`` keeps the gripper distance in bounds.

    The squared distance is a convex quadratic in ``s``, so the feasible set around 0 is
    an interval ending at the first crossing of ``d_ub`` or ``d_lb``. Grippers outside the
    bounds may only move to reduce the violation.
    """
    c0, c1, c2 = distance_quadratic(*relative_motion(grippers, action))
    lb = (bounds.d_lb * (1 + MARGIN)) ** 2
    ub = (bounds.d_ub * (1 - MARGIN)) ** 2
    # At or above the (tightened) upper bound, an inward first-order motion (c1 < 0) may
    # still end further apart than it started when it also moves sideways (convex q):
    # allow it only up to where q(s) comes back to c0, i.e. s < -c1/c2 (shrunk by the
    # margin so that q stays strictly below c0).
    back = jnp.where(c2 > _TINY_C2, -c1 / jnp.where(c2 > _TINY_C2, c2, 1.0), 1.0) * (1 - MARGIN)
    s_ub = jnp.where(c0 < ub, _exit_upper(c0, c1, c2, ub), jnp.where(c1 < 0, jnp.minimum(1.0, back), 0.0))
    # leaving the lower bound: the squared distance decreases through lb (below lb with
    # c1 > 0, q only grows for s > 0, so any s is fine)
    s_lb = jnp.where(c0 > lb, _exit_lower(c0, c1, c2, lb), jnp.where(c1 > 0, 1.0, 0.0))
    return jnp.clip(jnp.minimum(s_ub, s_lb), 0.0, 1.0)


def project(bounds: Bounds, grippers: jax.Array, action: jax.Array) -> jax.Array:
    """A feasible action near ``action`` (8,) for grippers at ``grippers`` (2, 4).

    Clip to the step bound, then shorten both arms' translations by one factor until the
    gripper distance stays in ``[d_lb, d_ub]`` (yaw does not move the grippers apart).
    """
    a = clip_norm(bounds, action)
    s = feasible_fraction(bounds, grippers, a)
    mask = jnp.asarray([1.0, 1.0, 1.0, 0.0] * 2, a.dtype)
    return a * (mask * s + (1 - mask))


def project_sequence(bounds: Bounds, grippers: jax.Array, actions: jax.Array):
    """Project a sequence ``actions`` (T, 8) step by step from ``grippers`` (2, 4).

    Returns ``(feasible actions (T, 8), gripper poses after each step (T, 2, 4))``.
    """

    def body(g, a):
        a = project(bounds, g, a)
        g = g + a.reshape(2, 4)
        return g, (a, g)

    # straight-line for planning horizons (a GPU pays a loop check per rolled iteration)
    _, (acts, grips) = jax.lax.scan(body, grippers, actions, unroll=max(1, min(actions.shape[0], 16)))
    return acts, grips


def is_feasible(bounds: Bounds, grippers: np.ndarray, actions: np.ndarray, tol: float = 1e-6) -> bool:
    """Host-side check that ``actions`` (T, 8) from ``grippers`` (2, 4) satisfy both bounds."""
    g = np.asarray(grippers, np.float64).copy()
    for a in np.asarray(actions, np.float64).reshape(-1, 8):
        if np.linalg.norm(a * bounds.weights) > bounds.eps * (1 + tol):
            return False
        g = g + a.reshape(2, 4)
        d = np.linalg.norm(g[0, :3] - g[1, :3])
        if not (bounds.d_lb * (1 - tol) <= d <= bounds.d_ub * (1 + tol)):
            return False
    return True
