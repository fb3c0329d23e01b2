"""Model files: one format for every kind, and one reader.

A :func:`soijax.fileio.write_msgpack` file of format ``soijax-checkpoint``, version 4,
whose payload holds ``kind`` (a :data:`~soijax.models.registry.KINDS` name), ``model``
(JSON of the kind's dataclass fields), ``scene`` (JSON of the
:class:`~soijax.scene.SceneSpec` of its training data, or ``null``), ``cost`` (JSON of
the :class:`~soijax.costs.CostConfig` it was trained with, read by ``from_dict`` so that a
cost recorded before ``chamfer`` existed reads as the squared Chamfer it was), ``extra``
(JSON metadata) and ``params`` (the parameter tree, float32, bit-exact on restore).

:func:`load_model` also reads version 3 (the same payload, written for baselines only)
and version 2 (a GNN checkpoint: ``model_config`` instead of ``kind`` and ``model``; the
shipped GNNs are such files). Version 1 recorded neither scene nor cost and is refused
with what to do: a model run on a scene other than the one it learned fails quietly.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from soijax.config import from_dict
from soijax.costs import CostConfig
from soijax.fileio import UnsupportedVersion, read_msgpack, write_msgpack

FORMAT = "soijax-checkpoint"
VERSION = 4  # 4: every kind, the GNN included; 3: the baselines only; 2: the GNN only
# what a message about a file that is no model file tells the user to pass instead
MODEL_FILE_FIX = "pass a model file written by `soijax train` or `soijax fit` (or a shipped one)"


class FittedModel(NamedTuple):
    """A model file's contents.

    Attributes:
      model: the :class:`~soijax.models.base.PlanningModel` (its kind and configuration).
      params: its parameters.
      scene: the scene of its training data; None if it had none (the demo cannot run it).
      cost: the loss it was trained with (what it is planned with by default).
      extra: free-form metadata (training configuration, dataset fingerprint, history, …).
    """

    model: Any
    params: Any
    scene: Any
    cost: CostConfig
    extra: dict


def _model_to_dict(model) -> dict:
    def value(v):
        return dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v

    return {f.name: value(getattr(model, f.name)) for f in dataclasses.fields(model)}


def save_model(path, model, params, *, scene, cost: CostConfig, extra: Optional[dict] = None) -> Path:
    """Write a model file of any kind atomically (a kill leaves the old file or the new one); returns its path."""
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
    return write_msgpack(path, FORMAT, VERSION, payload)


def _v1_message(path: Path) -> str:
    return (
        f"{path} is a version-1 soijax checkpoint, from before checkpoints recorded the scene a model was "
        f"trained on and the cost it was trained with. It is not read: a model run on another scene than "
        f"the one it learned fails quietly, so the scene is not guessed. Train the model again with this "
        f"soijax (`soijax train DATASET --out {path.name}`), which records both."
    )


def _scene(text: str):
    from soijax.scene import SceneSpec

    scene = json.loads(text)
    return None if scene is None else SceneSpec.from_dict(scene)


def _checked(path: Path, fitted: FittedModel, what: str) -> FittedModel:
    leaves = jax.tree.leaves(fitted.params)
    if not leaves or not all(bool(jnp.all(jnp.isfinite(x))) for x in leaves):
        raise ValueError(f"{path}: {what} parameters are empty or not finite")
    return fitted


def _read_v2(path: Path) -> FittedModel:
    from soijax.models.gnn import GNN, ModelConfig

    payload = read_msgpack(path, FORMAT, (2,), what="checkpoint", fix=MODEL_FILE_FIX)
    try:
        config = from_dict(ModelConfig, json.loads(payload["model_config"]))
        scene = _scene(payload["scene"])
        cost = CostConfig.from_dict(json.loads(payload["cost"]))
        extra = json.loads(payload["extra"])
        params = jax.tree.map(jnp.asarray, payload["params"])
    except (KeyError, json.JSONDecodeError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: damaged checkpoint ({type(e).__name__}: {e})") from e
    n = int((extra or {}).get("n_particles") or (scene.n_particles if scene is not None else 128))
    return _checked(path, FittedModel(GNN(config, n), params, scene, cost, extra), "checkpoint")


def load_model(path) -> FittedModel:
    """Read a model file of any kind and version 2 to 4; a missing, truncated, foreign, damaged or
    version-1 file raises an error that says what it is and what to do."""
    from soijax.models.registry import kind_class

    path = Path(path)
    try:
        payload = read_msgpack(path, FORMAT, (VERSION, 3), what="checkpoint", fix=MODEL_FILE_FIX)
    except UnsupportedVersion as e:
        if e.found == 1:
            raise ValueError(_v1_message(path)) from None
        if e.found == 2:
            return _read_v2(path)
        raise UnsupportedVersion(path, FORMAT, e.found, (VERSION, 3, 2), "checkpoint") from None
    try:
        model = from_dict(kind_class(payload["kind"]), json.loads(payload["model"]))
        scene = _scene(payload["scene"])
        cost = CostConfig.from_dict(json.loads(payload["cost"]))
        extra = json.loads(payload["extra"])
        template = jax.eval_shape(model.init_params, jax.random.PRNGKey(0))
        params = jax.tree.map(jnp.asarray, serialization.from_state_dict(template, payload["params"]))
    except (KeyError, json.JSONDecodeError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: damaged model file ({type(e).__name__}: {e})") from e
    return _checked(path, FittedModel(model, params, scene, cost, extra), "model")


__all__ = ["FORMAT", "MODEL_FILE_FIX", "VERSION", "FittedModel", "load_model", "save_model"]
