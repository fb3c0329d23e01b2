"""Episodes on the C MuJoCo backend: the same policy and records as the MJX generator.

The random policy stays the JAX function of :mod:`soijax.data.policy`, vmapped over
the batch of episodes and jitted once (it has no loops, so it is safe from the XLA
CPU wedge that long vmapped while-loops hit); only the physics runs in C. Episode
``i`` draws its actions from ``fold_in(PRNGKey(seed), i)`` as on MJX, so the two
backends see the same random streams; their trajectories differ only by the
physics' float32 (MJX) against float64 (C) rounding.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from soijax.data.policy import random_action
from soijax.sim.host import HostLoop


@functools.lru_cache(maxsize=8)
def _batched_policy(bounds, policy):
    def one(key, grippers):
        return random_action(key, bounds, grippers, policy=policy)

    return jax.jit(jax.vmap(one))


def _episode_step_keys(seed: int, indices: np.ndarray, n_actions: int) -> np.ndarray:
    """(B, n_actions) keys, as :func:`soijax.data.dataset.generate_episode` splits them."""
    base = jax.random.PRNGKey(seed)
    ep = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(indices, jnp.uint32))
    return jax.vmap(lambda k: jax.random.split(k, n_actions))(ep)


def generate_batch_host(config, indices: np.ndarray, loops: list[HostLoop] | None = None) -> dict:
    """Episodes ``indices`` in C MuJoCo; arrays shaped like the MJX generator's (B, ...)."""
    indices = np.asarray(indices)
    b, n_act, n = len(indices), config.actions_per_episode, config.n_particles
    loops = loops or [HostLoop(config.loop, config.sim) for _ in range(b)]
    policy = _batched_policy(config.bounds, config.policy)
    keys = _episode_step_keys(config.seed, indices, n_act)
    out = {
        "particles": np.zeros((b, n_act + 1, n, 3), np.float32),
        "grippers": np.zeros((b, n_act + 1, 2, 4), np.float32),
        "handles": np.zeros((b, n_act + 1, 2, 3), np.float32),
        "residual": np.zeros((b, n_act + 1, 2), np.float32),
        "actions": np.zeros((b, n_act, 8), np.float32),
    }

    def record(t):
        for e, lp in enumerate(loops[:b]):
            out["particles"][e, t] = lp.particles(n)
            out["grippers"][e, t] = lp.gripper_pose()
            out["handles"][e, t] = lp.handle_positions()
            out["residual"][e, t] = lp.closing_residual()

    for lp in loops[:b]:
        lp.reset()
    record(0)
    for t in range(n_act):
        grips = jnp.asarray(out["grippers"][:, t])
        acts = np.asarray(policy(keys[:, t], grips))
        out["actions"][:, t] = acts
        for e, lp in enumerate(loops[:b]):
            lp.step(acts[e])
        record(t + 1)
    return out
