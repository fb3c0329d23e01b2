"""Gripper poses: ``(x, y, z, yaw)`` and the mocap quaternions that hold them.

The grippers turn only about world z, so a pose is a position and a yaw. Both simulators
use these functions, with their array module as ``xp``, so that they agree to the bit.
"""

from __future__ import annotations

import numpy as np


def yaw_of(quat, xp=np):
    """(...,) yaw, radians about world z, of z-axis rotations ``quat`` (..., 4) ``(w, x, y, z)``."""
    return 2.0 * xp.arctan2(quat[..., 3], quat[..., 0])


def yaw_quat(yaw, xp=np):
    """(..., 4) quaternions ``(w, x, y, z)`` of rotations by ``yaw`` (...,) about world z."""
    half = yaw / 2
    # 0 * half: zeros of half's shape and dtype, traced or not
    return xp.stack([xp.cos(half), 0.0 * half, 0.0 * half, xp.sin(half)], axis=-1)


def pose_of(mocap_pos, mocap_quat, xp=np):
    """(2, 4) ``(x, y, z, yaw)`` poses from mocap positions (2, 3) and quaternions (2, 4)."""
    return xp.concatenate([mocap_pos, yaw_of(mocap_quat, xp)[:, None]], axis=1)


def interpolate(start, action, i, move_steps: int, xp=np):
    """(2, 4) poses at physics step ``i`` (traced or int) of a linear move from ``start`` by ``action``.

    ``start + action`` is reached after step ``move_steps - 1`` and held.
    """
    return start + xp.minimum((i + 1) / move_steps, 1.0) * action


__all__ = ["interpolate", "pose_of", "yaw_of", "yaw_quat"]
