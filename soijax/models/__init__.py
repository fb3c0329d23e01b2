"""Dynamics models the planner plans with: the learned particle GNN and the paper's baselines.

Every kind implements :class:`~soijax.models.base.PlanningModel` and is named in one
registry, :data:`~soijax.models.base.KINDS`: :mod:`.gnn` (the learned particle-graph
network), :mod:`.msm` (mass-spring), :mod:`.fem` (discrete elastic rod finite elements),
:mod:`.gdoom` (graph dynamics on keypoints). :mod:`.ring` orders a loop's unordered
particles into a ring, which the physics models and the keypoints start from.
"""

from soijax.models.base import KINDS, FittedModel, PlanningModel, kind_class, load_model, save_model
from soijax.models.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from soijax.models.evaluation import (
    Summary,
    WindowOptions,
    evaluate_model,
    metrics_cm,
    metrics_table,
    sample_test_windows,
)
from soijax.models.fitting import FitConfig, FitResult, fit, window_loss
from soijax.models.gnn import (
    DynState,
    ModelConfig,
    ParticleGNN,
    apply_action,
    features,
    init_params,
    initial_state,
    predict_motion,
    rollout,
    step,
)
from soijax.models.ring import handle_nodes, plane_frame, ring_angles, ring_nodes, ring_order, ring_particles
from soijax.models.training import TrainConfig, TrainResult, loss_curve_png, train

__all__ = [
    "KINDS",
    "Checkpoint",
    "DynState",
    "FitConfig",
    "FitResult",
    "FittedModel",
    "ModelConfig",
    "ParticleGNN",
    "PlanningModel",
    "Summary",
    "TrainConfig",
    "TrainResult",
    "WindowOptions",
    "apply_action",
    "evaluate_model",
    "features",
    "fit",
    "handle_nodes",
    "init_params",
    "initial_state",
    "kind_class",
    "load_checkpoint",
    "load_model",
    "loss_curve_png",
    "metrics_cm",
    "metrics_table",
    "plane_frame",
    "predict_motion",
    "ring_angles",
    "ring_nodes",
    "ring_order",
    "ring_particles",
    "rollout",
    "sample_test_windows",
    "save_checkpoint",
    "save_model",
    "step",
    "train",
    "window_loss",
]
