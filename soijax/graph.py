"""Particle graphs of the loop: attributes and a fixed-capacity radius graph.

Shapes stay static under ``jit``: every particle has ``max_neighbors`` edge slots, its
nearest neighbours in the radius, masked beyond them; more neighbours than slots set the
``overflow`` flag rather than losing edges without a trace.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

RIM, HANDLE0, HANDLE1 = 0, 1, 2  # particle attribute channels (one-hot)
EDGE_RIM_RIM, EDGE_HANDLE_RIM, EDGE_HANDLE_HANDLE = 0, 1, 2
N_ATTRS = 3
N_EDGE_TYPES = 3


class Graph(NamedTuple):
    """A radius graph with a fixed number of edge slots per receiving particle.

    Attributes:
      senders: (n, k) index of the particle sending along each slot.
      mask: (n, k) whether the slot holds a real edge.
      edge_type: (n, k, N_EDGE_TYPES) one-hot type of each edge.
      overflow: () bool, some particle had more than ``k`` neighbours in range.
      n_edges: () number of real edges.
    """

    senders: jax.Array
    mask: jax.Array
    edge_type: jax.Array
    overflow: jax.Array
    n_edges: jax.Array


def particle_attributes(points: jax.Array, handles: jax.Array, radius: float) -> jax.Array:
    """One-hot attributes ``(n, 3)``: rim, handle of arm 0, handle of arm 1.

    A particle of ``points`` (n, 3) is a handle particle of arm ``k`` inside the open ball
    of ``radius`` (m) around ``handles[k]`` (2, 3) (the paper's ``B_r(x_handle)``); in both
    balls the nearer handle wins.
    """
    d = jnp.linalg.norm(points[:, None, :] - handles[None, :, :], axis=-1)  # (n, 2)
    inside = d < radius
    nearer1 = d[:, 1] < d[:, 0]
    h0 = inside[:, 0] & ~(inside[:, 1] & nearer1)
    h1 = inside[:, 1] & ~h0
    rim = ~(h0 | h1)
    return jnp.stack([rim, h0, h1], axis=-1).astype(points.dtype)


def radius_graph(points: jax.Array, attrs: jax.Array, radius: float, max_neighbors: int) -> Graph:
    """Edges between particles closer than ``radius``, at most ``max_neighbors`` per receiver.

    Args:
      points: (n, 3) particles.
      attrs: (n, N_ATTRS) one-hot attributes from :func:`particle_attributes`.
      radius: connection distance ``d``, m (0.04 in the paper).
      max_neighbors: edge slots per receiving particle (static).
    """
    n = points.shape[0]
    k = min(max_neighbors, n - 1)
    d2 = jnp.sum((points[:, None, :] - points[None, :, :]) ** 2, axis=-1)
    d2 = jnp.where(jnp.eye(n, dtype=bool), jnp.inf, d2)
    in_range = d2 < radius**2
    neg, senders = jax.lax.top_k(-d2, k)  # nearest first
    mask = -neg < radius**2
    overflow = jnp.any(jnp.sum(in_range, axis=1) > k)
    if k < max_neighbors:  # fewer particles than slots: pad with masked slots
        pad = max_neighbors - k
        senders = jnp.pad(senders, ((0, 0), (0, pad)))
        mask = jnp.pad(mask, ((0, 0), (0, pad)))
    is_handle = 1.0 - attrs[:, RIM]
    h_recv = is_handle[:, None]
    h_send = is_handle[senders]
    n_handle = h_recv + h_send  # 0, 1 or 2 handle ends
    edge_type = jax.nn.one_hot(n_handle.astype(jnp.int32), N_EDGE_TYPES, dtype=points.dtype)
    edge_type = edge_type * mask[..., None]
    return Graph(senders, mask, edge_type, overflow, jnp.sum(mask))
