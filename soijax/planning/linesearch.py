"""A backtracking line search that differentiates once per step, for L-BFGS under ``vmap``.

``optax.scale_by_backtracking_linesearch(store_grad=True)`` linearises the objective at
every trial and keeps the accepted trial's gradient through a ``lax.cond``, which under
``vmap`` (the planner refines several candidates at once) becomes a ``select``: every trial
pays a backward pass. :func:`scale_by_backtracking` makes the same trials in the same order
and returns the same step, value and gradient (tested against optax), but a trial runs the
forward pass alone, keeping its residuals (``jax.vjp``), and one backward pass runs after
the loop, for the accepted trial: a step accepted at its first trial costs what a fixed
step costs. Its state is optax's ``ScaleByBacktrackingLinesearchState``, so
``optax.value_and_grad_from_state`` reads it as it reads optax's.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax
from optax._src.linesearch import BacktrackingLinesearchInfo, ScaleByBacktrackingLinesearchState


def _decrease_error(stepsize, slope, value, new_value, slope_rtol, rtol):
    """optax's Armijo residual ``max(f(w + ηu) − (1 + δ) f(w) − η c ⟨u, ∇f⟩, 0)``; NaN is infinite."""
    err = new_value - (1.0 + rtol) * value - stepsize * slope_rtol * slope
    return jnp.maximum(jnp.where(jnp.isnan(err), jnp.inf, err), 0.0)


def scale_by_backtracking(
    max_backtracking_steps: int,
    slope_rtol: float = 1e-4,
    decrease_factor: float = 0.8,
    increase_factor: float = 1.5,
    max_learning_rate: float = 1.0,
    atol: float = 0.0,
    rtol: float = 0.0,
) -> optax.GradientTransformationExtraArgs:
    """optax's backtracking line search with ``store_grad=True`` (same arguments and defaults).

    Trials ``η_0 = min(increase_factor · η_prev, max_learning_rate)``, then
    ``η_k = decrease_factor · η_{k−1}``, until ``f(w + η_k u)`` meets the sufficient
    decrease or ``max_backtracking_steps + 1`` trials are spent; an infinite residual
    (a NaN or infinite value) makes the step 0. The gradient stored is the one at the
    last trial, as optax stores it.
    """

    def init_fn(params) -> ScaleByBacktrackingLinesearchState:
        dtype = jnp.real(jnp.empty((), jax.tree.leaves(params)[0].dtype)).dtype
        return ScaleByBacktrackingLinesearchState(
            learning_rate=jnp.array(1.0, dtype),
            value=jnp.array(jnp.inf, dtype),
            grad=optax.tree.zeros_like(params),
            info=BacktrackingLinesearchInfo(
                num_linesearch_steps=jnp.asarray(0), decrease_error=jnp.array(jnp.inf, dtype)
            ),
        )

    def update_fn(updates, state, params, *, value, grad, value_fn: Callable, **extra_args):
        if extra_args:
            raise TypeError(f"scale_by_backtracking: unexpected arguments {sorted(extra_args)}")
        slope = optax.tree.real(optax.tree.vdot(updates, optax.tree.conj(grad)))

        def trial(lr):
            new_value, pullback = jax.vjp(value_fn, optax.tree.add_scale(params, lr, updates))
            err = _decrease_error(lr, slope, value, new_value, slope_rtol, rtol)
            return new_value, jax.tree.leaves(pullback), err, pullback

        lr = jnp.minimum(increase_factor * state.learning_rate, max_learning_rate).astype(state.learning_rate.dtype)
        new_value, residuals, err, pullback = trial(lr)
        # the pullback is a pytree of its residuals: the loop carries the leaves of the last trial's,
        # and its first trial's structure (same function, same shapes) puts them back together
        treedef = jax.tree.structure(pullback)

        def cond(c):
            _, _, _, err, it = c
            return ~(err <= atol) & (it <= max_backtracking_steps)

        def body(c):
            lr, _, _, _, it = c
            lr = (decrease_factor * lr).astype(lr.dtype)
            v, res, e, _ = trial(lr)
            return lr, v.astype(new_value.dtype), res, e.astype(err.dtype), it + 1

        lr, new_value, residuals, err, it = jax.lax.while_loop(
            cond, body, (lr, new_value, residuals, err, jnp.asarray(1))
        )
        (new_grad,) = jax.tree.unflatten(treedef, residuals)(jnp.ones_like(new_value))
        new_lr = jnp.where(jnp.isinf(err), 0.0, lr).astype(lr.dtype)
        new_state = ScaleByBacktrackingLinesearchState(
            learning_rate=new_lr,
            value=new_value,
            grad=new_grad,
            info=BacktrackingLinesearchInfo(num_linesearch_steps=it, decrease_error=err),
        )
        return optax.tree.scale(new_lr, updates), optax.tree.cast_like(new_state, other_tree=state)

    return optax.GradientTransformationExtraArgs(init_fn, update_fn)


def scale_by_parallel_backtracking(
    trials: int = 4,
    decrease_factor: float = 0.5,
    slope_rtol: float = 1e-4,
    increase_factor: float = 1.5,
    max_learning_rate: float = 1.0,
    atol: float = 0.0,
    rtol: float = 0.0,
) -> optax.GradientTransformationExtraArgs:
    """Backtracking with a fixed amount of work: all ``trials`` steps at once, the largest that passes.

    The trials are :func:`scale_by_backtracking`'s, ``η_k = decrease_factor^k ·
    min(increase_factor · η_prev, max_learning_rate)`` for ``k < trials``, evaluated in one
    batched forward pass (each trial's residuals kept). The first (largest) that meets
    Armijo's condition is the step the sequential search stops at, so with ``trials =
    max_backtracking_steps + 1`` both give the same step, value and gradient (tested); when
    none passes the smallest is taken, and a non-finite value there makes the step 0. One
    backward pass runs, for the accepted trial.

    Why: a real-time solve is budgeted by its slowest step. The sequential search spends
    one to ``max_backtracking_steps + 1`` forward passes, so the solve's time follows the
    data; this one always spends ``trials``, batched, which an accelerator runs in about
    the time of one.
    """
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if not 0 < decrease_factor < 1:
        raise ValueError(f"decrease_factor must lie in (0, 1), got {decrease_factor}")

    init_fn = scale_by_backtracking(
        trials - 1, slope_rtol, decrease_factor, increase_factor, max_learning_rate, atol, rtol
    ).init

    def update_fn(updates, state, params, *, value, grad, value_fn: Callable, **extra_args):
        if extra_args:
            raise TypeError(f"scale_by_parallel_backtracking: unexpected arguments {sorted(extra_args)}")
        slope = optax.tree.real(optax.tree.vdot(updates, optax.tree.conj(grad)))
        dtype = state.learning_rate.dtype
        lr0 = jnp.minimum(increase_factor * state.learning_rate, max_learning_rate).astype(dtype)
        # the sequential search's trials, each step the previous one times the factor
        lrs = lr0 * jnp.cumprod(jnp.full((trials,), decrease_factor, dtype).at[0].set(1.0))
        treedef = []

        def trial(lr):
            new_value, pullback = jax.vjp(value_fn, optax.tree.add_scale(params, lr, updates))
            treedef.append(jax.tree.structure(pullback))  # the same for every trial: one function
            return new_value, jax.tree.leaves(pullback)

        values, residuals = jax.vmap(trial)(lrs)
        errs = jax.vmap(lambda lr, v: _decrease_error(lr, slope, value, v, slope_rtol, rtol))(lrs, values)
        passed = errs <= atol
        k = jnp.where(jnp.any(passed), jnp.argmax(passed), trials - 1)
        lr, new_value, err = lrs[k], values[k], errs[k]
        (new_grad,) = jax.tree.unflatten(treedef[0], [r[k] for r in residuals])(jnp.ones_like(new_value))
        new_lr = jnp.where(jnp.isinf(err), 0.0, lr).astype(dtype)
        new_state = ScaleByBacktrackingLinesearchState(
            learning_rate=new_lr,
            value=new_value,
            grad=new_grad,
            info=BacktrackingLinesearchInfo(num_linesearch_steps=k + 1, decrease_error=err),
        )
        return optax.tree.scale(new_lr, updates), optax.tree.cast_like(new_state, other_tree=state)

    return optax.GradientTransformationExtraArgs(init_fn, update_fn)


__all__ = ["scale_by_backtracking", "scale_by_parallel_backtracking"]
