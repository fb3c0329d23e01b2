"""Figures: loops seen from above and from the side."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def loops_png(
    path,
    loops: Sequence[np.ndarray],
    labels: Sequence[str],
    grippers: Sequence[np.ndarray] | None = None,
    title: str = "",
    distances: np.ndarray | None = None,
) -> Path:
    """Top (x–y) and side (x–z) views of particle sets ``loops`` [(n, 3), …].

    If ``distances`` (steps,) is given, a third panel plots it (cm) against the step.
    """
    plt = _plt()
    n_panels = 3 if distances is not None else 2
    fig, axes = plt.subplots(1, n_panels, figsize=(4.2 * n_panels, 4))
    styles = ["o", "s", "^", "d", "v"]
    colors = ["tab:gray", "tab:green", "tab:red", "tab:blue", "tab:purple"]
    for k, (p, lab) in enumerate(zip(loops, labels)):
        p = np.asarray(p)
        for ax, (i, j) in zip(axes[:2], [(0, 1), (0, 2)]):
            ax.plot(p[:, i], p[:, j], styles[k % 5], ms=3.5, color=colors[k % 5], label=lab, alpha=0.85)
        if grippers is not None and grippers[k] is not None:
            g = np.asarray(grippers[k])
            for ax, (i, j) in zip(axes[:2], [(0, 1), (0, 2)]):
                ax.plot(g[:, i], g[:, j], "x", ms=9, mew=2, color=colors[k % 5])
    for ax, (xl, yl) in zip(axes[:2], [("x [m]", "y [m]"), ("x [m]", "z [m]")]):
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].set_title("top view")
    axes[1].set_title("side view")
    axes[0].legend(loc="best", fontsize=8)
    if distances is not None:
        ax = axes[2]
        ax.plot(np.arange(len(distances)), 100 * np.asarray(distances), "-o", ms=3)
        ax.axhline(5.0, color="tab:red", ls="--", lw=1, label="5 cm success threshold")
        ax.set_xlabel("control step")
        ax.set_ylabel("hybrid distance to target [cm]")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        ax.set_title("closed loop")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def loops_gif(path, frames: np.ndarray, target: np.ndarray, distances: np.ndarray, fps: int = 4) -> Path:
    """An animation of a closed-loop episode: ``frames`` (S, n, 3) against ``target`` (n, 3), top and side views."""
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    frames, target = np.asarray(frames), np.asarray(target)
    allp = np.concatenate([frames.reshape(-1, 3), target], axis=0)
    lo, hi = allp.min(0) - 0.02, allp.max(0) + 0.02
    fig, axes = plt.subplots(1, 2, figsize=(8, 4))
    arts = []
    for ax, (i, j), name in zip(axes, [(0, 1), (0, 2)], ["top view", "side view"]):
        ax.plot(target[:, i], target[:, j], "s", ms=3.5, color="tab:green", label="target", alpha=0.8)
        (line,) = ax.plot([], [], "^", ms=3.5, color="tab:red", label="loop")
        arts.append((line, i, j))
        ax.set_xlim(lo[i], hi[i])
        ax.set_ylim(lo[j], hi[j])
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(name)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    title = fig.suptitle("")

    def draw(k):
        for line, i, j in arts:
            line.set_data(frames[k, :, i], frames[k, :, j])
        title.set_text(f"step {k}: hybrid distance {100 * distances[k]:.2f} cm")
        return [a[0] for a in arts] + [title]

    anim = FuncAnimation(fig, draw, frames=len(frames), blit=False)
    path = Path(path)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path
