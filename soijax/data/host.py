"""Episodes on the C MuJoCo backend: the same policy and records as the MJX generator.

The policy stays the JAX function of :mod:`soijax.data.policy`, vmapped over the batch and
jitted once (no loops, so safe from the XLA CPU wedge of long vmapped while-loops); only
the physics runs in C. Episode ``i`` draws from ``fold_in(PRNGKey(seed), i)`` as on MJX,
so that the two backends differ only by float32 against float64 physics. An episode whose
config draws its physics (:meth:`~soijax.data.GenerateConfig.episode_loop`) runs on a
:class:`HostLoop` of its own loop; with fixed physics the batch's loops are reused.

An action's physics steps are split into ``frames_per_action`` chunks as
:meth:`HostLoop.step` runs them, a frame recorded after each with the kinematics
recomputed from the new state: every recorded array is a function of that frame's
``state``, which ``HostLoop.set_state`` reproduces, and more frames per action pass
through bit-identical states at the action boundaries. Camera observations are rendered
from the saved state (:func:`render_frame`, as :func:`soijax.data.render_observations` does).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from soijax.data.config import obs_frames
from soijax.data.policy import episode_keys, random_action
from soijax.sim.host import HostLoop


@functools.lru_cache(maxsize=8)
def _batched_policy(bounds, policy):
    def one(key, grippers):
        return random_action(key, bounds, grippers, policy=policy)

    return jax.jit(jax.vmap(one))


def _episode_step_keys(seed: int, indices: np.ndarray, n_actions: int) -> np.ndarray:
    """(B, n_actions) keys, as :func:`soijax.data.mjx_gen.generate_episode` splits them."""
    return jax.vmap(lambda k: jax.random.split(k, n_actions))(episode_keys(seed, indices))


@functools.lru_cache(maxsize=2)
def render_host(loop, sim) -> HostLoop:
    """The shared scene that observations are rendered on (one per scene, one renderer)."""
    return HostLoop(loop, sim)


def noise_stream(data_seed: int, episode: int, frame: int, view: int) -> tuple:
    """Depth-noise sub-stream of one view: fixed by the dataset seed, episode and frame."""
    return (int(data_seed) & 0xFFFFFFFF, int(episode), int(frame), int(view))


def render_frame(config, state: np.ndarray, episode: int, frame: int, depth_dtype=np.float16):
    """Noisy RGB-D views of one saved state: ``rgb (V, H, W, 3) uint8``, ``depth (V, H, W)``.

    ``config`` is the :class:`~soijax.data.config.GenerateConfig`; its ``cameras``
    give the rig and the noise, whose seed is ``cameras.seed`` on the sub-stream
    :func:`noise_stream` ``(config.seed, episode, frame, view)``. Deterministic: the
    same state, episode and frame give the same images.
    """
    from soijax.sim.cameras import apply_depth_noise, camera_rig, render_state

    cams = config.cameras
    host = render_host(config.episode_loop(episode), config.sim)
    frames = render_state(host, state, camera_rig(cams))
    rgb = np.stack([f.rgb for f in frames])
    depth = np.stack(
        [
            apply_depth_noise(f.depth, cams.seed, cams, stream=noise_stream(config.seed, episode, frame, v))
            for v, f in enumerate(frames)
        ]
    )
    return rgb, depth.astype(depth_dtype)


def generate_batch_host(config, indices: np.ndarray, loops: list[HostLoop] | None = None) -> dict:
    """Episodes ``indices`` in C MuJoCo; arrays shaped like the MJX generator's (B, ...).

    Returns ``particles (B, F, N, 3)``, ``grippers (B, F, 2, 4)``, ``handles (B, F, 2, 3)``,
    ``residual (B, F, 2)`` (float32), ``state (B, F, S)`` float64, ``actions (B, A, 8)``
    with ``F = A · frames_per_action + 1``; ``loops``: the scenes to reuse (fixed physics
    only: with varied physics each episode gets a :class:`HostLoop` of its own loop); with
    ``config.camera_every > 0`` also ``rgb (B, F_obs, V, H, W, 3)`` uint8 and
    ``depth (B, F_obs, V, H, W)`` float16 at the frames :func:`obs_frames`.
    """
    indices = np.asarray(indices)
    b, n_act, n = len(indices), config.actions_per_episode, config.n_particles
    fpa = int(getattr(config, "frames_per_action", 1))
    n_frames = n_act * fpa + 1
    if config.physics.varied:
        loops = [HostLoop(config.episode_loop(int(i)), config.sim) for i in indices]
    loops = loops or [HostLoop(config.loop, config.sim) for _ in range(b)]
    loops = loops[:b]
    policy = _batched_policy(config.bounds, config.policy)
    keys = _episode_step_keys(config.seed, indices, n_act)
    every = int(getattr(config, "camera_every", 0))
    obs_at = {int(t): j for j, t in enumerate(obs_frames(n_frames, every))}
    out = {
        "particles": np.zeros((b, n_frames, n, 3), np.float32),
        "grippers": np.zeros((b, n_frames, 2, 4), np.float32),
        "handles": np.zeros((b, n_frames, 2, 3), np.float32),
        "residual": np.zeros((b, n_frames, 2), np.float32),
        "state": np.zeros((b, n_frames, loops[0].state().size), np.float64),
        "actions": np.zeros((b, n_act, 8), np.float32),
    }
    if obs_at:
        c = config.cameras
        n_views = len(c.azimuths)
        out["rgb"] = np.zeros((b, len(obs_at), n_views, c.height, c.width, 3), np.uint8)
        out["depth"] = np.zeros((b, len(obs_at), n_views, c.height, c.width), np.float16)

    def record(e, lp, t):
        out["particles"][e, t] = lp.particles(n)
        out["grippers"][e, t] = lp.gripper_pose()
        out["handles"][e, t] = lp.handle_positions()
        out["residual"][e, t] = lp.closing_residual()
        out["state"][e, t] = lp.state()
        if t in obs_at:
            out["rgb"][e, obs_at[t]], out["depth"][e, obs_at[t]] = render_frame(
                config, out["state"][e, t], int(indices[e]), t
            )

    for e, lp in enumerate(loops):
        lp.reset()
        record(e, lp, 0)
    for t in range(n_act):
        grips = jnp.asarray(out["grippers"][:, t * fpa])
        acts = np.asarray(policy(keys[:, t], grips))
        out["actions"][:, t] = acts
        for e, lp in enumerate(loops):
            for j, _ in enumerate(lp.step_frames(acts[e], fpa)):
                record(e, lp, t * fpa + j + 1)
    return out
