"""One configuration mechanism: frozen dataclasses, overridable from the command line.

Every field of a (possibly nested) dataclass becomes an option named by its dotted
path: ``--planner.samples 512``, ``--loop.n_links 24``, ``--train.epochs 10``.
Booleans take ``true``/``false``; tuples take comma-separated values; numbers must be
finite. A value of the wrong type is a usage error naming the option and the type it
takes (``argument --planner.samples: expected an integer, got 'abc'``), and a value the
dataclass's own validation refuses is a ValueError that names the options given. A field
``Optional[SomeDataclass]`` whose value is None (e.g. ``DemoConfig.cost``: "the
checkpoint's") gets the options of ``SomeDataclass()``; setting any of them makes the
field ``SomeDataclass()`` with those fields replaced, setting none leaves it None.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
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


def _parse_int(s: str) -> int:
    try:
        return int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from None


def _parse_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not math.isfinite(v):  # no field means "infinite" or NaN; None-able ones take "none"
        raise argparse.ArgumentTypeError(f"expected a finite number, got {s!r}")
    return v


_PARSERS = {bool: _parse_bool, int: _parse_int, float: _parse_float, str: str}
_NAMES = {bool: "BOOL", int: "INT", float: "FLOAT", str: "STR"}


def _parse_tuple(inner):
    parse = _PARSERS.get(inner, inner)

    def convert(s: str) -> tuple:
        try:
            return tuple(parse(x) for x in s.split(",") if x.strip() != "")
        except argparse.ArgumentTypeError:
            what = {int: "integers", float: "numbers"}.get(inner, "values")
            raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {s!r}") from None

    return convert


def _converter(default: Any, annotation: Any):
    """The argparse ``type`` of a field: its message names the expected type (one line)."""
    if isinstance(default, tuple):
        return _parse_tuple(type(default[0]) if default else float)
    if default is None:  # Optional[X]: parse as X, "none" / "auto" for None
        inner = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(inner) == 1 and inner[0] in _PARSERS:
            parse = _PARSERS[inner[0]]
            return lambda s: None if s.strip().lower() in ("none", "auto") else parse(s)
        return str
    return _PARSERS.get(type(default), type(default))


def _metavar(default: Any, annotation: Any) -> str:
    """What an option takes, for the help: its type's name (``Optional[int]``: INT, not NONETYPE)."""
    if default is None:
        inner = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _NAMES.get(inner[0], "VALUE") if len(inner) == 1 else "VALUE"
    if isinstance(default, tuple):
        inner = _NAMES.get(type(default[0]) if default else float, "VALUE")
        return f"{inner},{inner},..."
    return _NAMES.get(type(default), "VALUE")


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
    docs = field_docs(type(instance))
    for f, ann in _fields(type(instance)):
        value = getattr(instance, f.name)
        dotted = f"{name}.{f.name}"
        if dataclasses.is_dataclass(value):
            add_options(parser, dotted, value)
            continue
        if value is None and _optional_dataclass(ann) is not None:  # None: the options of its default instance
            add_options(
                parser,
                dotted,
                _optional_dataclass(ann)(),
                "; unset by default: setting any of these starts from the defaults below",
            )
            continue
        shown = ",".join(map(str, value)) if isinstance(value, tuple) else value
        shown = "empty" if shown == "" else shown
        group.add_argument(
            f"--{dotted}",
            dest=dotted,
            type=_converter(value, ann),
            default=None,
            metavar=_metavar(value, ann),
            help=_help(docs.get(f.name, ""), "unset (none or auto unsets it)" if value is None else shown),
        )


def _help(doc: str, shown) -> str:
    return f"{doc} (default: {shown})" if doc else f"default: {shown}"


_ROLE = re.compile(r":\w+:`~?([^`]+)`")


def field_docs(cls) -> dict:
    """``{field: first sentence}`` from the ``Attributes:`` section of ``cls``'s docstring, as plain text.

    Entries are ``name: text`` (or ``a, b: text``, ``a / b: text``), continued on deeper-indented
    lines; reStructuredText roles and literals are reduced to their text (the help shows no markup).
    A field inherited from a dataclass base takes the base's entry unless ``cls`` documents it.
    """
    inherited = {
        k: v for base in cls.__mro__[:0:-1] if dataclasses.is_dataclass(base) for k, v in field_docs(base).items()
    }
    lines = (cls.__doc__ or "").splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:") + 1
    except StopIteration:
        return inherited
    docs, names, indent = {}, [], None
    for line in lines[start:]:
        if not line.strip():
            continue
        depth = len(line) - len(line.lstrip())
        indent = depth if indent is None else indent
        if depth < indent:
            break
        head = re.match(r"([\w ,/]+?):\s+(.*)", line.strip()) if depth == indent else None
        if head:
            names = [n.strip() for n in re.split(r"[,/]", head.group(1)) if n.strip()]
            for n in names:
                docs[n] = head.group(2)
        else:
            for n in names:
                docs[n] += " " + line.strip()
    out = {}
    for n, text in docs.items():
        text = _ROLE.sub(
            lambda m: m.group(1).split(".")[-1] if m.group(0).startswith(":") and "~" in m.group(0) else m.group(1),
            text,
        ).replace("``", "")
        first = re.match(r"(.+?)\.(\s+[A-Z]|$)", text)  # the first sentence: what the option is
        out[n] = first.group(1) if first else text
    return {**inherited, **out}  # a dataclass's bases document the fields it inherits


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
    if not changes:
        return instance
    try:
        return dataclasses.replace(instance, **changes)  # the dataclass validates its new values
    except ValueError as e:  # say which options made the bad value
        given = " ".join(
            f"--{k} {_shown(v)}" for k, v in sorted(vars(args).items()) if k.startswith(name + ".") and v is not None
        )
        raise ValueError(f"{e} (from {given})") from None


def _shown(value) -> str:
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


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
