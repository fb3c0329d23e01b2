"""The planner's backtracking line search against optax's, which it replaces.

``soijax.planning.linesearch.scale_by_backtracking`` must make optax's trials and
return optax's step, value and gradient; only where the backward passes run differs.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from soijax.planning import linesearch, mpc
from soijax.planning.mpc import PlannerConfig, plan


def rosenbrock(x):
    return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2)


def walled(x):
    """A bowl that is NaN beyond radius 1: long trial steps must be cut, a NaN one refused."""
    r2 = jnp.sum(x * x)
    return jnp.where(r2 < 1.0, jnp.sum((x - 0.9) ** 2), jnp.nan)


def lbfgs_run(ls, fn, x0, steps):
    """L-BFGS with ``ls``; returns the iterates' values, steps and trial counts."""
    opt = optax.lbfgs(memory_size=5, linesearch=ls)
    value_and_grad = optax.value_and_grad_from_state(fn)

    def body(carry, _):
        x, state = carry
        v, g = value_and_grad(x, state=state)
        updates, state = opt.update(g, state, x, value=v, grad=g, value_fn=fn)
        ls_state = state[-1]
        x = optax.apply_updates(x, updates)
        return (x, state), (v, ls_state.learning_rate, ls_state.info.num_linesearch_steps, x)

    _, out = jax.lax.scan(body, (x0, opt.init(x0)), None, length=steps)
    return out


@pytest.fixture(scope="module")
def runs():
    """optax's and ours on Rosenbrock (16 starts) and on the walled bowl (8 starts), vmapped."""
    starts = {
        "rosenbrock": 1.2 * jax.random.normal(jax.random.PRNGKey(0), (16, 6)),
        "walled": 0.1 * jax.random.normal(jax.random.PRNGKey(1), (8, 4)) - 0.3,
    }
    fns = {"rosenbrock": rosenbrock, "walled": walled}
    lss = {
        "optax": optax.scale_by_backtracking_linesearch(6, store_grad=True),
        "ours": linesearch.scale_by_backtracking(6),
        # the sequential search's 7 trials, all at once
        "parallel": linesearch.scale_by_parallel_backtracking(7, decrease_factor=0.8),
        # fewer trials than the sequential search may need: must differ somewhere
        "parallel_short": linesearch.scale_by_parallel_backtracking(2, decrease_factor=0.8),
    }
    return {
        (f, k): jax.jit(jax.vmap(lambda x, f=f, k=k: lbfgs_run(lss[k], fns[f], x, 5)))(starts[f])
        for f in fns
        for k in lss
    }


@pytest.mark.parametrize("ours", ["ours", "parallel"])
@pytest.mark.parametrize("fn", ["rosenbrock", "walled"])
def test_same_trials_steps_values_and_iterates_as_optax(runs, fn, ours):
    (v0, lr0, n0, x0), (v1, lr1, n1, x1) = runs[(fn, "optax")], runs[(fn, ours)]
    np.testing.assert_array_equal(np.asarray(n1), np.asarray(n0))  # the same number of trials every step
    np.testing.assert_allclose(np.asarray(lr1), np.asarray(lr0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(v1), np.asarray(v0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(x1), np.asarray(x0), rtol=1e-5, atol=1e-6)
    if fn == "walled":
        assert np.asarray(n0).max() > 1, "no step backtracked: the comparison would not test the trials"


def test_fewer_parallel_trials_than_needed_change_the_steps(runs):
    """The comparison above can fail: with 2 trials a step the walled bowl's search ends elsewhere."""
    (_, _, _, x0), (_, _, n1, x1) = runs[("walled", "optax")], runs[("walled", "parallel_short")]
    assert np.asarray(n1).max() <= 2
    assert not np.allclose(np.asarray(x1), np.asarray(x0), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("ours", ["ours", "parallel", "parallel_short"])
def test_a_nan_trial_is_cut_back_and_never_taken(runs, ours):
    _, lr, n, x = runs[("walled", ours)]
    assert np.all(np.isfinite(np.asarray(x)))
    assert np.all(np.sum(np.asarray(x) ** 2, axis=-1) < 1.0)
    assert np.asarray(n).max() >= 2  # the wall made some first trials fail


def test_parallel_search_spends_the_same_work_every_step():
    """An L-BFGS update with it has no more loops than one without a line search (its two-loop
    recursion's): the trials are one batched pass; the sequential search adds its own."""

    def update_hlo(ls):
        opt = optax.lbfgs(memory_size=5, linesearch=ls)

        def update(x):
            v, g = jax.value_and_grad(rosenbrock)(x)
            return opt.update(g, opt.init(x), x, value=v, grad=g, value_fn=rosenbrock)

        return jax.jit(update).lower(jnp.zeros(6)).as_text().count("stablehlo.while")

    loops = update_hlo(None)
    assert update_hlo(linesearch.scale_by_backtracking(3)) == loops + 1
    assert update_hlo(linesearch.scale_by_parallel_backtracking(4)) == loops


def test_parallel_search_refuses_bad_settings():
    with pytest.raises(ValueError, match="trials"):
        linesearch.scale_by_parallel_backtracking(0)
    with pytest.raises(ValueError, match="decrease_factor"):
        linesearch.scale_by_parallel_backtracking(3, decrease_factor=1.0)


def test_planner_plans_what_it_planned_with_optax(monkeypatch):
    """A whole solve with the new line search equals the one with optax's, on a smooth toy model."""
    target = jnp.asarray(np.random.default_rng(3).normal(size=(2, 4)) * 0.02, jnp.float32)
    grippers = jnp.array([[0.13, 0.0, 0.5, 0.1], [-0.13, 0.0, 0.5, -0.2]], jnp.float32)

    def dynamics(s, a):
        return s + jnp.tanh(30.0 * a.reshape(2, 4)) * 0.01

    def stage_cost(s, t):
        return jnp.sum((s - t) ** 2) + 0.1 * jnp.sum(jnp.sin(40.0 * s))

    cfg = PlannerConfig(horizon=3, samples=16, refine=4, lbfgs_steps=6, linesearch="backtracking")
    ours = jax.jit(lambda k: plan(dynamics, stage_cost, jnp.zeros((2, 4)), grippers, target, k, cfg))
    res = ours(jax.random.PRNGKey(0))
    monkeypatch.setattr(
        mpc,
        "_linesearch",
        lambda c: optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=mpc.MAX_LINESEARCH_STEPS["backtracking"], store_grad=True
        ),
    )
    ref = jax.jit(lambda k: plan(dynamics, stage_cost, jnp.zeros((2, 4)), grippers, target, k, cfg))(
        jax.random.PRNGKey(0)
    )
    assert float(res.cost) < float(res.shooting_cost)  # refinement did something
    np.testing.assert_allclose(float(res.cost), float(ref.cost), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(res.actions), np.asarray(ref.actions), atol=1e-5)


def test_parallel_is_optax_only():
    with pytest.raises(ValueError, match="linesearch='parallel'"):
        PlannerConfig(linesearch="parallel", optimizer="jaxopt")
    with pytest.raises(ValueError, match="PlannerConfig.linesearch must be one of"):
        PlannerConfig(linesearch="wolfe")
