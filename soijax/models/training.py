"""Training the particle dynamics on a dataset: optax Adam on the hybrid loss.

Samples are windows of an episode: ``h`` frames of history (the first frame repeated
before the episode starts, the scene being at rest), the gripper poses, ``K`` actions
and the ``K`` frames they lead to. The loss rolls the model out for ``K`` steps and
averages the hybrid ``α·CD + β·EMD`` (per-point means, Sinkhorn EMD) over them.
Episodes, not windows, are split 70/15/15, so no test frame shares an episode with
a training frame. The weights of the best validation loss are kept.

A run with a checkpoint path also keeps ``<checkpoint>.resume`` (parameters, Adam
state, best weights, loss history and the shuffling generator's state, written
atomically after every epoch in the container of :func:`soijax.fileio.write_msgpack`):
started again after a kill with the same configuration and dataset, :func:`train`
goes on from the last finished epoch and ends with the same weights as an
uninterrupted run of the same seed (tested). When the run completes the file is kept,
marked ``complete``: the same run started again returns its result without training
(rewriting the checkpoint if it is gone), so that a kill after :func:`train` returned
but before its caller wrote what it writes next (``soijax train``'s history and curve)
costs nothing to resume; more ``epochs`` go on from it; another configuration or dataset
starts from scratch over a complete state (and is refused over an unfinished one).
``on_epoch`` is called after each epoch, once its state is on disk.

Before the first epoch the checkpoint's directory is checked
(:func:`soijax.fileio.check_writable`): writable, with room for the checkpoint and the
resumable state (about five copies of the parameters: weights, best weights, Adam's two
moments); else an :class:`~soijax.fileio.OutputError` says which path and what to do.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from soijax import costs, faults
from soijax.data import splits  # module, not names: training re-exports neither split_episodes nor windows
from soijax.fileio import check_writable, read_msgpack, write_msgpack
from soijax.models import gnn as model_lib
from soijax.models.checkpoint import save_checkpoint
from soijax.models.loss import batch_loss_sum
from soijax.models.parallel import make_sharded_steps
from soijax.scene import SceneSpec

TRAIN_STATE_FORMAT = "soijax-train-state"
TRAIN_STATE_VERSION = 2  # 2: in the soijax.fileio container, with the cost nested in the training configuration
# TrainConfig fields a resumed run may change without changing its result
_RESUME_FREE = ("epochs", "devices", "eval_batch")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings (the paper's Adam, lr 5e-4, batch 32, 120 epochs by default).

    Attributes:
      epochs: passes over the training windows.
      batch_size: windows per optimiser step.
      learning_rate: Adam learning rate.
      cost: the loss, ``α·CD + β·EMD`` with its Sinkhorn settings; by default the
        planner's ``CostConfig()`` (one cost for training and planning, in metres).
      rollout_steps: ``K``, steps the loss rolls the model out for.
      split: train / validation / test fractions of the episodes.
      seed: initialisation, shuffling and split seed.
      eval_batch: windows per validation call.
      devices: devices to train data-parallel on (:mod:`soijax.models.parallel`): ``0``
        all (every local device of every process), ``n`` the first ``n``. The global
        batch stays ``batch_size`` windows, split over the devices; with one device the
        single-device step runs, as before the option existed.
    """

    epochs: int = 120
    batch_size: int = 32
    learning_rate: float = 5e-4
    # the planner's cost (fused solver, 30 iterations, ε 2e-3 m, Euclidean Chamfer: metres), so
    # that a model is planned with the loss it learned; the fused solver's loss and gradient are
    # ott's to float rounding (tests/test_costs.py). The default before was ott's solver, 50
    # iterations and the squared Chamfer; a checkpoint records the cost it was trained with.
    cost: costs.CostConfig = costs.CostConfig()
    rollout_steps: int = 1
    split: tuple = (0.7, 0.15, 0.15)
    seed: int = 0
    eval_batch: int = 64
    devices: int = 0

    def __post_init__(self):
        for name in ("epochs", "batch_size", "rollout_steps", "eval_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise ValueError(f"TrainConfig.learning_rate must be positive, got {self.learning_rate}")
        if self.devices < 0:
            raise ValueError(f"TrainConfig.devices must be >= 0 (0: all), got {self.devices}")
        splits.check_split(self.split, "TrainConfig.split")


class TrainResult(NamedTuple):
    params: Any
    best_epoch: int
    best_val: float
    history: list  # one dict per epoch: epoch, train, val, seconds


_POSTFIX_EVERY = 50  # steps between progress-bar loss readings (each one waits for the device)


def fingerprint(arrays: dict) -> str:
    """SHA-256 over the dataset's arrays: ties a checkpoint to the data it saw."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def make_steps(mcfg: model_lib.ModelConfig, tcfg: TrainConfig, optimizer):
    """Jitted ``train_step`` and ``eval_loss`` over batches of window indices."""

    def batch_loss(params, data, idx, weight):
        total = batch_loss_sum(mcfg, tcfg.cost, tcfg.rollout_steps, params, data, idx, weight)
        return total / jnp.maximum(jnp.sum(weight), 1.0)

    @jax.jit
    def train_step(params, opt_state, data, idx):
        loss, grads = jax.value_and_grad(batch_loss)(params, data, idx, jnp.ones(idx.shape[0]))
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    @jax.jit
    def eval_loss(params, data, idx, weight):
        return batch_loss(params, data, idx, weight)

    return train_step, eval_loss


def device_data(particles, grippers, actions, history: int) -> dict:
    """The arrays the jitted steps gather windows from, on the device."""
    particles = np.asarray(particles, np.float32)
    pad = np.repeat(particles[:, :1], history - 1, axis=1)
    return {
        "particles": jnp.asarray(particles),
        "padded": jnp.asarray(np.concatenate([pad, particles], axis=1)),
        "grippers": jnp.asarray(grippers, jnp.float32),
        "actions": jnp.asarray(actions, jnp.float32),
    }


def evaluate(eval_loss, params, data, idx: np.ndarray, batch: int) -> float:
    """Mean loss over windows ``idx`` in fixed-size, padded batches (one compile)."""
    losses, sizes = [], []
    for s in range(0, len(idx), batch):
        chunk = idx[s : s + batch]
        w = np.zeros(batch, np.float32)
        w[: len(chunk)] = 1
        padded = np.concatenate([chunk, np.repeat(chunk[:1], batch - len(chunk), axis=0)])
        losses.append(eval_loss(params, data, jnp.asarray(padded), jnp.asarray(w)))  # read once, at the end
        sizes.append(len(chunk))
    if not sizes:
        return 0.0
    return float(np.dot(np.asarray(jax.device_get(losses), np.float64), sizes) / sum(sizes))


def resume_path(checkpoint) -> Path:
    """Where a run with ``checkpoint`` keeps its resumable state."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.name + ".resume")


def _resume_key(config: TrainConfig, model_config, fp: str) -> str:
    cfg = {k: v for k, v in dataclasses.asdict(config).items() if k not in _RESUME_FREE}
    return json.dumps(
        {"train": cfg, "model": dataclasses.asdict(model_config), "fingerprint": fp}, sort_keys=True, default=list
    )


def _canonical_key(key) -> Any:
    """A resume key with its cost read through :meth:`CostConfig.from_dict`, for comparison.

    A state written before a field joined the cost records the cost without it
    (``chamfer``: such a run trained with the squared Chamfer, which ``from_dict`` fills
    in), so it is compared as the cost it really was, not as raw text.
    """
    try:
        d = json.loads(key)
        d["train"]["cost"] = costs.CostConfig.from_dict(d["train"]["cost"]).to_dict()
    except (TypeError, KeyError, ValueError):  # not a key of this format: compares unequal to any real one
        return key
    return json.dumps(d, sort_keys=True, default=list)


def _save_resume(
    path: Path, key: str, epoch: int, params, opt_state, best, history, rng, complete: bool = False
) -> None:
    from flax import serialization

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


def _load_resume(path: Path, key: str, params, opt_state, rng):
    """``(next epoch, params, opt_state, best, history)`` from ``path``, or None if there is none
    (or a complete state of another run, which a new run replaces)."""
    from flax import serialization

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


def train(
    particles: np.ndarray,
    grippers: np.ndarray,
    actions: np.ndarray,
    model_config: model_lib.ModelConfig = model_lib.ModelConfig(),
    config: TrainConfig = TrainConfig(),
    checkpoint: Optional[str | Path] = None,
    progress: bool = True,
    extra: Optional[dict] = None,
    scene: Optional[SceneSpec] = None,
    on_epoch: Optional[Callable[[int, dict], None]] = None,
) -> TrainResult:
    """Train on episodes ``particles`` (E, F, N, 3), ``grippers`` (E, F, 2, 4), ``actions`` (E, F-1, 8).

    Writes the best-validation weights to ``checkpoint`` (if given) whenever they
    improve, with the configurations, ``scene`` (the scene the episodes were made in,
    e.g. ``Dataset.scene``; a checkpoint without one cannot run the demo), the cost and
    the dataset's fingerprint inside, and resumes a killed run of the same
    configuration from ``resume_path(checkpoint)``.

    ``on_epoch(epoch, entry)`` is called after every epoch, once the checkpoint and the
    resumable state are written, with the epoch's history entry (epoch, train, val,
    seconds): for progress reports (a test kills a run between epochs with
    :mod:`soijax.faults`' ``train.epoch``).
    """
    particles = np.asarray(particles)
    n_ep, n_frames, n_particles = particles.shape[:3]
    if actions.shape[:2] != (n_ep, n_frames - 1) or grippers.shape[:2] != (n_ep, n_frames):
        raise ValueError(
            f"inconsistent episode arrays: particles {particles.shape}, grippers {grippers.shape}, "
            f"actions {actions.shape}"
        )
    if n_frames <= config.rollout_steps:
        raise ValueError(f"episodes of {n_frames} frames are too short for rollout_steps={config.rollout_steps}")
    if not (np.all(np.isfinite(particles)) and np.all(np.isfinite(actions))):
        raise ValueError("the dataset holds NaN or infinite values")
    tr, va, _ = splits.split_episodes(n_ep, config.split, config.seed)
    w_train = splits.windows(tr, n_frames, config.rollout_steps)
    w_val = splits.windows(va, n_frames, config.rollout_steps)
    data = device_data(particles, grippers, actions, model_config.history)
    fp = fingerprint({"particles": particles, "grippers": np.asarray(grippers), "actions": np.asarray(actions)})

    key = jax.random.PRNGKey(config.seed)
    if checkpoint is not None and jax.process_index() == 0:
        # checkpoint + resume state: weights, best weights, Adam's two moments, and the history;
        # the parameters' size from their shapes (eval_shape: nothing computed yet)
        shapes = jax.eval_shape(lambda k: model_lib.init_params(model_config, k, n_particles), key)
        nbytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(shapes))
        check_writable(Path(checkpoint).parent, 5 * nbytes + (1 << 20) + 512 * config.epochs, "checkpoint")
    params = model_lib.init_params(model_config, key, n_particles)
    optimizer = optax.adam(config.learning_rate)
    opt_state = optimizer.init(params)
    train_step, eval_loss = make_steps(model_config, config, optimizer)
    rng = np.random.default_rng(config.seed)
    best = (np.inf, -1, params)
    history, start = [], 0
    resume = resume_path(checkpoint) if checkpoint is not None else None
    resume_key = _resume_key(config, model_config, fp)
    if resume is not None:
        restored = _load_resume(resume, resume_key, params, opt_state, rng)
        if restored is not None:
            start, params, opt_state, best, history = restored
    from soijax import distributed as dist

    if dist.device_count(config.devices) > 1:  # data parallel: batch split, the rest replicated
        mesh = dist.make_mesh(config.devices)
        train_step, eval_loss = make_sharded_steps(model_config, config, optimizer, mesh)
        data, params, opt_state = dist.replicate((data, params, opt_state), mesh)
    steps_per_epoch = max(1, len(w_train) // config.batch_size)

    def save_best():
        if checkpoint is not None and jax.process_index() == 0:  # one writer in a multi-host run
            save_checkpoint(
                checkpoint,
                best[2],
                model_config,
                scene=scene,
                cost=config.cost,
                extra={
                    "train_config": dataclasses.asdict(config),
                    "dataset_fingerprint": fp,
                    "epoch": best[1],
                    "val_loss": best[0],
                    "history": history[: best[1] + 1],
                    **(extra or {}),
                },
            )

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.epochs * steps_per_epoch, initial=start * steps_per_epoch, desc="train", unit="step")
    for epoch in range(start, config.epochs):
        t0 = time.time()
        order = rng.permutation(len(w_train))
        if len(order) < steps_per_epoch * config.batch_size:  # fewer windows than a batch
            order = rng.choice(len(w_train), steps_per_epoch * config.batch_size)
        running = []  # device scalars: reading one every step would stall the dispatch queue
        for s in range(steps_per_epoch):
            idx = w_train[order[s * config.batch_size : (s + 1) * config.batch_size]]
            params, opt_state, loss = train_step(params, opt_state, data, jnp.asarray(idx))
            running.append(loss)
            if bar is not None:
                bar.update(1)
                if s % _POSTFIX_EVERY == 0 or s == steps_per_epoch - 1:
                    bar.set_postfix(
                        epoch=epoch, loss=f"{float(jnp.mean(jnp.stack(running))):.3e}", best_val=f"{best[0]:.3e}"
                    )
        running = np.asarray(jax.device_get(running), np.float64)
        val = evaluate(eval_loss, params, data, w_val, config.eval_batch)
        if not np.isfinite(val):
            raise FloatingPointError(
                f"validation loss is {val} at epoch {epoch}: training diverged (lower train.learning_rate?); "
                f"the best checkpoint so far is kept"
            )
        history.append({"epoch": epoch, "train": float(np.mean(running)), "val": val, "seconds": time.time() - t0})
        if val < best[0]:
            best = (val, epoch, params)
            save_best()
        if resume is not None and jax.process_index() == 0:
            _save_resume(resume, resume_key, epoch, params, opt_state, best, history, rng)
        faults.checkpoint("train.epoch")
        if on_epoch is not None:
            on_epoch(epoch, dict(history[-1]))
    if bar is not None:
        bar.close()
    if checkpoint is not None and best[1] >= 0 and not Path(checkpoint).exists():
        save_best()  # a complete run started again after its checkpoint was removed
    if resume is not None and jax.process_index() == 0 and history:
        # kept, marked complete: the same run again returns this result instead of training again
        _save_resume(resume, resume_key, history[-1]["epoch"], params, opt_state, best, history, rng, complete=True)
    return TrainResult(best[2], best[1], float(best[0]), history)


def loss_curve_png(history: list, path) -> None:
    """Train and validation loss per epoch, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.semilogy(ep, [h["train"] for h in history], label="train")
    ax.semilogy(ep, [h["val"] for h in history], label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("hybrid loss")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


__all__ = [
    "TrainConfig",
    "TrainResult",
    "device_data",
    "evaluate",
    "fingerprint",
    "loss_curve_png",
    "make_steps",
    "read_resume",
    "resume_path",
    "train",
]
