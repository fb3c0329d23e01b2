"""soijax: bimanual manipulation of deformable loops through a structure of interest.

MJX simulation and data (:mod:`soijax.sim`, :mod:`soijax.data`), particle graphs and
dynamics models (:mod:`soijax.graph`, :mod:`soijax.models`), point-set costs
(:mod:`soijax.costs`), constraints and MPC (:mod:`soijax.constraints`,
:mod:`soijax.planning`), the controllers and the closed loop (:mod:`soijax.control`),
tasks (:mod:`soijax.tasks`).

Every name here is imported on first use, so that ``import soijax`` (and ``soijax --help``)
does not load JAX.
"""

__version__ = "0.1.0"

# name -> (module, attribute); attribute None: the module itself
_LAZY = {
    **{m: (f"soijax.{m}", None) for m in ("config", "constraints", "costs", "distributed", "graph", "perception")},
    "Bounds": ("soijax.constraints", "Bounds"),
    **{
        n: ("soijax.costs", n)
        for n in (
            "CostConfig",
            "chamfer",
            "chamfer_mean",
            "exact_emd",
            "geodesic_distance",
            "hybrid",
            "hybrid_metric",
            "sinkhorn_emd",
        )
    },
    **{n: ("soijax.distributed", n) for n in ("initialize", "make_mesh", "replicate", "shard_batch")},
    **{n: ("soijax.models", n) for n in ("DynState", "ModelConfig", "TrainConfig", "load_model", "save_model")},
    **{n: ("soijax.planning", n) for n in ("PlanResult", "PlannerConfig", "plan")},
    **{n: ("soijax.control", n) for n in ("Controller", "ShardedController")},
    **{n: ("soijax.perception", n) for n in ("PerceptionConfig", "perceive")},
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        value = importlib.import_module(module)
        value = value if attr is None else getattr(value, attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'soijax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = sorted(_LAZY)
