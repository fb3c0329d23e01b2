"""MJX simulation of a closed loop held by two grippers."""

import contextlib as _contextlib
import io as _io

# mujoco.mjx prints "Failed to import warp" lines when its optional GPU backend is
# absent; import it once here with stdout captured so that they never reach a user
try:
    with _contextlib.redirect_stdout(_io.StringIO()):
        import mujoco.mjx  # noqa: F401
except ImportError:  # mujoco missing: the planner and costs still work
    pass

from soijax.scene import LoopParams, SimParams  # what the simulators take
from soijax.sim.batch import HostBatch, MjxBatch, PlantBatch, make_batch
from soijax.sim.cphysics import rest_mjx_data, step_reference
from soijax.sim.env import (
    ACTION_DIM,
    Loop,
    MjxLoop,
    cholesky_safe_width,
    closing_residual,
    gripper_pose,
    handle_positions,
    loop_vertices,
    make_loop,
    particles,
    resample_closed,
    reset,
    rollout,
    set_grippers,
    step,
    step_frames,
)
from soijax.sim.host import HostLoop
from soijax.sim.plant import Plant, make_plant
from soijax.sim.scene import build_mjcf, compile_model, rest_vertices, state_layout, state_size

__all__ = [
    "ACTION_DIM",
    "HostBatch",
    "HostLoop",
    "Loop",
    "LoopParams",
    "MjxBatch",
    "MjxLoop",
    "Plant",
    "PlantBatch",
    "SimParams",
    "build_mjcf",
    "cholesky_safe_width",
    "closing_residual",
    "compile_model",
    "gripper_pose",
    "handle_positions",
    "loop_vertices",
    "make_batch",
    "make_loop",
    "make_plant",
    "particles",
    "resample_closed",
    "reset",
    "rest_mjx_data",
    "rest_vertices",
    "rollout",
    "set_grippers",
    "state_layout",
    "state_size",
    "step",
    "step_frames",
    "step_reference",
]
