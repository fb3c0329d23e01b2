"""How much a loop remembers its path: the same final gripper poses reached two ways.

For each draw, a random feasible gripper pose ``g`` and a random intermediate pose ``m``
(both as :func:`random_pose` draws them); path A goes from rest straight to ``g``, path B
from rest to ``m`` and then to ``g`` (:func:`soijax.tasks.trials.move_actions`, the same
settling after each). The hybrid distance (:func:`soijax.costs.hybrid_metric`) between the
two settled loops is zero for a simulator whose shape is a function of the gripper poses;
friction in the bending joints and on the table make it grow.
"""

from __future__ import annotations

from typing import NamedTuple, Union

import numpy as np

from soijax.costs import hybrid_metric
from soijax.tasks.trials import move_actions, pose_at

REFERENCE_LENGTH = 0.9425  # the bag's loop length, m: path lengths scale with an object's


class PathMemory(NamedTuple):
    """Two-path distances of :func:`path_memory`.

    Attributes:
      distances: (draws,) hybrid distance, m, between the loops settled by the two paths.
      gaps: (draws,) largest closing gap, m, over both settled loops of a draw.
    """

    distances: np.ndarray
    gaps: np.ndarray

    @property
    def median(self) -> float:
        return float(np.median(self.distances))


def random_pose(rng: np.random.Generator, bounds, rest, shift: float, turn: float) -> np.ndarray:
    """(2, 4) feasible gripper poses: a separation inside the bounds, a mirrored yaw within
    ±0.4 rad, the midpoint moved up to ``shift`` (m) horizontally and 3 cm vertically from
    ``rest`` (2, 4), the axis turned up to ``turn`` (rad)."""
    sep = rng.uniform(bounds.d_lb * 1.05, bounds.d_ub * 0.95)
    offset = np.array([rng.uniform(-shift, shift), rng.uniform(-shift, shift), rng.uniform(-0.03, 0.03)])
    return pose_at(rest, sep, rng.uniform(-0.4, 0.4), rest, offset, rng.uniform(-turn, turn))


def _drive(plant, bounds, target, settle: int) -> None:
    for action in move_actions(plant.gripper_pose(), target, bounds, settle):
        plant.step(action)


def path_memory(
    obj: Union[str, object],
    draws: int = 16,
    seed: int = 0,
    shift: float = 0.15,
    turn: float = 1.0,
    settle_actions: int = 3,
    backend: str = "mujoco",
    n_particles: int = 64,
) -> PathMemory:
    """Two-path distances of object ``obj`` (a preset name or an :class:`~soijax.sim.objects.ObjectPreset`).

    ``shift`` (m, for the bag; scaled by the object's length) and ``turn`` (rad) bound how far
    each pose is from rest; ``settle_actions`` zero actions end each motion.
    """
    from soijax.sim.objects import preset
    from soijax.sim.plant import make_plant

    p = preset(obj) if isinstance(obj, str) else obj
    if draws < 1:
        raise ValueError(f"path_memory: draws must be >= 1, got {draws}")
    plant = make_plant(backend, p.loop, p.sim)
    rest = plant.gripper_pose()
    rng = np.random.default_rng(seed)
    reach = shift * p.length / REFERENCE_LENGTH
    dist, gaps = [], []
    for _ in range(draws):
        final = random_pose(rng, p.bounds, rest, reach, turn)
        middle = random_pose(rng, p.bounds, rest, reach, turn)
        plant.reset()
        _drive(plant, p.bounds, final, settle_actions)
        a, gap_a = plant.particles(n_particles), float(np.max(plant.closing_residual()))
        plant.reset()
        _drive(plant, p.bounds, middle, 0)
        _drive(plant, p.bounds, final, settle_actions)
        b, gap_b = plant.particles(n_particles), float(np.max(plant.closing_residual()))
        if not np.allclose(plant.gripper_pose(), final, atol=1e-6, rtol=0):  # both paths end on the same poses
            raise RuntimeError("path_memory: the two paths ended at different gripper poses (a bug)")
        dist.append(hybrid_metric(a, b))
        gaps.append(max(gap_a, gap_b))
    plant.reset()
    return PathMemory(np.asarray(dist), np.asarray(gaps))


def without_memory(p):
    """``p`` (an :class:`~soijax.sim.objects.ObjectPreset`) with the bending friction and the table switched off."""
    import dataclasses

    return dataclasses.replace(p, loop=dataclasses.replace(p.loop, bend_friction=0.0, table_below=0.0))


__all__ = ["PathMemory", "path_memory", "random_pose", "without_memory"]
