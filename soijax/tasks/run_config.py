"""What a closed-loop run is, for the demo and for evaluation alike: :class:`RunConfig`.

:class:`~soijax.tasks.servoing.DemoConfig` and :class:`~soijax.tasks.evaluation.EvaluateConfig`
extend it with what only they have (the demo's scripted target and figure; evaluation's
trials, chunks and log), so every field the two share is defined, documented and validated
here once.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

from soijax.costs import CostConfig

PERCEPTION = ("none", "gps", "lps")
CONTROLLERS = ("mpc", "vs")
BACKENDS = ("auto", "mujoco", "mjx")


def _either(names) -> str:
    return ", ".join(names[:-1]) + f" or {names[-1]}"


def _looks_like_path(model: str) -> bool:
    """A kind's name has no directory and no suffix; anything else names a file."""
    return "/" in model or "." in model or Path(model).exists()


def model_kinds() -> tuple:
    """The model kinds a run may plan with (:data:`soijax.models.KINDS`)."""
    from soijax.models import KINDS

    return tuple(KINDS)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """The settings every closed-loop run has.

    Attributes:
      model: the dynamics model the MPC plans with: a kind of :data:`soijax.models.KINDS`
        (the file shipped for the object) or a model file's path (any kind); empty: ``gnn``.
      controller: ``mpc`` (the planner with ``model``) or ``vs`` (model-free visual servoing).
      steps: control steps of an episode (10 per second of simulated time).
      threshold: success threshold on the final hybrid distance, m (the paper's 5 cm).
      seed: random-shooting seed (evaluation: the run's, each trial's derived from it).
      backend: simulator, ``auto`` (the device's, :func:`soijax.device.defaults`), ``mujoco`` or ``mjx``.
      perception: ``none`` (the planner gets the simulator's particles), ``gps`` or ``lps``
        (particles perceived from the four rendered RGB-D cameras with depth noise);
        distances are always measured on the simulator's particles.
      cost: the planning cost; None: the one the model was trained with (its file's), or
        ``CostConfig()`` for a file that records none.
    """

    model: str = "gnn"
    controller: str = "mpc"
    steps: int = 20
    threshold: float = 0.05
    seed: int = 0
    backend: str = "auto"
    perception: str = "none"
    cost: Optional[CostConfig] = None

    def __post_init__(self):
        name = type(self).__name__
        for field in ("steps",) + getattr(self, "_positive", ()):
            if getattr(self, field) < 1:
                raise ValueError(f"{name}.{field} must be >= 1, got {getattr(self, field)}")
        if not self.threshold > 0:
            raise ValueError(f"{name}.threshold must be positive, got {self.threshold}")
        for field, known in (("controller", CONTROLLERS), ("backend", BACKENDS)):
            if getattr(self, field) not in known:
                raise ValueError(f"{name}.{field} must be {_either(known)}, got {getattr(self, field)!r}")
        if self.perception not in PERCEPTION:
            raise ValueError(f"{name}.perception must be one of {', '.join(PERCEPTION)}, got {self.perception!r}")
        if self.model and not _looks_like_path(self.model):
            kinds = model_kinds()
            if self.model not in kinds:
                raise ValueError(
                    f"{name}.model must be {_either(kinds)} (a model kind) or a model file's path, got {self.model!r}"
                )

    @property
    def model_kind(self) -> Optional[str]:
        """The kind ``model`` names (empty: ``gnn``), or None for a file's path."""
        if not self.model:
            return "gnn"
        return self.model if self.model in model_kinds() else None

    def planning_cost(self, fitted) -> CostConfig:
        """The cost to plan with: ``cost``, else the model file's (``fitted``: a checkpoint or
        model file, or None), else ``CostConfig()``. A recorded ``sinkhorn_unroll`` of None
        resolves on the device the run uses (``soijax.costs.resolve_unroll``)."""
        if self.cost is not None:
            return self.cost
        recorded = getattr(fitted, "cost", None)
        return recorded if recorded is not None else CostConfig()


__all__ = ["BACKENDS", "CONTROLLERS", "PERCEPTION", "RunConfig", "model_kinds"]
