"""Episodes of the random policy on the MJX loop, in pure JAX.

:func:`generate_episode` rolls out one episode (a ``lax.scan`` over actions);
:func:`make_batch_fn` vmaps it under one ``jit``, ``vmap_width`` episodes at a time (capped
on CPU, :func:`soijax.sim.cholesky_safe_width`). Episode ``i``'s key is
``fold_in(PRNGKey(seed), i)``, so that a seed fixes the dataset whatever the batch size.
"""

from __future__ import annotations

import functools
from typing import Dict

import jax
import jax.numpy as jnp

from soijax.constraints import Bounds
from soijax.data.config import GenerateConfig
from soijax.data.policy import PolicyConfig, episode_keys, random_action
from soijax.sim import env as sim_env
from soijax.sim.cphysics import rest_mjx_data
from soijax.sim.scene import pack_state


def _frame(loop, data, n_particles):
    """The records of one frame; positions from the kinematics of ``data``'s own qpos."""
    from mujoco import mjx

    kin = mjx.kinematics(loop.model, data)  # mjx.step leaves the poses of the previous qpos
    return dict(
        particles=sim_env.particles(loop, kin, n_particles),
        grippers=sim_env.gripper_pose(loop, data),
        handles=sim_env.handle_positions(loop, kin),
        residual=sim_env.closing_residual(loop, kin),
        state=pack_state(data, jnp),
    )


def generate_episode(
    loop_model: sim_env.Loop,
    key: jax.Array,
    n_actions: int,
    n_particles: int,
    bounds: Bounds,
    policy: PolicyConfig = PolicyConfig(),
    data0=None,
    frames_per_action: int = 1,
) -> Dict[str, jax.Array]:
    """Roll out one random-policy episode of ``n_actions`` actions, ``frames_per_action`` frames each.

    ``data0`` is the start state (:func:`rest_data`; ``None``: the flat built circle of
    :func:`soijax.sim.reset`). Returns ``particles (F, N, 3)``, ``grippers (F, 2, 4)``,
    ``handles (F, 2, 3)``, ``residual (F, 2)``, ``state (F, S)`` (frame 0 the start,
    ``F = n_actions · fpa + 1``) and ``actions (A, 8)``, action ``k`` taking frame ``k·fpa``
    to ``(k+1)·fpa``.
    """
    if data0 is None:
        data0 = sim_env.reset(loop_model)
    fpa = int(frames_per_action)

    def body(data, k):
        grippers = sim_env.gripper_pose(loop_model, data)
        action = random_action(k, bounds, grippers, policy=policy)
        data, frames = sim_env.step_frames(
            loop_model, data, action, fpa, observe=lambda d: _frame(loop_model, d, n_particles)
        )
        return data, (action, frames)

    keys = jax.random.split(key, n_actions)
    _, (actions, frames) = jax.lax.scan(body, data0, keys)  # frames: (A, fpa, ...)
    first = _frame(loop_model, data0, n_particles)
    out = {k: jnp.concatenate([first[k][None], frames[k].reshape((-1,) + frames[k].shape[2:])], axis=0) for k in first}
    out["actions"] = actions
    return out


@functools.lru_cache(maxsize=8)
def make_batch_fn(
    n_actions: int,
    n_particles: int,
    bounds: Bounds,
    policy: PolicyConfig,
    vmap_width: int,
    frames_per_action: int = 1,
):
    """A jitted ``f(loop, data0, base_key, indices (P,)) -> dict of (P, ...) arrays``.

    ``P`` is a multiple of ``vmap_width``: groups of ``vmap_width`` run in a ``lax.map``, so
    that an episode is computed at the same vector width (bit-identical) in any batch and
    the batched Cholesky stays narrow. Memoised, the scene and key being arguments: calls
    that differ in seed, episode count or batch size share one compiled function.
    """

    def one(loop_model, data0, key):
        return generate_episode(
            loop_model, key, n_actions, n_particles, bounds, policy, data0=data0, frames_per_action=frames_per_action
        )

    def batch(loop_model, data0, base_key, indices):
        keys = episode_keys(base_key, indices)
        groups = keys.reshape((-1, vmap_width) + keys.shape[1:])
        vone = jax.vmap(one, in_axes=(None, None, 0))
        out = jax.lax.map(lambda k: vone(loop_model, data0, k), groups)
        return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), out)

    return jax.jit(batch)


def rest_data(mj_model, config: "GenerateConfig | None" = None):
    """``mjx.Data`` of the settled rest pose, computed in C MuJoCo (no XLA compile)."""
    config = config or GenerateConfig()
    return rest_mjx_data(config.loop, config.sim, mj_model)


__all__ = ["generate_episode", "make_batch_fn", "rest_data"]
