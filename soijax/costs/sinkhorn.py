"""Entropic optimal transport (Sinkhorn) between uniform point clouds, and the EMD it approximates.

Three solvers give the same plan to float rounding (tested): ``"ott"`` (ott-jax's
``Sinkhorn``), ``"log"`` (the same updates as one ``fori_loop`` of log-sum-exps, without
ott's per-iteration bookkeeping, which under ``vmap`` computes the marginal error every
iteration) and ``"fused"`` (those updates as matrix scalings of one kernel, with fewer
``n × m`` exponentials: the planner's).

``epsilon`` is ABSOLUTE, in metres (the ground cost is the Euclidean distance). Plain
Sinkhorn needs ~``cost_scale / epsilon`` iterations, far beyond a fixed budget at 1e-3 m,
so epsilon is annealed geometrically from ``anneal * epsilon`` over the first 70 % of the
iterations and the dual updates are over-relaxed (ott's constant ``Momentum``). A larger
epsilon adds a positive entropic bias, a much smaller one does not converge in the budget;
the problem is scale-equivariant, so scale epsilon with the scene. The defaults' accuracy
against the exact EMD is in ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
from ott.geometry import costs as ott_costs
from ott.geometry import epsilon_scheduler, pointcloud
from ott.problems.linear import linear_problem
from ott.solvers.linear import acceleration
from ott.solvers.linear import sinkhorn as ott_sinkhorn

from soijax import device
from soijax.costs.chamfer import _dists

SOLVERS = ("ott", "fused", "log")
# a floor for sums of exponentials, so that a fully underflowed row or column gives a
# finite (very negative) log instead of -inf (the log domain would give a finite one too)
_TINY = 1e-30

# Fraction of the iteration budget over which epsilon is annealed down to its
# target; the remaining iterations run at the target to settle the marginals.
_ANNEAL_FRACTION = 0.7


def _anneal_decay(anneal, iterations):
    """Per-iteration factor taking epsilon's multiplier from ``anneal`` to 1 over the annealed fraction."""
    return (1.0 / anneal) ** (1.0 / max(1.0, _ANNEAL_FRACTION * iterations))


def _sinkhorn_plan_log(x, y, epsilon, iterations, anneal, relaxation, unroll=False):
    """ott's annealed, over-relaxed log-domain Sinkhorn as one ``fori_loop``: ``solver="log"``.

    Two log-sum-exps, i.e. two ``n × m`` exponentials, per iteration; the reference of ``"fused"``.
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
    """The iterations of :func:`_sinkhorn_plan_log` as matrix scalings of one kernel.

    With ``K = exp((f + g − C)/ε − c)`` (``c`` its largest exponent) both half-steps are
    matrix-vector products on ``K``: column sums for ``g``, row sums scaled by ``exp(Δg/ε)``
    for the ``f`` that follows. While ε is annealed ``K`` is formed once per iteration (one
    exponential, not two); at the target ε once in all, every later half-step and the plan
    being scalings of it (the potentials kept in the log domain, so they never overflow).
    One kernel holds both sides' sums only while the potentials are roughly consistent at
    its ε (else rows or columns underflow), which annealing keeps; without it, or with no
    iteration left at the target ε, the log-domain loop runs instead.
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
    """Entropic optimal-transport plan between uniform point clouds, (n, d), (m, d) -> (n, m).

    ``x`` (n, d) and ``y`` (m, d) have weights 1/n and 1/m; the ground cost is ``|x_i -
    y_j|``. ``epsilon`` (metres, may be traced) is the target regularisation, the plan's;
    ``anneal`` the initial multiplier (<= 1: none); ``relaxation`` in [1, 1.8] (1: plain
    Sinkhorn); ``solver`` ``"ott"``, ``"log"`` or ``"fused"``; ``unroll`` (not ``"ott"``)
    unrolls the loop, since on a GPU a rolled loop checks its counter on the host every
    iteration. ott 0.6 rescales epsilon only with ``relative_epsilon`` (left at None).
    Exactly ``iterations`` run: with ``min_iterations == max_iterations`` ott scans blocks of
    ``inner_iterations``, hence 1 (its default 10 would run 25 as 20). The inputs go
    through ``stop_gradient``: the plan is a constant for autodiff (:func:`sinkhorn_emd`),
    which also avoids ott's implicit differentiation. Rows of the plan sum to 1/n exactly
    (a final plain half-step), columns to ~1/m.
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
    """EMD approximated by ``<P, C> = sum_ij P_ij |x_i - y_j|`` with the plan P held constant.

    The gradient w.r.t. x is then ``sum_j P_ij (x_i - y_j) / |x_i - y_j|``, by the envelope
    theorem the OT cost's gradient when P is optimal: cheap and NaN-free, where
    differentiating through ott is ill-conditioned at small epsilon. It is the primal cost,
    without the entropy term of ott's ``reg_ot_cost``.

    ``x`` (n, d), ``y`` (m, d) and the solver's arguments as :func:`sinkhorn_plan`;
    ``reduction`` "mean" (per point: with weights 1/n, <P, C> is the mean) or "sum" (mean
    * n, the paper's ``sum_x |x - lambda(x)|``). Returns a scalar, in length units.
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
    return device.accelerated() if setting is None else setting
