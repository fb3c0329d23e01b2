"""Data-parallel training steps over a device mesh (see :mod:`soijax.distributed`), for every kind.

:func:`make_sharded_steps` returns the same two functions as
:func:`soijax.models.training.make_steps`, with the same call signatures, for a mesh
of several devices: the global batch of window indices is padded with zero-weight
windows to a multiple of the device count and split over the mesh's ``"data"`` axis;
parameters, optimiser state and the dataset arrays are replicated. Inside
``shard_map`` each device takes the gradient of the weighted loss sum of its own
windows, and one ``psum`` (XLA's all-reduce) adds loss sums, gradients and weights
over the devices; every device then divides by the total weight and applies the same
Adam update to its copy of the parameters. The loss is the same weighted mean as on one device, so the numbers
agree with :func:`make_steps` to float32 summation order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from soijax import distributed as dist
from soijax.models.loss import batch_loss_sum


def make_sharded_steps(model, tcfg, optimizer, mesh: Mesh, axis: str = dist.AXIS):
    """``(train_step, eval_loss)`` like :func:`~soijax.models.training.make_steps`, sharded over ``mesh``.

    ``train_step(params, opt_state, data, idx (B, 2))`` and ``eval_loss(params, data,
    idx (B, 2), weight (B,))`` take host or device arrays of any ``B``; ``params``,
    ``opt_state`` and ``data`` should be :func:`soijax.distributed.replicate`-d once
    (they are moved otherwise). The functions carry ``mesh`` as an attribute.
    """
    n = mesh.size
    rep = dist.replicated_sharding(mesh)
    bat = dist.batch_sharding(mesh, axis)

    def local_sum(params, data, idx, weight):  # this device's windows: sum of weighted losses
        return batch_loss_sum(model, tcfg.cost, tcfg.rollout_steps, params, data, idx, weight)

    def local_grad(params, data, idx, weight):  # local sums and their gradient, then summed over devices
        total, grads = jax.value_and_grad(local_sum)(params, data, idx, weight)
        return jax.lax.psum((total, grads, jnp.sum(weight)), axis)

    def local_eval(params, data, idx, weight):
        return jax.lax.psum((local_sum(params, data, idx, weight), jnp.sum(weight)), axis)

    # check_vma off: ott's Sinkhorn loop mixes per-device and replicated values in a cond
    specs = dict(mesh=mesh, in_specs=(P(), P(), P(axis), P(axis)), out_specs=P(), check_vma=False)
    grad_sums = jax.shard_map(local_grad, **specs)
    eval_sums = jax.shard_map(local_eval, **specs)

    def batch_loss(params, data, idx, weight):
        total, count = eval_sums(params, data, idx, weight)
        return total / jnp.maximum(count, 1.0)

    def _train(params, opt_state, data, idx, weight):
        total, grads, count = grad_sums(params, data, idx, weight)
        denom = jnp.maximum(count, 1.0)
        loss, grads = total / denom, jax.tree_util.tree_map(lambda g: g / denom, grads)
        if tcfg.nonfinite == "skip":
            grads = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grads)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    train_jit = jax.jit(_train, in_shardings=(rep, rep, rep, bat, bat), out_shardings=(rep, rep, rep))
    eval_jit = jax.jit(batch_loss, in_shardings=(rep, rep, bat, bat), out_shardings=rep)

    def _batch(idx, weight=None):
        idx = np.asarray(idx)
        w = np.ones(len(idx), np.float32) if weight is None else np.asarray(weight, np.float32)
        m = dist.padded_size(len(idx), n)
        if m > len(idx):  # zero-weight windows make the batch a multiple of the device count
            idx = np.concatenate([idx, np.repeat(idx[:1], m - len(idx), axis=0)])
            w = np.concatenate([w, np.zeros(m - len(w), np.float32)])
        return dist.shard_batch((idx.astype(np.int32), w), mesh, axis)

    def train_step(params, opt_state, data, idx):
        i, w = _batch(idx)
        return train_jit(params, opt_state, data, i, w)

    def eval_loss(params, data, idx, weight):
        i, w = _batch(idx, weight)
        return eval_jit(params, data, i, w)

    train_step.mesh = eval_loss.mesh = mesh
    return train_step, eval_loss


__all__ = ["make_sharded_steps"]
