"""Evaluating a dynamics model on a dataset's test split: CD, exact EMD and GD over the horizon.

A *test window* is ``(episode, t)``: a test episode (:func:`soijax.data.split_episodes`,
the split training used) and a start frame with ``horizon`` frames after it. From each
window the model rolls out open loop under the recorded actions, and every predicted
frame is compared with the recorded one (host side, numpy / scipy), in cm:

* CD: the mean nearest-neighbour distance, ½(mean_x min_y |x−y| + mean_y min_x |x−y|)
  (:func:`soijax.costs.chamfer_mean` with ``squared=False``, as
  ``experiments/sampling_table.py``);
* EMD: the exact assignment's mean distance (:func:`soijax.costs.exact_emd`);
* GD: :func:`soijax.costs.geodesic_distance`.

The tables give mean ± std over the windows, one step ahead and averaged over the
horizon; the figure gives the mean against the prediction horizon. The no-motion
reference (every predicted frame is the start frame) is what a model must beat.

Shapes: ``E`` episodes, ``F`` frames an episode (action boundaries, as
:meth:`soijax.data.Dataset.action_frames`), ``N`` particles, ``W`` windows, ``T`` the horizon.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from soijax import costs
from soijax.data.splits import split_episodes
from soijax.models import gnn as model_lib

METRICS = ("CD", "EMD", "GD")

# (DynState, actions (T, 8)) -> predicted particles (T, N, 3)
Rollout = Callable[[model_lib.DynState, jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class WindowOptions:
    """Which test windows are evaluated, and how far (the ``--test.*`` options of the scripts
    that evaluate, the same in each so that their numbers compare).

    Attributes:
      horizon: ``T``, steps rolled out from each window.
      windows: how many windows are drawn (all of them if fewer exist).
      seed: the draw's seed (and the split's, when the checkpoint does not say).
    """

    horizon: int = 10
    windows: int = 60
    seed: int = 0

    def __post_init__(self):
        for name in ("horizon", "windows"):
            if getattr(self, name) < 1:
                raise ValueError(f"WindowOptions.{name} must be >= 1, got {getattr(self, name)}")


class Summary(NamedTuple):
    """Mean and std over windows of each metric, one step ahead and averaged over the horizon.

    Attributes:
      one_step_mean, one_step_std: (3,) CD, EMD, GD of the first predicted frame.
      horizon_mean, horizon_std: (3,) of each window's mean over the ``T`` frames.
    """

    one_step_mean: np.ndarray
    one_step_std: np.ndarray
    horizon_mean: np.ndarray
    horizon_std: np.ndarray


def metrics_cm(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """CD, exact EMD and GD between two particle sets ``x``, ``y`` (N, 3) in metres, in cm."""
    cd = float(costs.chamfer_mean(x, y, squared=False))
    return 100.0 * cd, 100.0 * costs.exact_emd(x, y), 100.0 * costs.geodesic_distance(x, y)


def sample_test_windows(
    n_episodes: int,
    n_frames: int,
    horizon: int,
    split: Sequence[float],
    seed: int,
    count: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """(W, 2) ``(episode, start frame)`` of test episodes with ``horizon`` frames after the start.

    The test episodes are those of ``split_episodes(n_episodes, split, seed)``; ``W`` is
    ``min(count, every such window)``, drawn without replacement by ``rng``.

    Raises:
      ValueError: no test window is ``horizon`` steps long.
    """
    _, _, test = split_episodes(n_episodes, split, seed)
    starts = np.arange(0, n_frames - horizon)
    pairs = np.array([(e, t) for e in test for t in starts])
    if len(pairs) == 0:
        raise ValueError(f"no test window of {horizon} steps: more episodes or a shorter --horizon")
    return pairs[rng.choice(len(pairs), min(count, len(pairs)), replace=False)]


def model_rollout(config: model_lib.ModelConfig, params) -> Rollout:
    """The trained model's open-loop rollout, as :func:`predict_windows` takes it."""
    return lambda state, actions: model_lib.rollout(config, params, state, actions)[1]


def predict_windows(
    rollout: Rollout, history: int, particles, grippers, actions, pairs: np.ndarray, horizon: int
) -> np.ndarray:
    """(W, T, N, 3) open-loop predictions from each window, all windows in one jitted vmap.

    A window starting at ``t`` sees frames ``t-h+1 .. t`` (``h = history``; before the
    episode's first frame, the first frame again, the scene being at rest), the grippers
    at ``t`` and actions ``t .. t+T-1``.

    Args:
      rollout: ``(DynState, (T, 8) actions) -> (T, N, 3)``, e.g. :func:`model_rollout`.
      history: ``h``, the frames a state holds.
      particles: (E, F, N, 3); grippers: (E, F, 2, 4); actions: (E, F-1, 8).
      pairs: (W, 2) windows of :func:`sample_test_windows`.
      horizon: ``T``.
    """

    def window(particles, grippers, actions, e, t):
        frames = jnp.clip(t - history + 1 + jnp.arange(history), 0)
        state = model_lib.DynState(particles[e, frames], grippers[e, t])
        return rollout(state, jax.lax.dynamic_slice_in_dim(actions[e], t, horizon))

    run = jax.jit(jax.vmap(window, in_axes=(None, None, None, 0, 0)))
    return np.asarray(
        run(
            jnp.asarray(particles),
            jnp.asarray(grippers),
            jnp.asarray(actions),
            jnp.asarray(pairs[:, 0]),
            jnp.asarray(pairs[:, 1]),
        )
    )


def no_motion(particles: np.ndarray, pairs: np.ndarray, horizon: int) -> np.ndarray:
    """(W, T, N, 3) the reference prediction: every frame is the window's start frame."""
    return np.repeat(particles[pairs[:, 0], pairs[:, 1]][:, None], horizon, axis=1)


def score_windows(pred: np.ndarray, particles: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(W, T, 3) CD / EMD / GD in cm of predictions ``pred`` (W, T, N, 3) against the recorded
    frames ``t+1 .. t+T`` of each window ``(e, t)`` of ``pairs`` (W, 2); ``particles`` (E, F, N, 3)."""
    horizon = pred.shape[1]
    out = np.zeros((len(pairs), horizon, 3))
    for i, (e, t) in enumerate(pairs):
        for k in range(horizon):
            out[i, k] = metrics_cm(pred[i, k], particles[e, t + 1 + k])
    return out


def evaluate_model(
    config: model_lib.ModelConfig,
    params,
    particles: np.ndarray,
    grippers: np.ndarray,
    actions: np.ndarray,
    pairs: np.ndarray,
    horizon: int,
) -> np.ndarray:
    """(W, T, 3) CD / EMD / GD in cm of the model's open-loop rollout from each window.

    ``params`` None scores the no-motion reference instead. Shapes as :func:`predict_windows`.
    """
    if params is None:
        pred = no_motion(particles, pairs, horizon)
    else:
        pred = predict_windows(
            model_rollout(config, params), config.history, particles, grippers, actions, pairs, horizon
        )
    return score_windows(pred, particles, pairs)


def summarize_metrics(metrics) -> Summary:
    """The :class:`Summary` of ``metrics`` (W, T, 3) from :func:`evaluate_model` (std: numpy's, ddof 0)."""
    m = np.asarray(metrics)
    one, over = m[:, 0], m.mean(axis=1)
    return Summary(
        _by_column(np.mean, one), _by_column(np.std, one), _by_column(np.mean, over), _by_column(np.std, over)
    )


def _by_column(f, a: np.ndarray) -> np.ndarray:
    """(C,) ``f`` of each column of ``a`` (W, C): numpy sums a strided column pairwise but an
    axis-0 reduction row by row, and the tables have always been the former (same digits)."""
    return np.array([f(a[:, j]) for j in range(a.shape[1])])


def metrics_table(study: str, results: Mapping[str, Mapping], n_windows: int) -> str:
    """A markdown table, one row per variant, mean ± std in cm, and the window count under it.

    Args:
      study: names the first column (``"<study> variant"``).
      results: label -> ``{"metrics": (W, T, 3) nested lists or array, "best_epoch": ...}``.
      n_windows: ``W``, said under the table.
    """
    rows = [
        f"| {study} variant | CD (cm) one step | EMD (cm) one step | GD (cm) one step | "
        f"CD (cm) horizon mean | EMD (cm) horizon mean | GD (cm) horizon mean | best epoch |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, r in results.items():
        s = summarize_metrics(r["metrics"])
        cells = [f"{s.one_step_mean[j]:.3f} ± {s.one_step_std[j]:.3f}" for j in range(3)]
        cells += [f"{s.horizon_mean[j]:.3f} ± {s.horizon_std[j]:.3f}" for j in range(3)]
        rows.append(f"| {label} | " + " | ".join(cells) + f" | {r['best_epoch']} |")
    return "\n".join(rows) + f"\n\nmean ± std over {n_windows} test windows.\n"


def horizon_curves(metrics) -> np.ndarray:
    """(T, 3) mean over windows of each metric at each step of the horizon; ``metrics`` (W, T, 3)."""
    m = np.asarray(metrics)
    return np.stack([m[:, :, j].mean(axis=0) for j in range(m.shape[2])], axis=-1)


def horizon_png(results: Mapping[str, Mapping], path: "str | Path", dpi: int = 130) -> None:
    """One panel per metric, each variant's :func:`horizon_curves` against the step; ``results`` as
    :func:`metrics_table`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
    for label, r in results.items():
        curves = horizon_curves(r["metrics"])
        steps = np.arange(1, curves.shape[0] + 1)
        for j, ax in enumerate(axes):
            ax.plot(steps, curves[:, j], marker="o", ms=3, label=label)
    for ax, name in zip(axes, METRICS):
        ax.set_xlabel("prediction horizon (steps)")
        ax.set_ylabel(f"{name} (cm)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


__all__ = [
    "METRICS",
    "Rollout",
    "Summary",
    "WindowOptions",
    "evaluate_model",
    "horizon_curves",
    "horizon_png",
    "metrics_cm",
    "metrics_table",
    "model_rollout",
    "no_motion",
    "predict_windows",
    "sample_test_windows",
    "score_windows",
    "summarize_metrics",
]
