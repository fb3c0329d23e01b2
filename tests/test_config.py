"""soijax.config: ``--section.field`` overrides of an ``Optional[dataclass]`` field that defaults to None."""

import argparse
import dataclasses
from typing import Optional

import pytest

from soijax.config import add_options, from_dict, from_options, to_dict
from soijax.costs import CostConfig
from soijax.tasks.servoing import DemoConfig


def _parse(argv, instance=DemoConfig(), name="demo"):
    parser = argparse.ArgumentParser()
    add_options(parser, name, instance)
    return from_options(parser.parse_args(argv), name, instance)


def test_a_none_cost_stays_none_until_one_of_its_fields_is_set():
    assert DemoConfig().cost is None  # the checkpoint's cost
    assert _parse([]).cost is None
    assert _parse(["--demo.steps", "3"]).cost is None
    # a field of a None cost starts from CostConfig()
    assert _parse(["--demo.cost.alpha", "0.2"]).cost == CostConfig(alpha=0.2)
    both = _parse(["--demo.cost.chamfer", "squared", "--demo.cost.sinkhorn_unroll", "false"]).cost
    assert both == CostConfig(chamfer="squared", sinkhorn_unroll=False)
    with pytest.raises(ValueError, match="CostConfig.chamfer"):  # validation re-runs
        _parse(["--demo.cost.chamfer", "l1"])


def test_a_given_cost_keeps_its_other_fields():
    given = DemoConfig(cost=CostConfig(alpha=0.3, sinkhorn_iterations=7))
    assert _parse(["--demo.cost.beta", "0.5"], given).cost == CostConfig(alpha=0.3, beta=0.5, sinkhorn_iterations=7)


def test_optional_dataclass_fields_round_trip_through_dicts():
    for cfg in (DemoConfig(), DemoConfig(cost=CostConfig(chamfer="squared", reduction="sum"))):
        assert from_dict(DemoConfig, to_dict(cfg)) == cfg
    # a nested cost recorded before CostConfig.chamfer existed reads as the squared Chamfer (CostConfig.from_dict)
    old = to_dict(DemoConfig(cost=CostConfig()))
    del old["cost"]["chamfer"]
    assert from_dict(DemoConfig, old).cost == CostConfig(chamfer="squared")


@dataclasses.dataclass(frozen=True)
class _Inner:
    a: int = 1
    b: float = 2.0


@dataclasses.dataclass(frozen=True)
class _Outer:
    inner: Optional[_Inner] = None
    n: int = 0


def test_the_mechanism_is_generic():
    assert _parse([], _Outer(), "o") == _Outer()
    assert _parse(["--o.inner.b", "3.5"], _Outer(), "o") == _Outer(inner=_Inner(b=3.5))
    assert from_dict(_Outer, to_dict(_Outer(inner=_Inner(a=4)))) == _Outer(inner=_Inner(a=4))
    parser = argparse.ArgumentParser()
    add_options(parser, "o", _Outer())
    assert "unset by default: setting any of these starts from the defaults below" in parser.format_help()


@dataclasses.dataclass(frozen=True)
class _Documented:
    """Something.

    Attributes:
      count: how many, at least one. More about it
        that the help leaves out.
      low, high: the range, :class:`~soijax.constraints.Bounds`-like, in ``m``; e.g. 0.1.
    """

    count: int = 2
    low: float = 0.0
    high: float = 1.0


def test_help_shows_each_fields_first_sentence_without_markup():
    from soijax.config import field_docs

    assert field_docs(_Documented) == {
        "count": "how many, at least one",
        "low": "the range, Bounds-like, in m; e.g. 0.1",
        "high": "the range, Bounds-like, in m; e.g. 0.1",
    }
    parser = argparse.ArgumentParser()
    add_options(parser, "d", _Documented())
    text = " ".join(parser.format_help().split())
    assert "--d.count INT how many, at least one (default: 2)" in text and "leaves out" not in text
