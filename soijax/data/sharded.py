"""MJX data generation over several devices (see :mod:`soijax.distributed`).

:func:`make_sharded_batch_fn` runs :func:`soijax.data.mjx_gen.make_batch_fn` in
``shard_map``, the episode indices split over the mesh's ``"data"`` axis and the scene,
start state and base key replicated (with physics drawn per episode, its scene values and
start split like the indices). An episode's arrays depend only on its key and the
vector width, so that they are those of one device (bit-identical on the CPU).
"""

from __future__ import annotations

import functools

import jax
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from soijax import distributed as dist
from soijax.data.mjx_gen import make_batch_fn


@functools.lru_cache(maxsize=8)
def make_sharded_batch_fn(
    n_actions: int,
    n_particles: int,
    bounds,
    policy,
    vmap_width: int,
    frames_per_action: int,
    mesh: Mesh,
    axis: str = dist.AXIS,
    varying: tuple = (),
):
    """``f(loop, data0, base_key, indices (P,), leaves=()) -> dict of (P, ...) arrays``, jitted over ``mesh``.

    ``P`` must be a multiple of ``vmap_width · mesh.size``. The outputs are split over
    ``mesh`` along the episode axis (``jax.device_get`` gathers them).
    """
    one_device = make_batch_fn(n_actions, n_particles, bounds, policy, vmap_width, frames_per_action, varying)
    per_episode = P(axis) if varying else P()  # data0 and the scene leaves
    sharded = jax.shard_map(
        one_device,
        mesh=mesh,
        in_specs=(P(), per_episode, P(), P(axis), P(axis)),
        out_specs=P(axis),
        check_vma=False,
    )
    run = jax.jit(sharded)
    rep = dist.replicated_sharding(mesh)

    def batch(loop_model, data0, base_key, indices, leaves=()):
        # arrays committed to one device (the scene, its start state) go whole to every device
        loop_model, base_key = jax.tree_util.tree_map(
            lambda x: jax.device_put(x, rep) if isinstance(x, jax.Array) else x, (loop_model, base_key)
        )
        if varying:  # one start and scene values per episode: split like the indices
            data0, leaves = dist.shard_batch((data0, tuple(leaves)), mesh, axis)
        else:
            data0 = jax.tree_util.tree_map(lambda x: jax.device_put(x, rep) if isinstance(x, jax.Array) else x, data0)
        return run(loop_model, data0, base_key, dist.shard_batch(indices, mesh, axis), tuple(leaves))

    return batch


__all__ = ["make_sharded_batch_fn"]
