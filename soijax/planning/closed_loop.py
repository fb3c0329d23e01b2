"""Receding-horizon control of the simulated loop with the learned dynamics.

At each control step the controller observes particles (ground truth from the
simulator, or any ``observe`` function, e.g. perception), plans ``T`` actions with
:func:`soijax.planning.plan`, executes the first one in the plant (C MuJoCo or MJX,
see :func:`soijax.sim.make_plant`) and warm-starts the next solve with the rest. The
solve is one jitted function whose shapes never change across the loop, so it compiles
once; :attr:`Controller.traces` counts the times it
was traced, which a test holds to one.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from soijax import constraints as cons
from soijax import costs
from soijax.costs import CostConfig
from soijax.dynamics import model as model_lib
from soijax.planning.mpc import PlannerConfig, PlanResult, plan, shift


def particle_cost(config: CostConfig):
    """Stage cost ``(DynState, target (n, 3)) -> ()`` for the planner: ``config``'s hybrid cost."""

    def stage_cost(state: model_lib.DynState, target: jax.Array) -> jax.Array:
        return costs.hybrid(state.current, target, config)

    return stage_cost


class Controller:
    """A jitted MPC solve for one learned model; ``solve`` never retraces for equal shapes."""

    def __init__(
        self,
        model_config: model_lib.ModelConfig,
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
        self.model_config, self.params = model_config, params
        self.planner, self.bounds, self.cost = planner, bounds, cost
        self.traces = 0
        stage_cost = particle_cost(cost)

        def _solve(params, state, grippers, target, key, warm):
            self.traces += 1  # runs only while tracing
            dynamics = lambda s, a: model_lib.step(model_config, params, s, a)  # noqa: E731
            return plan(dynamics, stage_cost, state, grippers, target, key, planner, bounds, warm)

        self._solve = jax.jit(_solve)
        # many independent scenes at once (experiments, benchmarks): vmap over scenes
        if scene_batch is None:
            batched = jax.vmap(_solve, in_axes=(None, 0, 0, 0, 0, 0))
        else:
            def batched(params, *scenes):
                return jax.lax.map(lambda scene: _solve(params, *scene), scenes, batch_size=scene_batch)
        self._batched = jax.jit(batched)

    def solve(self, state: model_lib.DynState, target: jax.Array, key: jax.Array, warm: Optional[jax.Array] = None):
        if warm is None:
            warm = jnp.zeros((self.planner.horizon, 8), jnp.float32)
        return self._solve(self.params, state, state.grippers, target, key, warm)

    def solve_batch(self, states: model_lib.DynState, targets: jax.Array, keys: jax.Array, warm=None):
        """Solve ``B`` independent scenes in one call: every argument has a leading axis ``B``."""
        b = targets.shape[0]
        if warm is None:
            warm = jnp.zeros((b, self.planner.horizon, 8), jnp.float32)
        return self._batched(self.params, states, states.grippers, targets, keys, warm)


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
        ``observe`` or ``perception`` replaced the ground truth).
    """

    particles: np.ndarray
    grippers: np.ndarray
    actions: np.ndarray
    distance: np.ndarray
    plan_cost: np.ndarray
    solve_ms: np.ndarray
    closing_residual: np.ndarray
    observed: np.ndarray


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
) -> EpisodeLog:
    """Servo ``plant`` from its current state towards ``target`` (n, 3) for ``steps`` steps.

    Args:
      plant: a stateful scene, :class:`soijax.sim.HostLoop` (C MuJoCo) or
        :class:`soijax.sim.MjxLoop`; it is advanced in place.
      controller: the jitted MPC.
      target: (n, 3) target particles.
      observe: ``plant -> (n, 3)`` particles (e.g. perception); the simulator's
        ground truth when None.
      perception: a :class:`soijax.perception.PerceptionConfig` to plan on particles
        perceived from the plant's rendered RGB-D cameras
        (:func:`soijax.perception.observer`, GPS with depth noise) instead of the
        ground truth; ignored when ``observe`` is given. Default None: ground truth.
    """
    h = controller.model_config.history
    if observe is None and perception is not None:
        from soijax.perception import observer

        observe = observer(perception, n_particles=n_particles)

    def look():
        """(what the planner is given, the simulator's particles): read once when they are the same."""
        truth = np.asarray(plant.particles(n_particles))
        return (truth if observe is None else np.asarray(observe(plant))), truth

    target_j = jnp.asarray(target, jnp.float32)
    key = jax.random.PRNGKey(seed)
    warm = None
    o, t = look()
    obs, truth = [o], [t]
    hist = [obs[-1]] * h
    grips = [plant.gripper_pose()]
    resid = [float(np.max(plant.closing_residual()))]
    actions, plan_cost, solve_ms = [], [], []
    it = range(steps)
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="servo", unit="step")
    for _ in it:
        key, sub = jax.random.split(key)
        state = model_lib.DynState(jnp.asarray(np.stack(hist[-h:]), jnp.float32), jnp.asarray(grips[-1], jnp.float32))
        t0 = time.perf_counter()
        res: PlanResult = controller.solve(state, target_j, sub, warm)
        a = np.asarray(res.actions[0])
        solve_ms.append((time.perf_counter() - t0) * 1e3)
        warm = shift(res.actions)
        plant.step(a)
        o, t = look()
        obs.append(o)
        truth.append(t)
        hist.append(obs[-1])
        grips.append(plant.gripper_pose())
        resid.append(float(np.max(plant.closing_residual())))
        actions.append(a)
        plan_cost.append(float(res.cost))
    distance = np.array([costs.hybrid_metric(p, target) for p in truth])
    return EpisodeLog(
        np.stack(truth), np.stack(grips), np.stack(actions), distance, np.array(plan_cost), np.array(solve_ms),
        np.array(resid), np.stack(obs),
    )
