"""Fitting any :class:`~soijax.models.base.PlanningModel` to a dataset's training split.

The same windows, split and loss as the GNN's training (:mod:`soijax.models.training`):
episodes split 70/15/15 by :func:`soijax.data.split_episodes` with the same seed, so the
held-out episodes are the same ones; a window is ``h`` observed frames, the ``K``
actions that follow and the ``K`` frames they lead to; its loss is the mean over the
``K`` predicted frames of the hybrid cost between the model's points and the target
points of the observed frame. Adam on the parameters, the best validation epoch kept.
A physical model's parameters are few (stiffnesses, damping, a gravity scale), so it is
fitted in a minute where the GNN trains for hours; a learned baseline (the keypoint
graph) is trained the same way, for longer.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from soijax import costs
from soijax.costs import CostConfig
from soijax.data.splits import check_split, split_episodes, windows
from soijax.models.gnn import DynState


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Fitting settings.

    Attributes:
      epochs: passes over the training windows (at most ``windows_per_epoch`` of them).
      batch_size: windows per Adam step.
      learning_rate: Adam's step (parameters are in the model's own, usually log, units).
      rollout_steps: ``K``, steps the loss rolls the model out for.
      split: train / validation / test fractions of the episodes (the GNN's).
      seed: split, shuffling and initialisation seed (the GNN's split for the same seed).
      cost: the hybrid loss; the planner's by default.
      eval_batch: windows per validation call.
      windows_per_epoch: training windows drawn per epoch (0: all of them).
      eval_windows: validation and test windows scored (0: all of them), a fixed subset.
    """

    epochs: int = 20
    batch_size: int = 32
    learning_rate: float = 3e-2
    rollout_steps: int = 1
    split: tuple = (0.7, 0.15, 0.15)
    seed: int = 0
    cost: CostConfig = CostConfig()
    eval_batch: int = 64
    windows_per_epoch: int = 0
    eval_windows: int = 0

    def __post_init__(self):
        for name in ("epochs", "batch_size", "rollout_steps", "eval_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"FitConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("windows_per_epoch", "eval_windows"):
            if getattr(self, name) < 0:
                raise ValueError(f"FitConfig.{name} must be >= 0 (0: all), got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise ValueError(f"FitConfig.learning_rate must be positive, got {self.learning_rate}")
        check_split(self.split, "FitConfig.split")


class FitResult(NamedTuple):
    """What :func:`fit` returns.

    Attributes:
      params: the parameters of the best validation epoch.
      initial_params: the parameters fitting started from.
      best_epoch: that epoch (0: the initial parameters were never beaten).
      best_val: its validation loss, m.
      initial: ``{"val", "test"}`` losses of the initial parameters, m.
      test: the test loss of ``params``, m.
      history: one dict per epoch: epoch, train, val, seconds.
      seconds: the fit's wall time.
    """

    params: Any
    initial_params: Any
    best_epoch: int
    best_val: float
    initial: dict
    test: float
    history: list
    seconds: float


def window_loss(model, cost: CostConfig, rollout_steps: int, params, data: dict, e, t) -> jax.Array:
    """``(1/K) Σ_k hybrid(points(x̂_{t+k}), target_points(x_{t+k}))`` from window ``(e, t)``."""
    h, k = model.history, rollout_steps
    hist = jax.lax.dynamic_slice_in_dim(data["padded"][e], t, h, axis=0)
    state = model.state(DynState(hist, data["grippers"][e, t]))
    acts = jax.lax.dynamic_slice_in_dim(data["actions"][e], t, k, axis=0)
    target = jax.lax.dynamic_slice_in_dim(data["particles"][e], t + 1, k, axis=0)

    def body(s, a):
        s = model.step(params, s, a)
        return s, model.points(s)

    _, pred = jax.lax.scan(body, state, acts)
    return jnp.mean(jax.vmap(lambda p, q: costs.hybrid(p, model.target_points(q), cost))(pred, target))


def _data(particles, grippers, actions, history: int) -> dict:
    particles = np.asarray(particles, np.float32)
    pad = np.repeat(particles[:, :1], history - 1, axis=1)
    return {
        "particles": jnp.asarray(particles),
        "padded": jnp.asarray(np.concatenate([pad, particles], axis=1)),
        "grippers": jnp.asarray(grippers, jnp.float32),
        "actions": jnp.asarray(actions, jnp.float32),
    }


def _subset(idx: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return idx if n == 0 or n >= len(idx) else idx[np.sort(rng.choice(len(idx), n, replace=False))]


def fit(
    model,
    particles: np.ndarray,
    grippers: np.ndarray,
    actions: np.ndarray,
    config: FitConfig = FitConfig(),
    params=None,
    progress: bool = True,
) -> FitResult:
    """Fit ``model`` on episodes ``particles`` (E, A+1, N, 3), ``grippers`` (E, A+1, 2, 4),
    ``actions`` (E, A, 8) (:meth:`soijax.data.Dataset.action_frames`).

    ``params``: where to start (default ``model.init_params(PRNGKey(seed))``).
    """
    t_start = time.time()
    e_count, frames = particles.shape[0], particles.shape[1]
    if frames <= config.rollout_steps:
        raise ValueError(f"episodes of {frames} frames are too short for rollout_steps={config.rollout_steps}")
    train_e, val_e, test_e = split_episodes(e_count, config.split, config.seed)
    rng = np.random.default_rng(config.seed)
    w_train = windows(train_e, frames, config.rollout_steps)
    w_val = _subset(windows(val_e, frames, config.rollout_steps), config.eval_windows, rng)
    w_test = _subset(windows(test_e, frames, config.rollout_steps), config.eval_windows, rng)
    data = _data(particles, grippers, actions, model.history)
    if params is None:
        params = model.init_params(jax.random.PRNGKey(config.seed))
    initial_params = params
    opt = optax.adam(config.learning_rate)

    def batch_loss(params, idx, weight):
        losses = jax.vmap(lambda e, t: window_loss(model, config.cost, config.rollout_steps, params, data, e, t))(
            idx[:, 0], idx[:, 1]
        )
        return jnp.sum(losses * weight) / jnp.maximum(jnp.sum(weight), 1.0)

    @jax.jit
    def train_step(params, opt_state, idx):
        loss, g = jax.value_and_grad(batch_loss)(params, idx, jnp.ones(idx.shape[0]))
        g = jax.tree.map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), g)  # a NaN window never poisons the fit
        updates, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    eval_loss = jax.jit(batch_loss)

    def score(params, idx):
        b = config.eval_batch
        total, count = 0.0, 0
        for s in range(0, len(idx), b):
            chunk = idx[s : s + b]
            w = np.zeros(b, np.float32)
            w[: len(chunk)] = 1
            padded = np.concatenate([chunk, np.repeat(chunk[:1], b - len(chunk), axis=0)])
            total += float(eval_loss(params, jnp.asarray(padded), jnp.asarray(w))) * len(chunk)
            count += len(chunk)
        return total / max(count, 1)

    initial = {"val": score(params, w_val), "test": score(params, w_test)}
    best = (initial["val"], 0, params)
    opt_state = opt.init(params)
    history = []
    per_epoch = len(w_train) if config.windows_per_epoch == 0 else min(config.windows_per_epoch, len(w_train))
    steps = max(1, per_epoch // config.batch_size)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.epochs, desc=f"fit {model.kind}", unit="epoch")
    for epoch in range(1, config.epochs + 1):
        t0 = time.time()
        order = rng.permutation(len(w_train))[: steps * config.batch_size]
        losses = []
        for s in range(steps):
            idx = jnp.asarray(w_train[order[s * config.batch_size : (s + 1) * config.batch_size]])
            params, opt_state, loss = train_step(params, opt_state, idx)
            losses.append(loss)
        train_loss = float(np.mean(jax.device_get(losses)))
        val = score(params, w_val)
        if np.isfinite(val) and val < best[0]:
            best = (val, epoch, params)
        history.append({"epoch": epoch, "train": train_loss, "val": val, "seconds": time.time() - t0})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(train=f"{100 * train_loss:.3f}cm", val=f"{100 * val:.3f}cm")
    if bar is not None:
        bar.close()
    test = score(best[2], w_test)
    return FitResult(best[2], initial_params, best[1], best[0], initial, test, history, time.time() - t_start)


def fit_and_save(
    make_model, path_to_dataset, out_path, fit_config: FitConfig, progress: bool = True, extra_of=None
) -> FitResult:
    """Fit the model ``make_model(dataset, n_particles)`` on a dataset and write its model file.

    What every baseline's ``fit_dataset`` does: the output directory is checked writable
    before the fit (not after it); the model file ``out_path``
    (:func:`~soijax.models.base.save_model`) records the dataset's scene, the fit's
    cost, and in ``extra`` the fit configuration, the initial, best validation and test
    losses (m), the best epoch, the wall time, the dataset's path and fingerprint, and what
    ``extra_of(model, result, (particles, grippers, actions))`` adds (e.g. fitted
    coefficients); the full history goes beside it (``.history.json``).
    """
    import json
    from pathlib import Path

    from soijax.data import load_dataset
    from soijax.fileio import atomic_write_bytes, check_writable
    from soijax.models.base import save_model
    from soijax.models.training import fingerprint

    check_writable(Path(out_path).parent, 0, "model file")
    ds = load_dataset(str(path_to_dataset))
    particles, grippers, actions = ds.action_frames()
    model = make_model(ds, int(particles.shape[2]))
    t0 = time.time()
    result = fit(model, particles, grippers, actions, fit_config, progress=progress)
    seconds = time.time() - t0
    extra = {
        "fit_config": dataclasses.asdict(fit_config),
        "initial_val": result.initial["val"],
        "initial_test": result.initial["test"],
        "best_val": result.best_val,
        "test": result.test,
        "best_epoch": result.best_epoch,
        "seconds": seconds,
        "dataset": str(path_to_dataset),
        "dataset_fingerprint": fingerprint({"particles": particles, "grippers": grippers, "actions": actions}),
        **(extra_of(model, result, (particles, grippers, actions)) if extra_of else {}),
    }
    out = Path(out_path)
    save_model(out, model, result.params, scene=ds.scene, cost=fit_config.cost, extra=extra)
    atomic_write_bytes(out.with_suffix(".history.json"), json.dumps(result.history, indent=1).encode())
    return result


__all__ = ["FitConfig", "FitResult", "fit", "fit_and_save", "window_loss"]
