"""A loop's particles as an ordered ring: what the physics baselines and keypoints start from.

Observed particles carry no order, but a mass-spring or finite-element model needs a
topology and keypoints an identity. :func:`ring_nodes` recovers both from the points
alone (the loop's plane, the points' angles about the centroid in it, the closed polygon
sampled at ``m`` evenly spaced angles from a canonical direction), so a target's nodes
correspond to a state's. It assumes the paper's loops: closed curves star-shaped about
their centroid in their best-fit plane.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from soijax.sim.env import resample_closed


def plane_frame(points: jax.Array):
    """``(centroid (3,), frame (3, 3))`` of points (n, 3): columns ``u, v, normal``.

    ``normal``: the least-variance direction, turned upwards (the loops are held roughly
    level), so the ring runs the same way for the same shape; ``u``, the angle origin: world
    +x projected on the plane (+y for a plane nearly normal to x). Both rules are continuous
    for these loops, so the nodes do not jump between frames.
    """
    c = jnp.mean(points, axis=0)
    d = points - c
    _, vecs = jnp.linalg.eigh(d.T @ d)
    normal = vecs[:, 0]
    normal = normal * jnp.where(normal[2] < 0, -1.0, 1.0)
    axes = jnp.eye(3, dtype=points.dtype)
    ref = jnp.where(jnp.abs(normal[0]) > 0.9, axes[1], axes[0])
    u = ref - jnp.dot(ref, normal) * normal
    u = u / jnp.linalg.norm(u)
    v = jnp.cross(normal, u)
    return c, jnp.stack([u, v, normal], axis=1)


def ring_angles(points: jax.Array) -> jax.Array:
    """(n,) angle of each point about the centroid in the loop's plane, in ``[-π, π)``."""
    c, frame = plane_frame(points)
    local = (points - c) @ frame
    return jnp.arctan2(local[:, 1], local[:, 0])


def ring_order(points: jax.Array) -> jax.Array:
    """(n,) indices that sort ``points`` (n, 3) around the ring."""
    return jnp.argsort(ring_angles(points))


def ring_nodes(points: jax.Array, m: int) -> jax.Array:
    """(m, 3) ordered nodes of the ring through ``points`` (n, 3), at angles ``-π + 2πj/m``, each
    interpolated linearly in angle between the two sorted points that bracket it."""
    order = ring_order(points)
    a = ring_angles(points)[order]
    p = points[order]
    a_ext = jnp.concatenate([a[-1:] - 2 * jnp.pi, a, a[:1] + 2 * jnp.pi])
    p_ext = jnp.concatenate([p[-1:], p, p[:1]], axis=0)
    theta = -jnp.pi + 2 * jnp.pi * jnp.arange(m, dtype=points.dtype) / m
    i = jnp.clip(jnp.searchsorted(a_ext, theta, side="right") - 1, 0, a_ext.shape[0] - 2)
    t = (theta - a_ext[i]) / jnp.maximum(a_ext[i + 1] - a_ext[i], 1e-9)
    return p_ext[i] + t[:, None] * (p_ext[i + 1] - p_ext[i])


def ring_particles(nodes: jax.Array, n: int) -> jax.Array:
    """(n, 3) particles spaced evenly by arc length along the closed polygon ``nodes`` (m, 3):
    a node model's prediction in the form the cost compares with observed particles."""
    return resample_closed(nodes, n)


def handle_nodes(nodes: jax.Array, grippers: jax.Array) -> jax.Array:
    """(2,) index of the node nearest each gripper's position (grippers (2, 4))."""
    d = jnp.linalg.norm(nodes[None, :, :] - grippers[:, None, :3], axis=-1)
    return jnp.argmin(d, axis=1)


__all__ = ["handle_nodes", "plane_frame", "ring_angles", "ring_nodes", "ring_order", "ring_particles"]
