"""soijax: bimanual manipulation of deformable loops through a structure of interest.

MJX simulation and data (:mod:`soijax.sim`, :mod:`soijax.data`), particle graphs and a
Flax GNN dynamics model (:mod:`soijax.graph`, :mod:`soijax.models`), point-set costs
(:mod:`soijax.costs`), constraints and MPC (:mod:`soijax.constraints`,
:mod:`soijax.planning`), tasks (:mod:`soijax.tasks`).
"""

__version__ = "0.1.0"

from soijax import config, constraints, costs, distributed, graph  # noqa: E402
from soijax.constraints import Bounds  # noqa: E402
from soijax.costs import (  # noqa: E402
    CostConfig,
    chamfer,
    chamfer_mean,
    exact_emd,
    geodesic_distance,
    hybrid,
    hybrid_metric,
    sinkhorn_emd,
)
from soijax.distributed import initialize, make_mesh, replicate, shard_batch  # noqa: E402
from soijax.models import DynState, ModelConfig, TrainConfig, load_checkpoint, save_checkpoint  # noqa: E402
from soijax.planning import Controller, PlannerConfig, PlanResult, ShardedController, plan  # noqa: E402

_LAZY = {"perception": None, "PerceptionConfig": "PerceptionConfig", "perceive": "perceive"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module = importlib.import_module("soijax.perception")
        return module if _LAZY[name] is None else getattr(module, _LAZY[name])
    raise AttributeError(f"module 'soijax' has no attribute {name!r}")


__all__ = [
    "Bounds",
    "Controller",
    "CostConfig",
    "DynState",
    "ModelConfig",
    "PlanResult",
    "PlannerConfig",
    "ShardedController",
    "TrainConfig",
    "chamfer",
    "chamfer_mean",
    "config",
    "constraints",
    "costs",
    "distributed",
    "exact_emd",
    "geodesic_distance",
    "graph",
    "hybrid",
    "hybrid_metric",
    "initialize",
    "load_checkpoint",
    "make_mesh",
    "perceive",
    "perception",
    "PerceptionConfig",
    "plan",
    "replicate",
    "save_checkpoint",
    "shard_batch",
    "sinkhorn_emd",
]
