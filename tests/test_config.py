"""soijax.config (``--section.field`` overrides; an ``Optional[dataclass]`` field that defaults to
None) and the configurations on it: the run configuration, the planner presets, the device defaults."""

import argparse
import dataclasses
import typing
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


def test_planner_presets_are_named_once():
    """``PlannerConfig.preset`` gives the paper's, the demo's and the CPU's planner; the demo and
    evaluation take theirs from it, and an unknown name is refused with the known ones."""
    from soijax.planning import PlannerConfig
    from soijax.tasks.evaluation import EvaluateConfig

    assert PlannerConfig.preset("paper") == PlannerConfig()
    assert PlannerConfig.preset("demo") == PlannerConfig(samples=64, refine=2, lbfgs_steps=6) == DemoConfig().planner
    assert PlannerConfig.preset("cpu") == PlannerConfig(horizon=4, samples=32, refine=2, lbfgs_steps=3)
    assert EvaluateConfig().planner is None  # the device's preset, chosen when the run starts
    with pytest.raises(ValueError, match="unknown preset 'fast'; known: paper, demo, cpu"):
        PlannerConfig.preset("fast")


def test_the_device_defaults_are_decided_in_one_place():
    """On this machine's backend: what ``auto`` means, and the one line a command prints."""
    import jax

    from soijax.device import defaults, describe

    d = defaults()
    fast = jax.default_backend() != "cpu"
    assert d.accelerator == fast
    assert (d.backend, d.solver, d.planner, d.model_size) == (
        ("mjx", "batch", "paper", "paper") if fast else ("mujoco", "each", "cpu", "small")
    )
    assert d.chunk == (0 if fast else 4)
    line = describe(d)
    assert line.startswith("device: ") and f"backend {d.backend}" in line and f"planner {d.planner}" in line


def test_auto_means_one_thing_on_each_device(monkeypatch):
    """The simulator that ``auto`` picks is device.simulator's, for plants, batches and generation alike."""
    from soijax import device
    from soijax.sim import make_batch, make_plant

    for fast, want in ((False, "mujoco"), (True, "mjx")):
        monkeypatch.setattr(device, "accelerated", lambda fast=fast: fast)
        assert device.simulator("auto") == want
        assert device.simulator("auto", cameras=True) == "mujoco"  # MJX has no renderer
        assert device.simulator("mjx") == "mjx" and device.simulator("mujoco") == "mujoco"
    monkeypatch.setattr(device, "accelerated", lambda: False)
    assert (type(make_plant("auto")).__name__, type(make_batch("auto")).__name__) == ("HostLoop", "HostBatch")


def test_the_run_configuration_is_shared():
    """Every field the demo and evaluation share is RunConfig's, validated there with the class's name."""
    from soijax.tasks.evaluation import EvaluateConfig
    from soijax.tasks.run_config import RunConfig

    shared = {f.name for f in dataclasses.fields(RunConfig)}
    assert shared == {"model", "controller", "steps", "threshold", "seed", "backend", "perception", "cost"} | {
        "object",
        "task",
        "out",
        "planner",
    }
    for cls in (DemoConfig, EvaluateConfig):
        assert issubclass(cls, RunConfig)
        # declared once: a config's own fields are RunConfig's or none of the other's
        hints = typing.get_type_hints(cls)
        assert all(hints[name] == typing.get_type_hints(RunConfig)[name] for name in shared)
        own = {f.name for f in dataclasses.fields(cls)} - shared
        other = DemoConfig if cls is EvaluateConfig else EvaluateConfig
        assert not own & {f.name for f in dataclasses.fields(other)}
        with pytest.raises(ValueError, match=f"{cls.__name__}.perception must be one of none, gps, lps"):
            cls(perception="true")
        with pytest.raises(ValueError, match=f"{cls.__name__}.model must be gnn, msm, fem or gdoom"):
            cls(model="spring")
    assert DemoConfig(model="runs/x.msgpack").model_kind is None and DemoConfig().model_kind == "gnn"


def test_each_run_keeps_its_defaults_of_the_shared_fields():
    """The demo and evaluation differ in their defaults of object, task, out and planner, not in
    the fields' declaration or validation; an empty object or task is the demo's only."""
    from soijax.device import defaults
    from soijax.planning import PlannerConfig
    from soijax.tasks.evaluation import EvaluateConfig
    from soijax.tasks.run_config import RunConfig

    demo, ev = DemoConfig(), EvaluateConfig()
    assert (demo.object, demo.task, demo.out, demo.planner) == ("", "", "soijax_demo.png", PlannerConfig.preset("demo"))
    assert (ev.object, ev.task, ev.out, ev.planner) == ("bag", "servo:LO-SO", "", None)
    assert ev.run_planner() == PlannerConfig.preset(defaults().planner) == DemoConfig(planner=None).run_planner()
    assert demo.run_planner() is demo.planner
    assert DemoConfig(object="hem-table").object == "hem-table" == EvaluateConfig(object="hem-table").object
    for field, value in (("object", "sock"), ("task", "servo:XX")):
        with pytest.raises(ValueError, match=f"DemoConfig.{field} must be one of .* \\(or empty: "):
            DemoConfig(**{field: value})
        for bad in (value, ""):
            with pytest.raises(ValueError, match=f"EvaluateConfig.{field}: unknown {field} '{bad}'; choose one of: "):
                EvaluateConfig(**{field: bad})
    with pytest.raises(TypeError, match="RunConfig.object is set by defaults=, not declared again"):

        @dataclasses.dataclass(frozen=True)
        class Twice(RunConfig, defaults={"object": "hem"}):
            object: str = "collar"

    with pytest.raises(TypeError, match="'trials', which is not a field of RunConfig"):

        class Unknown(RunConfig, defaults={"trials": 3}):
            pass
