"""Training any :class:`~soijax.models.base.PlanningModel` on a dataset: optax Adam on the window loss.

One trainer for the GNN and every fitted baseline. Samples are windows of an episode
(:mod:`.loss`); episodes, not windows, are split 70/15/15 (:func:`soijax.data.split_episodes`),
so no test frame shares an episode with a training frame and every kind holds out the same
episodes for the same seed. The weights of the best validation loss are kept.

With a model file path, the best weights are written there whenever they improve
(:func:`~soijax.models.files.save_model`) and the run is resumable (:mod:`.resume`): started
again after a kill with the same configuration and dataset it goes on from the last finished
epoch to the weights of an uninterrupted run; a complete run started again returns its result
without training; more ``epochs`` go on from it. Before the first epoch the directory is
checked writable with room for the file and the state (:func:`soijax.fileio.check_writable`).
With ``TrainConfig.devices`` above one the steps are data-parallel (:mod:`.parallel`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from soijax import costs, faults
from soijax.data import splits  # module, not names: training re-exports neither split_episodes nor windows
from soijax.fileio import check_writable
from soijax.models import resume as resume_lib
from soijax.models.files import save_model
from soijax.models.loss import batch_loss_sum
from soijax.models.parallel import make_sharded_steps
from soijax.models.resume import read_resume, resume_path
from soijax.scene import SceneSpec

NONFINITE = ("raise", "skip")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings; the defaults are the GNN's (the paper's Adam, lr 5e-4, batch 32, 120 epochs).

    :func:`TrainConfig.for_kind` gives a kind's own defaults; :data:`FITTING` is what the
    fitted baselines start from.

    Attributes:
      epochs: passes over the training windows (at most ``windows_per_epoch`` of them).
      batch_size: windows per optimiser step (the global batch, split over ``devices``).
      learning_rate: Adam's step (a baseline's parameters are in its own, usually log, units).
      cost: the loss, ``α·CD + β·EMD``; by default the planner's (one cost to learn and plan with).
      rollout_steps: ``K``, steps the loss rolls the model out for.
      split: train / validation / test fractions of the episodes.
      seed: initialisation, shuffling and split seed.
      eval_batch: windows per validation call.
      devices: devices to train data-parallel on: ``0`` all, ``n`` the first ``n``.
      windows_per_epoch: training windows drawn per epoch (0: all of them).
      eval_windows: validation and test windows scored (0: all), a fixed subset.
      keep_initial: score the initial parameters first (as epoch 0, the trained epochs
        numbered from 1) and keep them unless an epoch beats them: a baseline's initial
        guess is a physical model already. Off (the GNN's random start): epochs from 0.
      nonfinite: ``"raise"``: a non-finite validation loss stops the run (diverged, the
        GNN's); ``"skip"``: non-finite gradients are zeroed and a non-finite validation
        loss is never the best (a stiff baseline can blow up on a few windows).
      fill_batch: with fewer training windows than a batch, draw a full batch with
        replacement (the GNN's); off, one short batch of all of them (the baselines').
    """

    epochs: int = 120
    batch_size: int = 32
    learning_rate: float = 5e-4
    # the planner's cost (fused solver, 30 iterations, ε 2e-3 m, Euclidean Chamfer: metres), so
    # that a model is planned with the loss it learned; a model file records the cost it was trained with
    cost: costs.CostConfig = costs.CostConfig()
    rollout_steps: int = 1
    split: tuple = (0.7, 0.15, 0.15)
    seed: int = 0
    eval_batch: int = 64
    devices: int = 0
    windows_per_epoch: int = 0
    eval_windows: int = 0
    keep_initial: bool = False
    nonfinite: str = "raise"
    fill_batch: bool = True

    def __post_init__(self):
        for name in ("epochs", "batch_size", "rollout_steps", "eval_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("windows_per_epoch", "eval_windows"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0 (0: all), got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise ValueError(f"TrainConfig.learning_rate must be positive, got {self.learning_rate}")
        if self.devices < 0:
            raise ValueError(f"TrainConfig.devices must be >= 0 (0: all), got {self.devices}")
        if self.nonfinite not in NONFINITE:
            raise ValueError(f"TrainConfig.nonfinite must be one of {NONFINITE}, got {self.nonfinite!r}")
        splits.check_split(self.split, "TrainConfig.split")

    @classmethod
    def for_kind(cls, kind: str, **changes) -> "TrainConfig":
        """Kind ``kind``'s defaults (the GNN's: the class's; a baseline's: its module's ``FIT``), changed."""
        if kind == "gnn":
            return cls(**changes)
        from soijax.models.registry import kind_class

        return dataclasses.replace(sys.modules[kind_class(kind).__module__].FIT, **changes)


# what a fitted baseline starts from: few parameters, a physical initial guess, 20 epochs; one
# device, as baselines were always fitted (``devices=0`` spreads a fit over all of them)
FITTING = TrainConfig(epochs=20, learning_rate=3e-2, devices=1, keep_initial=True, nonfinite="skip", fill_batch=False)


class TrainResult(NamedTuple):
    """What :func:`train` returns (losses in the cost's units, m).

    Attributes:
      params: the parameters of the best validation epoch.
      best_epoch: that epoch (-1: none; 0 with ``keep_initial``: the initial parameters).
      best_val: its validation loss.
      history: one dict per epoch: epoch, train, val, seconds.
      test: the test loss of ``params``.
      initial: ``{"val", "test"}`` of the initial parameters (None without ``keep_initial``).
      initial_params: the parameters training started from.
      seconds: the run's wall time.
    """

    params: Any
    best_epoch: int
    best_val: float
    history: list
    test: float = float("nan")
    initial: Optional[dict] = None
    initial_params: Any = None
    seconds: float = 0.0


_POSTFIX_EVERY = 50  # steps between progress-bar loss readings (each one waits for the device)


def fingerprint(arrays: dict) -> str:
    """SHA-256 over the dataset's arrays: ties a model file to the data it saw."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def make_steps(model, tcfg: TrainConfig, optimizer):
    """Jitted ``train_step(params, opt_state, data, idx)`` and ``eval_loss(params, data, idx, weight)``."""

    def batch_loss(params, data, idx, weight):
        total = batch_loss_sum(model, tcfg.cost, tcfg.rollout_steps, params, data, idx, weight)
        return total / jnp.maximum(jnp.sum(weight), 1.0)

    @jax.jit
    def train_step(params, opt_state, data, idx):
        loss, grads = jax.value_and_grad(batch_loss)(params, data, idx, jnp.ones(idx.shape[0]))
        if tcfg.nonfinite == "skip":  # a NaN window never poisons the fit
            grads = jax.tree.map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), grads)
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


def _subset(idx: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return idx if n == 0 or n >= len(idx) else idx[np.sort(rng.choice(len(idx), n, replace=False))]


def _check_episodes(particles, grippers, actions, rollout_steps: int) -> None:
    n_ep, n_frames = particles.shape[:2]
    if actions.shape[:2] != (n_ep, n_frames - 1) or grippers.shape[:2] != (n_ep, n_frames):
        raise ValueError(
            f"inconsistent episode arrays: particles {particles.shape}, grippers {grippers.shape}, "
            f"actions {actions.shape}"
        )
    if n_frames <= rollout_steps:
        raise ValueError(f"episodes of {n_frames} frames are too short for rollout_steps={rollout_steps}")
    if not (np.all(np.isfinite(particles)) and np.all(np.isfinite(actions))):
        raise ValueError("the dataset holds NaN or infinite values")


def train(
    model,
    particles: np.ndarray,
    grippers: np.ndarray,
    actions: np.ndarray,
    config: TrainConfig = TrainConfig(),
    *,
    params=None,
    checkpoint: Optional[str | Path] = None,
    scene: Optional[SceneSpec] = None,
    extra: Optional[dict] = None,
    progress: bool = True,
    on_epoch: Optional[Callable[[int, dict], None]] = None,
) -> TrainResult:
    """Train ``model`` on episodes ``particles`` (E, F, N, 3), ``grippers`` (E, F, 2, 4), ``actions`` (E, F-1, 8).

    ``params``: where to start (default ``model.init_params(PRNGKey(seed))``).
    ``checkpoint``: the model file the best weights go to, with ``scene`` (the episodes'
    scene; without one the demo cannot run the model), the cost, the configuration, the
    dataset's fingerprint and ``extra``; the run resumes from ``resume_path(checkpoint)``.
    ``on_epoch(epoch, entry)`` is called after every epoch once its state is on disk (a
    test kills a run there with :mod:`soijax.faults`' ``train.epoch``).
    """
    t_start = time.time()
    particles = np.asarray(particles)
    _check_episodes(particles, grippers, actions, config.rollout_steps)
    n_ep, n_frames = particles.shape[:2]
    tr, va, te = splits.split_episodes(n_ep, config.split, config.seed)
    rng = np.random.default_rng(config.seed)
    w_train = splits.windows(tr, n_frames, config.rollout_steps)
    w_val = _subset(splits.windows(va, n_frames, config.rollout_steps), config.eval_windows, rng)
    w_test = _subset(splits.windows(te, n_frames, config.rollout_steps), config.eval_windows, rng)
    data = device_data(particles, grippers, actions, model.history)
    fp = fingerprint({"particles": particles, "grippers": np.asarray(grippers), "actions": np.asarray(actions)})

    key = jax.random.PRNGKey(config.seed)
    if checkpoint is not None and jax.process_index() == 0:
        # model file + resume state: weights, best weights, Adam's two moments, and the history;
        # the parameters' size from their shapes (eval_shape: nothing computed yet)
        nbytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(jax.eval_shape(model.init_params, key)))
        check_writable(Path(checkpoint).parent, 5 * nbytes + (1 << 20) + 512 * config.epochs, "checkpoint")
    if params is None:
        params = model.init_params(key)
    initial_params = params
    optimizer = optax.adam(config.learning_rate)
    opt_state = optimizer.init(params)
    train_step, eval_loss = make_steps(model, config, optimizer)
    first = 1 if config.keep_initial else 0  # the first trained epoch's number
    initial = None
    if config.keep_initial:
        initial = {"val": evaluate(eval_loss, params, data, w_val, config.eval_batch)}
        initial["test"] = evaluate(eval_loss, params, data, w_test, config.eval_batch)
        best = (initial["val"], 0, params)
    else:
        best = (np.inf, -1, params)
    history, start = [], first
    resume = resume_path(checkpoint) if checkpoint is not None else None
    resume_key = resume_lib.run_key(config, model, fp)
    if resume is not None:
        restored = resume_lib.load_resume(resume, resume_key, params, opt_state, rng)
        if restored is not None:
            start, params, opt_state, best, history = restored
    from soijax import distributed as dist

    if dist.device_count(config.devices) > 1:  # data parallel: batch split, the rest replicated
        mesh = dist.make_mesh(config.devices)
        train_step, eval_loss = make_sharded_steps(model, config, optimizer, mesh)
        data, params, opt_state = dist.replicate((data, params, opt_state), mesh)
    per_epoch = len(w_train) if config.windows_per_epoch == 0 else min(config.windows_per_epoch, len(w_train))
    steps_per_epoch = max(1, per_epoch // config.batch_size)
    drawn = steps_per_epoch * config.batch_size

    def save_best():
        if checkpoint is not None and jax.process_index() == 0:  # one writer in a multi-host run
            kept = [h for h in history if h["epoch"] <= best[1]]
            info = {"train_config": dataclasses.asdict(config), "dataset_fingerprint": fp, "epoch": best[1]}
            info.update(val_loss=best[0], history=kept, **(extra or {}))
            save_model(checkpoint, model, best[2], scene=scene, cost=config.cost, extra=info)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        done = (start - first) * steps_per_epoch
        bar = tqdm(total=config.epochs * steps_per_epoch, initial=done, desc=f"train {model.kind}", unit="step")
    for epoch in range(start, config.epochs + first):
        t0 = time.time()
        order = rng.permutation(len(w_train))
        if len(order) < drawn and config.fill_batch:  # fewer windows than a batch
            order = rng.choice(len(w_train), drawn)
        order = order[:drawn]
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
        if not np.isfinite(val) and config.nonfinite == "raise":
            raise FloatingPointError(
                f"validation loss is {val} at epoch {epoch}: training diverged (lower train.learning_rate?); "
                f"the best checkpoint so far is kept"
            )
        history.append({"epoch": epoch, "train": float(np.mean(running)), "val": val, "seconds": time.time() - t0})
        if np.isfinite(val) and val < best[0]:
            best = (val, epoch, params)
            save_best()
        if resume is not None and jax.process_index() == 0:
            resume_lib.save_resume(resume, resume_key, epoch, params, opt_state, best, history, rng)
        faults.checkpoint("train.epoch")
        if on_epoch is not None:
            on_epoch(epoch, dict(history[-1]))
    if bar is not None:
        bar.close()
    if checkpoint is not None and best[1] >= 0 and not Path(checkpoint).exists():
        save_best()  # a complete run started again after its file was removed, or the initial guess kept
    if resume is not None and jax.process_index() == 0 and history:
        # kept, marked complete: the same run again returns this result instead of training again
        last = history[-1]["epoch"]
        resume_lib.save_resume(resume, resume_key, last, params, opt_state, best, history, rng, complete=True)
    test = evaluate(eval_loss, best[2], data, w_test, config.eval_batch)
    return TrainResult(best[2], best[1], float(best[0]), history, test, initial, initial_params, time.time() - t_start)


def train_dataset(
    make_model, path_to_dataset, out_path, config: TrainConfig, progress: bool = True, extra_of=None
) -> TrainResult:
    """Train ``make_model(dataset, n_particles)`` on a dataset and write its model file ``out_path``: what
    every baseline's ``fit_dataset`` does.

    The directory is checked writable before the dataset is read. The file records the
    dataset's scene, the cost, and in ``extra`` the configuration, the initial, best
    validation and test losses (m), the best epoch, the wall time, the dataset's path and
    fingerprint, and what ``extra_of(model, result, (particles, grippers, actions))`` adds;
    the full history goes beside it (``.history.json``).
    """
    import json

    from soijax.data import load_dataset
    from soijax.fileio import atomic_write_bytes

    check_writable(Path(out_path).parent, 0, "model file")
    ds = load_dataset(str(path_to_dataset))
    particles, grippers, actions = ds.action_frames()
    model = make_model(ds, int(particles.shape[2]))
    out = Path(out_path)
    result = train(model, particles, grippers, actions, config, checkpoint=out, scene=ds.scene, progress=progress)
    initial = result.initial or {}
    extra = {
        "fit_config": dataclasses.asdict(config),  # the key the baselines' files have always had
        "initial_val": initial.get("val"),
        "initial_test": initial.get("test"),
        "best_val": result.best_val,
        "test": result.test,
        "best_epoch": result.best_epoch,
        "seconds": result.seconds,
        "dataset": str(path_to_dataset),
        "dataset_fingerprint": fingerprint({"particles": particles, "grippers": grippers, "actions": actions}),
        **(extra_of(model, result, (particles, grippers, actions)) if extra_of else {}),
    }
    save_model(out, model, result.params, scene=ds.scene, cost=config.cost, extra=extra)
    atomic_write_bytes(out.with_suffix(".history.json"), json.dumps(result.history, indent=1).encode())
    return result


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
    "FITTING",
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
    "train_dataset",
]
