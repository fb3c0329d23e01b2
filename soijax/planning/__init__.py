"""Model predictive control: random shooting refined by L-BFGS (the controllers that run it
in the closed loop are :mod:`soijax.control`'s)."""

from soijax.costs import CostConfig  # the one cost definition, shared with training
from soijax.planning.lbfgs import lbfgs_unrolled, scale_by_lbfgs_unrolled
from soijax.planning.mpc import (
    PRESETS,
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
    "PRESETS",
    "CostConfig",
    "PlanResult",
    "PlannerConfig",
    "feasible_actions",
    "lbfgs_unrolled",
    "plan",
    "scale_by_lbfgs_unrolled",
    "shift",
    "squash",
    "trajectory_cost",
    "unsquash",
]
