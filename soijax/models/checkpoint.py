"""Checkpoints: a trained model with the scene it learned and the cost it was trained on.

Format: a :func:`soijax.fileio.write_msgpack` file of kind ``soijax-checkpoint``,
version 2, whose payload is a map with ``model_config`` (JSON text of
:class:`ModelConfig`), ``scene`` (JSON text of :class:`~soijax.scene.SceneSpec`,
or ``null`` for a model trained without one), ``cost`` (JSON text of the
:class:`~soijax.costs.CostConfig` of its loss), ``extra`` (JSON text: training
configuration, dataset fingerprint, epoch, losses, …) and ``params`` (the Flax
parameter tree as nested maps of arrays, float32, bit-exact on restore). Files are
written to a temporary name and renamed, so a kill never leaves half a checkpoint.
The cost is read with :meth:`~soijax.costs.CostConfig.from_dict`, so a cost recorded
before ``CostConfig.chamfer`` existed reads as ``chamfer="squared"``, the Chamfer term
those models were trained with.

Version 1 (before the scene and the cost were part of the format) is refused with a
message saying so: a model run on a scene other than the one it learned fails
quietly, so the scene is not guessed.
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
from soijax.models.gnn import ModelConfig
from soijax.scene import SceneSpec

FORMAT = "soijax-checkpoint"
VERSION = 2
# what a message about a file that is no model file tells the user to pass instead
MODEL_FILE_FIX = "pass a model file written by `soijax train` or `soijax fit` (or a shipped one)"


class Checkpoint(NamedTuple):
    """A trained model.

    Attributes:
      params: the Flax parameter tree.
      model_config: the network's architecture.
      scene: the scene it was trained on; None if its training was given none (such
        a model cannot be run by the demo).
      cost: the loss it was trained with.
      extra: free-form metadata (training configuration, dataset fingerprint, epoch,
        losses, …).
    """

    params: Any
    model_config: ModelConfig
    scene: Optional[SceneSpec]
    cost: CostConfig
    extra: dict


def _v1_message(path: Path) -> str:
    return (
        f"{path} is a version-1 soijax checkpoint, from before checkpoints recorded the scene a model was "
        f"trained on and the cost it was trained with. It is not read: a model run on another scene than "
        f"the one it learned fails quietly, so the scene is not guessed. Train the model again with this "
        f"soijax (`soijax train DATASET --out {path.name}`), which records both."
    )


def save_checkpoint(
    path,
    params,
    model_config: ModelConfig,
    *,
    scene: Optional[SceneSpec],
    cost: CostConfig,
    extra: Optional[dict] = None,
) -> Path:
    """Write a checkpoint atomically; returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "model_config": json.dumps(dataclasses.asdict(model_config)),
        "scene": json.dumps(None if scene is None else scene.to_dict()),
        "cost": json.dumps(cost.to_dict()),
        "extra": json.dumps(extra or {}),
        "params": jax.tree.map(np.asarray, serialization.to_state_dict(params)),
    }
    return write_msgpack(path, FORMAT, VERSION, payload)


def load_checkpoint(path) -> Checkpoint:
    """Read a checkpoint; a missing, truncated, foreign or old-format file raises a clear error."""
    path = Path(path)
    try:
        payload = read_msgpack(path, FORMAT, (VERSION,), what="checkpoint", fix=MODEL_FILE_FIX)
    except UnsupportedVersion as e:
        if e.found == 1:
            raise ValueError(_v1_message(path)) from None
        if e.found == 3:  # a baseline's model file (soijax.models.base.save_model), not a GNN
            raise ValueError(
                f"{path} is a baseline's model file, not a GNN checkpoint; read it with "
                f"soijax.models.base.load_model (soijax evaluate --eval.model reads both)"
            ) from None
        raise
    try:
        config = from_dict(ModelConfig, json.loads(payload["model_config"]))
        scene = json.loads(payload["scene"])
        scene = None if scene is None else SceneSpec.from_dict(scene)
        cost = CostConfig.from_dict(json.loads(payload["cost"]))
        extra = json.loads(payload["extra"])
        params = jax.tree.map(jnp.asarray, payload["params"])
    except (KeyError, json.JSONDecodeError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: damaged checkpoint ({type(e).__name__}: {e})") from e
    leaves = jax.tree.leaves(params)
    if not leaves or not all(bool(jnp.all(jnp.isfinite(x))) for x in leaves):
        raise ValueError(f"{path}: checkpoint parameters are empty or not finite")
    return Checkpoint(params, config, scene, cost, extra)
