"""The kinds of dynamics model, defined once: each kind's module registers its class here when it
is imported (``soijax.models`` imports them all), and the CLI, evaluation, the demo, the tables and
the help read the names from :data:`KINDS`, :func:`~soijax.models.files.load_model` the classes.

The registry imports no model, so that the modules below it (files, training) can read it while
the models' own modules use the trainer.
"""

from __future__ import annotations

# name -> PlanningModel class (each class's ``kind``), in the order the kinds are listed
KINDS: dict = {}


def register(cls):
    """Add model class ``cls`` under its ``kind``; returns it (a class decorator)."""
    if KINDS.get(cls.kind, cls) is not cls:
        raise ValueError(f"model kind {cls.kind!r} is registered twice ({KINDS[cls.kind].__name__}, {cls.__name__})")
    KINDS[cls.kind] = cls
    return cls


def kind_class(name: str):
    """The class of model kind ``name``."""
    if name not in KINDS:
        raise ValueError(f"unknown model kind {name!r}; known: {', '.join(KINDS)}")
    return KINDS[name]


__all__ = ["KINDS", "kind_class", "register"]
