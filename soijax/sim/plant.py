"""The plant: the stateful scene that closed loops, tasks and data generation drive.

Two simulators implement :class:`Plant`, :class:`~soijax.sim.host.HostLoop` (C MuJoCo,
float64, the reference) and :class:`~soijax.sim.env.MjxLoop` (MJX, float32, jitted);
code that takes a plant uses only what the protocol names, so either runs it.
"""

from __future__ import annotations

from typing import Iterator, Protocol, runtime_checkable

import numpy as np

from soijax import device
from soijax.scene import LoopParams, SimParams
from soijax.sim.env import MjxLoop
from soijax.sim.host import HostLoop


@runtime_checkable
class Plant(Protocol):
    """One scene of the loop held by two grippers, advanced in place.

    Actions are ``(8,)``: per arm ``(dx, dy, dz, dyaw)`` in the world frame. Every
    read-out is of the current state, a new float64 numpy array.

    Attributes:
      params, sim: the loop and its integration settings (:mod:`soijax.scene`).
      mj_model: the C ``mujoco.MjModel`` of the scene, what the cameras render with :meth:`mj_data`.
    """

    params: LoopParams
    sim: SimParams
    mj_model: object  # mujoco.MjModel

    def reset(self) -> None:
        """Go back to the loop hanging at rest (:func:`soijax.sim.cphysics.rest_state`)."""

    def step(self, action) -> None:
        """Apply one action (8,): move over ``sim.move_steps`` physics steps, hold for ``sim.settle_steps``."""

    def step_frames(self, action, frames: int = 1) -> Iterator[None]:
        """:meth:`step` in ``frames`` chunks (:func:`~soijax.sim.scene.frame_boundaries`), yielding after each."""

    def particles(self, n: int = 64) -> np.ndarray:
        """(n, 3) ground-truth particles, evenly spaced along the loop's centre line."""

    def gripper_pose(self) -> np.ndarray:
        """(2, 4) ``(x, y, z, yaw)`` of the grippers, yaw in radians about world z."""

    def handle_positions(self) -> np.ndarray:
        """(2, 3) centres of the two handle links."""

    def closing_residual(self) -> np.ndarray:
        """(2,) gap, in metres, at each of the loop's two closing connects (≈ 0)."""

    def state(self) -> np.ndarray:
        """(S,) the physics state (:func:`~soijax.sim.scene.pack_state`), which :meth:`set_state` restores."""

    def set_state(self, state) -> None:
        """Go to a :meth:`state` (S,) of either backend; warm starts are cleared, so C MuJoCo replays it exactly."""

    def mj_data(self):
        """A C ``mujoco.MjData`` of the current state, kinematics current: the plant's own or a copy, read only."""


def make_plant(backend: str, loop: LoopParams = LoopParams(), sim: SimParams = SimParams()) -> Plant:
    """A :class:`Plant` at rest: ``"mujoco"`` (C, host), ``"mjx"``, or ``"auto"`` (MJX on an accelerator)."""
    backend = device.simulator(backend)
    if backend == "mujoco":
        return HostLoop(loop, sim)
    if backend == "mjx":
        return MjxLoop(loop, sim)
    raise ValueError(f"unknown simulator backend {backend!r} (want 'auto', 'mujoco' or 'mjx')")


__all__ = ["Plant", "make_plant"]
