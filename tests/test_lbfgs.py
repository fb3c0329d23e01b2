"""The planner's unrolled L-BFGS against ``optax.lbfgs``, whose arithmetic it repeats without loops.

``soijax.planning.lbfgs`` makes optax's direction in optax's order, so with the same line
search it must give optax's iterates to float32 rounding, find scipy's optimum, and compile
to an update with no ``while``; the planner with it must plan what it plans with optax's.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.optimize

from soijax.planning import PlannerConfig, lbfgs_unrolled, linesearch, scale_by_lbfgs_unrolled

MEMORY = 3  # fewer pairs than steps: the memory wraps around, so its order is tested
STEPS = 10


def rosenbrock(x):
    return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2)


def _spd(n=10, seed=0):
    """A random symmetric positive definite (n, n) matrix (eigenvalues in [0.1, 3]) and an (n,) vector."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, n))
    return (q @ q.T / n + 0.1 * np.eye(n)).astype(np.float32), rng.normal(size=n).astype(np.float32)


A, B = _spd()


def quadratic(x):
    return 0.5 * x @ jnp.asarray(A) @ x - jnp.asarray(B) @ x


FNS = {"rosenbrock": (rosenbrock, 6, 0.02), "quadratic": (quadratic, 10, 0.5)}  # fn, dimension, fixed step
LINESEARCHES = {
    "none": None,
    "backtracking": linesearch.scale_by_backtracking(6),
    "parallel": linesearch.scale_by_parallel_backtracking(4),
}


def run(make, ls, fn, x0, steps=STEPS, lr=0.1, memory=MEMORY):
    """``steps`` L-BFGS iterations from ``x0``: the iterates (steps, n) and their values (steps,)."""
    if ls is None:
        opt = make(learning_rate=lr, memory_size=memory, linesearch=None)
        value_and_grad = lambda x, state: jax.value_and_grad(fn)(x)  # noqa: E731
    else:
        opt = make(memory_size=memory, linesearch=ls)
        value_and_grad = optax.value_and_grad_from_state(fn)

    def body(carry, _):
        x, state = carry
        v, g = value_and_grad(x, state=state)
        updates, state = opt.update(g, state, x, value=v, grad=g, value_fn=fn)
        x = optax.apply_updates(x, updates)
        return (x, state), (x, v)

    return jax.lax.scan(body, (x0, opt.init(x0)), None, length=steps)[1]


def _starts(fn_name):
    _, n, _ = FNS[fn_name]
    key = jax.random.PRNGKey(0 if fn_name == "rosenbrock" else 1)
    return (1.2 if fn_name == "rosenbrock" else 1.0) * jax.random.normal(key, (8, n))


@pytest.fixture(scope="module")
def runs():
    """optax's and ours from 8 starts, computed when a test first asks for them (one program each)."""
    cache = {}

    def get(fn_name, ls_name, make):
        key = (fn_name, ls_name, make.__name__)
        if key not in cache:
            fn, _, lr = FNS[fn_name]
            one = lambda x: run(make, LINESEARCHES[ls_name], fn, x, lr=lr)  # noqa: E731
            cache[key] = tuple(np.asarray(a) for a in jax.jit(jax.vmap(one))(_starts(fn_name)))
        return cache[key]

    return get


# Measured (jax 0.10.2, CPU, 8 starts, 10 steps, memory 3): the quadratic's iterates were equal bit
# for bit with all three line searches; Rosenbrock's differed by up to 5.8e-5 of the largest
# coordinate with a line search (a one-ulp difference in a direction, grown by the steps on its
# curved valley) and 1.2e-7 with the fixed step. The bounds: 5x those.
RTOL = {"rosenbrock": 3e-4, "quadratic": 1e-6}


@pytest.mark.parametrize("ls_name", list(LINESEARCHES))
@pytest.mark.parametrize("fn_name", list(FNS))
def test_same_iterates_as_optax(runs, fn_name, ls_name):
    x0, v0 = runs(fn_name, ls_name, optax.lbfgs)
    x1, v1 = runs(fn_name, ls_name, lbfgs_unrolled)
    assert np.all(np.isfinite(x0)) and np.all(v0[:, -1] < v0[:, 0])  # the runs went somewhere
    scale = np.abs(x0).max()
    np.testing.assert_allclose(x1, x0, rtol=0, atol=RTOL[fn_name] * scale)
    np.testing.assert_allclose(v1, v0, rtol=RTOL[fn_name], atol=RTOL[fn_name] * np.abs(v0).max())


def test_another_memory_gives_other_iterates(runs):
    """The comparison above can fail: one pair less in the memory moves the quadratic's iterates."""
    x0, _ = runs("quadratic", "none", optax.lbfgs)
    fn, _, lr = FNS["quadratic"]
    x1 = np.asarray(
        jax.jit(jax.vmap(lambda x: run(lbfgs_unrolled, None, fn, x, lr=lr, memory=MEMORY - 1)[0]))(_starts("quadratic"))
    )
    assert np.abs(x1 - x0).max() > 100 * RTOL["quadratic"] * np.abs(x0).max()


@pytest.mark.parametrize("memory", [1, 3])
def test_direction_is_optaxs_for_any_pairs(memory):
    """Arbitrary points and gradients, not an optimiser's: pairs of negative curvature (kept, as
    optax keeps them), a repeated point (s = y = 0: weight 0 and γ = 1) and the memory wrapping.
    Measured: equal bit for bit, or within one float32 ulp of the largest component (m = 1)."""
    rng = np.random.default_rng(memory)
    n, steps = 7, 2 * memory + 4
    params = rng.normal(size=(steps, n)).astype(np.float32)
    grads = rng.normal(size=(steps, n)).astype(np.float32)
    params[4], grads[4] = params[3], grads[3]
    s, y = np.diff(params, axis=0), np.diff(grads, axis=0)
    assert np.any(np.sum(s * y, axis=1) < 0)

    def directions(t):
        def body(state, pg):
            d, state = t.update(pg[1], state, pg[0])
            return state, d

        return jax.lax.scan(body, t.init(jnp.zeros(n)), (params, grads))[1]

    ref = jax.jit(lambda: directions(optax.scale_by_lbfgs(memory)))()
    ours = jax.jit(lambda: directions(scale_by_lbfgs_unrolled(memory)))()
    np.testing.assert_allclose(np.asarray(ours), np.asarray(ref), rtol=0, atol=2e-7 * np.abs(ref).max())


def test_finds_scipys_optimum_of_a_quadratic():
    """From the origin, 40 steps with the backtracking search (memory 10) reach scipy's L-BFGS-B
    optimum. In float64: in float32 the search's sufficient-decrease test stops seeing a decrease
    about 4e-4 from the optimum (measured), which would hide the direction's errors. Measured: 6e-8
    from scipy's, which is itself 6e-8 from the solution of A x = b."""
    a, b = A.astype(np.float64), B.astype(np.float64)
    x_scipy = scipy.optimize.minimize(
        lambda x: (0.5 * x @ a @ x - b @ x, a @ x - b),
        np.zeros(10),
        jac=True,
        method="L-BFGS-B",
        options={"ftol": 1e-15, "gtol": 1e-12},
    ).x
    np.testing.assert_allclose(x_scipy, np.linalg.solve(a, b), rtol=0, atol=1e-6)
    with jax.enable_x64(True):
        a64, b64 = jnp.asarray(a), jnp.asarray(b)
        xs, _ = jax.jit(
            lambda x: run(
                lbfgs_unrolled,
                linesearch.scale_by_backtracking(6),
                lambda x: 0.5 * x @ a64 @ x - b64 @ x,
                x,
                40,
                memory=10,
            )
        )(jnp.zeros(10))
        assert xs.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(xs[-1]), x_scipy, rtol=0, atol=1e-6)
    assert np.abs(np.asarray(xs[9]) - x_scipy).max() > 1e-2  # far from it after 10 steps: the bound means something


def _whiles(opt):
    def update(x):
        v, g = jax.value_and_grad(rosenbrock)(x)
        return opt.update(g, opt.init(x), x, value=v, grad=g, value_fn=rosenbrock)

    return jax.jit(update).lower(jnp.zeros(6)).as_text().count("stablehlo.while")


def test_the_compiled_update_has_no_loop():
    """optax's two-loop recursion is two loops in the program; ours none, with or without the
    parallel line search (the sequential search keeps its own loop)."""
    assert _whiles(optax.lbfgs(memory_size=5, linesearch=None)) >= 1
    assert _whiles(lbfgs_unrolled(memory_size=5, linesearch=None)) == 0
    assert _whiles(lbfgs_unrolled(memory_size=5, linesearch=linesearch.scale_by_parallel_backtracking(4))) == 0
    assert _whiles(lbfgs_unrolled(memory_size=5, linesearch=linesearch.scale_by_backtracking(3))) == 1


def test_config_validates_the_field():
    with pytest.raises(ValueError, match="PlannerConfig.unrolled_lbfgs must be True or False"):
        PlannerConfig(unrolled_lbfgs=1)
    with pytest.raises(ValueError, match="unrolled_lbfgs is optax's only"):
        PlannerConfig(unrolled_lbfgs=True, optimizer="jaxopt")
    with pytest.raises(ValueError, match="memory_size"):
        scale_by_lbfgs_unrolled(0)
    assert dataclasses.replace(PlannerConfig(), unrolled_lbfgs=True).unrolled_lbfgs


# ---------------------------------------------------------------------------- in the planner

TOY_TARGET = jnp.asarray(np.random.default_rng(3).normal(size=(2, 4)) * 0.02, jnp.float32)
TOY_GRIPPERS = jnp.array([[0.13, 0.0, 0.5, 0.1], [-0.13, 0.0, 0.5, -0.2]], jnp.float32)


def toy_dynamics(s, a):
    return s + jnp.tanh(30.0 * a.reshape(2, 4)) * 0.01


def toy_cost(s, t):
    return jnp.sum((s - t) ** 2) + 0.1 * jnp.sum(jnp.sin(40.0 * s))


def assert_same_plan(a, b, action_tol, cost_rtol):
    from soijax.constraints import Bounds

    bounds = Bounds()
    scale = np.asarray(bounds.weights) / bounds.eps  # each action as a fraction of the step ball
    np.testing.assert_allclose(np.asarray(a.actions) * scale, np.asarray(b.actions) * scale, rtol=0, atol=action_tol)
    np.testing.assert_allclose(float(a.cost), float(b.cost), rtol=cost_rtol)
    np.testing.assert_allclose(np.asarray(a.refined_costs), np.asarray(b.refined_costs), rtol=cost_rtol)


# Measured on the toy model (8 keys; jax 0.10.2, CPU): actions within 1.7e-6 of the step ball and
# refined costs within 9.7e-7 relative with the parallel search (1.7e-6 and 2.2e-7 backtracking,
# 2.2e-7 and 1.6e-7 with none; equal bit for bit with unroll_lbfgs). The bounds: about 5x those.
TOY_ACTION_TOL, TOY_COST_RTOL = 1e-5, 5e-6


@pytest.mark.slow
@pytest.mark.parametrize("ls, unroll", [("parallel", False), ("none", True)])
def test_the_planner_plans_what_it_plans_with_optaxs(ls, unroll):
    """With the hoisted first step (the default), a line search, and the steps unrolled (the
    line searches themselves are compared above, and by the measurement of the bounds)."""
    from soijax.planning.mpc import plan

    cfg = PlannerConfig(horizon=3, samples=16, refine=4, lbfgs_steps=4, linesearch=ls, unroll_lbfgs=unroll)
    assert cfg.hoist
    solves = {
        u: jax.jit(
            lambda k, u=u: plan(
                toy_dynamics,
                toy_cost,
                jnp.zeros((2, 4)),
                TOY_GRIPPERS,
                TOY_TARGET,
                k,
                dataclasses.replace(cfg, unrolled_lbfgs=u),
            )
        )
        for u in (False, True)
    }
    for seed in range(3):
        off, on = (solves[u](jax.random.PRNGKey(seed)) for u in (False, True))
        assert float(off.cost) < float(off.shooting_cost)  # refinement did something
        assert_same_plan(on, off, TOY_ACTION_TOL, TOY_COST_RTOL)
    with pytest.raises(AssertionError):  # and the comparison can fail: another key, another plan
        assert_same_plan(solves[True](jax.random.PRNGKey(9)), off, TOY_ACTION_TOL, TOY_COST_RTOL)


@pytest.mark.slow
def test_the_gnn_planner_plans_what_it_plans_with_optaxs():
    """test_planner's small GNN solve (hoisted, no line search), through the Controller. Measured on
    6 keys: actions within 7.8e-9 of the step ball, costs equal; the bounds are the toy model's."""
    from soijax.control import Controller
    from soijax.models import gnn
    from soijax.planning import CostConfig
    from soijax.tasks.planner_setup import scene

    model = gnn.ModelConfig(hidden=16, propagation_steps=1, history=2)
    params = gnn.init_params(model, jax.random.PRNGKey(0), 16)
    p, target, grippers = scene(16, jax.random.PRNGKey(1))
    state = gnn.initial_state(p, grippers, model.history)
    cfg = PlannerConfig(horizon=2, samples=8, refine=2, lbfgs_steps=3, linesearch="none")
    solves = {
        u: Controller(
            model, params, dataclasses.replace(cfg, unrolled_lbfgs=u), cost=CostConfig(sinkhorn_iterations=5)
        ).solve
        for u in (False, True)
    }
    for seed in range(2):
        off, on = (solves[u](state, target, jax.random.PRNGKey(seed)) for u in (False, True))
        assert_same_plan(on, off, TOY_ACTION_TOL, TOY_COST_RTOL)
    with pytest.raises(AssertionError):
        assert_same_plan(solves[True](state, target, jax.random.PRNGKey(4)), off, TOY_ACTION_TOL, TOY_COST_RTOL)
