"""The closed loop: one runner over a batch of ``B`` scenes (``B = 1`` is the demo).

Every control step does observe → guard → act → step → record for all scenes at once:
each scene's observation (the simulator's particles, or its ``observe`` function, e.g.
perception) goes through its own :class:`~soijax.perception.observe.ObservationGuard`,
the controller acts (one batched solve, or one solve per scene), the plants execute the
first actions, and the step is recorded. A refused observation is never planned on: the
guard gives the planner the model's prediction instead, or the scene holds still (the
zero action), its controller memory kept; so does a scene whose planner returned
something not finite. Scene ``i``'s random-shooting stream is ``PRNGKey(seeds[i])`` split
once a step, so a scene takes the same actions in any batch, alone included.
"""

from __future__ import annotations

import functools
import time
from typing import Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from soijax import constraints as cons
from soijax import costs
from soijax.control.mpc import stack_memory
from soijax.models import gnn as model_lib
from soijax.planning.mpc import PlanResult


class EpisodeLog(NamedTuple):
    """One scene's closed-loop episode, host-side numpy.

    Attributes:
      particles: (S+1, n, 3) the simulator's particles, before each step and at the end.
      grippers: (S+1, 2, 4) gripper poses.
      actions: (S, 8) executed actions.
      distance: (S+1,) hybrid metric of ``particles`` to the target, m
        (:func:`soijax.costs.hybrid_metric`): always against the simulator's state.
      plan_cost: (S,) planner cost of each solution.
      solve_ms: (S,) wall time of each solve, ms (the first includes compilation).
      closing_residual: (S+1,) worst closing-constraint gap of the simulated loop, m.
      observed: (S+1, n, 3) what the planner was given (``particles`` again unless an
        observer replaced the ground truth; the fallback belief after a refused
        observation, NaN where there was none).
      perception_ok: (S+1,) bool, whether each observation was accepted (always with the
        ground truth).
      perception_reason: S+1 strings, why each refused observation was refused ("" if
        accepted); empty when the planner got the simulator's particles (nothing to check).
      held: (S,) bool, steps that executed the zero action without planning (perception
        fallback, or a planner state or action that was not finite); their ``plan_cost``
        is NaN.
    """

    particles: np.ndarray
    grippers: np.ndarray
    actions: np.ndarray
    distance: np.ndarray
    plan_cost: np.ndarray
    solve_ms: np.ndarray
    closing_residual: np.ndarray
    observed: np.ndarray
    perception_ok: Optional[np.ndarray] = None
    perception_reason: tuple = ()
    held: Optional[np.ndarray] = None

    @property
    def perception_failures(self) -> int:
        """Observations refused over the episode."""
        return 0 if self.perception_ok is None else int(np.sum(~np.asarray(self.perception_ok)))


class EpisodeResult(NamedTuple):
    """``B`` scenes' episodes, run together: :class:`EpisodeLog`'s fields with a leading
    axis ``B`` (``solve_ms`` (S,) is the batch's, shared), ``perception_reason`` one tuple a
    scene. :meth:`episode` cuts scene ``i`` out."""

    particles: np.ndarray  # (B, S+1, n, 3)
    grippers: np.ndarray  # (B, S+1, 2, 4)
    actions: np.ndarray  # (B, S, 8)
    distance: np.ndarray  # (B, S+1)
    plan_cost: np.ndarray  # (B, S)
    solve_ms: np.ndarray  # (S,)
    closing_residual: np.ndarray  # (B, S+1)
    observed: np.ndarray  # (B, S+1, n, 3)
    perception_ok: np.ndarray  # (B, S+1) bool
    perception_reason: tuple  # B tuples of S+1 strings (empty: nothing was checked)
    held: np.ndarray  # (B, S) bool

    def episode(self, i: int) -> EpisodeLog:
        """Scene ``i``'s :class:`EpisodeLog`."""
        return EpisodeLog(
            self.particles[i],
            self.grippers[i],
            self.actions[i],
            self.distance[i],
            self.plan_cost[i],
            self.solve_ms,
            self.closing_residual[i],
            self.observed[i],
            self.perception_ok[i],
            self.perception_reason[i],
            self.held[i],
        )


class StepView(NamedTuple):
    """One control step of scene 0, as :func:`run_episodes` hands it to ``on_step``.

    Attributes:
      index: the step, 0-based.
      particles, observed, grippers: before the step: the simulator's particles (n, 3), what
        the planner was given (n, 3) and the gripper poses (2, 4).
      state: the controller's input (a :class:`~soijax.models.gnn.DynState`, history included).
      result: the controller's :class:`~soijax.planning.mpc.PlanResult`; ``actions[0]`` was executed.
      solve_ms: wall time of the solve, ms.
      next_particles, next_observed, next_grippers: the same three after the step.
      target: (n, 3) the target particles.
    """

    index: int
    particles: np.ndarray
    observed: np.ndarray
    grippers: np.ndarray
    state: model_lib.DynState
    result: PlanResult
    solve_ms: float
    next_particles: np.ndarray
    next_observed: np.ndarray
    next_grippers: np.ndarray
    target: np.ndarray


def _jit_predict(model):
    return jax.jit(lambda params, state, a: model.points(model.step(params, model.state(state), a)))


_predict_fn = functools.lru_cache(maxsize=32)(_jit_predict)


def model_predictor(controller) -> Optional[Callable]:
    """``predict(state, action) -> (n, 3)``: the particles the controller's model expects after
    ``action`` from planner state ``state`` (a :class:`~soijax.models.gnn.DynState`), the
    perception fallback's belief; None for a controller without a model (visual servoing).

    Compiled on the first call only, so a loop whose perception never fails pays nothing.
    """
    model, params = getattr(controller, "model", None), getattr(controller, "params", None)
    if model is None or params is None or not all(hasattr(model, f) for f in ("state", "step", "points")):
        return None
    try:
        fn = _predict_fn(model)
    except TypeError:  # an unhashable model: compiled per controller
        fn = _jit_predict(model)
    return lambda state, a: np.asarray(fn(params, state, jnp.asarray(a, jnp.float32)))


def observation_guard(controller, n_particles: int, check=None, predict=None):
    """The :class:`~soijax.perception.observe.ObservationGuard` of one scene servoed by ``controller``:
    ``check`` (None: :class:`~soijax.perception.observe.ObservationCheck`'s defaults), the
    controller's model's prediction as the fallback (``predict``: one already made by
    :func:`model_predictor`, for several scenes), the controller's step bound as the unit."""
    from soijax.perception.observe import ObservationCheck, ObservationGuard

    return ObservationGuard(
        n_particles,
        check or ObservationCheck(),
        model_predictor(controller) if predict is None else predict,
        getattr(controller, "bounds", cons.Bounds()).eps,
    )


def planner_frames(hist: list, h: int) -> np.ndarray:
    """(h, n, 3) the last ``h`` frames of ``hist``, a frame with no belief (NaN) replaced by the
    frame after it, as the episode's first frame stands for the frames before it."""
    frames = [np.asarray(f, np.float32) for f in hist[-h:]]
    for i in range(len(frames) - 2, -1, -1):
        if not np.all(np.isfinite(frames[i])):
            frames[i] = frames[i + 1]
    return np.stack(frames)


def standstill(horizon: int, grippers) -> PlanResult:
    """The :class:`~soijax.planning.mpc.PlanResult` of a step that held still without planning
    (zero actions, the grippers where they are, no cost): what a viewer is shown then."""
    g = np.broadcast_to(np.asarray(grippers, np.float32), (horizon, 2, 4))
    nan = np.float32(np.nan)
    return PlanResult(np.zeros((horizon, 8), np.float32), nan, nan, g, np.bool_(False), nan, np.zeros(0, np.float32))


class _SceneView:
    """Scene ``i`` of a plant batch as the cameras and perception see a plant."""

    def __init__(self, batch, i: int):
        self._batch, self._i = batch, i
        self.mj_model = batch.mj_model

    def mj_data(self):
        return self._batch.mj_data(self._i)

    def gripper_pose(self):
        return self._batch.gripper_pose()[self._i]

    def particles(self, n: int):
        return self._batch.particles(n)[self._i]


class OnePlant:
    """One stateful plant (:func:`soijax.sim.make_plant`) as a batch of one scene, for
    :func:`run_episodes`; its observers see the plant itself."""

    size = 1

    def __init__(self, plant):
        self.plant = plant

    def scene(self, i: int):
        return self.plant

    def particles(self, n: int) -> np.ndarray:
        return np.asarray(self.plant.particles(n))[None]

    def gripper_pose(self) -> np.ndarray:
        return np.asarray(self.plant.gripper_pose())[None]

    def closing_residual(self) -> np.ndarray:
        return np.asarray(self.plant.closing_residual())[None]

    def step(self, actions) -> None:
        self.plant.step(actions[0])


class PlantList:
    """Stateful plants, each a scene of its own (e.g. its own physics, a
    :class:`~soijax.sim.host.HostLoop` of a trial's loop), as one batch for :func:`run_episodes`;
    scene ``i`` is ``plants[i]`` itself, as a :class:`~soijax.sim.batch.HostBatch`'s is."""

    def __init__(self, plants):
        self.plants = tuple(plants)
        self.size = len(self.plants)

    def scene(self, i: int):
        return self.plants[i]

    def set_states(self, states) -> None:
        for p, s in zip(self.plants, np.asarray(states, np.float64), strict=True):
            p.set_state(s)

    def particles(self, n: int) -> np.ndarray:
        return np.stack([np.asarray(p.particles(n)) for p in self.plants])

    def gripper_pose(self) -> np.ndarray:
        return np.stack([np.asarray(p.gripper_pose()) for p in self.plants])

    def closing_residual(self) -> np.ndarray:
        return np.stack([np.asarray(p.closing_residual()) for p in self.plants])

    def step(self, actions) -> None:
        for p, a in zip(self.plants, np.asarray(actions, np.float64), strict=True):
            p.step(a)


def _scene_of(plants, i: int):
    return plants.scene(i) if hasattr(plants, "scene") else _SceneView(plants, i)


# module level, so that every batch of every run calls the same compiled functions
_split = jax.jit(jax.vmap(jax.random.split))


@jax.jit
def scene_inputs(state, targets, keys, memory, i):
    """Scene ``i`` of batched solve inputs; ``i`` traced, so one compile serves every scene."""
    return jax.tree.map(lambda x: x[i], (state, targets, keys, memory))


def run_episodes(
    controller,
    plants,
    targets,
    seeds: Sequence[int],
    steps: int,
    n_particles: int,
    starts=None,
    observers: Optional[Sequence[Callable]] = None,
    solver: str = "batch",
    on_step: Optional[Callable[[StepView], None]] = None,
    check=None,
    progress: bool = False,
) -> EpisodeResult:
    """Servo ``B`` scenes towards ``targets`` (B, n, 3) for ``steps`` steps at once.

    Args:
      controller: any :class:`~soijax.control.mpc.ClosedLoopController` (the MPC
        :class:`~soijax.control.mpc.Controller`, visual servoing).
      plants: a :class:`~soijax.sim.batch.PlantBatch` of ``B`` scenes (or :class:`OnePlant`,
        :class:`PlantList`), advanced in place.
      seeds: (B,) each scene's random-shooting seed.
      starts: (B, S) physics states to start from (:meth:`~soijax.sim.batch.PlantBatch.set_states`);
        None: the plants' current states.
      observers: one ``observe(scene) -> (n, 3)`` per scene (e.g.
        :func:`soijax.perception.observer`), or None for the simulator's particles, which
        need no checking.
      solver: ``"batch"`` (one :meth:`act_batch` a step) or ``"each"`` (one :meth:`act` per
        scene, in turn; a held scene is not solved).
      on_step: called with scene 0's :class:`StepView` after each step (a
        :class:`soijax.viewer.Recorder`); it does not change the episodes.
      check: the guards' :class:`~soijax.perception.observe.ObservationCheck` (None: its defaults).
    """
    if solver not in ("batch", "each"):
        raise ValueError(f"run_episodes: solver must be 'batch' or 'each', got {solver!r}")
    targets_np = np.asarray(targets)
    b = len(targets_np)
    h = controller.history
    if starts is not None:
        plants.set_states(np.asarray(starts))
    guards = None
    if observers is not None:
        predict = model_predictor(controller)  # one for all the scenes
        guards = [observation_guard(controller, n_particles, check, predict) for _ in range(b)]
    nothing = np.full((n_particles, 3), np.nan, np.float32)

    def look():
        """(what the planner is given (B, n, 3), the simulator's particles (B, n, 3))."""
        truth = plants.particles(n_particles)
        if observers is None:
            return truth, truth
        seen = [g.look(obs, _scene_of(plants, i)) for i, (g, obs) in enumerate(zip(guards, observers))]
        return np.stack([nothing if p is None else p for p in seen]), truth

    targets_j = jnp.asarray(targets_np, jnp.float32)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray([int(s) % (2**31) for s in seeds], jnp.int32))
    memory = stack_memory(controller.initial_memory(), b)
    seen, truth = look()
    hist = [seen] * h
    parts, grips, resid = [truth], [plants.gripper_pose()], [plants.closing_residual().max(axis=1)]
    actions, plan_cost, solve_ms, held = [], [], [], []
    it = range(steps)
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="servo", unit="step")
    for k in it:
        pair = _split(keys)
        keys, sub = pair[:, 0], pair[:, 1]
        frames = np.stack([planner_frames([f[i] for f in hist], h) for i in range(b)])
        state = model_lib.DynState(jnp.asarray(frames, jnp.float32), jnp.asarray(grips[-1], jnp.float32))
        # never plan on garbage: a scene with no belief, or a state that is not finite, stands still
        hold = np.zeros(b, bool)
        if guards is not None:
            hold = np.array([g.hold() or not np.all(np.isfinite(frames[i])) for i, g in enumerate(guards)])
        t0 = time.perf_counter()
        if solver == "batch":
            res, new_memory = controller.act_batch(state, targets_j, sub, memory)
            first, cost = res.actions[:, 0], np.asarray(res.cost, np.float64)
            results = None
        else:
            outs = []
            for i in range(b):
                scene = scene_inputs(state, targets_j, sub, memory, i)
                outs.append((None, scene[3]) if hold[i] else controller.act(*scene))
            results = [r for r, _ in outs]
            first = jnp.stack([jnp.zeros(8, jnp.float32) if r is None else r.actions[0] for r in results])
            cost = np.array([np.nan if r is None else float(r.cost) for r in results])
            new_memory = jax.tree.map(lambda *m: jnp.stack(m), *[m for _, m in outs])
        a = np.asarray(first)
        hold |= ~np.all(np.isfinite(a), axis=1)  # a planner that failed: stand still, not NaN to the arms
        if hold.any():
            a = np.where(hold[:, None], np.float32(0), a)
            keep = jnp.asarray(hold)
            new_memory = jax.tree.map(
                lambda new, old: jnp.where(keep.reshape((b,) + (1,) * (new.ndim - 1)), old, new), new_memory, memory
            )
        memory = new_memory
        solve_ms.append(1e3 * (time.perf_counter() - t0))
        plan_cost.append(np.where(hold, np.nan, cost))
        if guards is not None:
            for i, g in enumerate(guards):
                g.executed(model_lib.DynState(frames[i], np.asarray(grips[-1][i], np.float32)), a[i])
        plants.step(a)
        before = (parts[-1][0], hist[-1][0], grips[-1][0])
        seen, truth = look()
        hist.append(seen)
        parts.append(truth)
        grips.append(plants.gripper_pose())
        resid.append(plants.closing_residual().max(axis=1))
        actions.append(a)
        held.append(hold)
        if on_step is not None:
            res0 = jax.tree.map(lambda x: x[0], res) if results is None else results[0]
            if hold[0]:
                res0 = standstill(controller.horizon, before[2])
            on_step(
                StepView(
                    k,
                    *before,
                    jax.tree.map(lambda x: x[0], state),
                    res0,
                    solve_ms[-1],
                    truth[0],
                    seen[0],
                    grips[-1][0],
                    targets_np[0],
                )
            )
    particles = np.stack(parts, 1)
    distance = np.array([[costs.hybrid_metric(p, targets_np[i]) for p in particles[i]] for i in range(b)])
    ok = np.ones((b, steps + 1), bool) if guards is None else np.array([g.ok for g in guards], bool)
    reasons = ((),) * b if guards is None else tuple(tuple(g.reasons) for g in guards)
    return EpisodeResult(
        particles,
        np.stack(grips, 1),
        np.stack(actions, 1) if actions else np.zeros((b, 0, 8), np.float32),
        distance,
        np.stack(plan_cost, 1) if plan_cost else np.zeros((b, 0)),
        np.array(solve_ms),
        np.stack(resid, 1),
        np.stack(hist[h - 1 :], 1),
        ok,
        reasons,
        np.stack(held, 1) if held else np.zeros((b, 0), bool),
    )


def run_episode(
    plant,
    controller,
    target,
    steps: int,
    n_particles: int,
    seed: int = 0,
    observe: Optional[Callable] = None,
    progress: bool = False,
    perception=None,
    on_step: Optional[Callable[[StepView], None]] = None,
    check=None,
) -> EpisodeLog:
    """One scene's :func:`run_episodes`: servo ``plant`` from its current state towards
    ``target`` (n, 3). ``observe``: ``plant -> (n, 3)``; ``perception``: a
    :class:`soijax.perception.PerceptionConfig` to plan on GPS particles of the plant's
    rendered cameras (ignored when ``observe`` is given); neither: the ground truth."""
    if observe is None and perception is not None:
        from soijax.perception import observer

        observe = observer(perception, n_particles=n_particles)
    result = run_episodes(
        controller,
        OnePlant(plant),
        np.asarray(target)[None],
        [seed],
        steps,
        n_particles,
        observers=None if observe is None else [observe],
        solver="each",
        on_step=on_step,
        check=check,
        progress=progress,
    )
    return result.episode(0)


__all__ = [
    "EpisodeLog",
    "EpisodeResult",
    "OnePlant",
    "PlantList",
    "StepView",
    "model_predictor",
    "observation_guard",
    "planner_frames",
    "run_episode",
    "run_episodes",
    "scene_inputs",
    "standstill",
]
