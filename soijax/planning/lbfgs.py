"""optax's L-BFGS with its two-loop recursion unrolled: a direction without a loop in the program.

``optax.scale_by_lbfgs`` applies its memory of ``m`` curvature pairs with two ``lax.scan``
loops over a ring buffer. Inside the planner's step loop each becomes a ``while`` of a few
tiny kernels per pair, which an accelerator runs with a device-to-host check per iteration.
:func:`scale_by_lbfgs_unrolled` does the same arithmetic in the same order with the loops
written out in Python over a buffer kept oldest pair first (a shift instead of a ring: every
index is static, so under ``vmap`` nothing becomes a gather or a scatter). The compact form
of Byrd, Nocedal and Schnabel would also do without a loop, but it reorders the sums and
needs a triangular solve; the unrolled recursion gives optax's iterates to float rounding.

What stays optax's: the pair ``(s, y) = (w_k − w_{k−1}, g_k − g_{k−1})`` enters the memory
at every step after the first (a pair with ``sᵀy = 0`` gets the weight 0, so it is a no-op
that still displaces the oldest pair; a negative ``sᵀy`` is kept as it is); the initial
scaling is ``γ = sᵀy / yᵀy`` of the newest pair (1 where ``yᵀy = 0``), and
``min(1, 1/‖g‖)`` on the first step.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional, Union

import jax
import jax.numpy as jnp
import optax


class ScaleByLBFGSUnrolledState(NamedTuple):
    """:class:`optax.ScaleByLBFGSState`'s fields, the memories ordered oldest pair first.

    Attributes:
      count: () int32, steps taken.
      params, updates: the previous step's parameters and gradient.
      diff_params_memory, diff_updates_memory: the pairs' ``s`` and ``y``, each leaf (m, ...).
      weights_memory: (m,) the pairs' ``1 / sᵀy`` (0 for an empty slot or ``sᵀy = 0``).
    """

    count: jax.Array
    params: Any
    updates: Any
    diff_params_memory: Any
    diff_updates_memory: Any
    weights_memory: jax.Array


def _pair(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


def _push(memory, new):
    """Drop the oldest entry of each (m, ...) leaf and append ``new`` as the newest."""
    return jax.tree.map(lambda m, x: jnp.concatenate([m[1:], x[None].astype(m.dtype)]), memory, new)


def precondition(updates, diff_params_memory, diff_updates_memory, weights_memory, identity_scale):
    """``H u`` by the two-loop recursion (Nocedal and Wright, algorithm 7.4), unrolled.

    ``updates``: a pytree; the memories: its leaves stacked (m, ...), oldest pair first;
    ``weights_memory`` (m,); ``identity_scale`` (): the initial ``H₀ = γ I``.
    """
    m = weights_memory.shape[0]
    vec, alphas = updates, [None] * m
    for i in reversed(range(m)):  # newest pair first
        alphas[i] = weights_memory[i] * optax.tree.real(optax.tree.vdot(_pair(diff_params_memory, i), vec))
        vec = optax.tree.cast_like(optax.tree.add_scale(vec, -alphas[i], _pair(diff_updates_memory, i)), vec)
    vec = optax.tree.scale(identity_scale, vec)
    for i in range(m):  # oldest pair first
        beta = weights_memory[i] * optax.tree.real(optax.tree.vdot(_pair(diff_updates_memory, i), vec))
        vec = optax.tree.cast_like(optax.tree.add_scale(vec, alphas[i] - beta, _pair(diff_params_memory, i)), vec)
    return vec


def scale_by_lbfgs_unrolled(memory_size: int = 10, scale_init_precond: bool = True) -> optax.GradientTransformation:
    """``optax.scale_by_lbfgs(memory_size, scale_init_precond)`` with no loop in its update."""
    if memory_size < 1:
        raise ValueError(f"memory_size must be >= 1, got {memory_size}")

    def init_fn(params) -> ScaleByLBFGSUnrolledState:
        stacked = jax.tree.map(lambda x: jnp.zeros((memory_size,) + x.shape, x.dtype), params)
        return ScaleByLBFGSUnrolledState(
            count=jnp.asarray(0, jnp.int32),
            params=optax.tree.zeros_like(params),
            updates=optax.tree.zeros_like(params),
            diff_params_memory=stacked,
            diff_updates_memory=stacked,
            weights_memory=jnp.zeros(memory_size),  # optax's dtype: the default float
        )

    def update_fn(updates, state: ScaleByLBFGSUnrolledState, params):
        started = state.count > 0
        diff_params = optax.tree.sub(params, state.params)
        diff_updates = optax.tree.sub(updates, state.updates)
        curvature = optax.tree.real(optax.tree.vdot(diff_updates, diff_params))
        weight = jnp.where(curvature == 0.0, 0.0, 1.0 / curvature)
        # before the first step there is no previous point: the pair is zero, as optax's
        diff_params, diff_updates, weight = jax.tree.map(
            lambda x: jnp.where(started, x, jnp.zeros_like(x)), (diff_params, diff_updates, weight)
        )
        dws = _push(state.diff_params_memory, diff_params)
        dus = _push(state.diff_updates_memory, diff_updates)
        rhos = _push(state.weights_memory, weight)
        if scale_init_precond:
            numerator = optax.tree.real(optax.tree.vdot(diff_updates, diff_params))
            denominator = optax.tree.norm(diff_updates, squared=True)
            identity_scale = jnp.where(denominator > 0.0, numerator / denominator, 1.0)
            capped_inv_norm = jnp.minimum(1.0, 1.0 / optax.tree.norm(jax.lax.stop_gradient(updates)))
            identity_scale = jnp.where(started, identity_scale, capped_inv_norm)
        else:
            identity_scale = 1.0
        direction = precondition(updates, dws, dus, rhos, identity_scale)
        return direction, ScaleByLBFGSUnrolledState(
            count=optax.safe_increment(state.count),
            params=params,
            updates=updates,
            diff_params_memory=dws,
            diff_updates_memory=dus,
            weights_memory=rhos,
        )

    return optax.GradientTransformation(init_fn, update_fn)


_DEFAULT = object()


def lbfgs_unrolled(
    learning_rate: Optional[optax.ScalarOrSchedule] = None,
    memory_size: int = 10,
    scale_init_precond: bool = True,
    linesearch: Union[optax.GradientTransformationExtraArgs, optax.GradientTransformation, None, object] = _DEFAULT,
) -> optax.GradientTransformationExtraArgs:
    """``optax.lbfgs`` (the same arguments and defaults) on :func:`scale_by_lbfgs_unrolled`.

    The chain is optax's: the direction, then ``−1`` or ``−learning_rate``, then the line
    search (optax's zoom search by default; None: none), so ``optax.value_and_grad_from_state``
    finds the line search's state where it finds it in optax's.
    """
    if linesearch is _DEFAULT:
        linesearch = optax.scale_by_zoom_linesearch(max_linesearch_steps=20, initial_guess_strategy="one")
    scaling = optax.scale(-1.0) if learning_rate is None else optax.scale_by_learning_rate(learning_rate)
    return optax.chain(
        scale_by_lbfgs_unrolled(memory_size, scale_init_precond),
        scaling,
        optax.identity() if linesearch is None else linesearch,
    )


__all__ = ["ScaleByLBFGSUnrolledState", "lbfgs_unrolled", "precondition", "scale_by_lbfgs_unrolled"]
