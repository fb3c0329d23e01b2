"""Checkpoints: parameters, the model configuration and metadata in one msgpack file.

Format (``soijax-checkpoint`` version 1): a msgpack map with keys ``format``,
``version``, ``model_config`` (JSON text of :class:`ModelConfig`), ``extra`` (JSON
text: training configuration, dataset fingerprint, epoch, losses, …) and ``params``
(the Flax parameter tree as nested maps of arrays, float32, bit-exact on restore).
Files are written to a temporary name and renamed, so a kill never leaves half a
checkpoint behind.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from soijax.config import from_dict
from soijax.dynamics.model import ModelConfig
from soijax.fileio import atomic_write_bytes

FORMAT = "soijax-checkpoint"
VERSION = 1


class Checkpoint(NamedTuple):
    params: Any
    model_config: ModelConfig
    extra: dict


def save_checkpoint(path, params, model_config: ModelConfig, extra: dict | None = None) -> Path:
    """Write a checkpoint atomically; returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "format": FORMAT,
        "version": VERSION,
        "model_config": json.dumps(dataclasses.asdict(model_config)),
        "extra": json.dumps(extra or {}),
        "params": jax.tree.map(np.asarray, serialization.to_state_dict(params)),
    }
    atomic_write_bytes(path, serialization.msgpack_serialize(state))
    return path


def load_checkpoint(path) -> Checkpoint:
    """Read a checkpoint; a missing, truncated or foreign file raises a clear error."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        state = serialization.msgpack_restore(path.read_bytes())
    except Exception as e:  # msgpack raises several types on truncated input
        raise ValueError(f"{path} is not a readable soijax checkpoint (truncated or corrupted?): {e}") from e
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"{path} is not a soijax checkpoint")
    if state.get("version") != VERSION:
        raise ValueError(f"{path}: checkpoint version {state.get('version')} is not supported (want {VERSION})")
    try:
        config = from_dict(ModelConfig, json.loads(state["model_config"]))
        extra = json.loads(state["extra"])
        params = jax.tree.map(jnp.asarray, state["params"])
    except (KeyError, json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"{path}: damaged checkpoint ({e})") from e
    leaves = jax.tree.leaves(params)
    if not leaves or not all(bool(jnp.all(jnp.isfinite(x))) for x in leaves):
        raise ValueError(f"{path}: checkpoint parameters are empty or not finite")
    return Checkpoint(params, config, extra)
