"""The scene in C MuJoCo: stepping and the rest state, in place on an ``MjData``.

:class:`~soijax.sim.host.HostLoop` steps with these; the MJX side takes its rest pose and
restored states from them, so that both backends start from the same float64 state.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from soijax.scene import LoopParams, SimParams
from soijax.sim import pose
from soijax.sim.scene import compile_model, frame_boundaries, pack_state, unpack_state


def drive(model, data, start: np.ndarray, action, move_steps: int, first: int, last: int) -> None:
    """Physics steps ``first .. last-1`` of an action (8,) from ``start`` (2, 4): :func:`soijax.sim.env.step`'s loop."""
    import mujoco

    action = np.asarray(action, np.float64).reshape(2, 4)
    for i in range(first, last):
        p = pose.interpolate(start, action, i, move_steps)
        data.mocap_pos[:] = p[:, :3]
        data.mocap_quat[:] = pose.yaw_quat(p[:, 3])
        mujoco.mj_step(model, data)


def gripper_pose(data) -> np.ndarray:
    """(2, 4) ``(x, y, z, yaw)`` of the grippers of ``data``."""
    return pose.pose_of(data.mocap_pos, data.mocap_quat)


def step_frames(model, data, action, sim: SimParams, frames: int = 1) -> Iterator[None]:
    """Apply one action (8,) in ``frames`` chunks (:func:`frame_boundaries`), yielding after each.

    Each yield has the kinematics of the state just integrated (``mj_step`` leaves those of the one before).
    """
    import mujoco

    start = gripper_pose(data)
    first = 0
    for end in frame_boundaries(sim.move_steps + sim.settle_steps, frames):
        drive(model, data, start, action, sim.move_steps, first, end)
        mujoco.mj_kinematics(model, data)
        first = end
        yield


def step_reference(mj_model, mj_data, action, move_steps: int, settle_steps: int) -> None:
    """:func:`soijax.sim.env.step` in C MuJoCo, in place, kinematics as MJX leaves them: the reference for MJX."""
    drive(mj_model, mj_data, gripper_pose(mj_data), action, move_steps, 0, move_steps + settle_steps)


def load_state(model, data, loop: LoopParams, state) -> None:
    """Restore a state vector (S,) into ``data``, reset first (warm starts, forces, time) so that it replays exactly."""
    import mujoco

    mujoco.mj_resetData(model, data)
    for name, part in unpack_state(loop, np.asarray(state)).items():
        getattr(data, name)[:] = part
    mujoco.mj_forward(model, data)


def state_data(model, loop: LoopParams, state):
    """A new ``MjData`` in state ``state`` (S,), kinematics current (:func:`load_state`)."""
    import mujoco

    data = mujoco.MjData(model)
    load_state(model, data, loop, state)
    return data


def rest_state(model, sim: SimParams) -> np.ndarray:
    """(S,) float64 state of the loop at rest: the built circle settled for ``sim.rest_actions`` zero actions."""
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for _ in range(sim.rest_actions):
        for _ in step_frames(model, data, np.zeros(8), sim):
            pass
    return pack_state(data)


def rest_mjx_data(loop: LoopParams = LoopParams(), sim: SimParams = SimParams(), mj_model=None):
    """``mjx.Data`` of :func:`rest_state` for ``mj_model`` (default: the scene's), computed in C: no XLA compile."""
    from mujoco import mjx

    model = compile_model(loop, sim)[0]
    return mjx.put_data(mj_model if mj_model is not None else model, state_data(model, loop, rest_state(model, sim)))


__all__ = [
    "drive",
    "gripper_pose",
    "load_state",
    "rest_mjx_data",
    "rest_state",
    "state_data",
    "step_frames",
    "step_reference",
]
