"""Splitting a dataset by episode, and the training windows inside episodes.

Episodes, not frames, are split into train / validation / test, so that no test frame
shares an episode with a training frame (the paper's 70/15/15).
"""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np


def check_split(fractions, name: str = "fractions") -> None:
    """Refuse ``fractions`` other than three positive numbers summing to 1 (``name`` says whose)."""
    f = np.asarray(fractions, dtype=np.float64)
    if f.shape != (3,) or not np.all(f > 0) or abs(f.sum() - 1.0) > 1e-6:
        raise ValueError(
            f"{name} must be three positive train, validation and test fractions summing to 1 "
            f"(e.g. 0.7,0.15,0.15), got {tuple(fractions)}"
        )


def split_episodes(
    n_episodes: int,
    fractions: Sequence[float] = (0.7, 0.15, 0.15),
    seed: int = 0,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split episode indices ``0 .. n_episodes-1`` into sorted, disjoint (train, val, test).

    Sizes follow ``fractions`` (largest remainder rounding), each at least one episode;
    the split depends only on ``(n_episodes, fractions, seed)``.

    Raises:
      ValueError: ``n_episodes < 3``, or ``fractions`` not three positive numbers summing to 1.
    """
    n = int(n_episodes)
    check_split(fractions)
    f = np.asarray(fractions, dtype=np.float64)
    if n < 3:
        raise ValueError(f"need at least 3 episodes for a train/val/test split, got {n}")
    raw = f * n
    counts = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    for i in range(3):  # every split non-empty: take from the largest
        while counts[i] < 1:
            counts[np.argmax(counts)] -= 1
            counts[i] += 1
    perm = np.random.default_rng(seed).permutation(n)
    a, b = counts[0], counts[0] + counts[1]
    return np.sort(perm[:a]), np.sort(perm[a:b]), np.sort(perm[b:])


def windows(episodes: np.ndarray, n_frames: int, rollout_steps: int) -> np.ndarray:
    """(W, 2) ``(episode, t)`` pairs: every start frame with ``K`` frames after it."""
    ts = np.arange(n_frames - rollout_steps)
    return np.stack(np.meshgrid(episodes, ts, indexing="ij"), -1).reshape(-1, 2)


__all__ = ["check_split", "split_episodes", "windows"]
