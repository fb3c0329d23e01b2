"""Point-set distances between particle clouds.

The JAX functions take ONE scene (``x: (n, d)``, ``y: (m, d)``) and are pure: vmap them
at the call site, jit them and differentiate them w.r.t. ``x`` (and ``y``). The host-side
metrics take NumPy arrays, validate them and serve evaluation and reports, not gradients.

* :mod:`~soijax.costs.chamfer`: ``chamfer`` (the paper's CD: summed squared
  nearest-neighbour distances, or Euclidean ones), ``chamfer_mean`` (per point), ``safe_sqrt``.
* :mod:`~soijax.costs.sinkhorn`: ``sinkhorn_plan`` (annealed, over-relaxed Sinkhorn; ott-jax
  or the same updates fused), ``sinkhorn_emd`` (EMD with the plan held constant).
* :mod:`~soijax.costs.hybrid`: ``CostConfig`` (the one cost of training, planning and
  evaluation) and ``hybrid``, ``alpha * CD + beta * EMD``.
* :mod:`~soijax.costs.metrics`: ``exact_emd`` / ``exact_assignment`` (Hungarian algorithm),
  ``hybrid_metric`` (the reporting metric, metres) and ``geodesic_distance`` (GD).
"""

from soijax.costs.chamfer import _dists as _dists  # the tests' reference distances
from soijax.costs.chamfer import chamfer, chamfer_mean, safe_sqrt
from soijax.costs.hybrid import ALPHA, BETA, CHAMFERS, REDUCTIONS, CostConfig, hybrid
from soijax.costs.metrics import exact_assignment, exact_emd, geodesic_distance, hybrid_metric
from soijax.costs.sinkhorn import SOLVERS, resolve_unroll, sinkhorn_emd, sinkhorn_plan

__all__ = [
    "ALPHA",
    "BETA",
    "CostConfig",
    "CHAMFERS",
    "REDUCTIONS",
    "SOLVERS",
    "resolve_unroll",
    "safe_sqrt",
    "chamfer",
    "chamfer_mean",
    "sinkhorn_plan",
    "sinkhorn_emd",
    "hybrid",
    "hybrid_metric",
    "exact_emd",
    "exact_assignment",
    "geodesic_distance",
]
