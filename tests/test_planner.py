"""The MPC planner on dynamics whose answers are known.

* A linear system ``x_{t+1} = A x_t + B a_t`` (``x`` ∈ R^12, not the grippers: the planner
  takes the grippers separately, for the constraints) with the quadratic stage cost
  ``‖x_t − y_t‖²`` towards a target trajectory ``y``. The unconstrained optimum is a
  linear least-squares problem, solved in closed form; the target is built so that
  it lies well inside the feasible set. The planner must reach that optimum, and so
  must scipy's L-BFGS-B on the very same squashed/projected parameterisation.
* Gripper dynamics ``g_{t+1} = g_t + a_t`` with targets beyond the distance bounds:
  the planner must stay feasible while pressing against them.

Each planner variant is jitted once for the module and reused by all its tests.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from soijax.constraints import is_feasible
from soijax.planning.mpc import (
    PlannerConfig,
    feasible_actions,
    plan,
    shift,
    squash,
    trajectory_cost,
    unsquash,
)
from soijax.planning.problems import (  # the problems benchmarks/tolerance_planner.py measures too
    ADVERSARIAL,
    BOUNDS,
    GRIP_CONFIG,
    GRIP_T,
    GRIPPERS,
    LQ,
    LQ_NX,
    LQ_T,
    grip_cost,
    grip_dynamics,
    target_at_distance,
)

T, NX = LQ_T, LQ_NX  # the linear problem's horizon and state size
LQ_STEPS = 30
# optax.lbfgs with each line search, and jaxopt.LBFGS (the selectable backend)
LINESEARCHES = ("backtracking", "parallel", "zoom", "none", "jaxopt-backtracking", "jaxopt-zoom")


@pytest.fixture(scope="module")
def lq():
    p = LQ()
    # the premise of the comparison: the unconstrained optimum is strictly feasible
    assert np.all(np.linalg.norm(p.a_star * BOUNDS.weights, axis=1) < 0.5 * BOUNDS.eps)
    assert is_feasible(BOUNDS, p.grippers, p.a_star)
    assert p.j_star > 1e-4  # and not trivially zero
    return p


@pytest.fixture(scope="module")
def lq_planners(lq):
    """One jitted plan per line search (compiled on first use)."""
    fns = {}

    def get(linesearch):
        if linesearch not in fns:
            optimizer, _, ls = linesearch.rpartition("-")
            cfg = PlannerConfig(
                horizon=T, samples=64, refine=4, lbfgs_steps=LQ_STEPS, linesearch=ls, optimizer=optimizer or "optax"
            )
            fns[linesearch] = jax.jit(
                lambda state, grippers, target, key, warm: plan(
                    lq.dynamics, lq.stage_cost, state, grippers, target, key, cfg, BOUNDS, warm
                )
            )
        return fns[linesearch]

    return get


@pytest.fixture(scope="module")
def lq_results(lq, lq_planners):
    cache = {}

    def get(linesearch):
        if linesearch not in cache:
            cache[linesearch] = lq_planners(linesearch)(
                lq.state,
                jnp.asarray(lq.grippers),
                jnp.asarray(lq.target, jnp.float32),
                jax.random.PRNGKey(0),
                jnp.zeros((T, 8), jnp.float32),
            )
        return cache[linesearch]

    return get


@pytest.fixture(scope="module")
def scipy_optimum(lq):
    """L-BFGS-B on J(u) = cost(feasible_actions(u)), the planner's own parameterisation."""
    target = jnp.asarray(lq.target, jnp.float32)
    grippers = jnp.asarray(lq.grippers)

    def objective(u):
        actions = feasible_actions(BOUNDS, grippers, u.reshape(T, 8))[0]
        return trajectory_cost(lq.dynamics, lq.stage_cost, lq.state, target, actions)

    vg = jax.jit(jax.value_and_grad(objective))

    def fun(u):
        v, g = vg(jnp.asarray(u, jnp.float32))
        return float(v), np.asarray(g, np.float64)

    res = scipy.optimize.minimize(
        fun, np.zeros(T * 8), jac=True, method="L-BFGS-B", options=dict(maxiter=2000, ftol=1e-13, gtol=1e-10)
    )
    u = jnp.asarray(res.x.reshape(T, 8), jnp.float32)
    return float(res.fun), np.asarray(feasible_actions(BOUNDS, grippers, u)[0])


def test_scipy_reaches_the_analytic_optimum(lq, scipy_optimum):
    """Sanity of the reference: inside the feasible set, the parameterisation loses nothing."""
    j, actions = scipy_optimum
    np.testing.assert_allclose(j, lq.j_star, rtol=1e-4)
    np.testing.assert_allclose(actions, lq.a_star, atol=2e-5)


@pytest.mark.parametrize("linesearch", LINESEARCHES)
def test_planner_matches_scipy_optimum(lq, lq_results, scipy_optimum, linesearch):
    res = lq_results(linesearch)
    j_scipy, a_scipy = scipy_optimum
    shooting_gap = float(res.shooting_cost) - j_scipy
    assert shooting_gap > 10 * j_scipy  # random shooting alone is far from the optimum
    np.testing.assert_allclose(float(res.cost), j_scipy, rtol=1e-3)
    np.testing.assert_allclose(float(res.cost), lq.j_star, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(res.actions), lq.a_star, atol=3e-4)
    assert np.isfinite(float(res.grad_norm))


@pytest.mark.parametrize("linesearch", LINESEARCHES)
def test_refined_cost_not_above_shooting_cost(lq_results, linesearch):
    res = lq_results(linesearch)
    assert float(res.cost) <= float(res.shooting_cost) + 1e-7
    # the returned plan is the best refined candidate, and every candidate improved
    # on (or matched) the sample it started from
    refined = np.asarray(res.refined_costs)
    assert np.all(np.isfinite(refined))
    np.testing.assert_allclose(float(res.cost), refined.min(), rtol=1e-5)
    assert refined.min() <= float(res.shooting_cost) + 1e-7


@pytest.mark.parametrize("linesearch", LINESEARCHES)
def test_lq_cost_is_the_cost_of_the_actions(lq, lq_results, linesearch):
    res = lq_results(linesearch)
    assert is_feasible(BOUNDS, lq.grippers, np.asarray(res.actions))
    np.testing.assert_allclose(float(res.cost), lq.cost_np(res.actions), rtol=1e-4)


def test_warm_start_at_the_optimum(lq, lq_planners):
    """Seeded with the analytic optimum, the planner returns something at least as good."""
    warm = jnp.asarray(lq.a_star, jnp.float32)
    target = jnp.asarray(lq.target, jnp.float32)
    # the warm start survives the unsquash -> squash -> project round trip
    np.testing.assert_allclose(
        np.asarray(feasible_actions(BOUNDS, jnp.asarray(lq.grippers), unsquash(BOUNDS, warm))[0]),
        lq.a_star,
        atol=1e-7,
    )
    warm_cost = float(trajectory_cost(lq.dynamics, lq.stage_cost, lq.state, target, warm))
    # a key whose shooting alone is poor: only the warm start can bring it this low
    res = lq_planners("backtracking")(lq.state, jnp.asarray(lq.grippers), target, jax.random.PRNGKey(7), warm)
    assert float(res.shooting_cost) <= warm_cost * (1 + 1e-5)  # the warm start was ranked first
    assert float(res.cost) <= warm_cost * (1 + 1e-5)
    np.testing.assert_allclose(float(res.cost), lq.j_star, rtol=1e-4)


# ---------------------------------------------------------------------------- gripper problem


@pytest.fixture(scope="module")
def grip_plan():
    return jax.jit(
        lambda g, target, key, warm: plan(grip_dynamics, grip_cost, g, g, target, key, GRIP_CONFIG, BOUNDS, warm)
    )


def _dist(g):
    g = np.asarray(g, np.float64)
    return np.linalg.norm(g[..., 0, :3] - g[..., 1, :3], axis=-1)


@pytest.fixture(scope="module")
def grip_results(grip_plan):
    out = {}
    for name, (target, _) in ADVERSARIAL.items():
        out[name] = grip_plan(jnp.asarray(GRIPPERS), jnp.asarray(target), jax.random.PRNGKey(1), jnp.zeros((GRIP_T, 8)))
    return out


@pytest.mark.parametrize("name", list(ADVERSARIAL))
def test_adversarial_targets_stay_feasible(grip_results, name):
    res = grip_results[name]
    _, side = ADVERSARIAL[name]
    actions = np.asarray(res.actions)
    assert np.all(np.isfinite(actions))
    assert is_feasible(BOUNDS, GRIPPERS, actions)
    d = _dist(np.asarray(res.grippers))
    assert np.all(d >= BOUNDS.d_lb * (1 - 1e-6)) and np.all(d <= BOUNDS.d_ub * (1 + 1e-6))
    # and the planner does press against the bound the target lies beyond
    if side == "ub":
        assert d[-1] > BOUNDS.d_ub - 0.01, d
    else:
        assert d[-1] < BOUNDS.d_lb + 0.01, d


def test_random_adversarial_targets_stay_feasible(grip_plan):
    rng = np.random.default_rng(5)
    for i in range(6):
        d = rng.choice([rng.uniform(0.5, 1.5), rng.uniform(-0.1, 0.08)])
        t = target_at_distance(
            d,
            direction=rng.normal(size=3),
            centre=rng.normal(size=3) * 0.05 + [0, 0, 0.5],
            yaw=rng.uniform(-1, 1, size=2),
        )
        res = grip_plan(jnp.asarray(GRIPPERS), jnp.asarray(t), jax.random.PRNGKey(10 + i), jnp.zeros((GRIP_T, 8)))
        assert is_feasible(BOUNDS, GRIPPERS, np.asarray(res.actions)), (i, d)
        assert float(res.cost) <= float(res.shooting_cost) + 1e-7


@pytest.mark.parametrize("name", list(ADVERSARIAL))
def test_returned_cost_is_cost_of_returned_actions(grip_results, name):
    res = grip_results[name]
    target = ADVERSARIAL[name][0]
    actions = np.asarray(res.actions)
    g0 = jnp.asarray(GRIPPERS)
    # the library's own evaluation, called independently
    j = trajectory_cost(grip_dynamics, grip_cost, g0, jnp.asarray(target), res.actions)
    np.testing.assert_allclose(float(res.cost), float(j), rtol=1e-5)
    # a plain python loop of dynamics and cost calls
    g, c = g0, 0.0
    for a in res.actions:
        g = grip_dynamics(g, a)
        c += float(grip_cost(g, jnp.asarray(target)))
    np.testing.assert_allclose(float(res.cost), c, rtol=1e-5)
    # and float64 numpy, from scratch
    g, c = GRIPPERS.astype(np.float64), 0.0
    w = np.array([1.0, 1.0, 1.0, 0.01])
    poses = []
    for a in actions.astype(np.float64):
        g = g + a.reshape(2, 4)
        poses.append(g)
        c += np.sum(w * (g - target) ** 2)
    np.testing.assert_allclose(float(res.cost), c, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(res.grippers), np.stack(poses), atol=1e-6)


def test_warm_start_is_never_worse(grip_plan, grip_results):
    target = jnp.asarray(ADVERSARIAL["far_apart_diagonal"][0])
    first = grip_results["far_apart_diagonal"]
    g0 = jnp.asarray(GRIPPERS)
    # re-plan from the same state, seeded with the previous answer
    again = grip_plan(g0, target, jax.random.PRNGKey(99), first.actions)
    prev_cost = float(trajectory_cost(grip_dynamics, grip_cost, g0, target, first.actions))
    assert float(again.cost) <= prev_cost * (1 + 1e-5)
    # one MPC step later: execute actions[0], warm-start with the shifted plan
    g1 = g0 + first.actions[0].reshape(2, 4)
    warm = shift(first.actions)
    warm_feasible = feasible_actions(BOUNDS, g1, unsquash(BOUNDS, warm))[0]
    warm_cost = float(trajectory_cost(grip_dynamics, grip_cost, g1, target, warm_feasible))
    nxt = grip_plan(g1, target, jax.random.PRNGKey(100), warm)
    assert float(nxt.cost) <= warm_cost * (1 + 1e-5)
    assert is_feasible(BOUNDS, np.asarray(g1), np.asarray(nxt.actions))


def test_shift():
    a = jnp.arange(5 * 8, dtype=jnp.float32).reshape(5, 8) + 1
    s = np.asarray(shift(a))
    assert s.shape == (5, 8)
    np.testing.assert_array_equal(s[:-1], np.asarray(a)[1:])
    np.testing.assert_array_equal(s[-1], 0.0)


def test_squash_roundtrip_and_inside_ball():
    rng = np.random.default_rng(6)
    u = jnp.asarray(rng.normal(size=(100, 8)) * rng.choice([0.1, 1.0, 100.0], size=(100, 1)), jnp.float32)
    a = squash(BOUNDS, u)
    norms = np.linalg.norm(np.asarray(a) * BOUNDS.weights, axis=-1)
    assert np.all(norms < BOUNDS.eps)
    small = np.linalg.norm(np.asarray(u), axis=-1) < 5
    np.testing.assert_allclose(np.asarray(unsquash(BOUNDS, a))[small], np.asarray(u)[small], rtol=1e-3, atol=1e-5)


def test_plan_is_deterministic_and_jit_matches_eager(grip_plan):
    target = jnp.asarray(ADVERSARIAL["far_apart"][0])
    g0 = jnp.asarray(GRIPPERS)
    key = jax.random.PRNGKey(3)
    warm = jnp.zeros((GRIP_T, 8))
    r1 = grip_plan(g0, target, key, warm)
    r2 = grip_plan(g0, target, key, warm)
    for a, b in zip(r1, r2):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the same plan, not jitted (op by op): float32 rounds otherwise, and L-BFGS amplifies it.
    # Measured by benchmarks/tolerance_planner.py (jax 0.10.2, CPU; 20 draws of key and target,
    # draw 0 this case; the same under XLA's default threading and under one thread):
    # shooting_cost rel 2.5e-7, cost rel 2.8e-6, actions |Δa·w|/ε 4.2e-5 (this case 1.3e-6),
    # and ulp noise (x(1 + 1e-7 N)) on the target alone moves the jitted actions by 2.1e-5 ε.
    # The bounds: >= 10x the largest seen (the yaw's is the largest in radians: 4.5e-6 rad).
    r3 = plan(grip_dynamics, grip_cost, g0, g0, target, key, GRIP_CONFIG, BOUNDS, warm)
    np.testing.assert_allclose(float(r3.shooting_cost), float(r1.shooting_cost), rtol=1e-5)
    w = BOUNDS.weights
    np.testing.assert_allclose(
        np.asarray(r3.actions, np.float64) * w / BOUNDS.eps,
        np.asarray(r1.actions, np.float64) * w / BOUNDS.eps,
        rtol=0,
        atol=5e-4,
    )
    np.testing.assert_allclose(float(r3.cost), float(r1.cost), rtol=1e-4)
    # while another key gives another shooting set
    r4 = grip_plan(g0, target, jax.random.PRNGKey(4), warm)
    assert float(r4.shooting_cost) != float(r1.shooting_cost)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(linesearch="wolfe"),
        dict(refine=0),
        dict(samples=4, refine=5),
        dict(horizon=0),
        dict(lbfgs_steps=-1),
        dict(shoot_radius=1.0),
        dict(hoist=1),
    ],
)
def test_invalid_planner_config_raises(kwargs):
    with pytest.raises(ValueError):
        PlannerConfig(**kwargs)


@pytest.mark.parametrize("unroll", [False, True])
def test_trajectory_cost_sums_stages_or_takes_the_last(unroll):
    """Σ_t L(x_t) over the rollout, or L(x_T) alone, against a Python loop."""
    dynamics = lambda x, a: 0.9 * x + a[:2]  # noqa: E731
    stage = lambda x, target: jnp.sum((x - target) ** 2)  # noqa: E731
    x0, target = jnp.array([0.3, -0.2]), jnp.array([0.1, 0.4])
    actions = jnp.asarray(np.random.default_rng(3).normal(size=(5, 8)), jnp.float32) * 0.1
    xs, x = [], x0
    for a in actions:
        x = dynamics(x, a)
        xs.append(float(stage(x, target)))
    total = trajectory_cost(dynamics, stage, x0, target, actions, False, unroll)
    last = trajectory_cost(dynamics, stage, x0, target, actions, True, unroll)
    np.testing.assert_allclose(float(total), sum(xs), rtol=1e-5)
    np.testing.assert_allclose(float(last), xs[-1], rtol=1e-5)


# ---------------------------------------------------------------------------- the hoisted first step

HOIST_MODEL = dict(hidden=16, propagation_steps=1, history=2)
HOIST_PLANNER = PlannerConfig(horizon=2, samples=8, refine=2, lbfgs_steps=2, linesearch="none")


@pytest.fixture(scope="module")
def gnn_problem():
    from soijax.models import gnn
    from soijax.tasks.planner_setup import scene

    model = gnn.ModelConfig(**HOIST_MODEL)
    params = gnn.init_params(model, jax.random.PRNGKey(0), 16)
    p, target, grippers = scene(16, jax.random.PRNGKey(1))
    return model, params, gnn.initial_state(p, grippers, model.history), target


def test_the_split_first_step_is_the_step_with_the_graph_taken_out(gnn_problem):
    """``split_first_step`` computes what the step computes, for any action, and the part that
    takes the action builds no graph (the graph's top-k is among the residuals' work)."""
    from soijax.models import gnn
    from soijax.planning.hoist import split_first_step

    model, params, state, _ = gnn_problem
    dynamics = lambda s, a: gnn.step(model, params, s, a)  # noqa: E731
    spec = jax.ShapeDtypeStruct((8,), jnp.float32)

    @jax.jit
    def both(a):
        first, residuals = split_first_step(dynamics, state, spec)
        return first(a), dynamics(state, a)

    for a in 0.01 * jax.random.normal(jax.random.PRNGKey(2), (3, 8)):
        hoisted, direct = both(a)
        # the same operations, compiled in one program: equal to float32 rounding
        np.testing.assert_allclose(hoisted.particles, direct.particles, rtol=0, atol=1e-7)
        np.testing.assert_array_equal(hoisted.grippers, direct.grippers)
    first, residuals = split_first_step(dynamics, state, spec)
    assert "top_k" in str(jax.make_jaxpr(lambda a: dynamics(state, a))(jnp.zeros(8)))
    assert "top_k" not in str(jax.make_jaxpr(first)(jnp.zeros(8)))
    assert any(r.shape[-1] == model.hidden for r in residuals)  # the edge encoder's output among them


def test_the_hoisted_solve_is_the_unhoisted_one(gnn_problem):
    """``hoist`` changes where the action-independent work runs, not the plan. Measured on 12
    solves (two gathers, three line searches; jax 0.10.2, CPU): the actions and costs were equal
    bit for bit, the refined costs within 2.7e-6 relative; the bounds are those of float32
    rounding amplified by L-BFGS (test_plan_is_deterministic_and_jit_matches_eager)."""
    import dataclasses

    from soijax.control import Controller
    from soijax.planning import CostConfig

    model, params, state, target = gnn_problem
    cost = CostConfig(sinkhorn_iterations=5)
    solves = {
        hoist: Controller(model, params, dataclasses.replace(HOIST_PLANNER, hoist=hoist), cost=cost).solve
        for hoist in (False, True)
    }
    off, on = (solves[h](state, target, jax.random.PRNGKey(3)) for h in (False, True))
    w = BOUNDS.weights

    def assert_same_plan(a, b):
        np.testing.assert_allclose(
            np.asarray(a.actions) * w / BOUNDS.eps, np.asarray(b.actions) * w / BOUNDS.eps, rtol=0, atol=5e-4
        )
        np.testing.assert_allclose(float(a.cost), float(b.cost), rtol=1e-4)
        np.testing.assert_allclose(float(a.shooting_cost), float(b.shooting_cost), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(a.refined_costs), np.asarray(b.refined_costs), rtol=1e-4)

    assert_same_plan(on, off)
    with pytest.raises(AssertionError):  # and it can fail: other samples, another plan
        assert_same_plan(solves[True](state, target, jax.random.PRNGKey(4)), off)
