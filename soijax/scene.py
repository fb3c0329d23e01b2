"""The scene record: the loop, its integration settings, the action bounds, the particle count.

:class:`SceneSpec` is what a dataset was made in and a model learned; the object presets
(:mod:`soijax.sim.objects`) and a dataset run (:class:`soijax.data.GenerateConfig`) build
on it. Plain values only, so that reading a record imports no simulator; the MJCF built
from it is :mod:`soijax.sim.scene`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Tuple

from soijax.config import from_dict
from soijax.constraints import Bounds


@dataclasses.dataclass(frozen=True)
class LoopParams:
    """Physical parameters of one loop object (the bag rim by default).

    Attributes:
      n_links: capsule links around the loop; a multiple of 4 (the tree's four chains).
      radius: radius of the rest circle, m (the loop length is ``2π·radius``).
      capsule_radius: link thickness, m.
      mass: mass of the whole loop, kg.
      bend_stiffness: ball-joint spring stiffness, N·m/rad.
      damping: ball-joint damping, N·m·s/rad.
      height: height of the loop's rest plane (the grippers' start) above the floor, m.
      bend_friction: dry friction in every bending joint, N·m (MuJoCo's ``frictionloss``):
        a bend holds until the moment on it exceeds this, the hysteresis of fabric bending.
      table_below: the top of a table this far below ``height``, m, on which the loop rests and
        drags with friction; 0 for none (the scene is then contact-free).
      table_friction: sliding friction coefficient between the loop and the table.
    """

    n_links: int = 16
    radius: float = 0.15
    capsule_radius: float = 0.006
    mass: float = 0.08
    bend_stiffness: float = 0.02
    damping: float = 0.004
    height: float = 0.5
    bend_friction: float = 0.0
    table_below: float = 0.0
    table_friction: float = 1.0

    def __post_init__(self):
        if self.n_links < 8 or self.n_links % 4:
            raise ValueError(f"LoopParams.n_links must be a multiple of 4 and at least 8, got {self.n_links}")
        for name in ("radius", "capsule_radius", "mass", "height"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LoopParams.{name} must be positive, got {getattr(self, name)}")
        for name in ("bend_stiffness", "damping", "bend_friction", "table_below", "table_friction"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"LoopParams.{name} must be >= 0, got {getattr(self, name)}")
        if self.table_below >= self.height:
            raise ValueError(f"LoopParams.table_below must be less than height {self.height}, got {self.table_below}")

    @property
    def table_height(self) -> float | None:
        """World height of the table top, m, or None without a table."""
        return self.height - self.table_below if self.table_below > 0 else None


@dataclasses.dataclass(frozen=True)
class SimParams:
    """Integration settings (values stable for the loops in C MuJoCo and MJX).

    Attributes:
      timestep: physics step, s.
      move_steps: physics steps over which one action is interpolated.
      settle_steps: physics steps the scene settles after the motion.
      iterations / ls_iterations: constraint-solver iterations (a bound: Newton stops once
        converged, and friction only holds in a converged solve).
      friction_impedance: ``solimpfriction`` of the bending joints' dry friction (MuJoCo's
        soft constraints creep under a steady load; close to 1, the friction holds).
      closing_solref: time constant of the closing ``connect`` (small: a tight loop).
      weld_solref: time constant of the gripper–handle welds.
      rest_actions: zero actions (of ``move_steps + settle_steps`` each) settled on reset,
        so that episodes start from the loop hanging at rest, not the flat circle it is built as.
    """

    timestep: float = 0.002
    move_steps: int = 25
    settle_steps: int = 25
    iterations: int = 4
    ls_iterations: int = 8
    closing_solref: float = 0.004
    weld_solref: float = 0.004
    rest_actions: int = 20
    friction_impedance: float = 0.99

    def __post_init__(self):
        for name in ("timestep", "closing_solref", "weld_solref"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SimParams.{name} must be positive, got {getattr(self, name)}")
        for name in ("move_steps", "iterations", "ls_iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"SimParams.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("settle_steps", "rest_actions"):
            if getattr(self, name) < 0:
                raise ValueError(f"SimParams.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.friction_impedance < 1:
            raise ValueError(f"SimParams.friction_impedance must be in (0, 1), got {self.friction_impedance}")

    @property
    def action_period(self) -> float:
        return self.timestep * (self.move_steps + self.settle_steps)


Range = Tuple[float, float]
FIXED: Range = (1.0, 1.0)


@dataclasses.dataclass(frozen=True)
class PhysicsRanges:
    """Factors on the scene's :class:`LoopParams` values that each episode draws its physics from.

    Each field is a ``(low, high)`` pair of positive factors, drawn log-uniformly;
    ``(1, 1)`` keeps that value fixed.

    Attributes:
      bend_stiffness: factor on ``LoopParams.bend_stiffness``.
      damping: factor on ``LoopParams.damping``.
      bend_friction: factor on ``LoopParams.bend_friction``.
      mass: factor on ``LoopParams.mass``.
      table_friction: factor on ``LoopParams.table_friction``.
      table_below: factor on ``LoopParams.table_below`` (what rests on what: the table's height).
    """

    bend_stiffness: Range = FIXED
    damping: Range = FIXED
    bend_friction: Range = FIXED
    mass: Range = FIXED
    table_friction: Range = FIXED
    table_below: Range = FIXED

    def __post_init__(self):
        for name in FACTOR_FIELDS:
            r = getattr(self, name)
            ok = isinstance(r, (tuple, list)) and len(r) == 2
            if not (ok and all(isinstance(x, (int, float)) and math.isfinite(x) and x > 0 for x in r) and r[0] <= r[1]):
                raise ValueError(f"PhysicsRanges.{name} must be a (low, high) pair of factors 0 < low <= high, got {r}")
            object.__setattr__(self, name, (float(r[0]), float(r[1])))

    @property
    def varied(self) -> bool:
        """Whether any value is drawn rather than the scene's (a range other than ``(1, 1)``)."""
        return any(getattr(self, name) != FIXED for name in FACTOR_FIELDS)

    def draw(self, loop: LoopParams, rng, held_out: bool = False) -> LoopParams:
        """``loop`` with each value times a factor drawn from its range (``rng``: a numpy Generator).

        ``held_out``: each factor from just outside its range instead, ``[high, high·high/low]``
        or ``[low·low/high, low]`` with equal odds (an unseen object). Two numbers a field are
        drawn either way, so the stream does not depend on which fields vary. The table stays
        below the handles (``table_below`` at most 0.99 ``height``).
        """
        u = rng.uniform(size=(len(FACTOR_FIELDS), 2))
        changes = {}
        for (side, where), name in zip(u, FACTOR_FIELDS):
            lo, hi = (math.log(x) for x in getattr(self, name))
            if held_out:
                width = hi - lo
                lo, hi = (hi, hi + width) if side < 0.5 else (lo - width, lo)
            changes[name] = getattr(loop, name) * math.exp(lo + where * (hi - lo))
        changes["table_below"] = min(changes["table_below"], 0.99 * loop.height)
        return dataclasses.replace(loop, **changes)


FACTOR_FIELDS = tuple(f.name for f in dataclasses.fields(PhysicsRanges))


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """Everything that fixes what a model sees.

    A dataset's ``meta.json`` and a model file both carry one (``scene``), so a model can
    be run on the scene it learned and refused on another.

    Attributes:
      loop, sim: the physical loop and its integration settings.
      bounds: the step and gripper-distance constraints the actions obey.
      n_particles: particles per frame (the model's input size).
      object: the preset the scene came from (:mod:`soijax.sim.objects`), ``""`` if custom.
      physics: the ranges each episode's physics is drawn from around ``loop``; fixed by default.
    """

    loop: LoopParams = LoopParams()
    sim: SimParams = SimParams()
    bounds: Bounds = Bounds()
    n_particles: int = 64
    object: str = ""
    physics: PhysicsRanges = PhysicsRanges()

    def __post_init__(self):
        if int(self.n_particles) < 1:  # the class's name: a subclass's error names itself
            raise ValueError(f"{type(self).__name__}.n_particles must be at least 1, got {self.n_particles}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SceneSpec":
        return from_dict(cls, d)

    def describe(self) -> str:
        """One line for messages: the object (or "custom"), links, particles."""
        return f"{self.object or 'custom'} loop ({self.loop.n_links} links, {self.n_particles} particles)"


__all__ = ["FACTOR_FIELDS", "LoopParams", "PhysicsRanges", "SceneSpec", "SimParams"]
