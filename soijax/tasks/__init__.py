"""Manipulation tasks: targets and closed-loop episodes."""

from soijax.tasks.servoing import DEMO_CHECKPOINT, DemoConfig, DemoResult, rollout_target, run_demo, squeeze_and_turn

__all__ = ["DEMO_CHECKPOINT", "DemoConfig", "DemoResult", "rollout_target", "run_demo", "squeeze_and_turn"]
