"""Point-set distances between particle clouds, for ONE scene.

Every JAX function here takes a single scene (``x: (n, d)``, ``y: (m, d)``)
and is pure, so batches are handled with ``jax.vmap`` at the call site and the
functions can be jitted and differentiated w.r.t. ``x`` (and ``y``).  The
host-side functions (``exact_emd``, ``exact_assignment``, ``hybrid_metric``,
``geodesic_distance``) take NumPy arrays, validate them and are meant for
evaluation and reports, not for gradients.

Distances
---------
* ``chamfer``       -- the paper's CD: summed squared nearest-neighbour distances
  in both directions (or summed Euclidean ones, ``squared=False``).
* ``chamfer_mean``  -- scale-free per-point mean variant (squared or not).
* ``sinkhorn_emd``  -- EMD approximated with an entropic (Sinkhorn, ott-jax)
  transport plan held constant, so its gradient is the envelope gradient.
* ``CostConfig``    -- the hybrid cost's weights, Chamfer kind, Sinkhorn settings and
  reduction: the one definition that training, planning and evaluation share.
* ``hybrid``        -- ``alpha * CD + beta * EMD`` (training loss / planning cost),
  driven by a ``CostConfig``.
* ``hybrid_metric`` -- host-side reporting metric in metres.
* ``exact_emd`` / ``exact_assignment`` -- Hungarian-algorithm EMD and bijection.
* ``geodesic_distance`` -- GD along the kNN graph of both sets.

Units of the hybrid cost
------------------------
By default (``CostConfig()``: ``chamfer="euclidean"``, ``reduction="mean"``) the
hybrid cost is ``alpha * chamfer_mean(squared=False) + beta * EMD_mean``: both
terms are per-point Euclidean lengths, so the cost is in metres, like the
reporting metric ``hybrid_metric``, and ``alpha`` / ``beta`` weigh two terms of
the same size (their ratio is a few units at any error scale).  The paper writes
``alpha * CD + beta * EMD`` with CD the SUMMED SQUARED nearest-neighbour
distances and EMD a summed length: squared metres plus metres.  At centimetre
errors the squared term is then hundreds to thousands of times smaller than the
EMD term and ``alpha`` hardly matters (measured in ``CostConfig``'s docstring).
That literal form is ``CostConfig.paper_literal()`` (``chamfer="squared"``,
``reduction="sum"``).  Before the ``chamfer`` field existed the Chamfer term was
always the squared one (the default cost was ``chamfer="squared"`` with
``reduction="mean"``), so ``CostConfig.from_dict`` reads a recorded cost without
that field as ``chamfer="squared"``.

Choosing epsilon (metre-scale scenes)
-------------------------------------
``epsilon`` is ABSOLUTE, in the units of the ground cost (metres; the cost is
the plain Euclidean distance, not its square).  Plain Sinkhorn needs on the
order of ``cost_scale / epsilon`` iterations, so at ``epsilon=1e-3`` m and 100
iterations an un-accelerated solver stops far from the optimal plan and
underestimates the EMD by 15-40 % on 64-particle loops of radius 0.15-0.3 m
(measured).  ``sinkhorn_plan`` therefore anneals epsilon geometrically from
``anneal * epsilon`` down to ``epsilon`` over the first 70 % of the iterations
and over-relaxes the dual updates (``relaxation``; ott's constant
``Momentum``).  With the defaults (``epsilon=1e-3``, ``iterations=100``,
``anneal=30``, ``relaxation=1.7``), measured against the exact EMD on 16-64
random scene pairs per setting (float32; loops of radius 0.15 m / 0.3 m with
1-2 cm noise, offsets 0-10 cm, and unit cubes):

* n <= 64 particles: typically < 1.2 %, worst seen 2.3 % (one of 64
  interleaved 0.3 m loop pairs); cubes of side 0.1-2 m: < 1.7 %;
* n = 128: < 4 %, n = 256: < 7 % (underestimates); ``iterations=200``
  brings these to < 1.5 % and < 3 %.
* Harder cases: noise-free (1-D) 0.3 m loops, n = 64: up to 1.5 %, n = 200:
  up to 17 % at 100 iterations.  Small scenes where the per-point EMD is only
  a few mm (0.05 m loops, 5 mm noise): +2..4 % entropic bias at n = 64 --
  scale epsilon with the scene (the problem is scale-equivariant: multiplying
  points and epsilon by s multiplies the EMD by s).

Larger epsilon adds a positive entropic bias (``epsilon=1e-2`` m: +15 % on the
0.15 m loops even when converged); much smaller epsilon converges too slowly
for a 100-iteration budget.  ``relaxation=1.8`` was unstable (errors > 100 %
on unit cubes) and 1.6 converges visibly slower: keep 1.7.  An epsilon far too
small for the scene gives a poor but finite value (see ``sinkhorn_plan``).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
import scipy.spatial.distance
from ott.geometry import costs as ott_costs
from ott.geometry import epsilon_scheduler, pointcloud
from ott.problems.linear import linear_problem
from ott.solvers.linear import acceleration
from ott.solvers.linear import sinkhorn as ott_sinkhorn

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

ALPHA = 0.15
BETA = 0.85
SOLVERS = ("ott", "fused", "log")
# a floor for sums of exponentials, so that a fully underflowed row or column gives a
# finite (very negative) log instead of -inf (the log domain would give a finite one too)
_TINY = 1e-30
REDUCTIONS = ("mean", "sum")
CHAMFERS = ("euclidean", "squared")

# Fraction of the iteration budget over which epsilon is annealed down to its
# target; the remaining iterations run at the target to settle the marginals.
_ANNEAL_FRACTION = 0.7


# ----------------------------------------------------------------------------
# JAX helpers
# ----------------------------------------------------------------------------


def _sq_dists(x, y):
    """Pairwise squared distances.

    x: (n, d), y: (m, d) -> (n, m).  Uses explicit differences rather than
    ``|x|^2 + |y|^2 - 2 x.y`` so the result is never negative and is exact for
    coincident points (the sets here are small).
    """
    diff = x[:, None, :] - y[None, :, :]
    return jnp.sum(diff * diff, axis=-1)


def safe_sqrt(d2):
    """sqrt with a finite (zero) gradient at 0.

    The double ``where`` keeps the value exact and stops the 1/(2 sqrt(0)) in
    the untaken branch from turning into NaN in the backward pass.
    """
    positive = d2 > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, d2, 1.0)), 0.0)


def _dists(x, y):
    """Pairwise Euclidean distances, (n, d), (m, d) -> (n, m), NaN-free grads."""
    return safe_sqrt(_sq_dists(x, y))


# ----------------------------------------------------------------------------
# Chamfer
# ----------------------------------------------------------------------------


def chamfer(x, y, squared=True):
    """Summed Chamfer distance; by default the paper's (squared distances).

    ``CD = sum_{x in X} min_y D(x, y) + sum_{y in Y} min_x D(x, y)`` with ``D`` the
    squared distance ``|x - y|^2`` (``squared=True``, the paper's CD) or the
    Euclidean distance ``|x - y|`` (``squared=False``; gradient finite at
    coincident points).

    Args:
      x: (n, d) points.
      y: (m, d) points; m may differ from n.
      squared: see above (a Python bool).

    Returns:
      Scalar, in squared length units (``squared=True``) or length units.
    """
    d = _sq_dists(x, y)
    if not squared:  # Python bool, fixed at trace time
        d = safe_sqrt(d)
    return jnp.sum(jnp.min(d, axis=1)) + jnp.sum(jnp.min(d, axis=0))


def chamfer_mean(x, y, squared=True):
    """Per-point mean Chamfer: ``0.5 * (mean_x min_y D + mean_y min_x D)``.

    Scale-free in the number of points, so it can be mixed with a per-point EMD.

    Args:
      x: (n, d) points.
      y: (m, d) points.
      squared: D is the squared distance if True (squared length units), the
        Euclidean distance otherwise (length units; gradient is finite at
        coincident points).

    Returns:
      Scalar.
    """
    d = _sq_dists(x, y)
    if not squared:  # Python bool, fixed at trace time
        d = safe_sqrt(d)
    return 0.5 * (jnp.mean(jnp.min(d, axis=1)) + jnp.mean(jnp.min(d, axis=0)))


# ----------------------------------------------------------------------------
# Sinkhorn EMD
# ----------------------------------------------------------------------------


def _anneal_decay(anneal, iterations):
    """Per-iteration factor taking epsilon's multiplier from ``anneal`` to 1 over the annealed fraction."""
    return (1.0 / anneal) ** (1.0 / max(1.0, _ANNEAL_FRACTION * iterations))


def _sinkhorn_plan_log(x, y, epsilon, iterations, anneal, relaxation, unroll=False):
    """ott's annealed, over-relaxed log-domain Sinkhorn as one ``fori_loop``: the reference of ``"fused"``.

    Two log-sum-exps, i.e. two ``n × m`` exponentials, per iteration (``solver="log"``).
    """
    cost = _dists(x, y)  # (n, m)
    n, m = cost.shape
    log_a = -jnp.log(jnp.asarray(n, cost.dtype))
    log_b = -jnp.log(jnp.asarray(m, cost.dtype))
    w = relaxation
    if anneal > 1.0:
        decay = _anneal_decay(anneal, iterations)
        eps_at = lambda it: epsilon * jnp.maximum(anneal * decay**it, 1.0)  # noqa: E731
    else:
        eps_at = lambda it: epsilon + 0.0 * it  # noqa: E731

    def lse_update(potential, log_marginal, eps, axis):
        # eps·log μ − eps·LSE((potential − C)/eps) along ``axis``: the other side's update
        z = (jnp.expand_dims(potential, 1 - axis) - cost) / eps
        return eps * log_marginal - eps * jax.nn.logsumexp(z, axis=axis)

    def body(it, fg):
        f, g = fg
        eps = eps_at(it.astype(cost.dtype))
        g = (1.0 - w) * g + w * lse_update(f, log_b, eps, 0)
        f = (1.0 - w) * f + w * lse_update(g, log_a, eps, 1)
        return f, g

    zeros = lambda k: jnp.zeros((k,), cost.dtype)  # noqa: E731
    f, g = jax.lax.fori_loop(0, iterations, body, (zeros(n), zeros(m)), unroll=unroll)
    f = lse_update(g, log_a, epsilon, 1)
    return jnp.exp((f[:, None] + g[None, :] - cost) / epsilon)


def _annealed_iterations(anneal, iterations):
    """How many of the first iterations run at an epsilon above the target (static)."""
    if anneal <= 1.0:
        return 0
    decay = _anneal_decay(anneal, iterations)
    return next((it for it in range(iterations) if anneal * decay**it <= 1.0), iterations)


def _log_sum(k, v, shift):
    """``log(k @ exp(v))`` for a nonnegative matrix ``k`` (n, m) and log-weights ``v`` (m,), stably."""
    top = jnp.max(v)
    return jnp.log(jnp.maximum(k @ jnp.exp(v - top), _TINY)) + top + shift


def _sinkhorn_plan_fused(x, y, epsilon, iterations, anneal, relaxation, unroll=False):
    """The iterations of :func:`_sinkhorn_plan_log`, with one ``n × m`` exponential where it had two.

    A log-domain half-step needs ``LSE_i((f_i − C_ij)/ε)``. With the kernel
    ``K = exp((f + g − C)/ε − c)`` (``c`` its largest exponent) both half-steps of an
    iteration are matrix-vector products on ``K``: the column sums give the ``g``
    update, and the row sums of ``K`` scaled by ``exp(Δg/ε)`` give the ``f`` update
    that follows it. While ε is annealed ``K`` is formed once per iteration (one
    exponential instead of two); once ε reaches its target ``K`` is formed once and
    every later half-step, the final one and the plan itself are scalings of it
    (Sinkhorn's matrix scaling with the potentials kept in the log domain, so that the
    scalings never overflow). Same updates, same order, same plan to float rounding
    (tested against ``"log"`` and ott): 22 exponentials of ``n × m`` for the planner's 30
    iterations instead of 62.

    One kernel can hold both sides' sums only while the potentials are roughly
    consistent at the kernel's ε (otherwise whole rows or columns underflow). Annealing
    from ``anneal · ε`` keeps them so (measured: plans within 1e-4 / n of ``"log"`` on loops
    30 cm apart and on unit cubes); without annealing, or when no iteration is left at
    the target ε, the log-domain iterations run instead.
    """
    n_anneal = _annealed_iterations(anneal, iterations)
    if n_anneal == 0 or n_anneal >= iterations:
        return _sinkhorn_plan_log(x, y, epsilon, iterations, anneal, relaxation, unroll)
    cost = _dists(x, y)  # (n, m)
    n, m = cost.shape
    log_a = -jnp.log(jnp.asarray(n, cost.dtype))
    log_b = -jnp.log(jnp.asarray(m, cost.dtype))
    w = relaxation
    decay = _anneal_decay(anneal, iterations)

    def kernel(f, g, eps):
        z = (f[:, None] + g[None, :] - cost) / eps
        c = jax.lax.stop_gradient(jnp.max(z))
        return jnp.exp(z - c), c

    def annealed(it, fg):
        f, g = fg
        eps = epsilon * jnp.maximum(anneal * decay ** it.astype(cost.dtype), 1.0)
        k, c = kernel(f, g, eps)
        # LSE_i((f_i − C_ij)/ε) = log Σ_i K_ij + c − g_j/ε
        lse_col = jnp.log(jnp.maximum(jnp.sum(k, axis=0), _TINY)) + c - g / eps
        g_new = (1.0 - w) * g + w * (eps * log_b - eps * lse_col)
        # LSE_j((g'_j − C_ij)/ε) = log Σ_j K_ij exp((g'_j − g_j)/ε) + c − f_i/ε
        lse_row = _log_sum(k, (g_new - g) / eps, c) - f / eps
        f = (1.0 - w) * f + w * (eps * log_a - eps * lse_row)
        return f, g_new

    zeros = lambda k: jnp.zeros((k,), cost.dtype)  # noqa: E731
    f0, g0 = jax.lax.fori_loop(0, n_anneal, annealed, (zeros(n), zeros(m)), unroll=unroll)
    # from here on ε is the target: one kernel, the potentials' moves as scalings of it
    k, c = kernel(f0, g0, epsilon)
    kt = k.T

    def lse_cols(f):  # LSE_i((f_i − C_ij)/ε), (m,)
        return _log_sum(kt, (f - f0) / epsilon, c) - g0 / epsilon

    def lse_rows(g):  # LSE_j((g_j − C_ij)/ε), (n,)
        return _log_sum(k, (g - g0) / epsilon, c) - f0 / epsilon

    def fixed(_, fg):
        f, g = fg
        g = (1.0 - w) * g + w * (epsilon * log_b - epsilon * lse_cols(f))
        f = (1.0 - w) * f + w * (epsilon * log_a - epsilon * lse_rows(g))
        return f, g

    f, g = jax.lax.fori_loop(n_anneal, iterations, fixed, (f0, g0), unroll=unroll)
    f = epsilon * log_a - epsilon * lse_rows(g)
    # exp((f + g − C)/ε) = K · exp(c + (f − f0)/ε) ⊗ exp((g − g0)/ε)
    row = jnp.exp(c + (f - f0) / epsilon)
    col = jnp.exp((g - g0) / epsilon)
    return k * row[:, None] * col[None, :]


def sinkhorn_plan(
    x,
    y,
    epsilon=1e-3,
    iterations=100,
    anneal=30.0,
    relaxation=1.7,
    solver="ott",
    unroll=False,
):
    """Entropic optimal-transport plan between uniform point clouds (ott-jax).

    Ground cost is the Euclidean distance ``|x_i - y_j|`` (not squared) and
    ``epsilon`` is absolute, in the cost's units (metres): ott 0.6 only
    rescales epsilon when ``relative_epsilon`` is set, which we leave at None
    (and it ignores ``relative_epsilon`` altogether when given an ``Epsilon``
    scheduler, as in the annealed case).  ``epsilon`` may be traced;
    ``iterations``, ``anneal`` and ``relaxation`` must be Python numbers.

    The solver runs EXACTLY ``iterations`` Sinkhorn iterations: with
    ``min_iterations == max_iterations`` ott 0.6 replaces its convergence
    ``while_loop`` by a ``lax.scan`` of ``max_iterations // inner_iterations``
    blocks of ``inner_iterations`` steps, so ``inner_iterations=1`` is used to
    make the count exact for any ``iterations`` (with the default of 10,
    ``iterations=25`` would silently run 20).  The marginal error is then only
    evaluated once, at the last iteration, so this costs nothing;
    ``threshold=0`` additionally documents that no early stop is wanted.

    To reach a sharp plan in a short fixed budget, epsilon is annealed
    geometrically from ``anneal * epsilon`` to ``epsilon`` over the first 70 %
    of the iterations (ott's ``Epsilon`` scheduler; the returned plan uses
    the target ``epsilon``), and the dual updates are over-relaxed by
    ``relaxation`` (ott's constant ``Momentum``; 1 = plain Sinkhorn).
    See the module docstring for measured accuracy.

    Inputs go through ``stop_gradient``: the plan is a constant for autodiff
    (see ``sinkhorn_emd``), which also avoids ott's implicit differentiation.

    Args:
      x: (n, d) points, uniform weights 1/n.
      y: (m, d) points, uniform weights 1/m.
      epsilon: target entropic regularisation, absolute (metres).
      iterations: number of Sinkhorn iterations.
      anneal: initial epsilon multiplier (<= 1 disables annealing).
      relaxation: over-relaxation weight of the dual updates, in [1, 1.8].
      solver: ``"ott"`` (ott-jax's ``Sinkhorn``), ``"log"``: the same iterations
        (same order of updates, schedule, relaxation and final half-step) written as
        one ``fori_loop`` of two log-sum-exps, without ott's per-iteration bookkeeping
        (under ``vmap`` its error ``cond`` becomes a select that computes the marginal
        error every iteration), or ``"fused"``: the same updates again, as matrix
        scalings of one kernel, with one ``n × m`` exponential per annealed iteration
        and none after (see ``_sinkhorn_plan_fused``). All three give the same plan to
        float rounding (tested); the planner uses ``"fused"``.
      unroll: (``"fused"`` and ``"log"``) unroll the iterations in the compiled program.
        On a GPU a rolled loop pays a device-to-host check of its counter per
        iteration; unrolled, the iterations are straight-line kernels.

    Returns:
      (n, m) transport plan; rows sum to 1/n exactly (a final plain
      half-step on ott's potentials), columns to ~1/m.
    """
    x = jax.lax.stop_gradient(x)
    y = jax.lax.stop_gradient(y)
    if solver == "fused":
        return _sinkhorn_plan_fused(x, y, epsilon, iterations, anneal, relaxation, unroll)
    if solver == "log":
        return _sinkhorn_plan_log(x, y, epsilon, iterations, anneal, relaxation, unroll)
    if solver != "ott":
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if anneal > 1.0:
        eps = epsilon_scheduler.Epsilon(target=epsilon, init=anneal, decay=_anneal_decay(anneal, iterations))
    else:
        eps = epsilon
    geom = pointcloud.PointCloud(x, y, cost_fn=ott_costs.Euclidean(), epsilon=eps)
    problem = linear_problem.LinearProblem(geom)  # uniform a, b by default
    solver = ott_sinkhorn.Sinkhorn(
        threshold=0.0,
        inner_iterations=1,
        min_iterations=iterations,
        max_iterations=iterations,
        momentum=acceleration.Momentum(value=relaxation),
    )
    out = solver(problem)
    # Over-relaxed potentials are not a plan yet: far from convergence (e.g.
    # epsilon too small for the scene) exp((f + g - C) / eps) overshoots and
    # can overflow to inf.  One plain f-update at the target epsilon makes
    # every row sum exactly 1/n, so entries are <= 1/n and the total mass is 1.
    f = geom.update_potential(out.f, out.g, jnp.log(problem.a), axis=1)
    return geom.transport_from_potentials(f, out.g)


def sinkhorn_emd(
    x,
    y,
    epsilon=1e-3,
    iterations=100,
    reduction="sum",
    anneal=30.0,
    relaxation=1.7,
    solver="ott",
    unroll=False,
):
    """EMD approximated by ``sum_ij P_ij |x_i - y_j|`` with a constant plan P.

    P comes from ``sinkhorn_plan`` and is treated as a constant, so the
    gradient w.r.t. x is ``sum_j P_ij (x_i - y_j) / |x_i - y_j|``: by the
    envelope theorem this is the gradient of the OT cost when P is optimal.
    It is cheap and NaN-free, unlike differentiating through ott (implicit
    differentiation is ill-conditioned at small epsilon).  It is the primal
    cost <P, C>, without the entropy term of ott's ``reg_ot_cost``.

    Args:
      x: (n, d) points.
      y: (m, d) points (n == m for the paper's bijection meaning).
      epsilon, iterations, anneal, relaxation, solver, unroll: see ``sinkhorn_plan``.
      reduction: "mean" -> per-point mean transport distance (with weights
        1/n, <P, C> already is the mean); "sum" -> mean * n, the paper's
        ``sum_x |x - lambda(x)|``.

    Returns:
      Scalar, in length units.
    """
    if reduction not in ("sum", "mean"):
        raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
    plan = sinkhorn_plan(x, y, epsilon, iterations, anneal, relaxation, solver, unroll)
    cost = jnp.sum(plan * _dists(x, y))
    if reduction == "sum":
        cost = cost * x.shape[0]
    return cost


def resolve_unroll(setting: Optional[bool]) -> bool:
    """An unroll setting, ``None`` meaning: unroll on an accelerator, not on a CPU.

    On a GPU a rolled loop pays a device-to-host check of its counter per
    iteration; on a CPU a rolled loop runs as fast and compiles faster.
    """
    return jax.default_backend() != "cpu" if setting is None else setting


@dataclasses.dataclass(frozen=True)
class CostConfig:
    """The hybrid cost ``alpha * CD + beta * EMD`` and how its terms are computed.

    One configuration for training and planning: ``soijax.models.TrainConfig``'s
    default ``cost`` is ``CostConfig()``, a checkpoint records the cost its model was
    trained with (``Checkpoint.cost``), and the demo plans with that cost.  The
    Sinkhorn defaults (``fused`` solver, 30 iterations, epsilon 2e-3 m) are the
    planner's, where every kernel on the solve's critical path counts; the fused
    solver gives ott's plan, loss and gradient to float rounding (tested).

    Units.  With the defaults (``chamfer="euclidean"``, ``reduction="mean"``) the cost
    is ``alpha * chamfer_mean(squared=False) + beta * EMD_mean``, two per-point
    Euclidean lengths: metres, the units of ``hybrid_metric``.  ``chamfer="squared"``
    mixes squared metres into it, which makes the Chamfer term negligible at the
    errors that matter.  Ratio of the two terms, ``beta * EMD / (alpha * CD)``,
    with the default weights, for a 64-particle loop of radius 0.15 m and Gaussian
    perturbations of the given rms displacement per point (8 draws each, Sinkhorn
    EMD at the defaults, float32):

    * ``chamfer="squared"`` (the old cost): ~1,800 at 0.3 cm (1,745-1,825), ~140 at
      7 cm (134-152);
    * ``chamfer="euclidean"`` (the default): 5.8 at 0.3 cm (5.79-5.81), 7.6 at 7 cm
      (7.1-8.2).

    With squared distances ``alpha`` is hardly felt, and the balance between the terms
    shifts by an order of magnitude with the size of the error; with Euclidean
    distances it stays near ``beta / alpha`` (5.7).

    Forms.  ``reduction="mean"``: ``alpha * chamfer_mean(x, y, squared=(chamfer ==
    "squared")) + beta * EMD_mean``, scale-free in the number of points.
    ``reduction="sum"``: ``alpha * CD_sum + beta * EMD_sum`` with ``CD_sum`` the summed
    nearest-neighbour distances in both directions (squared ones for
    ``chamfer="squared"``, i.e. the paper's ``chamfer(x, y)``), ``EMD_sum = n * EMD_mean``.
    ``CostConfig.paper_literal()`` is the paper's formula as written (summed squared
    Chamfer + summed EMD).  Every cost recorded before the ``chamfer`` field existed
    used ``chamfer="squared"``, and ``from_dict`` reads it so.

    Attributes:
      alpha, beta: weights of the Chamfer and EMD terms (>= 0, not both 0).
      sinkhorn_epsilon: entropic regularisation, absolute, metres (> 0); see
        ``sinkhorn_plan`` and the module docstring for the choice.
      sinkhorn_iterations: Sinkhorn iterations (>= 1), run exactly.
      sinkhorn_solver: ``"ott"``, ``"log"`` or ``"fused"`` (same plan to float rounding).
      sinkhorn_unroll: (``"fused"`` and ``"log"``) unroll the iterations; ``None``: on
        accelerators only (``resolve_unroll``).
      reduction: ``"mean"`` (per-point, scale-free: the training loss and planning
        cost) or ``"sum"`` (summed over the points; with ``chamfer="squared"`` the
        paper's formula, ``paper_literal``).
      chamfer: ``"euclidean"`` (nearest-neighbour Euclidean distances, metres; the
        gradient is finite at coincident points, ``safe_sqrt``) or ``"squared"``
        (squared distances, the paper's CD and the cost before this field existed).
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
        """The paper's formula as written: ``alpha * sum of squared NN distances + beta * summed EMD``.

        ``chamfer="squared"``, ``reduction="sum"`` (mixed units, m² + m; see the class
        docstring); ``overrides`` set any other field (or these two).
        """
        return cls(**{"chamfer": "squared", "reduction": "sum", **overrides})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CostConfig":
        """A ``CostConfig`` from ``to_dict``'s output; unknown keys are an error.

        A dict without ``"chamfer"`` was recorded before the field existed (in a
        checkpoint's cost, a training-resume state or a training configuration), when
        the Chamfer term was always the squared one: it is read as
        ``chamfer="squared"``, the cost that model was really trained with, not as
        today's default.
        """
        from soijax.config import from_dict

        if "chamfer" not in d:  # recorded before the field: always trained with the squared Chamfer
            d = {**d, "chamfer": "squared"}
        return from_dict(cls, d)


def hybrid(x, y, config: CostConfig = CostConfig()):
    """Hybrid distance ``alpha * CD + beta * EMD`` with the weights and settings of ``config``.

    reduction="mean": ``alpha * chamfer_mean(squared=(chamfer == "squared")) +
    beta * EMD_mean``, scale-free in the number of points; with the default
    ``chamfer="euclidean"`` it is in metres.  This is the training loss and the
    planning cost.  reduction="sum": ``alpha * CD_sum + beta * EMD_sum``, CD_sum
    the nearest-neighbour distances (squared for ``chamfer="squared"``) summed
    over both sets; with ``chamfer="squared"`` it is the paper's formula
    (``CostConfig.paper_literal()``; mixed units: squared metres + metres).

    Args:
      x: (n, d) points.
      y: (m, d) points.
      config: weights, Chamfer kind, Sinkhorn settings (see ``sinkhorn_plan``) and
        reduction.

    Returns:
      Scalar (metres with the default ``CostConfig()``).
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


# ----------------------------------------------------------------------------
# Host-side (NumPy / SciPy) metrics
# ----------------------------------------------------------------------------


def _check_cloud(a, name):
    """Validate one host-side point set: (n, d) finite, non-empty -> float64."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (n, d) array, got shape {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{name} is empty (shape {a.shape})")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    return a


def _check_pair(x, y, same_size):
    """Validate a pair of point sets; same_size for bijection-based metrics."""
    x = _check_cloud(x, "x")
    y = _check_cloud(y, "y")
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"x and y have different dimensions: {x.shape} vs {y.shape}")
    if same_size and x.shape[0] != y.shape[0]:
        raise ValueError(
            "exact EMD needs a bijection, so x and y must have the same number "
            f"of points; got {x.shape[0]} and {y.shape[0]}"
        )
    return x, y


def _reduce(values, reduction):
    if reduction == "mean":
        return float(np.mean(values))
    if reduction == "sum":
        return float(np.sum(values))
    raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")


def _assignment(x, y):
    """Validated inputs -> (lambda, Euclidean distance matrix)."""
    dist = scipy.spatial.distance.cdist(x, y)
    rows, cols = scipy.optimize.linear_sum_assignment(dist)
    lam = np.empty(x.shape[0], dtype=np.int64)
    lam[rows] = cols
    return lam, dist


def exact_assignment(x, y):
    """Optimal bijection lambda of the exact EMD (Hungarian algorithm).

    Args:
      x: (n, d) array.
      y: (n, d) array.

    Returns:
      (n,) int array: x[i] is matched to y[lam[i]].

    Raises:
      ValueError: different sizes, empty sets, wrong rank or NaN/inf.
    """
    x, y = _check_pair(x, y, same_size=True)
    return _assignment(x, y)[0]


def exact_emd(x, y, reduction="mean"):
    """Exact EMD, ``min_lambda sum_i |x_i - y_lambda(i)|``, over bijections.

    Solved with ``scipy.optimize.linear_sum_assignment`` on the Euclidean
    distance matrix.

    Args:
      x: (n, d) array.
      y: (n, d) array (same n).
      reduction: "mean" (per-point, length units) or "sum" (paper's EMD).

    Returns:
      Python float.

    Raises:
      ValueError: different sizes, empty sets, wrong rank or NaN/inf.
    """
    x, y = _check_pair(x, y, same_size=True)
    lam, dist = _assignment(x, y)
    return _reduce(dist[np.arange(x.shape[0]), lam], reduction)


def _chamfer_mean_np(x, y, squared):
    d = scipy.spatial.distance.cdist(x, y, "sqeuclidean" if squared else "euclidean")
    return 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())


def hybrid_metric(x, y, alpha=ALPHA, beta=BETA):
    """Host-side hybrid reporting metric, in metres.

    ``alpha * chamfer_mean(x, y, squared=False) + beta * exact_emd(x, y, "mean")``:
    both terms are per-point Euclidean lengths, so the result is a length.
    This is what "hybrid distance in cm" means in reports (value x 100).

    Args:
      x: (n, d) array.
      y: (n, d) array (same n, for the exact EMD).

    Returns:
      Python float, metres.
    """
    x, y = _check_pair(x, y, same_size=True)
    return float(alpha * _chamfer_mean_np(x, y, squared=False) + beta * exact_emd(x, y, "mean"))


def geodesic_distance(x, y, k=8):
    """Geodesic distance GD between two particle sets on the same kind of surface.

    Definition: the particles of both sets lie on the same kind of surface (a
    loop).  Build the k-nearest-neighbour graph of the union X u Y (each point
    linked to its k nearest other points, edge weight = Euclidean length,
    symmetrised so an edge exists if either end chose it), compute shortest
    path lengths g with Dijkstra (``scipy.sparse.csgraph``), take the exact
    EMD bijection lambda between X and Y (Euclidean cost), and return

        GD = mean_i g(x_i, y_lambda(i)).

    If x_i and y_lambda(i) are in different components of the graph, the
    Euclidean distance is used for that pair.  Since every graph path is at
    least as long as the straight segment, GD >= the exact per-point EMD, with
    equality when each matched segment is itself a graph path.

    Args:
      x: (n, d) array.
      y: (n, d) array (same n).
      k: neighbours per point (clipped to 2n - 1).

    Returns:
      Python float, length units.

    Raises:
      ValueError: different sizes, empty sets, NaN/inf or k < 1.
    """
    x, y = _check_pair(x, y, same_size=True)
    if int(k) < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n = x.shape[0]
    lam, dist = _assignment(x, y)
    euclid = dist[np.arange(n), lam]

    pts = np.concatenate([x, y], axis=0)
    kk = min(int(k), 2 * n - 1)
    # k + 1 because each point's nearest neighbour is itself.
    d_nn, i_nn = scipy.spatial.cKDTree(pts).query(pts, k=kk + 1)
    rows = np.repeat(np.arange(2 * n), kk)
    cols = i_nn[:, 1:].reshape(-1)
    w = d_nn[:, 1:].reshape(-1)
    # Duplicate particles give zero-length edges.  csgraph keeps explicitly
    # stored zeros as edges, but sparse arithmetic (e.g. G.maximum(G.T))
    # prunes them, so the kNN graph is passed as built and symmetrised by
    # directed=False (an edge is usable both ways if either end chose it).
    graph = scipy.sparse.csr_matrix((w, (rows, cols)), shape=(2 * n, 2 * n))
    geo = scipy.sparse.csgraph.dijkstra(graph, directed=False, indices=np.arange(n))
    g = geo[np.arange(n), n + lam]
    g = np.where(np.isfinite(g), g, euclid)
    # Dijkstra sums can undershoot the straight segment by rounding only.
    return float(np.mean(np.maximum(g, euclid)))
