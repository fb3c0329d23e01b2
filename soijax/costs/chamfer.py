"""Pairwise distances and the Chamfer distance between the particle clouds of one scene."""

from __future__ import annotations

import jax.numpy as jnp


def _sq_dists(x, y):
    """Pairwise squared distances, (n, d), (m, d) -> (n, m).

    Explicit differences rather than ``|x|^2 + |y|^2 - 2 x.y``: never negative, and exact
    for coincident points (the sets are small).
    """
    diff = x[:, None, :] - y[None, :, :]
    return jnp.sum(diff * diff, axis=-1)


def safe_sqrt(d2):
    """sqrt with a finite (zero) gradient at 0.

    The double ``where`` keeps the value exact and stops the untaken branch's
    1/(2 sqrt(0)) from turning into NaN in the backward pass.
    """
    positive = d2 > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, d2, 1.0)), 0.0)


def _dists(x, y):
    """Pairwise Euclidean distances, (n, d), (m, d) -> (n, m), NaN-free gradients."""
    return safe_sqrt(_sq_dists(x, y))


def chamfer(x, y, squared=True):
    """Summed Chamfer distance ``sum_x min_y D(x, y) + sum_y min_x D(x, y)``.

    Args:
      x: (n, d) points.
      y: (m, d) points; m may differ from n.
      squared: ``D = |x - y|^2`` if True (the paper's CD), else ``|x - y|`` (a Python bool).

    Returns:
      Scalar, in squared length units (``squared=True``) or length units.
    """
    d = _sq_dists(x, y)
    if not squared:  # Python bool, fixed at trace time
        d = safe_sqrt(d)
    return jnp.sum(jnp.min(d, axis=1)) + jnp.sum(jnp.min(d, axis=0))


def chamfer_mean(x, y, squared=True):
    """Per-point mean Chamfer ``0.5 * (mean_x min_y D + mean_y min_x D)``, ``D`` as in :func:`chamfer`.

    Independent of the number of points, so it can be mixed with a per-point EMD.

    Args:
      x: (n, d) points.
      y: (m, d) points.
      squared: see :func:`chamfer`.

    Returns:
      Scalar.
    """
    d = _sq_dists(x, y)
    if not squared:  # Python bool, fixed at trace time
        d = safe_sqrt(d)
    return 0.5 * (jnp.mean(jnp.min(d, axis=1)) + jnp.mean(jnp.min(d, axis=0)))
