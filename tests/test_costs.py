"""Tests for soijax.costs against independent NumPy / brute-force references.

Shapes are kept to a few (mostly (64, 3) and batches of 4) so each jitted
function compiles once per module.
"""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax import costs

# ---------------------------------------------------------------------------
# Jitted entry points, one compile per shape.
# ---------------------------------------------------------------------------

_chamfer = jax.jit(costs.chamfer)
_chamfer_mean = jax.jit(costs.chamfer_mean, static_argnames="squared")
# epsilon is traced, so the scale tests reuse the same executable.
_emd_mean = jax.jit(lambda x, y, eps: costs.sinkhorn_emd(x, y, epsilon=eps, reduction="mean"))
_emd_mean_b = jax.jit(jax.vmap(_emd_mean, in_axes=(0, 0, None)))
_emd_sum = jax.jit(lambda x, y: costs.sinkhorn_emd(x, y, reduction="sum"))
# the hybrid tests run at sinkhorn_emd's own defaults (ε 1e-3, 100 ott iterations),
# whose accuracy benchmarks/RESULTS.md records, so that they compare against the
# same references as the EMD tests
REF = costs.CostConfig(sinkhorn_epsilon=1e-3, sinkhorn_iterations=100, sinkhorn_solver="ott")
REF_SUM = dataclasses.replace(REF, reduction="sum")
REF_SQ = dataclasses.replace(REF, chamfer="squared")  # the cost before CostConfig.chamfer existed
PAPER = costs.CostConfig.paper_literal(sinkhorn_epsilon=1e-3, sinkhorn_iterations=100, sinkhorn_solver="ott")
_hybrid = jax.jit(lambda x, y: costs.hybrid(x, y, REF))
_hybrid_sum = jax.jit(lambda x, y: costs.hybrid(x, y, REF_SUM))
_hybrid_sq = jax.jit(lambda x, y: costs.hybrid(x, y, REF_SQ))
_hybrid_paper = jax.jit(lambda x, y: costs.hybrid(x, y, PAPER))
_hybrid_mean_b = jax.jit(jax.vmap(lambda x, y: costs.hybrid(x, y, REF)))

_grad_chamfer = jax.jit(jax.grad(costs.chamfer))
_grad_chamfer_mean = jax.jit(jax.grad(costs.chamfer_mean), static_argnames="squared")
_grad_emd_sum = jax.jit(jax.grad(lambda x, y: costs.sinkhorn_emd(x, y, reduction="sum")))
_grad_hybrid = jax.jit(jax.grad(lambda x, y: costs.hybrid(x, y, REF)))
_grad_hybrid_default = jax.jit(jax.grad(lambda x, y: costs.hybrid(x, y, costs.CostConfig())))
_grad_hybrid_paper = jax.jit(jax.grad(lambda x, y: costs.hybrid(x, y, PAPER)))


# ---------------------------------------------------------------------------
# Data and float64 NumPy references (independent of soijax.costs).
# ---------------------------------------------------------------------------


def _loop(rng, n, radius, noise, shift=(0.0, 0.0, 0.0)):
    """n particles on a noisy horizontal circle (a rope loop), (n, 3) float32."""
    t = rng.uniform(0.0, 2.0 * np.pi, n)
    p = np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros(n)], axis=1)
    return (p + noise * rng.normal(size=p.shape) + np.asarray(shift)).astype(np.float32)


def _loops(seed, batch, n, radius, noise, shift):
    rng = np.random.default_rng(seed)
    x = np.stack([_loop(rng, n, radius, noise) for _ in range(batch)])
    y = np.stack([_loop(rng, n, radius, noise, shift) for _ in range(batch)])
    return x, y


def _np_chamfer(x, y, squared=True):
    """Brute-force double loop: sum_x min_y D + sum_y min_x D, D = |x-y|^2 (squared) or |x-y|."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    dist = (
        (lambda a, b: float(np.sum((a - b) ** 2))) if squared else (lambda a, b: float(np.sqrt(np.sum((a - b) ** 2))))
    )
    a = sum(min(dist(xi, yj) for yj in y) for xi in x)
    b = sum(min(dist(xi, yj) for xi in x) for yj in y)
    return a + b


def _np_chamfer_mean(x, y, squared):
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    d = np.linalg.norm(x[:, None] - y[None], axis=-1)
    if squared:
        d = d**2
    return 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())


def _brute_emd(x, y):
    """Per-point exact EMD by enumerating every permutation (small n only)."""
    d = np.linalg.norm(np.asarray(x, np.float64)[:, None] - np.asarray(y, np.float64)[None], axis=-1)
    n = len(x)
    return min(d[np.arange(n), list(p)].sum() for p in itertools.permutations(range(n))) / n


def _fd_grad(f, x, h=1e-6):
    """Central finite differences of a float64 host function f(x) -> float."""
    x = np.asarray(x, np.float64)
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = h
        g[idx] = (f(x + e) - f(x - e)) / (2 * h)
    return g


def _rel_err(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.linalg.norm(a - b) / np.linalg.norm(b)


@pytest.fixture(scope="module")
def cloud_pair():
    """Generic (16, 3) / (20, 3) clouds in the unit cube, different sizes."""
    rng = np.random.default_rng(0)
    return rng.uniform(size=(16, 3)).astype(np.float32), rng.uniform(size=(20, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def equal_pair():
    """Generic equal-size (16, 3) clouds in the unit cube."""
    rng = np.random.default_rng(1)
    return rng.uniform(size=(16, 3)).astype(np.float32), rng.uniform(size=(16, 3)).astype(np.float32)


# ---------------------------------------------------------------------------
# Chamfer
# ---------------------------------------------------------------------------


def test_chamfer_matches_brute_force_different_sizes(cloud_pair):
    x, y = cloud_pair
    np.testing.assert_allclose(float(_chamfer(x, y)), _np_chamfer(x, y), rtol=1e-5)
    # Symmetric in its arguments although the sets differ in size.
    np.testing.assert_allclose(float(_chamfer(y, x)), _np_chamfer(x, y), rtol=1e-5)


@pytest.mark.parametrize("squared", [True, False])
def test_chamfer_mean_matches_numpy(cloud_pair, squared):
    x, y = cloud_pair
    got = float(_chamfer_mean(x, y, squared=squared))
    np.testing.assert_allclose(got, _np_chamfer_mean(x, y, squared), rtol=1e-5)


def test_euclidean_chamfer_matches_brute_force_unsquared_distances(cloud_pair):
    # per-point nearest-neighbour Euclidean distances (not squared), summed and averaged
    x, y = cloud_pair
    a, b = np.asarray(x, np.float64), np.asarray(y, np.float64)
    nn_x = [min(np.sqrt(np.sum((p - q) ** 2)) for q in b) for p in a]  # each x to its nearest y
    nn_y = [min(np.sqrt(np.sum((p - q) ** 2)) for p in a) for q in b]
    np.testing.assert_allclose(float(costs.chamfer(x, y, squared=False)), sum(nn_x) + sum(nn_y), rtol=1e-5)
    np.testing.assert_allclose(_np_chamfer(x, y, squared=False), sum(nn_x) + sum(nn_y), rtol=1e-12)
    brute_mean = 0.5 * (np.mean(nn_x) + np.mean(nn_y))
    np.testing.assert_allclose(float(_chamfer_mean(x, y, squared=False)), brute_mean, rtol=1e-5)
    # the default hybrid cost's Chamfer term is this one, in either reduction; the squared one is unchanged
    np.testing.assert_allclose(float(costs.hybrid(x, y, costs.CostConfig(beta=0.0))), 0.15 * brute_mean, rtol=1e-5)
    np.testing.assert_allclose(
        float(costs.hybrid(x, y, costs.CostConfig(beta=0.0, reduction="sum"))),
        0.15 * (sum(nn_x) + sum(nn_y)),
        rtol=1e-5,
    )
    np.testing.assert_allclose(
        float(costs.hybrid(x, y, costs.CostConfig(beta=0.0, chamfer="squared"))),
        0.15 * _np_chamfer_mean(x, y, True),
        rtol=1e-5,
    )
    np.testing.assert_allclose(
        float(costs.hybrid(x, y, costs.CostConfig.paper_literal(beta=0.0))), 0.15 * _np_chamfer(x, y), rtol=1e-5
    )


def test_chamfer_zero_for_identical_sets(cloud_pair):
    x, _ = cloud_pair
    assert float(_chamfer(x, x)) == 0.0
    assert float(_chamfer_mean(x, x, squared=False)) == 0.0


# ---------------------------------------------------------------------------
# Exact EMD (host)
# ---------------------------------------------------------------------------


def test_exact_emd_matches_permutation_brute_force():
    rng = np.random.default_rng(2)
    for _ in range(3):
        x, y = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
        ref = _brute_emd(x, y)
        np.testing.assert_allclose(costs.exact_emd(x, y), ref, rtol=1e-12)
        np.testing.assert_allclose(costs.exact_emd(x, y, reduction="sum"), 6 * ref, rtol=1e-12)
        lam = costs.exact_assignment(x, y)
        assert sorted(lam.tolist()) == list(range(6))
        np.testing.assert_allclose(np.linalg.norm(x - y[lam], axis=1).mean(), ref, rtol=1e-12)


def test_exact_emd_recovers_a_permutation():
    rng = np.random.default_rng(3)
    x = rng.uniform(size=(20, 3))
    perm = rng.permutation(20)
    assert costs.exact_emd(x, x[perm]) == 0.0
    np.testing.assert_array_equal(perm[costs.exact_assignment(x, x[perm])], np.arange(20))


@pytest.mark.parametrize("fn", [costs.exact_emd, costs.exact_assignment, costs.geodesic_distance, costs.hybrid_metric])
def test_host_metrics_reject_bad_input(fn):
    x = np.zeros((5, 3))
    with pytest.raises(ValueError, match="same number"):
        fn(x, np.zeros((6, 3)))
    bad = x.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fn(bad, x)
    with pytest.raises(ValueError, match="empty"):
        fn(np.zeros((0, 3)), np.zeros((0, 3)))


def test_hybrid_metric_in_metres():
    rng = np.random.default_rng(4)
    x, y = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    ref = 0.15 * _np_chamfer_mean(x, y, squared=False) + 0.85 * _brute_emd(x, y)
    np.testing.assert_allclose(costs.hybrid_metric(x, y), ref, rtol=1e-12)
    # A length: scaling the scene scales the metric.
    np.testing.assert_allclose(costs.hybrid_metric(100 * x, 100 * y), 100 * ref, rtol=1e-12)


# ---------------------------------------------------------------------------
# Sinkhorn EMD accuracy (defaults: epsilon=1e-3 m, 100 iterations)
# ---------------------------------------------------------------------------


def _assert_within(batch_x, batch_y, got, rtol):
    ref = np.array([costs.exact_emd(a, b) for a, b in zip(batch_x, batch_y)])
    rel = np.abs(np.asarray(got) - ref) / ref
    assert rel.max() < rtol, (rel, ref)


def test_sinkhorn_emd_unit_cube_within_2_percent():
    rng = np.random.default_rng(5)
    x = rng.uniform(size=(4, 32, 3)).astype(np.float32)
    y = rng.uniform(size=(4, 32, 3)).astype(np.float32)
    _assert_within(x, y, _emd_mean_b(x, y, 1e-3), 0.02)


@pytest.mark.parametrize(
    "radius, noise, shift",
    [
        (0.3, 0.02, (0.0, 0.0, 0.0)),  # 0.3 m loops, interleaved
        (0.3, 0.02, (0.05, 0.02, 0.0)),  # 0.3 m loops, offset 5 cm
        (0.15, 0.01, (0.0, 0.0, 0.0)),  # cm scale: 0.15 m loop, 1 cm noise
        (0.15, 0.01, (0.01, 0.02, 0.0)),
    ],
)
def test_sinkhorn_emd_loops_within_2_percent(radius, noise, shift):
    x, y = _loops(6, 4, 64, radius, noise, shift)
    _assert_within(x, y, _emd_mean_b(x, y, 1e-3), 0.02)


def test_sinkhorn_emd_absolute_epsilon_is_scale_equivariant():
    # Same scene in centimetres with epsilon in centimetres: exactly 100x.
    # (A relative epsilon would not scale like this.)
    x, y = _loops(7, 4, 64, 0.15, 0.01, (0.01, 0.0, 0.0))
    metres = np.asarray(_emd_mean_b(x, y, 1e-3))
    cm = np.asarray(_emd_mean_b(100 * x, 100 * y, 0.1))
    np.testing.assert_allclose(cm, 100 * metres, rtol=2e-3)
    _assert_within(100 * x, 100 * y, cm, 0.02)
    # A 10 cm epsilon on the metre scene is far too blurry: the test can
    # tell epsilon values apart.  A far too sharp one must stay finite.
    too_blurry = np.asarray(_emd_mean_b(x, y, 0.1))
    assert np.max(np.abs(too_blurry / metres - 1)) > 0.05
    assert np.all(np.isfinite(np.asarray(_emd_mean_b(100 * x, 100 * y, 1e-4))))


def test_plain_sinkhorn_is_not_enough_at_100_iterations():
    # Documents why sinkhorn_plan anneals and over-relaxes by default.
    x, y = _loops(6, 4, 64, 0.3, 0.02, (0.0, 0.0, 0.0))
    plain = jax.jit(jax.vmap(lambda a, b: costs.sinkhorn_emd(a, b, reduction="mean", anneal=1.0, relaxation=1.0)))(x, y)
    ref = np.array([costs.exact_emd(a, b) for a, b in zip(x, y)])
    assert np.max(np.abs(np.asarray(plain) / ref - 1)) > 0.05


def _np_sinkhorn_plan(x, y, eps, iterations, anneal, relaxation):
    """float64 re-implementation of the annealed, over-relaxed log-Sinkhorn."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    c = np.linalg.norm(x[:, None] - y[None], axis=-1)
    n, m = c.shape
    f, g = np.zeros(n), np.zeros(m)
    decay = (1.0 / anneal) ** (1.0 / (0.7 * iterations))

    def lse(a, axis):
        mx = a.max(axis=axis, keepdims=True)
        return (mx + np.log(np.exp(a - mx).sum(axis=axis, keepdims=True))).squeeze(axis)

    for it in range(iterations):
        e = eps * max(anneal * decay**it, 1.0)
        g_new = e * np.log(1.0 / m) - e * lse((f[:, None] - c) / e, axis=0)
        g = (1 - relaxation) * g + relaxation * g_new
        f_new = e * np.log(1.0 / n) - e * lse((g[None, :] - c) / e, axis=1)
        f = (1 - relaxation) * f + relaxation * f_new
    # Final plain f-update at the target epsilon: rows sum to 1/n.
    f = eps * np.log(1.0 / n) - eps * lse((g[None, :] - c) / eps, axis=1)
    return np.exp((f[:, None] + g[None, :] - c) / eps)


def test_sinkhorn_plan_runs_exactly_the_requested_iterations():
    # 25 is not a multiple of ott's default inner_iterations (10), which
    # would silently run 20: the plan must match a float64 25-iteration
    # re-implementation (same update order, schedule and relaxation as ott).
    rng = np.random.default_rng(8)
    x = rng.uniform(size=(8, 3)).astype(np.float32)
    y = rng.uniform(size=(8, 3)).astype(np.float32)
    got = np.asarray(jax.jit(lambda a, b: costs.sinkhorn_plan(a, b, epsilon=0.02, iterations=25))(x, y))
    ref25 = _np_sinkhorn_plan(x, y, 0.02, 25, 30.0, 1.7)
    np.testing.assert_allclose(got, ref25, atol=2e-5)  # float32 vs float64
    # The check can tell one iteration apart (observed 5e-4) and 20 (5e-3).
    for other in (20, 24, 26):
        assert np.abs(_np_sinkhorn_plan(x, y, 0.02, other, 30.0, 1.7) - ref25).max() > 1e-4
    assert got.shape == (8, 8)


@pytest.mark.parametrize("anneal, relaxation, n, m", [(30.0, 1.7, 64, 64), (1.0, 1.0, 24, 40), (10.0, 1.5, 40, 24)])
def test_fused_sinkhorn_equals_ott_solver(anneal, relaxation, n, m):
    rng = np.random.default_rng(12)
    x = (0.15 * rng.normal(size=(n, 3))).astype(np.float32)
    y = (0.15 * rng.normal(size=(m, 3)) + 0.03).astype(np.float32)
    plans = {
        s: np.asarray(jax.jit(lambda a, b, s=s: costs.sinkhorn_plan(a, b, 2e-3, 30, anneal, relaxation, s))(x, y))
        for s in ("ott", "fused")
    }
    ref = _np_sinkhorn_plan(x, y, 2e-3, 30, anneal, relaxation) if anneal > 1 else None
    scale = plans["ott"].max()
    np.testing.assert_allclose(plans["fused"], plans["ott"], atol=2e-3 * scale)
    if ref is not None:  # both follow the float64 re-implementation
        np.testing.assert_allclose(plans["fused"], ref, atol=2e-3 * scale)
    with pytest.raises(ValueError, match="solver"):
        costs.sinkhorn_plan(x, y, solver="pot")


def _scaling_cases():
    """Scenes where one kernel for both half-steps could underflow: far apart, large, random."""
    rng = np.random.default_rng(21)
    t = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    loop = np.stack([0.15 * np.cos(t), 0.15 * np.sin(t), 0 * t], -1)
    yield "30 cm apart", loop, loop * [0.6, 1.2, 1] + [0.3, 0.0, 0.05]
    yield "0.3 m loops", 2 * loop, 2 * loop[:40] * [0.5, 1.3, 1] + 0.02 * rng.normal(size=(40, 3))
    yield "unit cubes", rng.uniform(size=(48, 3)), rng.uniform(size=(64, 3))


@pytest.mark.parametrize("epsilon, iterations, anneal", [(2e-3, 30, 30.0), (1e-3, 100, 30.0), (5e-3, 10, 10.0)])
def test_fused_sinkhorn_is_the_log_domain_iteration(epsilon, iterations, anneal):
    """``fused`` (one kernel, matrix scalings) runs the log-domain updates of ``log``: same plan."""
    for name, x, y in _scaling_cases():
        x, y = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
        plans = {
            s: np.asarray(
                jax.jit(lambda a, b, s=s: costs.sinkhorn_plan(a, b, epsilon, iterations, anneal, 1.7, s))(x, y)
            )
            for s in ("fused", "log")
        }
        assert np.all(np.isfinite(plans["fused"])), name
        np.testing.assert_allclose(plans["fused"], plans["log"], atol=3e-4 / len(x), err_msg=name)
        emd = {s: float(jnp.sum(plans[s] * costs._dists(x, y))) for s in plans}
        assert abs(emd["fused"] / emd["log"] - 1) < 2e-5, (name, emd)
        # a 10 % larger ε is told apart, so the comparison can fail
        other = np.asarray(costs.sinkhorn_plan(x, y, 1.1 * epsilon, iterations, anneal, 1.7, "log"))
        assert np.abs(other - plans["log"]).max() > 10 * np.abs(plans["fused"] - plans["log"]).max(), name


def test_fused_sinkhorn_falls_back_where_one_kernel_would_underflow():
    """No annealing (or no iteration left at the target ε): the log-domain iterations, exactly."""
    _, x, y = list(_scaling_cases())[2]
    x, y = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
    for iterations, anneal in ((1, 30.0), (20, 1.0)):
        got = costs.sinkhorn_plan(x, y, 2e-3, iterations, anneal, 1.7, "fused")
        ref = costs.sinkhorn_plan(x, y, 2e-3, iterations, anneal, 1.7, "log")
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))


def test_fused_sinkhorn_emd_within_2_percent_of_exact():
    x, y = _loops(6, 4, 64, 0.15, 0.01, (0.01, 0.02, 0.0))
    emd = jax.jit(jax.vmap(lambda a, b: costs.sinkhorn_emd(a, b, 1e-3, 100, "mean", solver="fused")))
    _assert_within(x, y, emd(x, y), 0.02)


def test_sinkhorn_plan_marginals():
    x, y = _loops(9, 1, 64, 0.15, 0.01, (0.0, 0.0, 0.0))
    plan = np.asarray(jax.jit(costs.sinkhorn_plan)(x[0], y[0]))
    assert np.all(plan >= 0)
    np.testing.assert_allclose(plan.sum(axis=1), 1 / 64, rtol=1e-4)
    np.testing.assert_allclose(plan.sum(axis=0), 1 / 64, atol=0.1 / 64)


# ---------------------------------------------------------------------------
# Reductions and hybrid composition
# ---------------------------------------------------------------------------


def test_reductions_and_hybrid_composition():
    x, y = _loops(10, 1, 64, 0.15, 0.01, (0.02, 0.0, 0.0))
    x, y = x[0], y[0]
    mean = float(_emd_mean(x, y, 1e-3))
    total = float(_emd_sum(x, y))
    np.testing.assert_allclose(total, 64 * mean, rtol=1e-5)
    # default chamfer="euclidean": per-point lengths, metres
    np.testing.assert_allclose(
        float(_hybrid_sum(x, y)),
        0.15 * _np_chamfer(x, y, squared=False) + 0.85 * total,
        rtol=1e-4,
    )
    np.testing.assert_allclose(
        float(_hybrid(x, y)),
        0.15 * _np_chamfer_mean(x, y, False) + 0.85 * mean,
        rtol=1e-4,
    )
    # chamfer="squared": the cost as it was before the field existed, unchanged
    np.testing.assert_allclose(
        float(_hybrid_sq(x, y)),
        0.15 * _np_chamfer_mean(x, y, True) + 0.85 * mean,
        rtol=1e-4,
    )
    with pytest.raises(ValueError):
        costs.sinkhorn_emd(x, y, reduction="max")


def test_paper_literal_is_the_summed_formula():
    # the paper as written: alpha * sum of squared NN distances (both ways) + beta * sum_i |x_i - lambda(x_i)|
    x, y = _loops(10, 1, 64, 0.15, 0.01, (0.02, 0.0, 0.0))
    x, y = x[0], y[0]
    assert PAPER.chamfer == "squared" and PAPER.reduction == "sum" and PAPER.sinkhorn_iterations == 100
    assert costs.CostConfig.paper_literal() == costs.CostConfig(chamfer="squared", reduction="sum")
    d = np.linalg.norm(x.astype(np.float64)[:, None] - y.astype(np.float64)[None], axis=-1)
    cd_sum = np.sum(d.min(axis=1) ** 2) + np.sum(d.min(axis=0) ** 2)
    np.testing.assert_allclose(
        float(_hybrid_paper(x, y)), 0.15 * cd_sum + 0.85 * costs.exact_emd(x, y, "sum"), rtol=0.02
    )  # the Sinkhorn EMD's tolerance (module docstring)
    np.testing.assert_allclose(float(_hybrid_paper(x, y)), 0.15 * cd_sum + 0.85 * float(_emd_sum(x, y)), rtol=1e-5)


def test_default_hybrid_cost_is_a_length():
    # metres: scaling both sets by s scales the cost by s (within the Sinkhorn's tolerance at a fixed,
    # absolute epsilon; exactly when epsilon scales too); the squared Chamfer does not
    x, y = _loops(14, 4, 64, 0.15, 0.01, (0.02, 0.0, 0.0))
    cfg = costs.CostConfig()
    run = lambda c: jax.jit(jax.vmap(lambda a, b: costs.hybrid(a, b, c)))  # noqa: E731
    base = np.asarray(run(cfg)(x, y), np.float64)
    for s in (0.5, 2.0):
        scaled = np.asarray(run(cfg)(s * x, s * y), np.float64)
        # 5 %: at s = 0.5 the fixed 2 mm epsilon adds ~3 % entropic bias (measured; module docstring)
        np.testing.assert_allclose(scaled, s * base, rtol=0.05)
        exact = np.asarray(run(dataclasses.replace(cfg, sinkhorn_epsilon=s * cfg.sinkhorn_epsilon))(s * x, s * y))
        np.testing.assert_allclose(exact, s * base, rtol=1e-4)
    sq = dataclasses.replace(cfg, alpha=1.0, beta=0.0, chamfer="squared")
    np.testing.assert_allclose(np.asarray(run(sq)(2 * x, 2 * y)), 4 * np.asarray(run(sq)(x, y)), rtol=1e-5)


def test_hybrid_follows_its_cost_config():
    x, y = _loops(10, 1, 64, 0.15, 0.01, (0.02, 0.0, 0.0))
    x, y = x[0], y[0]
    cfg = costs.CostConfig(alpha=0.4, beta=0.25, sinkhorn_epsilon=3e-3, sinkhorn_iterations=20, sinkhorn_solver="fused")
    emd = costs.sinkhorn_emd(x, y, 3e-3, 20, "mean", solver="fused")
    np.testing.assert_allclose(
        float(jax.jit(lambda a, b: costs.hybrid(a, b, cfg))(x, y)),
        0.4 * _np_chamfer_mean(x, y, False) + 0.25 * float(emd),
        rtol=1e-5,
    )
    only_cd = dataclasses.replace(cfg, beta=0.0)
    np.testing.assert_allclose(float(costs.hybrid(x, y, only_cd)), 0.4 * _np_chamfer_mean(x, y, False), rtol=1e-5)
    only_sq = dataclasses.replace(only_cd, chamfer="squared")
    np.testing.assert_allclose(float(costs.hybrid(x, y, only_sq)), 0.4 * _np_chamfer_mean(x, y, True), rtol=1e-5)


def test_cost_config_defaults_are_the_planners():
    # the planner's fused 30 iterations and the Euclidean Chamfer; TrainConfig's default cost is the same
    assert costs.CostConfig() == costs.CostConfig(0.15, 0.85, 2e-3, 30, "fused", None, "mean", "euclidean")
    assert costs.CostConfig().alpha == costs.ALPHA and costs.CostConfig().beta == costs.BETA
    cfg = costs.CostConfig(sinkhorn_unroll=True, reduction="sum")
    assert costs.CostConfig.from_dict(cfg.to_dict()) == cfg
    for chamfer in costs.CHAMFERS:
        cfg = costs.CostConfig(chamfer=chamfer)
        assert costs.CostConfig.from_dict(cfg.to_dict()) == cfg


def test_cost_config_from_dict_reads_a_record_without_chamfer_as_squared():
    # every cost recorded before the field existed was trained with the squared Chamfer
    old = {
        k: v
        for k, v in costs.CostConfig(sinkhorn_iterations=50, sinkhorn_solver="ott").to_dict().items()
        if k != "chamfer"
    }
    assert costs.CostConfig.from_dict(old) == costs.CostConfig(
        sinkhorn_iterations=50, sinkhorn_solver="ott", chamfer="squared"
    )
    assert costs.CostConfig.from_dict({}) == costs.CostConfig(chamfer="squared")
    assert costs.CostConfig.from_dict({"chamfer": "euclidean"}) == costs.CostConfig()


@pytest.mark.parametrize(
    "field, value",
    [
        ("sinkhorn_epsilon", 0.0),
        ("sinkhorn_epsilon", -1e-3),
        ("sinkhorn_epsilon", float("nan")),
        ("sinkhorn_iterations", 0),
        ("sinkhorn_iterations", 2.5),
        ("sinkhorn_solver", "pot"),
        ("reduction", "max"),
        ("alpha", -0.1),
        ("beta", float("nan")),
        ("chamfer", "l1"),
        ("chamfer", None),
    ],
)
def test_cost_config_refuses_a_bad_value_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"CostConfig.{field}"):
        costs.CostConfig(**{field: value})


def test_cost_config_refuses_a_zero_cost():
    with pytest.raises(ValueError, match="alpha and CostConfig.beta are both 0"):
        costs.CostConfig(alpha=0.0, beta=0.0)
    with pytest.raises(ValueError, match="unknown keys"):
        costs.CostConfig.from_dict({"alpha": 0.1, "gamma": 1.0})


# ---------------------------------------------------------------------------
# Gradients vs central finite differences of float64 references
# ---------------------------------------------------------------------------


def test_grad_chamfer(cloud_pair):
    x, y = cloud_pair
    fd = _fd_grad(lambda a: _np_chamfer(a, y), x)
    assert _rel_err(_grad_chamfer(x, y), fd) < 1e-4


@pytest.mark.parametrize("squared", [True, False])
def test_grad_chamfer_mean(cloud_pair, squared):
    x, y = cloud_pair
    fd = _fd_grad(lambda a: _np_chamfer_mean(a, y, squared), x)
    assert _rel_err(_grad_chamfer_mean(x, y, squared=squared), fd) < 1e-4


def test_grad_sinkhorn_emd_is_envelope_gradient_of_exact_emd(equal_pair):
    # Envelope gradient of the entropic plan vs FD of the EXACT EMD (sum):
    # they agree when the plan is close to the optimal bijection.
    x, y = equal_pair
    fd = _fd_grad(lambda a: costs.exact_emd(a, y, reduction="sum"), x)
    got = np.asarray(_grad_emd_sum(x, y))
    assert _rel_err(got, fd) < 0.05
    # Per point the exact gradient is a unit vector; so is the envelope one.
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=0.05)


def test_grad_hybrid(equal_pair):
    x, y = equal_pair

    def ref(a):
        return 0.15 * _np_chamfer_mean(a, y, False) + 0.85 * costs.exact_emd(a, y)

    assert _rel_err(_grad_hybrid(x, y), _fd_grad(ref, x)) < 0.05


@pytest.mark.parametrize("anneal, relaxation", [(30.0, 1.7), (1.0, 1.0)])
def test_fused_hybrid_loss_and_gradient_equal_ott(anneal, relaxation):
    # training took ott's solver before TrainConfig's cost became the planner's fused one: the loss
    # and its gradient (what the optimiser sees) agree to float rounding, on the training settings
    x, y = _loops(15, 4, 64, 0.15, 0.01, (0.01, 0.02, 0.0))
    x = x + 0.003 * np.random.default_rng(16).normal(size=x.shape).astype(np.float32)

    def f(solver):
        def one(a, b):
            cd = costs.chamfer_mean(a, b, squared=False)
            emd = costs.sinkhorn_emd(a, b, 2e-3, 30, "mean", anneal, relaxation, solver)
            return 0.15 * cd + 0.85 * emd

        return jax.jit(jax.vmap(jax.value_and_grad(one)))

    (v_ott, g_ott), (v_fused, g_fused) = f("ott")(x, y), f("fused")(x, y)
    np.testing.assert_allclose(np.asarray(v_fused), np.asarray(v_ott), rtol=1e-4)
    for a, b in zip(np.asarray(g_fused), np.asarray(g_ott)):
        assert _rel_err(a, b) < 1e-3
    # the library's own default cost is this fused loss, and the ott variant of it is the same
    default = jax.jit(jax.vmap(jax.value_and_grad(lambda a, b: costs.hybrid(a, b, costs.CostConfig()))))
    if anneal == 30.0:
        v, g = default(x, y)
        np.testing.assert_allclose(np.asarray(v), np.asarray(v_fused), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(g), np.asarray(g_fused), atol=1e-6)


def test_gradients_finite_at_coincident_points(equal_pair):
    x, _ = equal_pair
    y = x.copy()
    y[3:] += 0.1  # first three points coincide exactly
    for g in (
        _grad_chamfer(x, y),
        _grad_chamfer_mean(x, y, squared=False),
        _grad_chamfer_mean(x, x, squared=False),
        _grad_emd_sum(x, x),
        _grad_emd_sum(x, y),
        _grad_hybrid(x, x),
        _grad_hybrid(x, y),
        _grad_hybrid_default(x, x),  # the default, Euclidean Chamfer: safe_sqrt at zero distances
        _grad_hybrid_default(x, y),
        _grad_hybrid_paper(x, y),
    ):
        assert np.all(np.isfinite(np.asarray(g)))


# ---------------------------------------------------------------------------
# jit / vmap
# ---------------------------------------------------------------------------


def test_jit_equals_eager(cloud_pair, equal_pair):
    x, y = cloud_pair
    np.testing.assert_allclose(float(_chamfer(x, y)), float(costs.chamfer(x, y)), rtol=1e-6)
    np.testing.assert_allclose(
        float(_chamfer_mean(x, y, squared=False)), float(costs.chamfer_mean(x, y, squared=False)), rtol=1e-6
    )
    x, y = equal_pair
    np.testing.assert_allclose(
        float(_emd_mean(x, y, 1e-3)), float(costs.sinkhorn_emd(x, y, reduction="mean")), rtol=1e-4
    )


def test_vmap_equals_loop():
    x, y = _loops(11, 4, 64, 0.15, 0.01, (0.01, 0.0, 0.0))
    batched = np.asarray(_hybrid_mean_b(x, y))
    looped = np.array([float(_hybrid(a, b)) for a, b in zip(x, y)])
    np.testing.assert_allclose(batched, looped, rtol=1e-4)
    np.testing.assert_allclose(
        np.asarray(_emd_mean_b(x, y, 1e-3)),
        [float(_emd_mean(a, b, 1e-3)) for a, b in zip(x, y)],
        rtol=1e-4,
    )
    cd = jax.jit(jax.vmap(costs.chamfer))(x, y)
    np.testing.assert_allclose(np.asarray(cd), [_np_chamfer(a, b) for a, b in zip(x, y)], rtol=1e-4)


# ---------------------------------------------------------------------------
# Geodesic distance (host)
# ---------------------------------------------------------------------------


def _circle(angles, radius):
    return np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros_like(angles)], axis=1)


def test_geodesic_equals_emd_when_segments_are_edges():
    # Dense circle and the same circle rotated by 0.3 spacing: every x_i is
    # matched to its rotated copy, a direct kNN edge, so GD == EMD (chords).
    n, r = 64, 0.15
    theta = 2 * np.pi * np.arange(n) / n
    phi = 0.3 * 2 * np.pi / n
    x, y = _circle(theta, r), _circle(theta + phi, r)
    emd = costs.exact_emd(x, y)
    np.testing.assert_allclose(emd, 2 * r * np.sin(phi / 2), rtol=1e-9)
    np.testing.assert_allclose(costs.geodesic_distance(x, y), emd, rtol=1e-9)


def test_geodesic_follows_the_loop():
    # X: half circle, Y: X rotated by pi -> the union is a dense full circle.
    # GD must equal the arc length R * (angle between matched points) while
    # the EMD is the (much shorter) chord.
    n, r = 64, 0.15
    theta = np.pi * (np.arange(n) + 0.5) / n
    x, y = _circle(theta, r), _circle(theta + np.pi, r)
    lam = costs.exact_assignment(x, y)
    dtheta = np.abs(theta - (theta[lam] + np.pi)) % (2 * np.pi)
    arc = r * np.minimum(dtheta, 2 * np.pi - dtheta)
    chord = 2 * r * np.sin(np.minimum(dtheta, 2 * np.pi - dtheta) / 2)
    emd = costs.exact_emd(x, y)
    np.testing.assert_allclose(emd, chord.mean(), rtol=1e-9)
    gd = costs.geodesic_distance(x, y)
    np.testing.assert_allclose(gd, arc.mean(), rtol=5e-3)
    assert gd > 1.1 * emd


def test_geodesic_disconnected_falls_back_to_euclidean():
    # Two far-apart clusters: with k=3 no kNN edge joins them.
    rng = np.random.default_rng(12)
    x = rng.normal(scale=0.01, size=(10, 3))
    y = rng.normal(scale=0.01, size=(10, 3)) + np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(costs.geodesic_distance(x, y, k=3), costs.exact_emd(x, y), rtol=1e-12)


def test_geodesic_at_least_emd_on_noisy_loops():
    x, y = _loops(13, 4, 64, 0.15, 0.01, (0.03, 0.0, 0.0))
    for a, b in zip(x, y):
        assert costs.geodesic_distance(a, b) >= costs.exact_emd(a, b)
    assert costs.geodesic_distance(x[0], x[0]) == 0.0
