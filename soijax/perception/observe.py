"""Perception in the closed loop: render the plant's cameras, perceive the particles.

:func:`observer` makes the ``observe(plant) -> (N, 3)`` function that
:func:`soijax.planning.run_closed_loop` calls before every control step (or pass
``perception=PerceptionConfig()`` to ``run_closed_loop``, which builds one). Each call
renders the four-camera rig (:func:`soijax.sim.cameras.render_plant`) on the current
state of the plant (any :class:`soijax.sim.Plant`), adds D435-like depth noise on a
fresh sub-stream, and runs GPS (or LPS), with the plant's gripper positions as the
handles' ordering hint.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from soijax.perception.gps import Perception, PerceptionConfig
from soijax.perception.methods import perceive


class Observer:
    """``observer(plant) -> (N, 3)`` perceived particles; ``last`` holds the last
    :class:`~soijax.perception.Perception` (timings, handles, notes) and ``calls`` counts
    the observations (each gets its own depth-noise stream)."""

    def __init__(self, config: PerceptionConfig, cameras, method: str, noise: bool, seed: int):
        from soijax.sim import cameras as C

        self.config, self.cameras, self.method = config, cameras, method
        self.noise, self.seed = noise, int(seed)
        self.rig = C.camera_rig(cameras)
        self.calls = 0
        self.last: Perception | None = None

    def frames(self, plant):
        from soijax.sim import cameras as C

        frames = C.render_plant(plant, self.rig)
        if self.noise:
            frames = [
                f._replace(depth=C.apply_depth_noise(f.depth, self.seed, self.cameras, stream=(self.calls, i)))
                for i, f in enumerate(frames)
            ]
        return frames

    def __call__(self, plant) -> np.ndarray:
        frames = self.frames(plant)
        self.calls += 1
        self.last = perceive(frames, self.config, self.method, grippers=plant.gripper_pose())
        return self.last.particles


def observer(
    config: PerceptionConfig = PerceptionConfig(),
    cameras=None,
    method: str = "gps",
    noise: bool = True,
    seed: int = 0,
    n_particles: int | None = None,
) -> Observer:
    """A closed-loop ``observe`` function that perceives particles from rendered views.

    Args:
      config: perception parameters (``n_particles`` overrides its ``n_particles``).
      cameras: a :class:`soijax.sim.cameras.CameraConfig` (default rig, 640×480).
      method: ``"gps"`` or ``"lps"``.
      noise: add depth noise (``cameras``' model), seeded by ``seed`` and the call count.
    """
    from soijax.sim.cameras import CameraConfig

    if n_particles is not None and n_particles != config.n_particles:
        config = dataclasses.replace(config, n_particles=int(n_particles))
    return Observer(config, cameras or CameraConfig(), method, noise, seed)


__all__ = ["Observer", "observer"]
