"""The training loss of one window: a ``K``-step rollout scored by the hybrid cost.

A window ``(e, t)`` of episode ``e`` starts at frame ``t``: ``h`` frames of history
(``data["padded"]`` repeats the first frame before the episode starts, the scene
being at rest), the gripper poses at ``t``, the ``K`` actions from ``t`` and the
``K`` frames they lead to. Both the single-device steps (:mod:`.training`) and the
data-parallel ones (:mod:`.parallel`) take their loss from here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from soijax import costs
from soijax.models import gnn as model_lib


def window_loss(
    model_config: model_lib.ModelConfig,
    cost: costs.CostConfig,
    rollout_steps: int,
    params,
    data: dict,
    e: jax.Array,
    t: jax.Array,
) -> jax.Array:
    """``(1/K) Σ_k hybrid(x̂_{t+k}, x_{t+k})`` over the model's ``K``-step rollout from window ``(e, t)``.

    Args:
      model_config, params: the model.
      cost: the hybrid cost scoring each predicted frame.
      rollout_steps: ``K``.
      data: the arrays of :func:`soijax.models.training.device_data`: ``padded``
        (E, h-1+F, N, 3), ``particles`` (E, F, N, 3), ``grippers`` (E, F, 2, 4),
        ``actions`` (E, F-1, 8).
      e, t: () episode and start frame.

    Returns:
      () the mean loss over the ``K`` steps.
    """
    h, k = model_config.history, rollout_steps
    hist = jax.lax.dynamic_slice_in_dim(data["padded"][e], t, h, axis=0)
    state = model_lib.DynState(hist, data["grippers"][e, t])
    acts = jax.lax.dynamic_slice_in_dim(data["actions"][e], t, k, axis=0)
    target = jax.lax.dynamic_slice_in_dim(data["particles"][e], t + 1, k, axis=0)
    _, pred = model_lib.rollout(model_config, params, state, acts)
    return jnp.mean(jax.vmap(lambda p, q: costs.hybrid(p, q, cost))(pred, target))


def batch_loss_sum(model_config, cost, rollout_steps, params, data, idx: jax.Array, weight: jax.Array) -> jax.Array:
    """``Σ_i weight_i · window_loss(idx_i)`` over windows ``idx`` (B, 2) with weights (B,)."""
    losses = jax.vmap(lambda e, t: window_loss(model_config, cost, rollout_steps, params, data, e, t))(
        idx[:, 0], idx[:, 1]
    )
    return jnp.sum(losses * weight)


__all__ = ["batch_loss_sum", "window_loss"]
