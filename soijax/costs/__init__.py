"""Point-set distances between particle clouds: Chamfer, Sinkhorn EMD, the hybrid cost, host metrics.

The JAX functions (:mod:`~soijax.costs.chamfer`, :mod:`~soijax.costs.sinkhorn`,
:mod:`~soijax.costs.hybrid`) take ONE scene (``x: (n, d)``, ``y: (m, d)``) and are pure:
vmap them at the call site, jit them, differentiate them. The host-side metrics
(:mod:`~soijax.costs.metrics`: exact EMD, ``hybrid_metric``, geodesic distance) take NumPy
arrays, validate them and serve evaluation and reports, not gradients.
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
