"""The kinds of dynamics model, defined once: the CLI, evaluation, the demo, the tables and the help
read their names from :data:`KINDS`, and :func:`~soijax.models.files.load_model` their classes."""

from __future__ import annotations

from soijax.models.fem import ElasticRod
from soijax.models.gdoom import KeypointGraph
from soijax.models.gnn import GNN
from soijax.models.msm import MassSpring

# name -> PlanningModel class (each class's ``kind`` is its name here)
KINDS = {cls.kind: cls for cls in (GNN, MassSpring, ElasticRod, KeypointGraph)}


def kind_class(name: str):
    """The class of model kind ``name``."""
    if name not in KINDS:
        raise ValueError(f"unknown model kind {name!r}; known: {', '.join(KINDS)}")
    return KINDS[name]


__all__ = ["KINDS", "kind_class"]
