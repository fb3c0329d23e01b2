"""The scene in C MuJoCo: stepping and the rest state.

The C primitives that both simulators need: :class:`soijax.sim.host.HostLoop` steps
with them, and :class:`soijax.sim.env.MjxLoop` (and the MJX data generator) take their
settled rest pose and their restored states from them, so that the two backends start
from the same float64 state. Functions of an ``MjModel`` and an ``MjData``, in place.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from soijax.scene import LoopParams, SimParams
from soijax.sim import pose
from soijax.sim.scene import compile_model, frame_boundaries, pack_state, unpack_state


def drive(model, data, start: np.ndarray, action, move_steps: int, first: int, last: int) -> None:
    """Physics steps ``first .. last-1`` of one action, in place on ``data``.

    The grippers move linearly from ``start`` (2, 4) by ``action`` (8,) over ``move_steps``
    steps, then hold (:func:`soijax.sim.pose.interpolate`): the C MuJoCo twin of
    :func:`soijax.sim.env.step`'s loop.
    """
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
    """Apply one action (8,) in ``frames`` chunks (:func:`frame_boundaries`); a generator.

    It yields after each chunk with the kinematics of the state just integrated
    (``mj_step`` leaves those of the state before it), so read-outs see the new state.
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
    """:func:`soijax.sim.env.step` in C MuJoCo, in place on ``mj_data``: the reference for MJX.

    Like :func:`soijax.sim.env.step`, it leaves the kinematics of the state before the
    last physics step.
    """
    drive(mj_model, mj_data, gripper_pose(mj_data), action, move_steps, 0, move_steps + settle_steps)


def load_state(model, data, loop: LoopParams, state) -> None:
    """Restore a state vector (S,) (:func:`soijax.sim.scene.pack_state`) into ``data``.

    ``data`` is reset first, which clears warm starts, forces and time, so a saved state
    replays exactly; the kinematics are then computed (``mj_forward``).
    """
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
    """(S,) float64 state of the loop hanging at rest.

    From the built pose (the flat circle) the scene settles for ``sim.rest_actions``
    zero actions under gravity; episodes start there.
    """
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for _ in range(sim.rest_actions):
        for _ in step_frames(model, data, np.zeros(8), sim):
            pass
    return pack_state(data)


def rest_mjx_data(loop: LoopParams = LoopParams(), sim: SimParams = SimParams(), mj_model=None):
    """``mjx.Data`` of the settled rest pose (:func:`rest_state`), computed in C MuJoCo
    (no XLA compile), put on the device for ``mj_model`` (default: the scene's model)."""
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
