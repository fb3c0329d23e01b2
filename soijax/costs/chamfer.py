"""Pairwise distances and the Chamfer distance between the particle clouds of one scene."""

from __future__ import annotations

import jax.numpy as jnp


def _sq_dists(x, y):
    """Pairwise squared distances, (n, d), (m, d) -> (n, m).

    Explicit differences, not ``|x|^2 + |y|^2 - 2 x.y``: never negative, exact for
    coincident points (the sets are small).
    """
    diff = x[:, None, :] - y[None, :, :]
    return jnp.sum(diff * diff, axis=-1)


def safe_sqrt(d2):
    """sqrt with a zero gradient at 0: the inner ``where`` keeps 1/(2 sqrt(0)) out of the backward pass."""
    positive = d2 > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, d2, 1.0)), 0.0)


def _dists(x, y):
    """Pairwise Euclidean distances, (n, d), (m, d) -> (n, m), NaN-free gradients."""
    return safe_sqrt(_sq_dists(x, y))


def chamfer(x, y, squared=True):
    """Summed Chamfer distance ``sum_x min_y D(x, y) + sum_y min_x D(x, y)``.

    ``x`` (n, d), ``y`` (m, d) -> scalar; ``D = |x - y|^2`` if ``squared`` (a Python bool;
    the paper's CD), else ``|x - y|``.
    """
    d = _sq_dists(x, y)
    if not squared:  # Python bool, fixed at trace time
        d = safe_sqrt(d)
    return jnp.sum(jnp.min(d, axis=1)) + jnp.sum(jnp.min(d, axis=0))


def chamfer_mean(x, y, squared=True):
    """Per-point mean Chamfer ``0.5 * (mean_x min_y D + mean_y min_x D)``; arguments as :func:`chamfer`.

    Independent of the number of points, so it can be mixed with a per-point EMD.
    """
    d = _sq_dists(x, y)
    if not squared:  # Python bool, fixed at trace time
        d = safe_sqrt(d)
    return 0.5 * (jnp.mean(jnp.min(d, axis=1)) + jnp.mean(jnp.min(d, axis=0)))
