"""The MPC controller: a jitted solve of the planner for any dynamics model.

Each control step plans ``T`` actions with :func:`soijax.planning.plan` and keeps the
rest of the plan, shifted, as the next solve's warm start. The solve is one jitted
function whose shapes never change across a loop, so it compiles once;
:attr:`Controller.traces` counts the times it was traced, which a test holds to one.
:func:`soijax.control.runner.run_episodes` drives it (or any
:class:`ClosedLoopController`) in the closed loop.
"""

from __future__ import annotations

from typing import Any, Optional, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from soijax import constraints as cons
from soijax import costs
from soijax.costs import CostConfig
from soijax.models import gnn as model_lib
from soijax.planning.mpc import PlannerConfig, plan, shift


def particle_cost(config: CostConfig):
    """Stage cost ``(DynState, target (n, 3)) -> ()`` for the planner: ``config``'s hybrid cost."""

    def stage_cost(state: model_lib.DynState, target: jax.Array) -> jax.Array:
        return costs.hybrid(state.current, target, config)

    return stage_cost


class ClosedLoopController(Protocol):
    """What :func:`soijax.control.runner.run_episodes` drives: any controller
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
    from soijax.models import GNN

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
