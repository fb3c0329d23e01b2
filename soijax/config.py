"""One configuration mechanism: frozen dataclasses, overridable from the command line.

Every field of a (possibly nested) dataclass becomes an option named by its dotted
path: ``--planner.samples 512``, ``--loop.n_links 24``, ``--train.epochs 10``.
Booleans take ``true``/``false``; tuples take comma-separated values. A field
``Optional[SomeDataclass]`` whose value is None (e.g. ``DemoConfig.cost``: "the
checkpoint's") gets the options of ``SomeDataclass()``; setting any of them makes the
field ``SomeDataclass()`` with those fields replaced, setting none leaves it None.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Any


def _is_dataclass_type(t) -> bool:
    return isinstance(t, type) and dataclasses.is_dataclass(t)


def _parse_bool(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {s!r}")


def _converter(default: Any, annotation: Any):
    if isinstance(default, bool):
        return _parse_bool
    if isinstance(default, tuple):
        inner = type(default[0]) if default else float
        return lambda s: tuple(inner(x) for x in s.split(",") if x != "")
    if default is None:  # Optional[X]: parse as X, "none" / "auto" for None
        inner = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(inner) == 1 and inner[0] in (bool, int, float, str):
            parse = _parse_bool if inner[0] is bool else inner[0]
            return lambda s: None if s.strip().lower() in ("none", "auto") else parse(s)
        return str
    return type(default)


def _metavar(default: Any, annotation: Any) -> str:
    """What an option takes, for the help: its type's name (``Optional[int]``: INT, not NONETYPE)."""
    if default is None:
        inner = [a for a in typing.get_args(annotation) if a is not type(None)]
        return inner[0].__name__.upper() if len(inner) == 1 and isinstance(inner[0], type) else "VALUE"
    return type(default).__name__.upper()


def _optional_dataclass(annotation):
    """``X`` for an annotation ``Optional[X]`` with ``X`` a dataclass, else None."""
    if typing.get_origin(annotation) is not typing.Union:
        return None
    inner = [a for a in typing.get_args(annotation) if a is not type(None)]
    return inner[0] if len(inner) == 1 and _is_dataclass_type(inner[0]) else None


def _fields(cls):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        yield f, hints.get(f.name, f.type)


def add_options(parser: argparse.ArgumentParser, name: str, instance, _note: str = "") -> None:
    """Add one ``--name.field`` option per leaf field of the dataclass ``instance``."""
    group = parser.add_argument_group(f"{name} ({type(instance).__name__}{_note})")
    for f, ann in _fields(type(instance)):
        value = getattr(instance, f.name)
        dotted = f"{name}.{f.name}"
        if dataclasses.is_dataclass(value):
            add_options(parser, dotted, value)
            continue
        if value is None and _optional_dataclass(ann) is not None:  # None: the options of its default instance
            cls = _optional_dataclass(ann).__name__
            add_options(parser, dotted, _optional_dataclass(ann)(),
                        f"; default None: setting any of these starts from {cls}()")
            continue
        shown = ",".join(map(str, value)) if isinstance(value, tuple) else value
        group.add_argument(
            f"--{dotted}", dest=dotted, type=_converter(value, ann), default=None, metavar=_metavar(value, ann),
            help=f"default: {shown}" + (" (none/auto: unset)" if value is None else ""),
        )


def from_options(args: argparse.Namespace, name: str, instance):
    """``instance`` with the fields that ``args`` set replaced (validation re-runs)."""
    changes = {}
    for f, ann in _fields(type(instance)):
        value = getattr(instance, f.name)
        dotted = f"{name}.{f.name}"
        if value is None and _optional_dataclass(ann) is not None:
            value = _optional_dataclass(ann)()  # an option set on a None field starts from the default instance
            new = from_options(args, dotted, value)
            if new is not value:  # else it stays None
                changes[f.name] = new
            continue
        if dataclasses.is_dataclass(value):
            new = from_options(args, dotted, value)
            if new is not value:
                changes[f.name] = new
            continue
        given = getattr(args, dotted, None)
        if given is not None:
            changes[f.name] = given
    return dataclasses.replace(instance, **changes) if changes else instance


def to_dict(instance) -> dict:
    return dataclasses.asdict(instance)


def from_dict(cls, d: dict):
    """Rebuild a (nested) dataclass from :func:`to_dict`'s output; unknown keys are an error.

    A nested dataclass with a ``from_dict`` classmethod of its own is read with it (e.g.
    :meth:`soijax.costs.CostConfig.from_dict`, which knows how older records read).
    """
    kwargs = {}
    known = {f.name: (f, ann) for f, ann in _fields(cls)}
    unknown = set(d) - set(known)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {sorted(unknown)}")
    for k, v in d.items():
        f, ann = known[k]
        nested = ann if _is_dataclass_type(ann) else _optional_dataclass(ann)
        if nested is not None and v is not None:
            v = nested.from_dict(v) if hasattr(nested, "from_dict") else from_dict(nested, v)
        elif isinstance(f.default, tuple) or (isinstance(v, list)):
            v = tuple(v)
        kwargs[k] = v
    return cls(**kwargs)
