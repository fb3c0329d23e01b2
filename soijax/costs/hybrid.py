"""The hybrid cost ``alpha * CD + beta * EMD``: its configuration and its value for one scene.

By default both terms are per-point Euclidean lengths, so the cost is in metres like
:func:`~soijax.costs.hybrid_metric` and ``alpha`` / ``beta`` weigh terms of the same size.
The paper's CD sums SQUARED distances (m² + m with its summed EMD): at centimetre errors
that Chamfer term is negligible, so ``alpha`` hardly matters (``benchmarks/RESULTS.md``).
That literal form is ``CostConfig.paper_literal()``.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from soijax.costs.chamfer import chamfer, chamfer_mean
from soijax.costs.sinkhorn import SOLVERS, resolve_unroll, sinkhorn_emd

ALPHA = 0.15
BETA = 0.85
REDUCTIONS = ("mean", "sum")
CHAMFERS = ("euclidean", "squared")


@dataclasses.dataclass(frozen=True)
class CostConfig:
    """The hybrid cost ``alpha * CD + beta * EMD`` and how its terms are computed.

    The one cost of training, planning and evaluation (a checkpoint records the cost its
    model was trained with). The Sinkhorn defaults are the planner's, where every kernel on
    the solve's critical path counts. ``reduction="mean"``: ``alpha * chamfer_mean + beta *
    EMD_mean``; ``"sum"``: ``alpha * chamfer + beta * n * EMD_mean``. With squared distances
    the terms' balance shifts tenfold with the size of the error; with Euclidean ones it
    stays near ``beta / alpha``.

    Attributes:
      alpha, beta: weights of the Chamfer and EMD terms (>= 0, not both 0).
      sinkhorn_epsilon: entropic regularisation, absolute, metres (> 0).
      sinkhorn_iterations: Sinkhorn iterations (>= 1), run exactly.
      sinkhorn_solver: ``"ott"``, ``"log"`` or ``"fused"`` (same plan to float rounding).
      sinkhorn_unroll: unroll the iterations; ``None``: on accelerators (``resolve_unroll``).
      reduction: ``"mean"`` (per point: the training loss and planning cost) or ``"sum"``.
      chamfer: ``"euclidean"`` (metres; finite gradient at coincident points) or
        ``"squared"`` (the paper's CD).
    """

    alpha: float = ALPHA
    beta: float = BETA
    sinkhorn_epsilon: float = 2e-3
    sinkhorn_iterations: int = 30
    sinkhorn_solver: str = "fused"
    sinkhorn_unroll: Optional[bool] = None
    reduction: str = "mean"
    chamfer: str = "euclidean"

    def __post_init__(self):
        if not (self.sinkhorn_epsilon > 0):
            raise ValueError(f"CostConfig.sinkhorn_epsilon must be positive, got {self.sinkhorn_epsilon}")
        iterations = self.sinkhorn_iterations
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
            raise ValueError(f"CostConfig.sinkhorn_iterations must be an integer >= 1, got {self.sinkhorn_iterations}")
        if self.sinkhorn_solver not in SOLVERS:
            raise ValueError(f"CostConfig.sinkhorn_solver must be one of {SOLVERS}, got {self.sinkhorn_solver!r}")
        if self.reduction not in REDUCTIONS:
            raise ValueError(f"CostConfig.reduction must be one of {REDUCTIONS}, got {self.reduction!r}")
        if self.chamfer not in CHAMFERS:
            raise ValueError(f"CostConfig.chamfer must be one of {CHAMFERS}, got {self.chamfer!r}")
        for name in ("alpha", "beta"):
            if not (getattr(self, name) >= 0):
                raise ValueError(f"CostConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.alpha == 0 and self.beta == 0:
            raise ValueError("CostConfig.alpha and CostConfig.beta are both 0: the cost would be constant")

    @classmethod
    def paper_literal(cls, **overrides) -> "CostConfig":
        """The paper's formula as written: ``chamfer="squared"``, ``reduction="sum"`` (m² + m).

        ``overrides`` set any other field (or these two).
        """
        return cls(**{"chamfer": "squared", "reduction": "sum", **overrides})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CostConfig":
        """A ``CostConfig`` from ``to_dict``'s output; unknown keys are an error.

        A dict without ``"chamfer"`` (an older checkpoint, resume state or training
        configuration) is read as ``chamfer="squared"``: the cost its model was trained with.
        """
        from soijax.config import from_dict

        if "chamfer" not in d:  # recorded before the field: always the squared Chamfer
            d = {**d, "chamfer": "squared"}
        return from_dict(cls, d)


def hybrid(x, y, config: CostConfig = CostConfig()):
    """Hybrid distance ``alpha * CD + beta * EMD`` as ``config`` defines it (see :class:`CostConfig`).

    ``x`` (n, d), ``y`` (m, d) -> scalar (metres with the default ``CostConfig()``).
    """
    c = config
    squared = c.chamfer == "squared"  # a Python bool, fixed at trace time
    cd = chamfer(x, y, squared) if c.reduction == "sum" else chamfer_mean(x, y, squared)
    emd = sinkhorn_emd(
        x,
        y,
        epsilon=c.sinkhorn_epsilon,
        iterations=c.sinkhorn_iterations,
        reduction=c.reduction,
        solver=c.sinkhorn_solver,
        unroll=resolve_unroll(c.sinkhorn_unroll),
    )
    return c.alpha * cd + c.beta * emd
