"""The first step's work that does not depend on the action, done once a solve (``PlannerConfig.hoist``).

Every sample and every L-BFGS evaluation starts ``dynamics(state, a_0)`` from the same
state, and whatever the step computes from the state alone (for the GNN: the graph, the
edge features, the edge encoder and the edge term of the messages) is the same each time.
:func:`split_first_step` unzips the step by data dependence, with the partial evaluation
that ``jax.linearize`` is built on: the part that reads the state alone runs once, where
it is called, and its results (the residuals) become constants of the part that reads the
action. Under ``vmap`` a constant stays unbatched and in a loop it is an invariant, so the
residuals are computed once per solve, not once per sample and evaluation. The two parts
are the step's own operations, split, not a rewrite: the same function of the action.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
from jax._src.interpreters import partial_eval as pe  # jax has no public partial evaluation
from jax.extend.core import jaxpr_as_fun


def split_first_step(dynamics: Callable[[Any, jax.Array], Any], state, action: jax.ShapeDtypeStruct):
    """``first(a) == dynamics(state, a)`` for any ``a`` of ``action``'s shape and dtype, with the
    work that reads ``state`` alone done now, once.

    Returns ``(first, residuals)``: ``first(a) -> next state``, and the list of arrays it captures.
    """
    leaves = jax.tree.leaves(state)
    # make_jaxpr returns what partial_eval_jaxpr_nounits takes in every jax it runs on
    # (a ClosedJaxpr up to 0.10, a Jaxpr with its constants from 0.11)
    jaxpr, out_shape = jax.make_jaxpr(dynamics, return_shape=True)(state, action)
    if "custom_vjp" in str(jaxpr):
        # a custom_vjp (the FEM's equilibrium) does not split: its backward would be handed the
        # residuals of another program, so such a step runs whole, as without hoisting
        return (lambda a: dynamics(state, a)), []
    unknowns = [False] * len(leaves) + [True]  # the state is known now, the action is not
    known, unknown, _, res_avals = pe.partial_eval_jaxpr_nounits(jaxpr, unknowns, instantiate=True)
    residuals = jaxpr_as_fun(known)(*leaves)  # every output is instantiated unknown: residuals alone
    assert len(residuals) == len(res_avals), (len(residuals), len(res_avals))
    out_tree = jax.tree.structure(out_shape)

    def first(a: jax.Array):
        return jax.tree.unflatten(out_tree, jaxpr_as_fun(unknown)(*residuals, a))

    return first, list(residuals)
