"""Controllers that close the loop, and the loop: the MPC of any model (:mod:`.mpc`),
model-free visual servoing (:mod:`.vs`), the runner over a batch of scenes (:mod:`.runner`)."""

from soijax.control.mpc import ClosedLoopController, Controller, particle_cost
from soijax.control.runner import (
    EpisodeLog,
    EpisodeResult,
    OnePlant,
    StepView,
    run_episode,
    run_episodes,
)
from soijax.control.sharded import ShardedController, solve_batch_sharded
from soijax.control.vs import VisualServo

__all__ = [
    "ClosedLoopController",
    "Controller",
    "EpisodeLog",
    "EpisodeResult",
    "OnePlant",
    "ShardedController",
    "StepView",
    "VisualServo",
    "particle_cost",
    "run_episode",
    "run_episodes",
    "solve_batch_sharded",
]
