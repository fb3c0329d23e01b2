"""A recorded closed-loop episode: the :class:`Episode` record, its ``.npz`` file and the
:class:`Recorder` that builds one from a closed loop's steps (what ``soijax view`` plays and
``soijax demo`` / ``soijax evaluate --view`` stream into :mod:`soijax.viewer`).

The episode file
----------------
An ``.npz`` (plain NumPy, ``numpy.load`` reads it without soijax) written atomically
(:func:`soijax.fileio.atomic_write`), with ``S`` control steps, ``n`` particles, a plan
horizon ``T`` and ``m`` predicted points (the model's, ``m = 0`` for a controller without
a model, e.g. visual servoing):

===================  ============  ==============================================================
array                shape         what
===================  ============  ==============================================================
``meta``             () str        JSON: ``format`` ("soijax-episode"), ``version``, ``bounds``
                                   (eps, d_lb, d_ub, rot_radius), ``threshold`` (m), ``label``
``particles``        (S+1, n, 3)   the simulator's particles, before each step and at the end
``observed``         (S+1, n, 3)   what the planner was given (perception, or the same)
``grippers``         (S+1, 2, 4)   gripper poses ``(x, y, z, yaw)``
``target``           (n, 3)        target particles
``target_grippers``  (2, 4)        the target's gripper poses (NaN where unknown)
``actions``          (S, 8)        executed actions
``plan``             (S, T, m, 3)  the model's predicted points along the plan made at step s
``plan_grippers``    (S, T, 2, 4)  the gripper poses the plan leads to
``distance``         (S+1,)        hybrid metric to the target (:func:`soijax.costs.hybrid_metric`), m
``solve_ms``         (S,)          wall time of each solve, ms (the first includes compilation)
``plan_cost``        (S,)          the planner's cost of each plan
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, NamedTuple, Optional

import numpy as np

from soijax.constraints import Bounds

FORMAT = "soijax-episode"
VERSION = 1
ARRAYS = (
    "particles",
    "observed",
    "grippers",
    "target",
    "target_grippers",
    "actions",
    "plan",
    "plan_grippers",
    "distance",
    "solve_ms",
    "plan_cost",
)


# ----------------------------------------------------------------------------- the file


class Episode(NamedTuple):
    """A closed-loop episode as the viewer shows it (arrays as in the module docstring)."""

    particles: np.ndarray
    observed: np.ndarray
    grippers: np.ndarray
    target: np.ndarray
    target_grippers: np.ndarray
    actions: np.ndarray
    plan: np.ndarray
    plan_grippers: np.ndarray
    distance: np.ndarray
    solve_ms: np.ndarray
    plan_cost: np.ndarray
    bounds: Bounds = Bounds()
    threshold: float = 0.05
    label: str = ""

    @property
    def steps(self) -> int:
        return int(self.actions.shape[0])


def check_episode(ep: Episode, where: str = "episode") -> Episode:
    """``ep`` with float32 arrays, or a ValueError naming the array whose shape or values are wrong."""
    arrays = {k: np.asarray(getattr(ep, k), np.float32) for k in ARRAYS}
    s = arrays["actions"].shape[0] if arrays["actions"].ndim == 2 else -1
    n = arrays["target"].shape[0] if arrays["target"].ndim == 2 else -1
    plan = arrays["plan"]
    t, m = (plan.shape[1], plan.shape[2]) if plan.ndim == 4 else (-1, -1)
    want = {
        "actions": (s, 8),
        "particles": (s + 1, n, 3),
        "observed": (s + 1, n, 3),
        "grippers": (s + 1, 2, 4),
        "target": (n, 3),
        "target_grippers": (2, 4),
        "plan": (s, t, m, 3),
        "plan_grippers": (s, t, 2, 4),
        "distance": (s + 1,),
        "solve_ms": (s,),
        "plan_cost": (s,),
    }
    for k, shape in want.items():
        if min(shape) < 0 or arrays[k].shape != shape:
            raise ValueError(
                f"{where}: {k} has shape {arrays[k].shape}, want {shape} for {max(s, 0)} steps of "
                f"{max(n, 0)} particles (see soijax.viewer's episode file)"
            )
    for k in ("particles", "observed", "grippers", "target", "actions", "distance"):
        if not np.all(np.isfinite(arrays[k])):
            raise ValueError(f"{where}: {k} holds NaN or infinite values")
    return ep._replace(**arrays, threshold=float(ep.threshold), label=str(ep.label))


def save_episode(path, ep: Episode) -> Path:
    """Write ``ep`` (checked) to ``path`` atomically as an ``.npz``; returns the path."""
    from soijax.fileio import atomic_write

    ep = check_episode(ep)
    b = ep.bounds
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "threshold": ep.threshold,
        "label": ep.label,
        "bounds": {"eps": b.eps, "d_lb": b.d_lb, "d_ub": b.d_ub, "rot_radius": b.rot_radius},
    }
    arrays = {k: getattr(ep, k) for k in ARRAYS}
    path = Path(path)
    atomic_write(path, lambda f: np.savez_compressed(f, meta=np.array(json.dumps(meta)), **arrays))
    return path


def load_episode(path) -> Episode:
    """The episode at ``path`` (from :func:`save_episode`), checked.

    Raises:
      FileNotFoundError: no file at ``path``.
      ValueError: a file that is not an episode, truncated or damaged, or with wrong shapes.
      soijax.fileio.UnsupportedVersion: (a ValueError) an episode of another version.
    """
    from soijax.fileio import UnsupportedVersion

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no episode file at {path}; `soijax demo` writes one beside its figure")

    def unreadable(e: Exception) -> ValueError:
        return ValueError(
            f"{path} is not a readable episode file (truncated or corrupted?): {type(e).__name__}; "
            f"record it again with `soijax demo`"
        )

    # zipfile, zlib and numpy raise several types on a truncated or foreign file
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:
        raise unreadable(e) from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ValueError(f"{path} is a single NumPy array, not an episode file (an .npz from `soijax demo`)")
    try:
        with z:
            data = {k: z[k] for k in z.files}
    except Exception as e:
        raise unreadable(e) from None
    try:
        meta = json.loads(str(data["meta"]))
        fmt = meta.get("format")
    except Exception:
        meta, fmt = {}, None
    if fmt != FORMAT:
        raise ValueError(
            f"{path} is not a soijax episode (its meta names no {FORMAT!r} format); "
            f"record one with `soijax demo` or soijax.viewer.save_episode"
        )
    if meta.get("version") != VERSION:
        raise UnsupportedVersion(path, FORMAT, meta.get("version"), (VERSION,), "episode")
    missing = [k for k in ARRAYS if k not in data]
    if missing:
        raise ValueError(f"{path}: damaged episode, arrays {missing} are missing")
    try:
        bounds = Bounds(**meta["bounds"])
        threshold = float(meta["threshold"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: damaged episode, its meta's bounds or threshold are unreadable ({e})") from None
    return check_episode(
        Episode(**{k: data[k] for k in ARRAYS}, bounds=bounds, threshold=threshold, label=str(meta.get("label", ""))),
        where=str(path),
    )


# ----------------------------------------------------------------------------- recording


def plan_predictor(controller) -> Optional[Callable]:
    """``(state, actions (T, 8)) -> (T, m, 3)``: the controller's model rolled out on a plan, or
    None for a controller without a model (visual servoing).

    This is the rollout the planner scored (same model, parameters and start state), run once
    more outside the solve, jitted on its own, so the solve itself is untouched.
    """
    model, params = getattr(controller, "model", None), getattr(controller, "params", None)
    if model is None or not all(hasattr(model, a) for a in ("state", "step", "points")):
        return None
    import jax

    from soijax.models.base import rollout

    predict = jax.jit(lambda params, obs, actions: rollout(model, params, model.state(obs), actions)[1])
    return lambda state, actions: np.asarray(predict(params, state, actions), np.float32)


class Recorder:
    """An :class:`Episode` built from :func:`soijax.control.run_episode`'s steps.

    Pass it as ``on_step``; each :class:`~soijax.control.StepView` adds a step, and
    ``on_update(episode)`` (a :meth:`Viewer.show`) receives the episode so far after each.

    Args:
      target: (n, 3) target particles.
      bounds, threshold: the constraint set and the success threshold (m) to show.
      predict: :func:`plan_predictor` of the controller, or None (no predicted rollout).
      target_grippers: (2, 4) the target's gripper poses, if known.
    """

    def __init__(
        self,
        target,
        bounds: Bounds = Bounds(),
        threshold: float = 0.05,
        predict=None,
        target_grippers=None,
        label: str = "",
        on_update: Optional[Callable] = None,
    ):
        self.target = np.asarray(target, np.float32)
        self.bounds, self.threshold, self.predict, self.label = bounds, float(threshold), predict, label
        self.target_grippers = (
            np.full((2, 4), np.nan, np.float32) if target_grippers is None else np.asarray(target_grippers, np.float32)
        )
        self.on_update = on_update
        self._frames, self._steps = [], []

    def _frame(self, particles, observed, grippers):
        from soijax.costs import hybrid_metric

        p = np.asarray(particles, np.float32)
        self._frames.append(
            (p, np.asarray(observed, np.float32), np.asarray(grippers, np.float32), hybrid_metric(p, self.target))
        )

    def begin(self, particles, grippers, observed=None) -> None:
        """The start, before the first step (so that a viewer shows it while the solve compiles)."""
        self._frames, self._steps = [], []
        self._frame(particles, particles if observed is None else observed, grippers)
        if self.on_update is not None:
            self.on_update(self.episode())

    def __call__(self, view) -> None:
        if view.index == 0:  # the closed loop's own start replaces begin()'s
            self._frames, self._steps = [], []
            self._frame(view.particles, view.observed, view.grippers)
        elif view.index != len(self._steps):
            raise ValueError(f"Recorder: step {view.index} after {len(self._steps)} steps; one recorder per episode")
        res = view.result
        actions = np.asarray(res.actions, np.float32)
        plan = (
            np.zeros((actions.shape[0], 0, 3), np.float32)
            if self.predict is None
            else self.predict(view.state, res.actions)
        )
        self._steps.append(
            (actions[0], plan, np.asarray(res.grippers, np.float32), float(view.solve_ms), float(res.cost))
        )
        self._frame(view.next_particles, view.next_observed, view.next_grippers)
        if self.on_update is not None:
            self.on_update(self.episode())

    def episode(self) -> Episode:
        """The episode so far (``S`` steps done, ``S + 1`` frames)."""
        if not self._frames:
            raise ValueError("Recorder: nothing recorded yet; call begin() or run a step")
        p, o, g, d = (np.stack(x) for x in zip(*self._frames))
        if self._steps:
            a, plan, pg, ms, cost = (np.stack(x) for x in zip(*self._steps))
        else:
            a, plan, pg = np.zeros((0, 8)), np.zeros((0, 0, 0, 3)), np.zeros((0, 0, 2, 4))
            ms = cost = np.zeros(0)
        return check_episode(
            Episode(
                p,
                o,
                g,
                self.target,
                self.target_grippers,
                a,
                plan,
                pg,
                d,
                ms,
                cost,
                self.bounds,
                self.threshold,
                self.label,
            )
        )
