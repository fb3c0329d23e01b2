"""Dynamics models the planner plans with: the learned particle GNN and the paper's baselines.

Every kind implements :class:`~soijax.models.base.PlanningModel`, is named once in
:data:`~soijax.models.registry.KINDS` (:mod:`.gnn`, :mod:`.msm`, :mod:`.fem`,
:mod:`.gdoom`), is written and read in one file format (:mod:`.files`) and trained by one
trainer (:mod:`.training`). :mod:`.ring` orders a loop's particles into a ring, which the
physics models and the keypoints start from.
"""

# the kinds, in the order registry.KINDS lists them: each module registers its class when imported
from soijax.models import gnn, msm, fem, gdoom  # noqa: I001, F401
from soijax.models.base import PlanningModel
from soijax.models.evaluation import (
    Summary,
    WindowOptions,
    evaluate_model,
    metrics_cm,
    metrics_table,
    sample_test_windows,
)
from soijax.models.files import FittedModel, load_model, save_model
from soijax.models.gnn import (
    GNN,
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
from soijax.models.loss import window_loss
from soijax.models.registry import KINDS, kind_class
from soijax.models.ring import handle_nodes, plane_frame, ring_angles, ring_nodes, ring_order, ring_particles
from soijax.models.training import FITTING, TrainConfig, TrainResult, loss_curve_png, train, train_dataset

__all__ = [
    "FITTING",
    "GNN",
    "KINDS",
    "DynState",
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
    "handle_nodes",
    "init_params",
    "initial_state",
    "kind_class",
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
    "save_model",
    "step",
    "train",
    "train_dataset",
    "window_loss",
]
