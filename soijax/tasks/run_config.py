"""What a closed-loop run is, for the demo and for evaluation alike: :class:`RunConfig`.

:class:`~soijax.tasks.servoing.DemoConfig` and :class:`~soijax.tasks.evaluation.EvaluateConfig`
extend it with what only they have (the demo's scripted target and figure; evaluation's
trials, chunks and physics), so every field the two share is declared, documented and
validated here once. A subclass gives its own defaults of these fields in its class
statement (``class DemoConfig(RunConfig, defaults={...})``), never a second declaration.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Optional

from soijax.costs import CostConfig
from soijax.planning.mpc import PlannerConfig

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


def object_names() -> tuple:
    """The object presets a run may be on (:mod:`soijax.sim.objects`, the table ones last)."""
    from soijax.sim.objects import ON_TABLE, PRESETS

    return (*PRESETS, *ON_TABLE)


def task_names() -> tuple:
    """The tasks a run may draw its trials from (:func:`soijax.tasks.trials.task_names`)."""
    from soijax.tasks.trials import task_names

    return task_names()


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """The settings every closed-loop run has.

    Attributes:
      object: the object preset the run is on (:mod:`soijax.sim.objects`: bag, collar, hem and
        their table variants), or empty where the run allows it (the demo: the bag, unchecked
        against the model's scene).
      task: the task whose trials the run draws (:func:`soijax.tasks.trials.task_names`, e.g.
        ``servo:LO-SO``; the demo runs trial 0 of ``seed``), or empty where the run allows it
        (the demo: from rest towards the scripted squeeze).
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
      planner: the MPC's settings; None: the device's preset (``paper`` on an accelerator,
        ``cpu`` on a CPU, :meth:`run_planner`).
      out: where the run writes: the demo's figure (PNG; an animation and the recorded episode
        go beside it) or evaluation's JSONL log (empty: ``runs/evaluate/<object>_<task>[_<perception>].jsonl``).
    """

    object: str = "bag"
    task: str = "servo:LO-SO"
    model: str = "gnn"
    controller: str = "mpc"
    steps: int = 20
    threshold: float = 0.05
    seed: int = 0
    backend: str = "auto"
    perception: str = "none"
    cost: Optional[CostConfig] = None
    planner: Optional[PlannerConfig] = None
    out: str = ""

    # what an empty object or task means to a subclass that allows one; the others need one set
    _empty = {}

    def __init_subclass__(cls, defaults=None, **kwargs):
        """``defaults``: ``{field: value}``, the subclass's own defaults of fields declared here."""
        super().__init_subclass__(**kwargs)
        hints = typing.get_type_hints(RunConfig)
        own = dict(cls.__dict__.get("__annotations__", {}))
        for name, value in (defaults or {}).items():
            if name not in hints:
                raise TypeError(f"{cls.__name__}: defaults= names {name!r}, which is not a field of RunConfig")
            if name in own:
                raise TypeError(f"{cls.__name__}: RunConfig.{name} is set by defaults=, not declared again")
            setattr(cls, name, value)
        # the annotation (RunConfig's type) beside the value makes the dataclass take the new default
        cls.__annotations__ = {**{name: hints[name] for name in defaults or {}}, **own}

    def __post_init__(self):
        name = type(self).__name__
        for field in ("steps",) + getattr(self, "_positive", ()):
            if getattr(self, field) < 1:
                raise ValueError(f"{name}.{field} must be >= 1, got {getattr(self, field)}")
        if not self.threshold > 0:
            raise ValueError(f"{name}.threshold must be positive, got {self.threshold}")
        for field, known in (("object", object_names()), ("task", task_names())):
            value = getattr(self, field)
            if field in self._empty and value in known + ("",):
                continue
            if field in self._empty:
                raise ValueError(
                    f"{name}.{field} must be one of {', '.join(known)} (or empty: {self._empty[field]}), got {value!r}"
                )
            if value not in known:
                raise ValueError(f"{name}.{field}: unknown {field} {value!r}; choose one of: {', '.join(known)}")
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

    def run_planner(self) -> PlannerConfig:
        """The planner the run plans with: ``planner``, else the device's preset."""
        from soijax.device import defaults

        return self.planner or PlannerConfig.preset(defaults().planner)

    def planning_cost(self, fitted) -> CostConfig:
        """The cost to plan with: ``cost``, else the model file's (``fitted``: a checkpoint or
        model file, or None), else ``CostConfig()``. A recorded ``sinkhorn_unroll`` of None
        resolves on the device the run uses (``soijax.costs.resolve_unroll``)."""
        if self.cost is not None:
            return self.cost
        recorded = getattr(fitted, "cost", None)
        return recorded if recorded is not None else CostConfig()


__all__ = ["BACKENDS", "CONTROLLERS", "PERCEPTION", "RunConfig", "model_kinds", "object_names", "task_names"]
