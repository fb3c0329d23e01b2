"""The `soijax` command end to end: generate → inspect → train, bad input, and the demo's refusals
(the default demo itself runs in ``tests/test_readme.py``, against the README's numbers)."""

import argparse
import dataclasses
import json

import pytest

from soijax import cli
from soijax.config import add_options, from_dict, from_options, to_dict
from soijax.costs import CostConfig
from soijax.data import load_dataset
from soijax.models import TrainConfig, load_model, save_model
from soijax.planning import PlannerConfig
from soijax.tasks.servoing import DEMO_CHECKPOINT, DemoConfig, planning_cost


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "data"
    rc = cli.main(
        [
            "--quiet",
            "generate",
            str(out),
            "--data.n_episodes",
            "4",
            "--data.actions_per_episode",
            "3",
            "--data.batch_size",
            "3",
            "--data.seed",
            "7",
        ]
    )
    assert rc == 0
    return out


def test_generate_writes_a_loadable_dataset(dataset, capsys):
    assert (dataset / "meta.json").is_file()
    assert sorted(p.name for p in dataset.glob("episodes_*.npz")) == ["episodes_00000.npz", "episodes_00001.npz"]
    assert cli.main(["inspect", str(dataset)]) == 0
    out = capsys.readouterr().out
    assert "4 episodes × 4 frames × 64 particles" in out
    assert "particles" in out and "actions" in out


def test_train_writes_checkpoint_and_curve(dataset, tmp_path):
    ckpt = tmp_path / "m.msgpack"
    rc = cli.main(
        [
            "--quiet",
            "train",
            str(dataset),
            "--out",
            str(ckpt),
            "--model.hidden",
            "16",
            "--model.propagation_steps",
            "1",
            "--train.epochs",
            "2",
            "--train.batch_size",
            "4",
            "--train.cost.sinkhorn_iterations",
            "5",
            "--train.eval_batch",
            "4",
        ]
    )
    assert rc == 0
    restored = load_model(ckpt)
    assert restored.model.config.hidden == 16 and restored.model.config.propagation_steps == 1
    assert restored.extra["train_config"]["epochs"] == 2
    assert restored.scene == load_dataset(dataset).scene  # the demo needs the scene it was trained on
    assert restored.cost == dataclasses.replace(TrainConfig().cost, sinkhorn_iterations=5)
    assert restored.extra["dataset"] == str(dataset) and "generate_config" not in restored.extra
    assert ckpt.with_suffix(".png").stat().st_size > 1000
    history = json.loads(ckpt.with_suffix(".history.json").read_text())
    assert [h["epoch"] for h in history] == [0, 1] and all(h["seconds"] > 0 for h in history)


def test_corrupted_dataset_is_refused_with_a_clear_message(dataset, tmp_path, capsys):
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in dataset.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    chunk = bad / "episodes_00001.npz"
    chunk.write_bytes(chunk.read_bytes()[:200])
    assert cli.main(["inspect", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "episodes_00001.npz" in err and "error" in err
    assert cli.main(["inspect", str(tmp_path / "missing")]) == 2


def test_config_overrides_reach_nested_dataclasses():
    parser = argparse.ArgumentParser()
    add_options(parser, "demo", DemoConfig())
    args = parser.parse_args(
        ["--demo.planner.samples", "32", "--demo.planner.terminal_only", "true", "--demo.steps", "5"]
    )
    cfg = from_options(args, "demo", DemoConfig())
    assert cfg.planner == PlannerConfig(samples=32, refine=2, lbfgs_steps=6, terminal_only=True)
    assert cfg.steps == 5 and cfg.cost == DemoConfig().cost
    assert from_dict(DemoConfig, to_dict(cfg)) == cfg
    with pytest.raises(SystemExit):
        parser.parse_args(["--demo.planner.terminal_only", "maybe"])
    with pytest.raises(ValueError):  # validation re-runs on the overridden config
        from_options(parser.parse_args(["--demo.planner.refine", "999"]), "demo", DemoConfig())
    # Optional[bool] fields: true / false, or auto (None) for the default behaviour
    on = from_options(
        parser.parse_args(
            [
                "--demo.planner.unroll_horizon",
                "true",
                "--demo.cost.sinkhorn_unroll",
                "false",
                "--demo.planner.terminal_only",
                "yes",
            ]
        ),
        "demo",
        DemoConfig(),
    )
    assert on.planner.unroll_horizon is True and on.cost.sinkhorn_unroll is False and on.planner.terminal_only is True
    auto = from_options(parser.parse_args(["--demo.planner.unroll_horizon", "auto"]), "demo", DemoConfig())
    assert auto.planner.unroll_horizon is None


def test_demo_reports_a_missing_checkpoint(tmp_path, capsys):
    assert cli.main(["--quiet", "demo", "--demo.checkpoint", str(tmp_path / "nope.msgpack")]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_demo_refuses_a_checkpoint_without_a_scene(tmp_path, capsys):
    shipped = load_model(DEMO_CHECKPOINT)
    path = save_model(tmp_path / "sceneless.msgpack", shipped.model, shipped.params, scene=None, cost=shipped.cost)
    assert cli.main(["--quiet", "demo", "--demo.checkpoint", str(path)]) == 2
    err = capsys.readouterr().err
    assert "sceneless.msgpack does not record the scene it was trained on" in err and "soijax train" in err


def test_shipped_model_records_its_scene_and_training_cost():
    ck = load_model(DEMO_CHECKPOINT)
    assert ck.scene.describe() == "bag loop (16 links, 64 particles)" and ck.scene.bounds.eps == 0.03
    # trained with the one cost training and planning share (tests/test_models.py checks the recipe)
    assert ck.cost == CostConfig()


def test_demo_plans_with_the_checkpoints_cost_unless_given_one():
    ck = load_model(DEMO_CHECKPOINT)
    assert planning_cost(DemoConfig(), ck) == ck.cost  # the loss the model learned, sinkhorn_unroll as recorded
    given = CostConfig(alpha=0.2)
    assert planning_cost(DemoConfig(cost=given), ck) is given
    assert planning_cost(DemoConfig(), ck._replace(cost=None)) == CostConfig()  # a checkpoint without one


def test_demo_runs_an_objects_task_with_its_shipped_model(tmp_path, capsys):
    from soijax.tasks.trials import Task, draw_trial

    png = tmp_path / "hem.png"
    # the spelling (--object, --task) and a planner small enough to compile quickly
    assert (
        cli.main(
            [
                "--quiet",
                "demo",
                "--object",
                "hem",
                "--task",
                "servo:LO-RO",
                "--demo.steps",
                "2",
                "--demo.out",
                str(png),
                "--demo.planner.horizon",
                "1",
                "--demo.planner.samples",
                "4",
                "--demo.planner.refine",
                "1",
                "--demo.planner.lbfgs_steps",
                "1",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "gnn model hem-small.msgpack" in out and "task servo:LO-RO on the hem" in out
    # it starts where the evaluation's trial 0 starts, as far from that trial's target
    trial = draw_trial(Task("servo:LO-RO"), "hem", 0, 0, 64)
    assert float(out.split("initial ")[1].split(" cm")[0]) == pytest.approx(100 * trial.initial_distance, abs=0.006)
    assert png.stat().st_size > 10_000 and png.with_suffix(".gif").is_file()


def test_top_level_help_imports_no_jax():
    """``soijax --help`` lists the subcommands without importing JAX (which takes seconds)."""
    import subprocess
    import sys

    code = (
        "import runpy, sys\n"
        "sys.argv = ['soijax', '--help']\n"
        "try:\n"
        "    runpy.run_module('soijax.cli', run_name='__main__')\n"
        "except SystemExit as e:\n"
        "    assert e.code == 0, e.code\n"
        "print('jax loaded' if 'jax' in sys.modules else 'no jax')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("no jax"), out.stdout[-500:]
    for name in cli.COMMANDS:
        assert name in out.stdout


def test_the_help_table_is_the_parsers():
    """``COMMANDS`` (what the top-level help shows) says what each subcommand's parser says."""
    import argparse

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert {c.dest: c.help for c in sub._choices_actions} == cli.COMMANDS
