"""Manipulation tasks: the paper's servoing and preserving trials, batched evaluation, the demo."""

from soijax.tasks.evaluation import EvaluateConfig, EvaluateResult, evaluate, read_log, summarize
from soijax.tasks.run_config import RunConfig
from soijax.tasks.servoing import DEMO_CHECKPOINT, DemoConfig, DemoResult, rollout_target, run_demo, squeeze_and_turn
from soijax.tasks.trials import Task, Trial, carry, draw_trial, shape_error, task_names

__all__ = [
    "DEMO_CHECKPOINT",
    "DemoConfig",
    "DemoResult",
    "EvaluateConfig",
    "EvaluateResult",
    "RunConfig",
    "Task",
    "Trial",
    "carry",
    "draw_trial",
    "evaluate",
    "read_log",
    "rollout_target",
    "run_demo",
    "shape_error",
    "squeeze_and_turn",
    "summarize",
    "task_names",
]
