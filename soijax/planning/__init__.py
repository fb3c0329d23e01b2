"""Model predictive control: random shooting refined by L-BFGS, and the closed loop."""

from soijax.planning.mpc import (
    PlannerConfig,
    PlanResult,
    feasible_actions,
    plan,
    shift,
    squash,
    trajectory_cost,
    unsquash,
)

__all__ = [
    "PlanResult",
    "PlannerConfig",
    "feasible_actions",
    "plan",
    "shift",
    "squash",
    "trajectory_cost",
    "unsquash",
]
from soijax.costs import CostConfig  # noqa: E402  (the one cost definition, shared with training)
from soijax.planning.closed_loop import Controller, EpisodeLog, StepView, particle_cost, run_closed_loop  # noqa: E402

__all__ += ["Controller", "CostConfig", "EpisodeLog", "StepView", "particle_cost", "run_closed_loop"]
from soijax.planning.sharded import ShardedController, solve_batch_sharded  # noqa: E402

__all__ += ["ShardedController", "solve_batch_sharded"]
