"""Perception in the closed loop: render the plant's cameras, perceive the particles.

:func:`observer` makes the ``observe(plant) -> (N, 3)`` function that
:func:`soijax.planning.run_closed_loop` calls before every control step (or pass
``perception=PerceptionConfig()`` to ``run_closed_loop``, which builds one). Each call
renders the four-camera rig (:func:`soijax.sim.cameras.render_plant`) on the current
state of the plant (any :class:`soijax.sim.Plant`), adds D435-like depth noise on a
fresh sub-stream, and runs GPS (or LPS), with the plant's gripper positions as the
handles' ordering hint.

Perception failures in the loop
-------------------------------
A camera may stop returning depth, or the SOI may be hidden in a frame: perception then
raises :class:`~soijax.perception.PerceptionError`, or returns a set that is no loop
(too few points, NaN, or far from where the loop just was). :class:`ObservationGuard`
(one per scene, used by :func:`soijax.planning.run_closed_loop` and
:func:`soijax.tasks.evaluation.run_chunk`) checks every observation
(:func:`check_observation`) and never hands a refused one to the planner. Its fallback,
per scene:

1. after a refused observation the planner is given the model's own prediction of the
   current particles: the last planner state advanced by the dynamics model under the
   action just executed (the controller's ``model`` and ``params``); a refused
   observation in a row advances the prediction again;
2. from ``hold_after`` refused observations in a row (:class:`ObservationCheck`), or at
   once when there is nothing to predict from (a model-free controller, no good
   observation yet, a prediction that is not finite), the loop *holds still*: it
   executes the zero action (always feasible; the quasi-static loop stays where it is)
   and does not call the controller, whose memory is kept;
3. the first good observation ends it, and planning goes on from it.

Each observation's verdict is recorded (``EpisodeLog.perception_ok`` and
``perception_reason``, the held steps in ``EpisodeLog.held``; ``soijax evaluate``'s trial
records count them, see :func:`soijax.tasks.evaluation.trial_record`).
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


@dataclasses.dataclass(frozen=True)
class ObservationCheck:
    """When the closed loop refuses a perceived particle set, and when it stops moving.

    Attributes:
      max_jump: m; a perceived set is refused when its symmetric Hausdorff distance to
        the last good observation, ``k`` control steps before, exceeds ``max_jump · k``: a
        part of the loop missing (hidden) or points where no loop was. A step moves each
        gripper by at most the step bound (3 cm by default) and good GPS particles sit
        about 0.7 cm from the true ones (``experiments/results/sampling_table.md``); a
        hidden half of a bag rim is 15–20 cm away from the seen half. 8 cm by default.
      hold_after: refused observations in a row from which the loop executes the zero
        action instead of planning on the model's prediction (0: hold at the first).
    """

    max_jump: float = 0.08
    hold_after: int = 3

    def __post_init__(self):
        if not self.max_jump > 0:
            raise ValueError(f"ObservationCheck.max_jump must be positive (m), got {self.max_jump}")
        if self.hold_after < 0:
            raise ValueError(f"ObservationCheck.hold_after must be >= 0, got {self.hold_after}")


def _hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


def check_observation(points, n_particles: int, last_good: Optional[np.ndarray] = None, steps_since: int = 1,
                      check: ObservationCheck = ObservationCheck()) -> str:
    """Why ``points`` cannot be planned on, or ``""`` when it can.

    ``points``: what an observer returned; it must be ``(n_particles, 3)`` and finite, and
    within ``check.max_jump · steps_since`` (symmetric Hausdorff) of ``last_good`` (the
    last observation accepted, ``steps_since`` control steps before), when there is one.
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
    if last_good is not None:
        jump = _hausdorff(p.astype(np.float64), np.asarray(last_good, np.float64))
        limit = check.max_jump * max(1, steps_since)
        if jump > limit:
            return (f"perceived points {100 * jump:.1f} cm (Hausdorff) from the last good observation "
                    f"{steps_since} step(s) before, more than {100 * limit:.1f} cm (SOI hidden?)")
    return ""


class ObservationGuard:
    """One scene's observations, checked, with the fallback of the module docstring.

    ``predict(state, action) -> (n, 3)``: the controller's model's prediction of the
    particles after ``action`` from planner state ``state``, or None (a model-free
    controller). Call :meth:`look` for each observation (the initial one, then one after
    each executed action), :meth:`hold` before each control step, :meth:`executed` after
    it. ``ok`` and ``reasons`` (one per observation) are the record.
    """

    def __init__(self, n_particles: int, check: ObservationCheck = ObservationCheck(),
                 predict: Optional[Callable] = None):
        self.n, self.check, self.predict = n_particles, check, predict
        self.last_good: Optional[np.ndarray] = None
        self.belief: Optional[np.ndarray] = None  # what the planner is given
        self.since = 0  # control steps since the last good observation
        self.in_a_row = 0  # refused observations in a row
        self._last = None  # (planner state, action) of the last executed step, for the prediction
        self.ok: List[bool] = []
        self.reasons: List[str] = []

    def look(self, observe, plant) -> Optional[np.ndarray]:
        """Observe ``plant`` with ``observe``; the particles to plan on (the observation, or the
        fallback belief), or None when there is nothing safe to plan on."""
        self.since += 1
        try:
            points = np.asarray(observe(plant))
            reason = check_observation(points, self.n, self.last_good, self.since, self.check)
        except PerceptionError as e:
            points, reason = None, f"perception failed: {e}"
        return self.accept(points, reason)

    def accept(self, points, reason: str) -> Optional[np.ndarray]:
        """Record an observation already checked (``reason`` empty: good)."""
        self.ok.append(not reason)
        self.reasons.append(reason)
        if not reason:
            self.last_good = self.belief = np.asarray(points, np.float32)
            self.since, self.in_a_row = 0, 0
            return self.belief
        self.in_a_row += 1
        if self._last is not None:
            state, action = self._last
            if not np.any(action):  # held still: the quasi-static loop stayed where it was believed
                pass
            elif self.predict is None:
                self.belief = None
            else:
                pred = np.asarray(self.predict(state, action), np.float32)
                self.belief = pred if pred.shape == (self.n, 3) and np.all(np.isfinite(pred)) else None
        return self.belief

    def hold(self) -> bool:
        """Whether this control step must execute the zero action without planning."""
        return self.belief is None or self.in_a_row > 0 and (self.predict is None or
                                                             self.in_a_row >= self.check.hold_after)

    def executed(self, state, action) -> None:
        """Record the step's planner ``state`` and executed ``action`` (zero when held)."""
        self._last = (state, np.asarray(action))

    @property
    def recovered(self) -> bool:
        """No refused observation, or a good one at the end (the last observation was accepted)."""
        return not self.ok or self.ok[-1]


__all__ = ["ObservationCheck", "ObservationGuard", "Observer", "check_observation", "observer"]
