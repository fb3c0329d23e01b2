"""Receding-horizon control of the simulated loop with the learned dynamics.

At each control step the controller observes particles (ground truth from the
simulator, or any ``observe`` function, e.g. perception), plans ``T`` actions with
:func:`soijax.planning.plan`, executes the first one in the plant (C MuJoCo or MJX,
see :func:`soijax.sim.make_plant`) and warm-starts the next solve with the rest. The
solve is one jitted function whose shapes never change across the loop, so it compiles
once; :attr:`Controller.traces` counts the times it
was traced, which a test holds to one.

An observation that fails (perception raises, or returns no usable loop) is never
planned on: :class:`soijax.perception.observe.ObservationGuard` gives the planner the
model's prediction instead, or holds the grippers still (the zero action), and the
episode log records it (``perception_ok``, ``perception_reason``, ``held``); see
:mod:`soijax.perception.observe`.
"""

from __future__ import annotations

import functools
import time
from typing import Any, Callable, NamedTuple, Optional, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from soijax import constraints as cons
from soijax import costs
from soijax.costs import CostConfig
from soijax.models import gnn as model_lib
from soijax.planning.mpc import PlannerConfig, PlanResult, plan, shift


def particle_cost(config: CostConfig):
    """Stage cost ``(DynState, target (n, 3)) -> ()`` for the planner: ``config``'s hybrid cost."""

    def stage_cost(state: model_lib.DynState, target: jax.Array) -> jax.Array:
        return costs.hybrid(state.current, target, config)

    return stage_cost


class ClosedLoopController(Protocol):
    """What :func:`run_closed_loop` and :func:`soijax.tasks.evaluate` drive: any controller
    that returns feasible actions (the MPC :class:`Controller`, or a model-free one such as
    :class:`soijax.control.vs.VisualServo`).

    ``memory`` is what the controller carries from one control step to the next, for one
    scene (the MPC: its shifted previous plan; visual servoing: its Jacobian estimate).
    ``act`` returns a :class:`~soijax.planning.mpc.PlanResult` whose ``actions[0]`` is
    executed, and the next memory; ``act_batch`` does the same for ``B`` scenes (every
    argument with a leading axis ``B``, the memory stacked).
    """

    planner: PlannerConfig
    bounds: cons.Bounds
    traces: int

    @property
    def history(self) -> int: ...

    @property
    def horizon(self) -> int: ...

    def initial_memory(self) -> Any: ...

    def act(self, obs: model_lib.DynState, target: jax.Array, key: jax.Array, memory) -> tuple: ...

    def act_batch(self, obs: model_lib.DynState, targets: jax.Array, keys: jax.Array, memory) -> tuple: ...


def stack_memory(memory, b: int):
    """``b`` copies of one scene's memory, stacked on a leading axis."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), memory)


def check_inputs(state: model_lib.DynState, target, history: int, batch: bool = False) -> None:
    """Refuse a solve's inputs of the wrong shape, or NumPy inputs holding NaN or infinity.

    Shapes are checked for every array (they are static); values only for NumPy arrays,
    since reading a JAX array's values would wait for the device, and the jitted solve
    stays as it is. ``batch``: every input has a leading scene axis.
    """
    lead, extra = ("B, ", 1) if batch else ("", 0)
    for name, x, tail in (
        ("state.particles", state.particles, f"{history}, n, 3"),
        ("state.grippers", state.grippers, "2, 4"),
        ("target", target, "n, 3"),
    ):
        shape = getattr(x, "shape", None)
        if shape is None:
            raise ValueError(f"{name} must be an array ({lead}{tail}), got {type(x).__name__}")
        want = (history, None, 3) if name == "state.particles" else (2, 4) if name == "state.grippers" else (None, 3)
        if len(shape) != len(want) + extra or any(w is not None and s != w for s, w in zip(shape[extra:], want)):
            raise ValueError(
                f"{name} must be ({lead}{tail}) (the model's history is {history}), got shape {tuple(shape)}"
            )
        if isinstance(x, np.ndarray) and not np.all(np.isfinite(x)):
            raise ValueError(f"{name} holds NaN or infinite values; the planner needs finite particles and poses")


def _as_model(model, n_particles: int):
    """A :class:`~soijax.models.base.PlanningModel`; a bare ``ModelConfig`` is the GNN."""
    from soijax.models.base import GNN

    return GNN(model, n_particles) if isinstance(model, model_lib.ModelConfig) else model


class Controller:
    """A jitted MPC solve for one dynamics model; ``solve`` never retraces for equal shapes.

    ``model``: any :class:`~soijax.models.base.PlanningModel` (the GNN, a baseline),
    or a :class:`~soijax.models.gnn.ModelConfig`, which means the GNN. The planner
    minimises the hybrid cost between the model's predicted ``points`` and the target's
    ``target_points``; the observation is turned into the model's state inside the solve.
    """

    def __init__(
        self,
        model,
        params,
        planner: PlannerConfig = PlannerConfig(),
        bounds: cons.Bounds = cons.Bounds(),
        cost: CostConfig = CostConfig(),
        scene_batch: Optional[int] = None,
    ):
        """``scene_batch``: :meth:`solve_batch` solves this many scenes at a time (``lax.map``
        over chunks of a ``vmap``), bounding memory; None: all scenes in one ``vmap``."""
        if scene_batch is not None and scene_batch < 1:
            raise ValueError(f"scene_batch must be >= 1 or None, got {scene_batch}")
        self.model = model = _as_model(model, 128)
        self.params = params
        self.planner, self.bounds, self.cost = planner, bounds, cost
        self.traces = 0

        def stage_cost(state, target_points):
            return costs.hybrid(model.points(state), target_points, cost)

        def _solve(params, obs, grippers, target, key, warm):
            self.traces += 1  # runs only while tracing
            dynamics = lambda s, a: model.step(params, s, a)  # noqa: E731
            return plan(
                dynamics,
                stage_cost,
                model.state(obs),
                grippers,
                model.target_points(target),
                key,
                planner,
                bounds,
                warm,
            )

        self._solve = jax.jit(_solve)
        # many independent scenes at once (experiments, benchmarks): vmap over scenes
        if scene_batch is None:
            batched = jax.vmap(_solve, in_axes=(None, 0, 0, 0, 0, 0))
        else:

            def batched(params, *scenes):
                return jax.lax.map(lambda scene: _solve(params, *scene), scenes, batch_size=scene_batch)

        self._batched = jax.jit(batched)

    @property
    def model_config(self):
        """The GNN's :class:`~soijax.models.gnn.ModelConfig` (for a GNN controller), else the model's config."""
        return self.model.config

    @property
    def history(self) -> int:
        return self.model.history

    @property
    def horizon(self) -> int:
        return self.planner.horizon

    def solve(self, state: model_lib.DynState, target: jax.Array, key: jax.Array, warm: Optional[jax.Array] = None):
        check_inputs(state, target, self.history)
        if warm is None:
            warm = jnp.zeros((self.planner.horizon, 8), jnp.float32)
        return self._solve(self.params, state, state.grippers, target, key, warm)

    def solve_batch(self, states: model_lib.DynState, targets: jax.Array, keys: jax.Array, warm=None):
        """Solve ``B`` independent scenes in one call: every argument has a leading axis ``B``."""
        check_inputs(states, targets, self.history, batch=True)
        b = targets.shape[0]
        if warm is None:
            warm = jnp.zeros((b, self.planner.horizon, 8), jnp.float32)
        return self._batched(self.params, states, states.grippers, targets, keys, warm)

    # the closed-loop protocol: the memory is the warm start, the previous plan shifted by a step
    def initial_memory(self) -> jax.Array:
        return jnp.zeros((self.planner.horizon, 8), jnp.float32)

    def act(self, obs: model_lib.DynState, target: jax.Array, key: jax.Array, memory):
        res = self.solve(obs, target, key, memory)
        return res, _shift(res.actions)

    def act_batch(self, obs: model_lib.DynState, targets: jax.Array, keys: jax.Array, memory):
        res = self.solve_batch(obs, targets, keys, memory)
        return res, _shift_batch(res.actions)


_shift = jax.jit(shift)
_shift_batch = jax.jit(jax.vmap(shift))


class EpisodeLog(NamedTuple):
    """A closed-loop episode, host-side numpy.

    Attributes:
      particles: (S+1, n, 3) the simulator's particles, before each step and at the end.
      grippers: (S+1, 2, 4) gripper poses.
      actions: (S, 8) executed actions.
      distance: (S+1,) hybrid metric of ``particles`` to the target, m
        (:func:`soijax.costs.hybrid_metric`): always against the simulator's state.
      plan_cost: (S,) planner cost of each solution.
      solve_ms: (S,) wall time of each solve, ms (the first includes compilation).
      closing_residual: (S+1,) worst closing-constraint gap of the simulated loop, m.
      observed: (S+1, n, 3) what the planner was given (``particles`` again unless
        ``observe`` or ``perception`` replaced the ground truth; the fallback belief after
        a refused observation, NaN where there was none).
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


class StepView(NamedTuple):
    """One control step of a closed loop, as :func:`run_closed_loop` hands it to ``on_step``.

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


def run_closed_loop(
    plant,
    controller: Controller,
    target: np.ndarray,
    steps: int,
    n_particles: int,
    seed: int = 0,
    observe: Optional[Callable] = None,
    progress: bool = False,
    perception=None,
    on_step: Optional[Callable[[StepView], None]] = None,
    check=None,
) -> EpisodeLog:
    """Servo ``plant`` from its current state towards ``target`` (n, 3) for ``steps`` steps.

    Args:
      plant: a stateful scene, :class:`soijax.sim.HostLoop` (C MuJoCo) or
        :class:`soijax.sim.MjxLoop`; it is advanced in place.
      controller: any :class:`ClosedLoopController`: the jitted MPC :class:`Controller`, or a
        model-free controller (visual servoing).
      target: (n, 3) target particles.
      observe: ``plant -> (n, 3)`` particles (e.g. perception); the simulator's
        ground truth when None.
      perception: a :class:`soijax.perception.PerceptionConfig` to plan on particles
        perceived from the plant's rendered RGB-D cameras
        (:func:`soijax.perception.observer`, GPS with depth noise) instead of the
        ground truth; ignored when ``observe`` is given. Default None: ground truth.
      on_step: called with a :class:`StepView` after each executed step (a live viewer, a
        recorder: :mod:`soijax.viewer`); it does not change the episode.
      check: a :class:`soijax.perception.observe.ObservationCheck` (None: its defaults):
        when an observation of ``observe`` / ``perception`` is refused and when the loop
        holds still. A refused observation (perception raised
        :class:`~soijax.perception.PerceptionError`, or returned too few, non-finite or
        implausibly moved points) is never planned on: the planner gets the model's
        prediction of the current particles; after ``check.hold_after`` refusals in a
        row, or with nothing to predict from, the step executes the zero action without
        planning. Recorded in ``EpisodeLog.perception_ok``, ``perception_reason``, ``held``.
    """
    h = controller.history
    if observe is None and perception is not None:
        from soijax.perception import observer

        observe = observer(perception, n_particles=n_particles)
    # the simulator's particles need no checking
    guard = None if observe is None else observation_guard(controller, n_particles, check)
    nothing = np.full((n_particles, 3), np.nan, np.float32)

    def look():
        """(what the planner is given, the simulator's particles): read once when they are the same."""
        truth = np.asarray(plant.particles(n_particles))
        if guard is None:
            return truth, truth
        seen = guard.look(observe, plant)
        return (nothing if seen is None else seen), truth

    target_j = jnp.asarray(target, jnp.float32)
    key = jax.random.PRNGKey(seed)
    memory = controller.initial_memory()
    o, t = look()
    obs, truth = [o], [t]
    hist = [obs[-1]] * h
    grips = [plant.gripper_pose()]
    resid = [float(np.max(plant.closing_residual()))]
    actions, plan_cost, solve_ms, held = [], [], [], []
    it = range(steps)
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="servo", unit="step")
    for k in it:
        key, sub = jax.random.split(key)
        frames = planner_frames(hist, h)
        state = model_lib.DynState(jnp.asarray(frames), jnp.asarray(grips[-1], jnp.float32))
        # never plan on garbage: a refused observation with no belief, or a state that is not finite
        hold = guard is not None and (guard.hold() or not np.all(np.isfinite(frames)))
        t0 = time.perf_counter()
        a, c = np.zeros(8, np.float32), float("nan")
        if not hold:
            res, new_memory = controller.act(state, target_j, sub, memory)
            a = np.asarray(res.actions[0])
            if np.all(np.isfinite(a)):
                memory, c = new_memory, float(res.cost)
            else:  # a planner that failed: stand still rather than send NaN to the arms
                a, hold = np.zeros(8, np.float32), True
        solve_ms.append((time.perf_counter() - t0) * 1e3)
        if guard is not None:
            guard.executed(state, a)
        plant.step(a)
        o, t = look()
        obs.append(o)
        truth.append(t)
        hist.append(obs[-1])
        grips.append(plant.gripper_pose())
        resid.append(float(np.max(plant.closing_residual())))
        actions.append(a)
        plan_cost.append(c)
        held.append(hold)
        if on_step is not None:
            shown = standstill(controller.horizon, grips[-2]) if hold else res
            on_step(
                StepView(
                    k,
                    truth[-2],
                    obs[-2],
                    grips[-2],
                    state,
                    shown,
                    solve_ms[-1],
                    truth[-1],
                    obs[-1],
                    grips[-1],
                    np.asarray(target),
                )
            )
    distance = np.array([costs.hybrid_metric(p, target) for p in truth])
    ok = np.ones(steps + 1, bool) if guard is None else np.array(guard.ok)
    reasons = () if guard is None else tuple(guard.reasons)  # nothing checked: the simulator's particles
    return EpisodeLog(
        np.stack(truth),
        np.stack(grips),
        np.stack(actions),
        distance,
        np.array(plan_cost),
        np.array(solve_ms),
        np.array(resid),
        np.stack(obs),
        ok,
        reasons,
        np.array(held, bool),
    )
