"""SOI neural dynamics: the particle-graph network, its training and checkpoints."""

from soijax.dynamics.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from soijax.dynamics.model import (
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
from soijax.dynamics.training import TrainConfig, TrainResult, loss_curve_png, train

__all__ = [
    "Checkpoint",
    "DynState",
    "ModelConfig",
    "ParticleGNN",
    "TrainConfig",
    "TrainResult",
    "apply_action",
    "features",
    "init_params",
    "initial_state",
    "load_checkpoint",
    "loss_curve_png",
    "predict_motion",
    "rollout",
    "save_checkpoint",
    "step",
    "train",
]
from soijax.dynamics.evaluation import (  # noqa: E402
    Summary,
    WindowOptions,
    evaluate_model,
    metrics_cm,
    metrics_table,
    sample_test_windows,
)

__all__ += ["Summary", "WindowOptions", "evaluate_model", "metrics_cm", "metrics_table", "sample_test_windows"]
