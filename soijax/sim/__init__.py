"""MJX simulation of a closed loop held by two grippers."""

from soijax.sim.env import (
    ACTION_DIM,
    Loop,
    MjxLoop,
    make_plant,
    closing_residual,
    gripper_pose,
    handle_positions,
    loop_vertices,
    make_loop,
    particles,
    reset,
    resample_closed,
    rollout,
    set_grippers,
    step,
    step_reference,
)
from soijax.sim.host import HostLoop
from soijax.sim.scene import LoopParams, SimParams, build_mjcf, compile_model, rest_vertices

__all__ = [
    "ACTION_DIM", "HostLoop", "Loop", "MjxLoop", "make_plant", "LoopParams", "SimParams", "build_mjcf", "closing_residual", "compile_model",
    "gripper_pose", "handle_positions", "loop_vertices", "make_loop", "particles", "reset",
    "resample_closed", "rest_vertices", "rollout", "set_grippers", "step", "step_reference",
]
