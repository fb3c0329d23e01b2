"""Episodes of the random policy on the MJX loop, in pure JAX.

:func:`generate_episode` rolls out one episode (a ``lax.scan`` over actions);
:func:`make_batch_fn` vmaps it under one ``jit``, ``vmap_width`` episodes at a time (capped
on CPU, :func:`soijax.sim.cholesky_safe_width`). Episode ``i``'s key is
``fold_in(PRNGKey(seed), i)``, so that a seed fixes the dataset whatever the batch size.

With physics drawn per episode (:meth:`~soijax.data.GenerateConfig.episode_loop`) the
episodes' scenes differ only in the values of some model leaves (stiffness, damping,
friction, masses and inertias, the table's position; the structure is the same):
:func:`varying_leaves` names them, :func:`episode_scenes` stacks them and the episodes' rest
states, and the batch function vmaps over both.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Dict, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from soijax.constraints import Bounds
from soijax.data.config import GenerateConfig
from soijax.data.policy import PolicyConfig, episode_keys, random_action
from soijax.scene import FACTOR_FIELDS
from soijax.sim import cphysics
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
    varying: Tuple[int, ...] = (),
):
    """A jitted ``f(loop, data0, base_key, indices (P,), leaves=()) -> dict of (P, ...) arrays``.

    ``P`` is a multiple of ``vmap_width``: groups of ``vmap_width`` run in a ``lax.map``, so
    that an episode is computed at the same vector width (bit-identical) in any batch and
    the batched Cholesky stays narrow. Memoised, the scene and key being arguments: calls
    that differ in seed, episode count or batch size share one compiled function.

    ``varying``: indices of ``loop``'s leaves that differ per episode (:func:`varying_leaves`);
    then ``leaves`` holds them, each ``(P, ...)``, and ``data0`` is ``(P, ...)``, one start a
    episode (:func:`episode_scenes`). Empty: one scene and start for every episode.
    """

    def one(loop_model, data0, key):
        return generate_episode(
            loop_model, key, n_actions, n_particles, bounds, policy, data0=data0, frames_per_action=frames_per_action
        )

    def batch(loop_model, data0, base_key, indices, leaves=()):
        keys = episode_keys(base_key, indices)
        groups = keys.reshape((-1, vmap_width) + keys.shape[1:])
        if not varying:
            vone = jax.vmap(one, in_axes=(None, None, 0))
            out = jax.lax.map(lambda k: vone(loop_model, data0, k), groups)
        else:
            shared, tree = jax.tree_util.tree_flatten(loop_model)

            def own(mine, d0, key):  # the episode's scene: the shared leaves with its own ones
                flat = list(shared)
                for i, x in zip(varying, mine):
                    flat[i] = x
                return one(jax.tree_util.tree_unflatten(tree, flat), d0, key)

            # explicit sizes: some fields have no elements (no constraint rows of a kind)
            fold = lambda x: x.reshape((x.shape[0] // vmap_width, vmap_width) + x.shape[1:])  # noqa: E731
            per_episode = jax.tree_util.tree_map(fold, (tuple(leaves), data0))
            out = jax.lax.map(lambda g: jax.vmap(own)(*g), (*per_episode, groups))
        return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), out)

    return jax.jit(batch)


def rest_data(mj_model, config: "GenerateConfig | None" = None):
    """``mjx.Data`` of the settled rest pose, computed in C MuJoCo (no XLA compile)."""
    config = config or GenerateConfig()
    return rest_mjx_data(config.loop, config.sim, mj_model)


def _flat_leaves(loop_model) -> list:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(loop_model)]


def varying_leaves(config: GenerateConfig) -> Tuple[int, ...]:
    """Indices of the MJX scene's leaves that ``config.physics`` can change: those that differ
    between the scene of ``config.loop`` and those of every factor at its range's low or high end."""
    return _varying(config.loop, config.sim, config.physics)


@functools.lru_cache(maxsize=8)
def _varying(loop, sim, ranges) -> Tuple[int, ...]:
    base = _flat_leaves(sim_env.make_loop(loop, sim)[0])
    out = set()
    for end in (0, 1):
        other = dataclasses.replace(loop, **{k: getattr(loop, k) * getattr(ranges, k)[end] for k in FACTOR_FIELDS})
        other = dataclasses.replace(other, table_below=min(other.table_below, 0.99 * loop.height))
        other = _flat_leaves(sim_env.make_loop(other, sim)[0])
        out |= {i for i, (a, b) in enumerate(zip(base, other)) if not np.array_equal(a, b)}
    return tuple(sorted(out))


def episode_scenes(config: GenerateConfig, indices, varying: Tuple[int, ...]):
    """``(leaves, data0)`` of episodes ``indices`` (P,): the ``varying`` leaves of each episode's
    scene, each stacked to ``(P, ...)``, and its rest state (``mjx.Data``, leading axis P), both
    from :meth:`~soijax.data.GenerateConfig.episode_loop` and computed in C (no XLA compile)."""
    from mujoco import mjx

    try:
        cpu = jax.devices("cpu")[0]
    except RuntimeError:  # JAX_PLATFORMS without the CPU
        cpu = None
    leaves, datas = [], []
    for i in np.asarray(indices):
        loop = config.episode_loop(int(i))
        scene, mj_model = sim_env.make_loop(loop, config.sim)
        flat = jax.tree_util.tree_leaves(scene)
        leaves.append([np.asarray(flat[k]) for k in varying])
        rest = cphysics.state_data(mj_model, loop, cphysics.rest_state(mj_model, config.sim))
        datas.append(mjx.put_data(mj_model, rest, device=cpu))
    stacked = tuple(np.stack([e[j] for e in leaves]) for j in range(len(varying)))
    data0 = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *datas)
    return jax.device_put((stacked, data0), jax.devices()[0])


__all__ = ["episode_scenes", "generate_episode", "make_batch_fn", "rest_data", "varying_leaves"]
