"""What the planner needs of a dynamics model, and the model files every kind shares.

The MPC (:func:`soijax.planning.plan`) plans with any ``dynamics(state, action) ->
state`` and any stage cost. A :class:`PlanningModel` is what turns an observation into
those: the learned GNN (:class:`GNN`), and the baselines of :mod:`soijax.models`
(mass-spring, finite elements, keypoint graph dynamics) implement it, so each is
planned by the same solver, on the same cost, inside the same tasks.

A model is two things: a *kind* (a frozen, hashable object holding its configuration:
the code) and its *parameters* (a pytree of arrays: what fitting changes). The planner
jits over the parameters, so a fitted model and its initial guess share one compile.

Contract (every function pure and ``jit``-able, written for one scene):

- ``state(obs)``: the model's state from an observation, a
  :class:`~soijax.models.gnn.DynState` of the last ``history`` observed particle
  sets (h, n, 3), oldest first, and the gripper poses (2, 4). Observed particles carry
  no order and no correspondence between frames.
- ``step(params, state, action (8,)) -> state``: one control step; differentiable in
  ``action`` (the planner's gradient) and in ``params`` (fitting).
- ``points(state) -> (m, 3)``: the points the cost compares.
- ``target_points(target (n, 3)) -> (m, 3)``: the target in the same form.
- ``grippers(state) -> (2, 4)``: the gripper poses the state was advanced to.
- ``init_params(key)``: parameters before fitting.

Model files: :func:`save_model` / :func:`load_model`, the
:mod:`soijax.models.checkpoint` container, version 3, with the kind's name beside its
configuration. A version-2 checkpoint (before other kinds existed) reads as a GNN.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from pathlib import Path
from typing import Any, NamedTuple, Optional, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from soijax.config import from_dict
from soijax.costs import CostConfig
from soijax.models import gnn as model_lib
from soijax.models.gnn import DynState

# the kinds of model there are: name -> "module:Class" (imported when first asked for)
KINDS = {
    "gnn": "soijax.models.base:GNN",
    "msm": "soijax.models.msm:MassSpring",
    "fem": "soijax.models.fem:ElasticRod",
    "gdoom": "soijax.models.gdoom:KeypointGraph",
}


@runtime_checkable
class PlanningModel(Protocol):
    """A dynamics model the MPC can plan with and the fitter can fit (see the module docstring)."""

    kind: str  # the name in KINDS
    config: Any  # its frozen dataclass configuration

    @property
    def history(self) -> int: ...

    def init_params(self, key: jax.Array) -> Any: ...

    def state(self, obs: DynState) -> Any: ...

    def step(self, params: Any, state: Any, action: jax.Array) -> Any: ...

    def points(self, state: Any) -> jax.Array: ...

    def target_points(self, target: jax.Array) -> jax.Array: ...

    def grippers(self, state: Any) -> jax.Array: ...


@dataclasses.dataclass(frozen=True)
class GNN:
    """The learned particle-graph network (:mod:`soijax.models.gnn`) as a :class:`PlanningModel`.

    Its state is the observation itself; its points are its particles.
    """

    config: model_lib.ModelConfig = model_lib.ModelConfig()
    n_particles: int = 128
    kind = "gnn"

    @property
    def history(self) -> int:
        return self.config.history

    def init_params(self, key: jax.Array):
        return model_lib.init_params(self.config, key, self.n_particles)

    def state(self, obs: DynState) -> DynState:
        return obs

    def step(self, params, state: DynState, action: jax.Array) -> DynState:
        return model_lib.step(self.config, params, state, action)

    def points(self, state: DynState) -> jax.Array:
        return state.current

    def target_points(self, target: jax.Array) -> jax.Array:
        return target

    def grippers(self, state: DynState) -> jax.Array:
        return state.grippers


def kind_class(name: str):
    """The class of model kind ``name`` (a :data:`KINDS` key)."""
    if name not in KINDS:
        raise ValueError(f"unknown model kind {name!r}; known: {', '.join(KINDS)}")
    module, cls = KINDS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def rollout(model: PlanningModel, params, state, actions: jax.Array):
    """``T`` steps of ``model`` under ``actions`` (T, 8): (final state, (T, m, 3) points)."""

    def body(s, a):
        s = model.step(params, s, a)
        return s, model.points(s)

    return jax.lax.scan(body, state, actions)


class FittedModel(NamedTuple):
    """A model file's contents.

    Attributes:
      model: the :class:`PlanningModel` (its kind and configuration).
      params: its parameters.
      scene: the :class:`~soijax.scene.SceneSpec` of its training data (None if it had none).
      cost: the loss it was fitted with (what it is planned with by default).
      extra: free-form metadata (fitting configuration, dataset fingerprint, history, …).
    """

    model: Any
    params: Any
    scene: Any
    cost: CostConfig
    extra: dict


def _model_to_dict(model) -> dict:
    return {
        f.name: getattr(model, f.name)
        if not dataclasses.is_dataclass(getattr(model, f.name))
        else dataclasses.asdict(getattr(model, f.name))
        for f in dataclasses.fields(model)
    }


def save_model(path, model, params, *, scene, cost: CostConfig, extra: Optional[dict] = None) -> Path:
    """Write a model file (any kind) atomically; returns its path.

    A GNN is written as a version-2 checkpoint, which every reader of
    :mod:`soijax.models.checkpoint` knows; the other kinds as version 3, with ``kind``
    and ``model`` (the JSON of the kind's dataclass fields) in the payload.
    """
    from soijax.fileio import write_msgpack
    from soijax.models.checkpoint import FORMAT, save_checkpoint

    if model.kind == "gnn":
        extra = dict(extra or {}, n_particles=model.n_particles)
        return save_checkpoint(path, params, model.config, scene=scene, cost=cost, extra=extra)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "kind": model.kind,
        "model": json.dumps(_model_to_dict(model)),
        "scene": json.dumps(None if scene is None else scene.to_dict()),
        "cost": json.dumps(cost.to_dict()),
        "extra": json.dumps(extra or {}),
        "params": jax.tree.map(np.asarray, serialization.to_state_dict(params)),
    }
    return write_msgpack(path, FORMAT, 3, payload)


def load_model(path) -> FittedModel:
    """Read a model file of any kind; a GNN checkpoint (version 2) reads as :class:`GNN`."""
    from soijax.fileio import UnsupportedVersion, read_msgpack
    from soijax.models.checkpoint import FORMAT, MODEL_FILE_FIX, VERSION, load_checkpoint
    from soijax.scene import SceneSpec

    path = Path(path)
    try:
        payload = read_msgpack(path, FORMAT, (3,), what="checkpoint", fix=MODEL_FILE_FIX)
    except UnsupportedVersion as e:
        if e.found not in (1, VERSION):
            raise
        ck = load_checkpoint(path)
        n = int((ck.extra or {}).get("n_particles") or (ck.scene.n_particles if ck.scene is not None else 128))
        return FittedModel(GNN(ck.model_config, n), ck.params, ck.scene, ck.cost, ck.extra)
    try:
        cls = kind_class(payload["kind"])
        model = from_dict(cls, json.loads(payload["model"]))
        scene = json.loads(payload["scene"])
        scene = None if scene is None else SceneSpec.from_dict(scene)
        cost = CostConfig.from_dict(json.loads(payload["cost"]))
        extra = json.loads(payload["extra"])
        template = model.init_params(jax.random.PRNGKey(0))
        params = jax.tree.map(jnp.asarray, serialization.from_state_dict(template, payload["params"]))
    except (KeyError, json.JSONDecodeError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: damaged model file ({type(e).__name__}: {e})") from e
    leaves = jax.tree.leaves(params)
    if not leaves or not all(bool(jnp.all(jnp.isfinite(x))) for x in leaves):
        raise ValueError(f"{path}: model parameters are empty or not finite")
    return FittedModel(model, params, scene, cost, extra)


__all__ = ["FittedModel", "GNN", "KINDS", "PlanningModel", "kind_class", "load_model", "rollout", "save_model"]
