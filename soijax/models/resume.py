"""A training run's resumable state: ``<model file>.resume``, written atomically after every epoch.

It holds the parameters, Adam's state, the best weights, the loss history and the shuffling
generator's state, keyed by the run (training configuration less what a resumed run may
change, the model, the dataset's fingerprint), so :func:`soijax.models.train` started again
after a kill goes on from the last finished epoch and ends with the weights of an
uninterrupted run. A finished run's state is kept, marked ``complete``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from soijax import costs
from soijax.fileio import read_msgpack, write_msgpack

TRAIN_STATE_FORMAT = "soijax-train-state"
TRAIN_STATE_VERSION = 2  # 2: in the soijax.fileio container, with the cost nested in the training configuration
# TrainConfig fields a resumed run may change without changing its result
RESUME_FREE = ("epochs", "devices", "eval_batch")


def resume_path(checkpoint) -> Path:
    """Where a run with ``checkpoint`` keeps its resumable state."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.name + ".resume")


def model_key(model) -> dict:
    """The part of a run's key that names its model: the GNN's architecture, or a kind and its fields."""
    if model.kind == "gnn":  # as before other kinds trained here: the particle count changes no parameter
        return dataclasses.asdict(model.config)
    from soijax.models.files import _model_to_dict

    return {"kind": model.kind, **_model_to_dict(model)}


def run_key(config, model, fp: str) -> str:
    """The key a resumable state is kept under: what decides the run's result."""
    cfg = {k: v for k, v in dataclasses.asdict(config).items() if k not in RESUME_FREE}
    return json.dumps({"train": cfg, "model": model_key(model), "fingerprint": fp}, sort_keys=True, default=list)


def _canonical_key(key) -> Any:
    """A key with its cost read through :meth:`CostConfig.from_dict`: a state written before a cost
    field existed records the cost without it, and is compared as the cost it really was."""
    try:
        d = json.loads(key)
        d["train"]["cost"] = costs.CostConfig.from_dict(d["train"]["cost"]).to_dict()
    except (TypeError, KeyError, ValueError):  # not a key of this format: compares unequal to any real one
        return key
    return json.dumps(d, sort_keys=True, default=list)


def save_resume(path: Path, key: str, epoch: int, params, opt_state, best, history, rng, complete=False) -> None:
    """Write the state after ``epoch``; ``best`` is ``(val, epoch, params)``."""
    to_np = lambda t: jax.tree.map(np.asarray, serialization.to_state_dict(t))  # noqa: E731
    state = {
        "key": key,
        "epoch": epoch,
        "params": to_np(params),
        "opt_state": to_np(opt_state),
        "best_params": to_np(best[2]),
        "best_val": float(best[0]),
        "best_epoch": int(best[1]),
        "history": json.dumps(history),
        "rng": json.dumps(rng.bit_generator.state),
        "complete": bool(complete),
    }
    write_msgpack(path, TRAIN_STATE_FORMAT, TRAIN_STATE_VERSION, state)  # a kill leaves the old state or the new one


def read_resume(path) -> dict:
    """The resumable state at ``path`` (epoch, key, arrays, …); a clear error for a file it cannot read."""
    try:
        return read_msgpack(path, TRAIN_STATE_FORMAT, (TRAIN_STATE_VERSION,), what="training state")
    except ValueError as e:  # a missing file (FileNotFoundError) is no ValueError and passes as it is
        raise ValueError(f"{e}; delete it to start over") from e


def load_resume(path: Path, key: str, params, opt_state, rng):
    """``(next epoch, params, opt_state, best, history)`` from ``path``, restoring ``rng``; None if there
    is none or it is a complete state of another run (which a new run replaces)."""
    if not path.exists():
        return None
    state = read_resume(path)
    if _canonical_key(state.get("key")) != _canonical_key(key):
        if state.get("complete", False):
            return None
        raise ValueError(
            f"{path} belongs to another run (a different training or model configuration, or "
            f"another dataset); delete it or choose another --out"
        )
    rng.bit_generator.state = json.loads(state["rng"])
    restore = serialization.from_state_dict
    params = jax.tree.map(jnp.asarray, restore(params, state["params"]))
    opt_state = jax.tree.map(jnp.asarray, restore(opt_state, state["opt_state"]))
    best = (state["best_val"], state["best_epoch"], jax.tree.map(jnp.asarray, restore(params, state["best_params"])))
    return state["epoch"] + 1, params, opt_state, best, json.loads(state["history"])


__all__ = ["RESUME_FREE", "load_resume", "read_resume", "resume_path", "run_key", "save_resume"]
