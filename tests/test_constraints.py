"""The bimanual constraints: ``project`` always lands in the feasible set, is minimal where
it can be (feasible actions pass unchanged), cuts adversarial translations at the
bounds, has finite gradients, and ``feasible_fraction`` matches a brute-force scan.

Every check is made twice: by the library's host-side :func:`is_feasible` and by an
independent float64 numpy computation (including the whole straight-line motion, not
only its end point, since the grippers move along the segment).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax import constraints as cons
from soijax.constraints import Bounds, action_norm, feasible_fraction, is_feasible, project, project_sequence

# explicit (not the package defaults, which may be retuned): the geometry below is built for these
BOUNDS = Bounds(eps=0.03, d_lb=0.12, d_ub=0.40, rot_radius=0.1)
N = 3000  # random cases per batch
TOL = 1e-6  # relative slack on the bounds (float32 arithmetic inside, float64 checks)


# ---------------------------------------------------------------------------- helpers


def _unit(rng, n, d=3):
    v = rng.normal(size=(n, d))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _grippers_at(rng, dist):
    """(n, 2, 4) gripper poses with the given distances (n,) in random directions."""
    dist = np.asarray(dist, np.float64)
    n = dist.shape[0]
    centre = rng.uniform(-0.3, 0.3, size=(n, 3)) + np.array([0.0, 0.0, 0.5])
    u = _unit(rng, n)
    g = np.zeros((n, 2, 4))
    g[:, 0, :3] = centre + 0.5 * dist[:, None] * u
    g[:, 1, :3] = centre - 0.5 * dist[:, None] * u
    g[:, :, 3] = rng.uniform(-np.pi, np.pi, size=(n, 2))
    return g


def _random_grippers(rng, n, bounds=BOUNDS):
    """Distances uniform in [d_lb, d_ub], a third of them exactly at one of the bounds."""
    d = rng.uniform(bounds.d_lb, bounds.d_ub, size=n)
    k = n // 6
    d[:k] = bounds.d_lb
    d[k : 2 * k] = bounds.d_ub
    return _grippers_at(rng, d)


def _random_actions(rng, n, bounds=BOUNDS, max_scale=10.0):
    """Actions whose weighted norm is spread over (0, max_scale·eps], some exactly eps."""
    w = bounds.weights
    v = rng.normal(size=(n, 8))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    scale = bounds.eps * np.exp(rng.uniform(np.log(1e-3), np.log(max_scale), size=n))
    scale[: n // 10] = bounds.eps
    a = v * scale[:, None] / w
    # pure separation / approach moves, the hardest ones for the distance bound
    k = n // 10
    sep = np.zeros((k, 8))
    rng_dir = rng.choice([-1.0, 1.0], size=k)[:, None]
    sep_dir = _unit(rng, k)
    sep[:, :3] = rng_dir * sep_dir
    sep[:, 4:7] = -rng_dir * sep_dir
    a[-k:] = sep * scale[-k:, None]
    return a


def _dist_path_np(bounds, g, a):
    """float64 (end distance, min distance along the segment, weighted norm) of action a from g."""
    g = np.asarray(g, np.float64)
    a = np.asarray(a, np.float64).reshape(2, 4)
    r = g[0, :3] - g[1, :3]
    v = a[0, :3] - a[1, :3]
    c0, c1, c2 = r @ r, 2 * r @ v, v @ v
    s_min = np.clip(-c1 / (2 * c2), 0.0, 1.0) if c2 > 0 else 0.0
    q = lambda s: c0 + c1 * s + c2 * s * s  # noqa: E731
    d_end = np.sqrt(max(q(1.0), 0.0))
    d_min = np.sqrt(max(min(q(0.0), q(1.0), q(s_min)), 0.0))
    return d_end, d_min, np.linalg.norm(a.reshape(8) * bounds.weights)


def _check_feasible_np(bounds, g, a):
    d_end, d_min, n = _dist_path_np(bounds, g, a)
    # the maximum of a convex quadratic on the segment is at an end point
    return n <= bounds.eps * (1 + TOL) and d_end <= bounds.d_ub * (1 + TOL) and d_min >= bounds.d_lb * (1 - TOL)


@pytest.fixture(scope="module")
def project_batch():
    return jax.jit(jax.vmap(lambda g, a: project(BOUNDS, g, a)))


@pytest.fixture(scope="module")
def fraction_batch():
    return jax.jit(jax.vmap(lambda g, a: feasible_fraction(BOUNDS, g, a)))


# ---------------------------------------------------------------------------- project


def test_project_random_always_feasible(project_batch):
    rng = np.random.default_rng(0)
    g = _random_grippers(rng, N)
    a = _random_actions(rng, N)
    p = np.asarray(project_batch(jnp.asarray(g, jnp.float32), jnp.asarray(a, jnp.float32)))
    assert np.all(np.isfinite(p))
    g32 = np.asarray(jnp.asarray(g, jnp.float32), np.float64)  # the poses project actually saw
    bad_lib = [i for i in range(N) if not is_feasible(BOUNDS, g32[i], p[i][None])]
    bad_np = [i for i in range(N) if not _check_feasible_np(BOUNDS, g32[i], p[i])]
    assert not bad_lib, f"is_feasible rejects {len(bad_lib)} projected actions, e.g. case {bad_lib[:5]}"
    assert not bad_np, f"numpy check rejects {len(bad_np)} projected actions, e.g. case {bad_np[:5]}"
    # and the batch really exercised both constraints: many inputs were infeasible
    too_long = np.linalg.norm(a * BOUNDS.weights, axis=-1) > BOUNDS.eps
    clipped = np.asarray(jax.vmap(lambda x: cons.clip_norm(BOUNDS, x))(jnp.asarray(a, jnp.float32)), np.float64)
    dist_cut = np.array([not _check_feasible_np(BOUNDS, g32[i], clipped[i]) for i in range(N)])
    assert too_long.mean() > 0.2 and dist_cut.mean() > 0.1, (too_long.mean(), dist_cut.mean())
    # the weighted norm is exactly what action_norm computes
    norms = np.linalg.norm(p * BOUNDS.weights, axis=-1)
    np.testing.assert_allclose(
        np.asarray(jax.vmap(lambda x: action_norm(BOUNDS, x))(jnp.asarray(p))), norms, rtol=1e-5, atol=1e-9
    )


def test_project_random_feasible_with_package_defaults():
    """The same guarantee for whatever ``Bounds()`` the data pipeline and planner use."""
    b = Bounds()
    rng = np.random.default_rng(10)
    n = 1000
    g = np.asarray(jnp.asarray(_random_grippers(rng, n, b), jnp.float32), np.float64)
    a = _random_actions(rng, n, b)
    p = np.asarray(
        jax.jit(jax.vmap(lambda g, a: project(b, g, a)))(jnp.asarray(g, jnp.float32), jnp.asarray(a, jnp.float32))
    )
    bad = [i for i in range(n) if not (is_feasible(b, g[i], p[i][None]) and _check_feasible_np(b, g[i], p[i]))]
    assert not bad, bad[:5]


def test_project_shrinks_large_actions_onto_the_ball(project_batch):
    """Far outside the ball (10x eps), in a roomy spot: the result is on the ball, same direction."""
    rng = np.random.default_rng(1)
    n = 200
    g = _grippers_at(rng, np.full(n, 0.26))  # mid-range distance
    v = rng.normal(size=(n, 8))
    v[:, [0, 1, 2]] = v[:, [4, 5, 6]]  # both arms translate alike: the distance does not change
    v /= np.linalg.norm(v * BOUNDS.weights, axis=-1, keepdims=True)
    a = 10 * BOUNDS.eps * v
    p = np.asarray(project_batch(jnp.asarray(g, jnp.float32), jnp.asarray(a, jnp.float32)))
    norms = np.linalg.norm(p * BOUNDS.weights, axis=-1)
    np.testing.assert_allclose(norms, BOUNDS.eps, rtol=2e-4)
    assert np.all(norms <= BOUNDS.eps * (1 + TOL))
    np.testing.assert_allclose(p / norms[:, None], a / np.linalg.norm(a * BOUNDS.weights, axis=-1)[:, None], atol=1e-5)


def test_feasible_action_is_unchanged(project_batch):
    rng = np.random.default_rng(2)
    n = 500
    g = _grippers_at(rng, rng.uniform(0.16, 0.36, size=n))  # ≥ 4 cm from either bound
    v = rng.normal(size=(n, 8))
    v /= np.linalg.norm(v * BOUNDS.weights, axis=-1, keepdims=True)
    a = v * BOUNDS.eps * rng.uniform(0.0, 0.95, size=(n, 1))  # moves the distance by < 4.1 cm
    a[0] = 0.0
    a32 = np.asarray(jnp.asarray(a, jnp.float32))
    p = np.asarray(project_batch(jnp.asarray(g, jnp.float32), jnp.asarray(a32)))
    np.testing.assert_array_equal(p, a32)


def test_pull_apart_at_upper_bound_is_cut():
    g = jnp.array([[0.2, 0.0, 0.5, 0.0], [-0.2, 0.0, 0.5, 0.0]])  # exactly d_ub apart
    a = jnp.array([0.01, 0.0, 0.0, 0.1, -0.01, 0.0, 0.0, -0.1])  # straight apart, plus yaw
    p = np.asarray(project(BOUNDS, g, a))
    np.testing.assert_allclose(p[[0, 1, 2, 4, 5, 6]], 0.0, atol=1e-9)  # translation cut entirely
    np.testing.assert_allclose(p[[3, 7]], np.asarray(a)[[3, 7]], rtol=1e-6)  # yaw kept (norm was fine)
    assert is_feasible(BOUNDS, np.asarray(g), p[None])

    # from 1 cm inside the bound, the same push is cut to reach the bound, not beyond
    g2 = jnp.array([[0.195, 0.0, 0.5, 0.0], [-0.195, 0.0, 0.5, 0.0]])
    p2 = np.asarray(project(BOUNDS, g2, a))
    d_end, _, _ = _dist_path_np(BOUNDS, g2, p2)
    assert d_end <= BOUNDS.d_ub
    np.testing.assert_allclose(d_end, BOUNDS.d_ub, rtol=3e-4)
    np.testing.assert_allclose(p2[0], 0.005, atol=3e-5)  # 0.5 cm each (less the margin), not 1 cm
    np.testing.assert_allclose(p2[0], -p2[4], rtol=1e-6)  # both arms cut by the same factor

    # a second pull from where the first one left the grippers (a hair inside the
    # tightened bound, where a naive quadratic root cancels to 0 in float32) gets nothing
    g3 = g2 + jnp.asarray(p2).reshape(2, 4)
    for ey, ez in ((0.0, 0.0), (0.02, 0.0), (0.0, -0.01)):
        a3 = jnp.array([0.01, ey, ez, 0.0, -0.01, -ey, -ez, 0.0])
        p3 = np.asarray(project(BOUNDS, g3, a3))
        assert is_feasible(BOUNDS, np.asarray(g3), p3[None]), (ey, ez)
        assert _check_feasible_np(BOUNDS, g3, p3), (ey, ez)


def test_sideways_slide_at_upper_bound_does_not_leave():
    """At d_ub, a move that is inward to first order but mostly sideways still ends further
    apart (the distance is convex in s); it must be cut too, not only pure pulls."""
    g = jnp.array([[0.2, 0.0, 0.5, 0.0], [-0.2, 0.0, 0.5, 0.0]])
    a = jnp.array([-0.0005, 0.021, 0.0, 0.0, 0.0005, -0.021, 0.0, 0.0])
    p = np.asarray(project(BOUNDS, g, a))
    assert is_feasible(BOUNDS, np.asarray(g), p[None])
    assert _check_feasible_np(BOUNDS, g, p)
    assert np.abs(p[1]) > 0.005  # but it is not frozen: it may slide as far as the distance allows


def test_push_together_at_lower_bound_is_cut():
    g = jnp.array([[0.06, 0.0, 0.5, 0.0], [-0.06, 0.0, 0.5, 0.0]])  # exactly d_lb apart
    a = jnp.array([-0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0])
    p = np.asarray(project(BOUNDS, g, a))
    np.testing.assert_allclose(p, 0.0, atol=1e-9)
    # moving apart from d_lb is allowed in full
    p_out = np.asarray(project(BOUNDS, g, -a))
    np.testing.assert_allclose(p_out, -np.asarray(a), rtol=1e-6)
    # from 1 cm above the bound: cut to reach d_lb exactly, not below
    g2 = jnp.array([[0.065, 0.0, 0.5, 0.0], [-0.065, 0.0, 0.5, 0.0]])
    p2 = np.asarray(project(BOUNDS, g2, a))
    d_end, d_min, _ = _dist_path_np(BOUNDS, g2, p2)
    assert d_min >= BOUNDS.d_lb
    np.testing.assert_allclose(d_end, BOUNDS.d_lb, rtol=3e-4)
    np.testing.assert_allclose(p2[0], -0.005, atol=3e-5)


def test_passing_through_each_other_stops_at_the_first_crossing():
    """Swapping sides ends at a feasible distance, but crosses below d_lb on the way."""
    big = Bounds(eps=1.0, d_lb=BOUNDS.d_lb, d_ub=BOUNDS.d_ub)
    g = jnp.array([[0.1, 0.0, 0.5, 0.0], [-0.1, 0.0, 0.5, 0.0]])  # 0.20 apart
    a = jnp.array([-0.2, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0])  # would end 0.20 apart, swapped
    s = float(feasible_fraction(big, g, a))
    np.testing.assert_allclose(s, 0.2, rtol=1e-3)  # distance 0.20 - 0.4 s reaches 0.12 at s = 0.2
    p = np.asarray(project(big, g, a))
    assert _check_feasible_np(big, g, p)


@pytest.mark.parametrize("where", ["interior", "zero_action", "at_d_ub", "at_d_lb", "cut", "on_ball"])
def test_project_gradients_are_finite(where):
    g = jnp.array([[0.13, 0.0, 0.5, 0.2], [-0.13, 0.0, 0.5, -0.1]])  # 0.26 apart
    a = jnp.array([0.004, -0.003, 0.002, 0.05, -0.002, 0.001, 0.003, -0.02])
    identity_expected = where in ("interior", "zero_action")
    if where == "zero_action":
        a = jnp.zeros(8)
    elif where == "at_d_ub":
        g = g.at[:, 0].set(jnp.array([0.2, -0.2]))
        a = jnp.zeros(8)
    elif where == "at_d_lb":
        g = g.at[:, 0].set(jnp.array([0.06, -0.06]))
        a = jnp.zeros(8)
    elif where == "cut":
        g = g.at[:, 0].set(jnp.array([0.195, -0.195]))
        a = jnp.array([0.01, 0.002, 0.0, 0.1, -0.01, 0.0, 0.001, 0.0])
    elif where == "on_ball":
        a = a / action_norm(BOUNDS, a) * BOUNDS.eps * 3
    ja, jg = jax.jacobian(lambda a, g: project(BOUNDS, g, a), argnums=(0, 1))(a, g)
    assert np.all(np.isfinite(np.asarray(ja))), where
    assert np.all(np.isfinite(np.asarray(jg))), where
    # scalar losses through project, as the planner differentiates them
    gl = jax.grad(lambda a: jnp.sum(project(BOUNDS, g, a) ** 2) + action_norm(BOUNDS, project(BOUNDS, g, a)))(a)
    assert np.all(np.isfinite(np.asarray(gl))), where
    if identity_expected:  # unchanged nearby, so the jacobian is the identity
        np.testing.assert_allclose(np.asarray(ja), np.eye(8), atol=1e-6)


# ---------------------------------------------------------------------------- feasible_fraction


def _brute_fraction(bounds, g, a, grid):
    """Largest s on ``grid`` such that the distance stays allowed on all of [0, s].

    Allowed: inside the (margin-tightened) bounds, or — if the grippers start outside
    them — no further outside than at the start.
    """
    g = np.asarray(g, np.float64)
    a = np.asarray(a, np.float64).reshape(2, 4)
    r = g[0, :3] - g[1, :3]
    v = a[0, :3] - a[1, :3]
    q = np.sum((r[None] + grid[:, None] * v[None]) ** 2, axis=1)
    lb = (bounds.d_lb * (1 + cons.MARGIN)) ** 2
    ub = (bounds.d_ub * (1 - cons.MARGIN)) ** 2
    ok = (q <= max(ub, q[0])) & (q >= min(lb, q[0]))
    bad = np.nonzero(~ok)[0]
    return 1.0 if bad.size == 0 else grid[max(bad[0] - 1, 0)]


def test_feasible_fraction_matches_brute_force(fraction_batch):
    rng = np.random.default_rng(3)
    n = 1500
    g = _random_grippers(rng, n)
    # feasible_fraction sees any action (the norm clip comes first in project): moves of
    # several cm per arm, so crossings of both bounds are common, plus tiny ones
    a = rng.normal(size=(n, 8)) * rng.choice([1e-4, 0.01, 0.03, 0.08], size=(n, 1))
    a[-n // 10 :] = _random_actions(rng, n // 10, max_scale=3.0)
    g32 = np.asarray(jnp.asarray(g, jnp.float32), np.float64)
    a32 = np.asarray(jnp.asarray(a, jnp.float32), np.float64)
    s = np.asarray(fraction_batch(jnp.asarray(g32, jnp.float32), jnp.asarray(a32, jnp.float32)), np.float64)
    assert np.all((s >= 0) & (s <= 1))
    grid = np.linspace(0.0, 1.0, 20001)
    step = grid[1]
    brute = np.array([_brute_fraction(BOUNDS, g32[i], a32[i], grid) for i in range(n)])
    err = s - brute
    print("feasible_fraction - brute force: max %.2e min %.2e" % (err.max(), err.min()))
    # never beyond the feasible interval (the safety side) ...
    assert err.max() <= step + 1e-4, f"worst overshoot {err.max():.2e} at case {err.argmax()}"
    # ... and not needlessly short of it (the margin only shrinks it by ~1e-4 relative)
    assert err.min() >= -(step + 5e-4), f"worst shortfall {err.min():.2e} at case {err.argmin()}"
    # the cases were not trivial: both full motions and cut ones, at both bounds
    assert np.mean(brute < 1) > 0.15 and np.mean(brute == 1) > 0.1
    assert np.mean((brute < 1) & (brute > 0)) > 0.05
    # and scaling the action by s really keeps it in the true bounds along the whole path
    no_step_bound = Bounds(eps=1e3, d_lb=BOUNDS.d_lb, d_ub=BOUNDS.d_ub)
    bad = [i for i in range(n) if not _check_feasible_np(no_step_bound, g32[i], s[i] * a32[i])]
    assert not bad, f"{len(bad)} fractions leave the bounds, e.g. {bad[:5]}"


# ---------------------------------------------------------------------------- project_sequence


def test_project_sequence_feasible_at_every_step():
    rng = np.random.default_rng(4)
    b, t = 64, 12
    g = _random_grippers(rng, b)
    a = _random_actions(rng, b * t, max_scale=10.0).reshape(b, t, 8)
    # a few sequences that keep pulling apart / pushing together along the gripper axis
    axis = g[:8, 0, :3] - g[:8, 1, :3]
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    push = np.zeros((8, t, 8))
    sign = np.array([1.0] * 4 + [-1.0] * 4)[:, None, None]
    push[:, :, :3] = sign * axis[:, None] * 0.02
    push[:, :, 4:7] = -sign * axis[:, None] * 0.02
    a[:8] = push
    g32 = jnp.asarray(g, jnp.float32)
    acts, grips = jax.jit(jax.vmap(lambda g, a: project_sequence(BOUNDS, g, a)))(g32, jnp.asarray(a, jnp.float32))
    acts, grips = np.asarray(acts, np.float64), np.asarray(grips, np.float64)
    g64 = np.asarray(g32, np.float64)
    for i in range(b):
        assert is_feasible(BOUNDS, g64[i], acts[i]), i
        prev = g64[i]
        for k in range(t):
            assert _check_feasible_np(BOUNDS, prev, acts[i, k]), (i, k)
            prev = prev + acts[i, k].reshape(2, 4)
            np.testing.assert_allclose(grips[i, k], prev, atol=1e-5)
    # the pulls ended pinned at the bounds, not stuck far from them
    d_end = np.linalg.norm(grips[:8, -1, 0, :3] - grips[:8, -1, 1, :3], axis=-1)
    pulled = d_end[:4]
    pushed = d_end[4:]
    np.testing.assert_allclose(pulled, BOUNDS.d_ub, rtol=1e-3)
    np.testing.assert_allclose(pushed, BOUNDS.d_lb, rtol=1e-3)
    # each step is project applied to the poses so far
    i = 20
    prev = jnp.asarray(g64[i], jnp.float32)
    for k in range(t):
        pk = project(BOUNDS, prev, jnp.asarray(a[i, k], jnp.float32))
        np.testing.assert_allclose(np.asarray(pk), acts[i, k], atol=1e-7)
        prev = prev + pk.reshape(2, 4)


def test_is_feasible_rejects_violations():
    """The host-side check itself can fail: a too-long step, or a distance out of bounds."""
    g = np.array([[0.1, 0.0, 0.5, 0.0], [-0.1, 0.0, 0.5, 0.0]])
    ok = np.zeros((1, 8))
    assert is_feasible(BOUNDS, g, ok)
    long = np.zeros((1, 8))
    long[0, 1] = 0.031
    assert not is_feasible(BOUNDS, g, long)
    yaw = np.zeros((1, 8))
    yaw[0, 3] = 0.31  # 0.31 rad at 10 cm = 3.1 cm of arc
    assert not is_feasible(BOUNDS, g, yaw)
    apart = np.tile(np.array([0.014, 0, 0, 0, -0.014, 0, 0, 0]), (8, 1))  # +2.8 cm a step, 8 steps
    assert not is_feasible(BOUNDS, g, apart)
    together = -apart[:4]  # 0.20 - 4 * 0.028 < 0.12
    assert not is_feasible(BOUNDS, g, together)


# ---------------------------------------------------------------------------- Bounds


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(d_lb=0.4, d_ub=0.4),
        dict(d_lb=0.5, d_ub=0.4),
        dict(d_lb=-0.1, d_ub=0.4),
        dict(eps=0.0),
        dict(eps=-0.01),
        dict(eps=float("nan")),
    ],
)
def test_invalid_bounds_raise(kwargs):
    with pytest.raises(ValueError):
        Bounds(**kwargs)


def test_valid_bounds_construct():
    b = Bounds(eps=0.01, d_lb=0.0, d_ub=0.1, rot_radius=0.05)
    np.testing.assert_array_equal(b.weights, [1, 1, 1, 0.05, 1, 1, 1, 0.05])


# ---------------------------------------------------------------------------- shared helpers
# The policy and the planner once had their own copies of these: the references below are
# those copies, verbatim, so that the one definition is held to the same random streams
# (key splits, shapes) and the same arithmetic.


def _old_policy_sample_ball(key, bounds, n, dtype=jnp.float32):
    k_dir, k_rad = jax.random.split(key)
    u = jax.random.normal(k_dir, (n, 8), dtype)
    u = u / jnp.maximum(jnp.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    r = bounds.eps * (1 - 1e-4) * jax.random.uniform(k_rad, (n, 1), dtype) ** (1.0 / 8.0)
    return r * u / jnp.asarray(bounds.weights, dtype)


def _old_planner_sample_u(key, bounds, samples, horizon, shoot_radius, dtype=jnp.float32):
    shape = (samples, horizon, 8)
    k1, k2 = jax.random.split(key)
    direction = jax.random.normal(k1, shape, dtype)
    direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
    radius = shoot_radius * bounds.eps * jax.random.uniform(k2, shape[:-1] + (1,), dtype) ** (1 / 8)
    v = direction * radius
    return v / jnp.sqrt(bounds.eps**2 - jnp.sum(v * v, axis=-1, keepdims=True))


def test_step_ball_sampling_keeps_the_policy_and_planner_streams():
    from soijax.data.policy import sample_ball
    from soijax.planning import PlannerConfig
    from soijax.planning.mpc import _sample_u

    keys = jax.random.split(jax.random.PRNGKey(11), 8)
    cfg = PlannerConfig(samples=32, horizon=3, refine=2, shoot_radius=0.9)
    for wrap in (lambda f: f, jax.jit):  # eager and compiled (as random_action and plan run)
        for key in keys:
            # the planner's samples: bit for bit (the demo's episode depends on them)
            new = wrap(lambda k: _sample_u(k, BOUNDS, cfg, jnp.float32))(key)
            old = wrap(lambda k: _old_planner_sample_u(k, BOUNDS, 32, 3, 0.9))(key)
            assert np.asarray(new).tobytes() == np.asarray(old).tobytes()
            # the policy's: the same draws; its copy guarded the normalisation against a
            # zero norm, which compiled keeps a true division where the planner's became a
            # multiply by rsqrt, so compiled they agree to float32 rounding, eagerly exactly
            new = np.asarray(wrap(lambda k: sample_ball(k, BOUNDS, 16))(key))
            old = np.asarray(wrap(lambda k: _old_policy_sample_ball(k, BOUNDS, 16))(key))
            np.testing.assert_allclose(new, old, rtol=4e-7, atol=0)
            if wrap is not jax.jit:
                assert new.tobytes() == old.tobytes()
    # and the samples are what they claim: inside the ball, filling it
    v = np.asarray(cons.sample_step_ball(keys[0], BOUNDS, (4000,), 0.5), np.float64)
    norms = np.linalg.norm(v, axis=-1) / (0.5 * BOUNDS.eps)
    assert norms.max() <= 1 + 1e-6 and np.quantile(norms, 0.5) == pytest.approx(0.5 ** (1 / 8), abs=0.02)


def test_distance_quadratic_is_the_squared_distance_along_the_motion():
    rng = np.random.default_rng(12)
    g = jnp.asarray(_random_grippers(rng, 1)[0], jnp.float32)
    a = jnp.asarray(_random_actions(rng, 64, max_scale=2.0), jnp.float32)
    r, v = cons.relative_motion(g, a)
    c0, c1, c2 = (np.asarray(c, np.float64) for c in cons.distance_quadratic(r, v))
    assert c0.shape == () and c1.shape == c2.shape == (64,)
    g64, a64 = np.asarray(g, np.float64), np.asarray(a, np.float64).reshape(-1, 2, 4)
    for s in (0.0, 0.3, 1.0):
        end = (g64[0, :3] + s * a64[:, 0, :3]) - (g64[1, :3] + s * a64[:, 1, :3])
        np.testing.assert_allclose(c0 + c1 * s + c2 * s * s, np.sum(end * end, axis=-1), rtol=1e-5, atol=1e-9)

    # the same bits as the copies it replaces: feasible_fraction's (one action, vmapped by
    # the planner) and the policy's feasible_mask (a batch of candidates)
    def old_one(g, a):
        r, v = g[0, :3] - g[1, :3], a.reshape(2, 4)[0, :3] - a.reshape(2, 4)[1, :3]
        return r @ r, 2 * (r @ v), v @ v

    def old_batch(g, a):
        r, aa = g[0, :3] - g[1, :3], a.reshape(-1, 2, 4)
        v = aa[:, 0, :3] - aa[:, 1, :3]
        return r @ r, 2.0 * (v @ r), jnp.sum(v * v, axis=1)

    new = lambda g, a: cons.distance_quadratic(*cons.relative_motion(g, a))  # noqa: E731
    for got, want in (
        (jax.jit(jax.vmap(new, (None, 0)))(g, a), jax.jit(jax.vmap(old_one, (None, 0)))(g, a)),
        (jax.jit(new)(g, a), jax.jit(old_batch)(g, a)),
    ):
        for x, y in zip(got, want):
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
