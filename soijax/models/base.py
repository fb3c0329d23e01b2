"""What the planner needs of a dynamics model: the :class:`PlanningModel` protocol.

The MPC (:func:`soijax.planning.plan`) plans with any ``dynamics(state, action) -> state``
and any stage cost; a :class:`PlanningModel` turns an observation into those, so the GNN
and every baseline are planned by one solver on one cost, and trained by one trainer
(:func:`soijax.models.train`). A model is a *kind* (a frozen, hashable dataclass: the code
and its configuration) and *parameters* (a pytree: what training changes); the planner jits
over the parameters, so a fitted model and its initial guess share one compile.

Contract (every function pure and ``jit``-able, written for one scene):

- ``state(obs)``: the model's state from a :class:`~soijax.models.gnn.DynState` (the last
  ``history`` observed particle sets (h, n, 3), oldest first, unordered and without
  correspondence between frames, and the gripper poses (2, 4)).
- ``step(params, state, action (8,)) -> state``: differentiable in ``action`` and ``params``.
- ``points(state) -> (m, 3)`` and ``target_points(target (n, 3)) -> (m, 3)``: what the cost compares.
- ``grippers(state) -> (2, 4)``; ``init_params(key)``: parameters before training.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax

from soijax.models.gnn import DynState


@runtime_checkable
class PlanningModel(Protocol):
    """A dynamics model the MPC can plan with and the trainer can train (see the module docstring)."""

    kind: str  # its name in soijax.models.KINDS
    config: Any  # its frozen dataclass configuration

    @property
    def history(self) -> int: ...

    def init_params(self, key: jax.Array) -> Any: ...

    def state(self, obs: DynState) -> Any: ...

    def step(self, params: Any, state: Any, action: jax.Array) -> Any: ...

    def points(self, state: Any) -> jax.Array: ...

    def target_points(self, target: jax.Array) -> jax.Array: ...

    def grippers(self, state: Any) -> jax.Array: ...


def rollout(model: PlanningModel, params, state, actions: jax.Array):
    """``T`` steps of ``model`` under ``actions`` (T, 8): (final state, (T, m, 3) points)."""

    def body(s, a):
        s = model.step(params, s, a)
        return s, model.points(s)

    return jax.lax.scan(body, state, actions)


__all__ = ["PlanningModel", "rollout"]
