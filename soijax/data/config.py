"""What a dataset run produces: :class:`GenerateConfig`, its dict form, and the backend it runs on."""

from __future__ import annotations

import dataclasses
import zlib
from typing import Any, Dict, Optional

import numpy as np

from soijax.config import from_dict
from soijax.data.policy import PolicyConfig
from soijax.scene import LoopParams, SceneSpec
from soijax.sim.cameras import CameraConfig
from soijax.sim.scene import frame_boundaries

PHYSICS_STREAM = zlib.crc32(b"physics")  # the third word of an episode's physics stream


def physics_rng(seed: int, episode: int) -> np.random.Generator:
    """The stream an episode draws its physics from: fixed by the dataset seed and the episode."""
    return np.random.default_rng(np.random.SeedSequence((int(seed) & 0xFFFFFFFF, int(episode), PHYSICS_STREAM)))


def obs_frames(n_frames: int, camera_every: int) -> np.ndarray:
    """(F_obs,) int64 frames that get camera observations: ``0, k, 2k, ... < n_frames`` (none for ``k = 0``)."""
    if camera_every <= 0:
        return np.zeros((0,), np.int64)
    return np.arange(0, n_frames, camera_every, dtype=np.int64)


@dataclasses.dataclass(frozen=True)
class GenerateConfig(SceneSpec):
    """What :func:`soijax.data.generate` produces: a scene and the episodes made in it.

    The scene's fields (``loop``, ``sim``, ``bounds``, ``n_particles``, ``object``, ``physics``) are
    :class:`~soijax.scene.SceneSpec`'s, inherited, so that they are defined once;
    :attr:`scene` is that record alone.

    Attributes:
      n_episodes: number of episodes.
      actions_per_episode: actions per episode (the paper uses 20).
      seed: base PRNG seed; episode ``i`` uses ``fold_in(PRNGKey(seed), i)``.
      batch_size: episodes simulated at once (vmap); also the episodes per chunk file.
      policy: rejection settings of the random policy.
      backend: physics: ``"mjx"`` (vmapped, for accelerators), ``"mujoco"`` (C MuJoCo on
        the host: faster on a CPU, see :mod:`soijax.sim.host`) or ``"auto"`` (MJX with an
        accelerator, else C MuJoCo; C MuJoCo whenever ``camera_every > 0``).
      vmap_width: MJX backend: episodes vectorised together in one call (``None``: the
        widest safe on CPU, :func:`soijax.sim.cholesky_safe_width`). Batches are padded to
        a multiple of it; one width gives the same arrays for any ``batch_size``.
      frames_per_action: frames recorded per action (the paper: 6), evenly spaced, the last
        at its end; at most ``sim.move_steps + sim.settle_steps``.
      camera_every: ``0``: no images (they can be rendered later from the saved states,
        :func:`soijax.data.render_observations`); ``k``: the RGB-D views of ``cameras`` at
        every ``k``-th frame (C MuJoCo backend only).
      cameras: the camera rig and depth noise (:class:`soijax.sim.cameras.CameraConfig`).
    """

    n_episodes: int = 8
    actions_per_episode: int = 10
    seed: int = 0
    batch_size: int = 4
    policy: PolicyConfig = PolicyConfig()
    backend: str = "auto"
    vmap_width: Optional[int] = None
    frames_per_action: int = 1
    camera_every: int = 0
    cameras: CameraConfig = CameraConfig()

    def __post_init__(self):
        if self.backend not in ("auto", "mjx", "mujoco"):
            raise ValueError(f"GenerateConfig.backend must be 'auto', 'mjx' or 'mujoco', got {self.backend!r}")
        if self.vmap_width is not None and self.vmap_width < 1:
            raise ValueError(f"GenerateConfig.vmap_width must be at least 1, got {self.vmap_width}")
        super().__post_init__()
        for name in ("n_episodes", "actions_per_episode", "batch_size", "frames_per_action"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"GenerateConfig.{name} must be at least 1, got {getattr(self, name)}")
        frame_boundaries(self.sim.move_steps + self.sim.settle_steps, self.frames_per_action)
        if int(self.camera_every) < 0:
            raise ValueError(f"GenerateConfig.camera_every must be 0 (no images) or positive, got {self.camera_every}")
        if self.camera_every and self.backend == "mjx":
            raise ValueError(
                "camera_every > 0 needs the C MuJoCo backend (backend='mujoco' or 'auto'); with MJX, "
                "render afterwards from the saved states (soijax.data.render_observations)"
            )

    @property
    def n_frames(self) -> int:
        return self.actions_per_episode * self.frames_per_action + 1

    @property
    def scene(self) -> SceneSpec:
        """The scene alone: what a model trained on these episodes learns."""
        return SceneSpec(**{f.name: getattr(self, f.name) for f in dataclasses.fields(SceneSpec)})

    @classmethod
    def in_scene(cls, scene: SceneSpec, **run) -> "GenerateConfig":
        """Episodes made in ``scene``, the inverse of :attr:`scene`; ``run`` sets any field, a scene's too."""
        return cls(**{**{f.name: getattr(scene, f.name) for f in dataclasses.fields(SceneSpec)}, **run})

    def episode_loop(self, episode: int) -> LoopParams:
        """The loop episode ``episode`` is simulated with: ``loop`` itself with fixed physics,
        else drawn from ``physics`` on :func:`physics_rng` ``(seed, episode)``."""
        if not self.physics.varied:
            return self.loop
        return self.physics.draw(self.loop, physics_rng(self.seed, episode))

    @property
    def action_frame(self) -> np.ndarray:
        """(A,) the frame each action starts at: ``k · frames_per_action``."""
        return np.arange(self.actions_per_episode, dtype=np.int64) * self.frames_per_action

    @property
    def obs_frame(self) -> np.ndarray:
        """(F_obs,) the frames with camera observations (empty without)."""
        return obs_frames(self.n_frames, self.camera_every)


def config_to_dict(config: GenerateConfig) -> Dict[str, Any]:
    """The config as nested plain dicts (JSON-ready)."""
    return dataclasses.asdict(config)


def config_from_dict(d: Dict[str, Any]) -> GenerateConfig:
    """Inverse of :func:`config_to_dict` (fields missing from older datasets take their defaults)."""
    return from_dict(GenerateConfig, d)


__all__ = ["GenerateConfig", "config_from_dict", "config_to_dict", "obs_frames", "physics_rng"]
