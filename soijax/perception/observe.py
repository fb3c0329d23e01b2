"""Perception in the closed loop: render the plant's cameras, perceive the particles.

:func:`observer` makes the ``observe(plant) -> (N, 3)`` that
:func:`soijax.control.run_episodes` calls before every control step: the four-camera
rig rendered on the plant's state, D435-like depth noise on a fresh sub-stream, GPS (or
LPS) with the gripper positions ordering the handles.

Perception may raise :class:`~soijax.perception.PerceptionError` (a camera without depth, a
hidden SOI) or return a set that is no loop (too few points, NaN, far from where the loop
is believed to be). :class:`ObservationGuard` checks every observation and never hands a
refused one to the planner: the planner gets the model's prediction instead (the last
planner state advanced under the executed action); from ``hold_after`` refusals in a row,
or with nothing to predict from, the loop holds still (the zero action, always feasible;
the controller not called); a good observation ends it. A model whose predictions drift
beyond the jump limit keeps refusing good observations: such a trial ends held and is
marked (``perception_recovered`` false). Verdicts are recorded in ``EpisodeLog``
(``perception_ok``, ``perception_reason``, ``held``).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, List, Optional

import numpy as np

from soijax.perception.gps import Perception, PerceptionConfig
from soijax.perception.methods import perceive
from soijax.perception.stages import PerceptionError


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

    ``method``: ``"gps"`` or ``"lps"``; ``n_particles`` overrides ``config``'s; ``cameras``: a
    :class:`soijax.sim.cameras.CameraConfig` (default rig); ``noise``: add its depth noise,
    seeded by ``seed`` and the call count.
    """
    from soijax.sim.cameras import CameraConfig

    if n_particles is not None and n_particles != config.n_particles:
        config = dataclasses.replace(config, n_particles=int(n_particles))
    return Observer(config, cameras or CameraConfig(), method, noise, seed)


@dataclasses.dataclass(frozen=True)
class ObservationCheck:
    """When the closed loop refuses a perceived particle set, and when it stops moving.

    Attributes:
      max_jump_eps: a perceived set is refused when its symmetric Hausdorff distance to
        where the loop is believed to be exceeds ``max_jump_eps · eps · k``: ``eps`` the
        step bound (scaled with each object), ``k`` the moving steps since that belief. 2.5:
        between consecutive good observations and a partly hidden loop (RESULTS.md).
      hold_after: refused observations in a row from which the loop executes the zero
        action instead of planning on the model's prediction (0: hold at the first).
    """

    max_jump_eps: float = 2.5
    hold_after: int = 3

    def __post_init__(self):
        if not self.max_jump_eps > 0:
            raise ValueError(f"ObservationCheck.max_jump_eps must be positive (step bounds), got {self.max_jump_eps}")
        if self.hold_after < 0:
            raise ValueError(f"ObservationCheck.hold_after must be >= 0, got {self.hold_after}")


def _hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


def check_observation(
    points, n_particles: int, reference: Optional[np.ndarray] = None, max_jump: float = np.inf
) -> str:
    """Why ``points`` cannot be planned on, or ``""`` when it can.

    ``points``: what an observer returned; it must be ``(n_particles, 3)`` and finite, and
    within ``max_jump`` m (symmetric Hausdorff) of ``reference`` (where the loop is
    believed to be), when there is one.
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[-1] != 3:
        return f"perceived points of shape {p.shape}, not (n, 3)"
    if len(p) == 0:
        return "no points perceived (SOI hidden?)"
    if len(p) != n_particles:
        return f"{len(p)} points perceived, {n_particles} needed (SOI partly hidden?)"
    if not np.all(np.isfinite(p)):
        return f"{int(np.sum(~np.isfinite(p).all(axis=1)))} of {len(p)} perceived points are NaN or infinite"
    if reference is not None:
        jump = _hausdorff(p.astype(np.float64), np.asarray(reference, np.float64))
        if jump > max_jump:
            return (
                f"perceived points {100 * jump:.1f} cm (Hausdorff) from where the loop was believed to be, more "
                f"than {100 * max_jump:.1f} cm (SOI hidden?)"
            )
    return ""


class ObservationGuard:
    """One scene's observations, checked, with the fallback of the module docstring.

    ``predict(state, action) -> (n, 3)``: the controller's model's prediction of the
    particles after ``action`` from planner state ``state``, or None (a model-free
    controller). ``eps``: the step bound, m (the jump check's unit). Call :meth:`look` for
    each observation (the initial one, then one after each executed action), :meth:`hold`
    before each control step, :meth:`executed` after it. ``ok`` and ``reasons`` (one per
    observation) are the record.
    """

    def __init__(
        self,
        n_particles: int,
        check: ObservationCheck = ObservationCheck(),
        predict: Optional[Callable] = None,
        eps: float = 0.03,
    ):
        self.n, self.check, self.predict, self.eps = n_particles, check, predict, float(eps)
        self.last_good: Optional[np.ndarray] = None
        self.belief: Optional[np.ndarray] = None  # what the planner is given: an observation or a prediction
        self.moved_belief = 0  # moving steps since the belief was made
        self.moved_good = 0  # moving steps since the last good observation
        self.in_a_row = 0  # refused observations in a row
        self._last = None  # (planner state, action) of the last executed step, for the prediction
        self.ok: List[bool] = []
        self.reasons: List[str] = []

    def look(self, observe, plant) -> Optional[np.ndarray]:
        """Observe ``plant`` with ``observe``; the particles to plan on (the observation, or the
        fallback belief), or None when there is nothing safe to plan on."""
        if self.belief is not None:
            reference, moved = self.belief, self.moved_belief
        else:
            reference, moved = self.last_good, self.moved_good
        limit = self.check.max_jump_eps * self.eps * max(1, moved)
        try:
            points = np.asarray(observe(plant))
            reason = check_observation(points, self.n, reference, limit)
        except PerceptionError as e:
            points, reason = None, f"perception failed: {e}"
        return self.accept(points, reason)

    def accept(self, points, reason: str) -> Optional[np.ndarray]:
        """Record an observation already checked (``reason`` empty: good)."""
        self.ok.append(not reason)
        self.reasons.append(reason)
        if not reason:
            self.last_good = self.belief = np.asarray(points, np.float32)
            self.moved_belief = self.moved_good = self.in_a_row = 0
            return self.belief
        self.in_a_row += 1
        if self._last is not None and np.any(self._last[1]):  # held still: the loop stayed where it was believed
            if self.predict is None:
                self.belief = None
            else:
                state, action = self._last
                pred = np.asarray(self.predict(state, action), np.float32)
                ok = pred.shape == (self.n, 3) and np.all(np.isfinite(pred))
                self.belief, self.moved_belief = (pred, 0) if ok else (None, 0)
        return self.belief

    def hold(self) -> bool:
        """Whether this control step must execute the zero action without planning."""
        return (
            self.belief is None
            or self.in_a_row > 0
            and (self.predict is None or self.in_a_row >= self.check.hold_after)
        )

    def executed(self, state, action) -> None:
        """Record the step's planner ``state`` and executed ``action`` (zero when held)."""
        self._last = (state, np.asarray(action))
        if np.any(self._last[1]):
            self.moved_belief += 1
            self.moved_good += 1

    @property
    def recovered(self) -> bool:
        """No refused observation, or a good one at the end (the last observation was accepted)."""
        return not self.ok or self.ok[-1]


__all__ = ["ObservationCheck", "ObservationGuard", "Observer", "check_observation", "observer"]
