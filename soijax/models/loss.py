"""The training loss of one window, for every kind: a ``K``-step rollout scored by the hybrid cost.

A window ``(e, t)`` of episode ``e`` starts at frame ``t``: ``h`` frames of history
(``data["padded"]`` repeats the first frame before the episode starts, the scene being at
rest), the gripper poses at ``t``, the ``K`` actions from ``t`` and the ``K`` frames they
lead to. The single-device steps (:mod:`.training`) and the data-parallel ones
(:mod:`.parallel`) both take their loss from here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from soijax import costs
from soijax.models.gnn import DynState


def window_loss(model, cost: costs.CostConfig, rollout_steps: int, params, data: dict, e, t) -> jax.Array:
    """``(1/K) Σ_k hybrid(points(x̂_{t+k}), target_points(x_{t+k}))``: () from window ``(e, t)``.

    ``data``: :func:`soijax.models.training.device_data`'s ``padded`` (E, h-1+F, N, 3),
    ``particles`` (E, F, N, 3), ``grippers`` (E, F, 2, 4), ``actions`` (E, F-1, 8).
    """
    h, k = model.history, rollout_steps
    hist = jax.lax.dynamic_slice_in_dim(data["padded"][e], t, h, axis=0)
    state = model.state(DynState(hist, data["grippers"][e, t]))
    acts = jax.lax.dynamic_slice_in_dim(data["actions"][e], t, k, axis=0)
    target = jax.lax.dynamic_slice_in_dim(data["particles"][e], t + 1, k, axis=0)

    def body(s, a):
        s = model.step(params, s, a)
        return s, model.points(s)

    _, pred = jax.lax.scan(body, state, acts)
    return jnp.mean(jax.vmap(lambda p, q: costs.hybrid(p, model.target_points(q), cost))(pred, target))


def batch_loss_sum(model, cost, rollout_steps, params, data, idx: jax.Array, weight: jax.Array) -> jax.Array:
    """``Σ_i weight_i · window_loss(idx_i)`` over windows ``idx`` (B, 2) with weights (B,)."""
    losses = jax.vmap(lambda e, t: window_loss(model, cost, rollout_steps, params, data, e, t))(idx[:, 0], idx[:, 1])
    return jnp.sum(losses * weight)


__all__ = ["batch_loss_sum", "window_loss"]
