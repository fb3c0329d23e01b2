"""Gradient-based MPC: random shooting, then L-BFGS on the best few samples.

The planner knows nothing of GNNs or particles: it takes a dynamics function
``dynamics(state, action) -> state`` and a stage cost ``stage_cost(state, target) ->
()``, so any model (the learned GNN, a baseline, a linear system in a test) and any
cost plug in unchanged. It minimises

    J(a_{0:T-1}) = Σ_{t=1..T} L(x_t, x*)     (or L(x_T, x*) alone, ``terminal_only``)

subject to ``‖a_t‖_w ≤ ε`` and ``d_lb ≤ ‖R0_t − R1_t‖ ≤ d_ub``. The constraints hold
by construction: the optimiser works on unconstrained ``u``, squashed smoothly into
the open step ball, then the translations are shortened where the gripper distance
would leave its bounds (:func:`soijax.constraints.project_sequence`). Every action
the planner can return is therefore feasible, whatever the cost or the optimiser does.

One call of :func:`plan` is one ``jit``-able function of arrays: shooting, ranking,
refinement and the final evaluation all happen inside it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax

from soijax import constraints as cons
from soijax.costs import resolve_unroll
from soijax.planning.hoist import split_first_step
from soijax.planning.lbfgs import lbfgs_unrolled
from soijax.planning.linesearch import scale_by_backtracking, scale_by_parallel_backtracking

Dynamics = Callable[[Any, jax.Array], Any]
StageCost = Callable[[Any, Any], jax.Array]


LINESEARCHES = ("backtracking", "parallel", "zoom", "none")


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Planner settings (the paper's horizon 6 and 11 gradient steps by default).

    Attributes:
      horizon: planning horizon ``T``.
      samples: random-shooting samples.
      refine: how many of the best samples L-BFGS refines (``M``).
      lbfgs_steps: L-BFGS iterations per refined sample.
      memory: L-BFGS memory size.
      linesearch: ``"backtracking"`` (Armijo's, trials one after another until one
        passes), ``"parallel"`` (the same rule on a fixed set of trials evaluated at once:
        the same work every solve, for a bounded latency), ``"zoom"`` (optax's default,
        costly under ``vmap``) or ``"none"`` (a fixed ``learning_rate`` along the L-BFGS
        direction).
      learning_rate: step along the L-BFGS direction when ``linesearch="none"``.
      terminal_only: cost on the last predicted state alone.
      shoot_radius: random-shooting actions fill this fraction of the step ball.
      tol: gradient-norm tolerance behind ``PlanResult.converged``.
      optimizer: ``"optax"`` (``optax.lbfgs``, maintained) or ``"jaxopt"``
        (``jaxopt.LBFGS``, unmaintained upstream but still selectable).
      unroll_horizon: unroll the rollout over the horizon in the compiled
        program (a GPU pays a device-to-host loop check per rolled iteration).
        None (default): unrolled on an accelerator, rolled on a CPU, where it
        runs as fast and compiles in half the time (measured).
      unroll_lbfgs: likewise for the L-BFGS iterations (optax only; longer
        compiles, so off by default).
      shooting_batch: evaluate the samples this many at a time (``lax.map``)
        instead of all at once (``vmap``): same costs, memory bounded by the
        chunk. None: all at once. The paper's GNN holds about 1.8 MB of edge
        activations per sample and step in float32 (128 particles × 12 slots × 300),
        several of them live at once, so thousands of samples want chunks.
      hoist: compute the first step's work that does not depend on the action (for the
        GNN: the graph, edge features and edge encoder of the current state) once per
        solve instead of once per sample and evaluation (:mod:`soijax.planning.hoist`);
        the same function, False computes it where it is used.
      unrolled_lbfgs: L-BFGS's two-loop recursion written out over its memory
        (:func:`soijax.planning.lbfgs.lbfgs_unrolled`: optax's iterates, no loop inside a
        step) instead of ``optax.lbfgs``'s two rolled loops (optax only).
    """

    horizon: int = 6
    samples: int = 256
    refine: int = 8
    lbfgs_steps: int = 11
    memory: int = 5
    linesearch: str = "backtracking"
    learning_rate: float = 0.5
    terminal_only: bool = False
    shoot_radius: float = 0.95
    tol: float = 1e-6
    optimizer: str = "optax"
    unroll_horizon: Optional[bool] = None
    unroll_lbfgs: bool = False
    shooting_batch: Optional[int] = None
    hoist: bool = True
    unrolled_lbfgs: bool = False

    def __post_init__(self):
        if self.optimizer not in ("optax", "jaxopt"):
            raise ValueError(f"PlannerConfig.optimizer must be 'optax' or 'jaxopt', got {self.optimizer!r}")
        if self.linesearch not in LINESEARCHES:
            raise ValueError(
                f"PlannerConfig.linesearch must be one of {', '.join(LINESEARCHES)}, got {self.linesearch!r}"
            )
        if self.optimizer == "jaxopt" and self.linesearch == "parallel":
            raise ValueError(
                "PlannerConfig.linesearch='parallel' is optax's only; with optimizer='jaxopt' "
                "use 'backtracking', 'zoom' or 'none'"
            )
        for name in ("horizon", "samples", "memory"):
            if getattr(self, name) < 1:
                raise ValueError(f"PlannerConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not (1 <= self.refine <= self.samples):
            raise ValueError(f"PlannerConfig.refine must lie in [1, samples] = [1, {self.samples}], got {self.refine}")
        if self.lbfgs_steps < 0:
            raise ValueError(f"PlannerConfig.lbfgs_steps must be >= 0, got {self.lbfgs_steps}")
        if not (0 < self.shoot_radius < 1):
            raise ValueError(f"PlannerConfig.shoot_radius must lie in (0, 1), got {self.shoot_radius}")
        if not self.learning_rate > 0:
            raise ValueError(f"PlannerConfig.learning_rate must be positive, got {self.learning_rate}")
        if not self.tol >= 0:
            raise ValueError(f"PlannerConfig.tol must be >= 0, got {self.tol}")
        for name in ("hoist", "unrolled_lbfgs"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"PlannerConfig.{name} must be True or False, got {getattr(self, name)!r}")
        if self.unrolled_lbfgs and self.optimizer == "jaxopt":
            raise ValueError("PlannerConfig.unrolled_lbfgs is optax's only; with optimizer='jaxopt' leave it False")
        if self.shooting_batch is not None and self.shooting_batch < 1:
            raise ValueError(f"PlannerConfig.shooting_batch must be >= 1 or None, got {self.shooting_batch}")

    @classmethod
    def preset(cls, name: str) -> "PlannerConfig":
        """The named planner of :data:`PRESETS` (``paper``, ``demo``, ``cpu``)."""
        if name not in PRESETS:
            raise ValueError(f"PlannerConfig.preset: unknown preset {name!r}; known: {', '.join(PRESETS)}")
        return PRESETS[name]


# the named planners, defined once: the CLI, the experiments and the benchmarks take them by name
PRESETS = {
    # the paper's: 256 samples, the best 8 refined by 11 L-BFGS steps, horizon 6
    "paper": PlannerConfig(),
    # the demo's: lighter, so that the demo stays well under a minute on two CPU cores
    "demo": PlannerConfig(samples=64, refine=2, lbfgs_steps=6),
    # evaluate's on a CPU: the paper's solve of the paper-sized model takes tens of seconds
    # on two cores, this one of the small model about half a second
    "cpu": PlannerConfig(horizon=4, samples=32, refine=2, lbfgs_steps=3),
}


class PlanResult(NamedTuple):
    """What :func:`plan` returns.

    Attributes:
      actions: (T, 8) feasible actions; execute ``actions[0]``.
      cost: () cost of ``actions`` (evaluated on exactly these actions).
      shooting_cost: () best cost among the random-shooting samples.
      grippers: (T, 2, 4) gripper poses the actions lead to.
      converged: () bool, the refined solution's gradient norm is below ``tol``.
      grad_norm: () gradient norm (w.r.t. ``u``) at the returned solution.
      refined_costs: (M,) final cost of each refined candidate.
    """

    actions: jax.Array
    cost: jax.Array
    shooting_cost: jax.Array
    grippers: jax.Array
    converged: jax.Array
    grad_norm: jax.Array
    refined_costs: jax.Array


def squash(bounds: cons.Bounds, u: jax.Array) -> jax.Array:
    """Map unconstrained ``u`` (..., 8) into the open weighted step ball, smoothly."""
    w = jnp.asarray(bounds.weights, u.dtype)
    r2 = jnp.sum(u * u, axis=-1, keepdims=True)
    return bounds.eps * u / jnp.sqrt(1.0 + r2) / w


def unsquash(bounds: cons.Bounds, a: jax.Array, max_fraction: float = 0.999) -> jax.Array:
    """Inverse of :func:`squash` for actions inside the ball (clamped to ``max_fraction``·ε)."""
    w = jnp.asarray(bounds.weights, a.dtype)
    v = a * w
    n = jnp.linalg.norm(v, axis=-1, keepdims=True)
    lim = max_fraction * bounds.eps
    v = v * jnp.minimum(1.0, lim / jnp.maximum(n, 1e-12))
    n2 = jnp.sum(v * v, axis=-1, keepdims=True)
    return v / jnp.sqrt(bounds.eps**2 - n2)


def feasible_actions(bounds: cons.Bounds, grippers: jax.Array, u: jax.Array):
    """Feasible actions (T, 8) and gripper poses (T, 2, 4) for unconstrained ``u`` (T, 8)."""
    return cons.project_sequence(bounds, grippers, squash(bounds, u))


def trajectory_cost(
    dynamics: Dynamics,
    stage_cost: StageCost,
    state,
    target,
    actions: jax.Array,
    terminal_only: bool = False,
    unroll: bool = False,
    first_step: Optional[Callable[[jax.Array], Any]] = None,
) -> jax.Array:
    """``Σ_t L(x_t, x*)`` over the states that ``actions`` (T, 8) lead to from ``state``.

    The rollout is sequential, but the stage costs are not: they are evaluated on
    the stacked states at once (``vmap`` over ``t``), so an iterative cost such as
    Sinkhorn adds its iterations to the solve's critical path once, not ``T`` times.
    ``first_step``: ``dynamics(state, ·)`` with its action-independent work done
    (:func:`~soijax.planning.hoist.split_first_step`); it takes the first action, outside the scan.
    """

    def body(s, a):
        s = dynamics(s, a)
        return s, None if terminal_only else s

    with jax.named_scope("rollout"):
        if first_step is None:
            last, states = jax.lax.scan(body, state, actions, unroll=unroll)
        else:
            first = first_step(actions[0])
            last, rest = jax.lax.scan(body, first, actions[1:], unroll=unroll)
            if not terminal_only:
                states = jax.tree.map(lambda x, xs: jnp.concatenate([x[None], xs]), first, rest)
    with jax.named_scope("cost"):
        if terminal_only:
            return stage_cost(last, target)
        return jnp.sum(jax.vmap(stage_cost, in_axes=(0, None))(states, target))


def _sample_u(key, bounds: cons.Bounds, config: PlannerConfig, dtype):
    """Uniform samples (S, T, 8) in the weighted step ball (radius ``shoot_radius``·ε), as ``u``."""
    v = cons.sample_step_ball(key, bounds, (config.samples, config.horizon), config.shoot_radius, dtype)
    return v / jnp.sqrt(bounds.eps**2 - jnp.sum(v * v, axis=-1, keepdims=True))


# the most function evaluations one line search may spend, the same for both backends
# (under vmap a line search runs until its slowest lane stops, so the cap is paid often)
MAX_LINESEARCH_STEPS = {"backtracking": 6, "zoom": 10}
# "parallel": always these trials, each half the one before (down to 1/8 of the first guess)
PARALLEL_TRIALS, PARALLEL_DECREASE = 4, 0.5


def _linesearch(config: PlannerConfig):
    if config.linesearch == "zoom":
        return optax.scale_by_zoom_linesearch(max_linesearch_steps=MAX_LINESEARCH_STEPS["zoom"])
    if config.linesearch == "backtracking":  # optax's trials, one backward pass a step (linesearch.py)
        return scale_by_backtracking(max_backtracking_steps=MAX_LINESEARCH_STEPS["backtracking"])
    if config.linesearch == "parallel":
        return scale_by_parallel_backtracking(PARALLEL_TRIALS, decrease_factor=PARALLEL_DECREASE)
    return None


def _refine_jaxopt(objective, u0, config: PlannerConfig):
    """``jaxopt.LBFGS`` from ``u0``; returns (u, cost, grad_norm), never worse than ``u0``."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import jaxopt

    kwargs = dict(
        fun=objective, maxiter=config.lbfgs_steps, history_size=config.memory, tol=config.tol, implicit_diff=False
    )
    if config.linesearch == "none":
        kwargs["stepsize"] = config.learning_rate
    else:
        kwargs.update(linesearch=config.linesearch, maxls=MAX_LINESEARCH_STEPS[config.linesearch])
    u, _ = jaxopt.LBFGS(**kwargs).run(u0)
    v, g = jax.value_and_grad(objective)(u)
    v0, g0 = jax.value_and_grad(objective)(u0)
    better = jnp.isfinite(v) & (v <= v0)
    return (
        jnp.where(better, u, u0),
        jnp.where(better, v, v0),
        jnp.where(better, optax.tree.norm(g), optax.tree.norm(g0)),
    )


def _refine(objective, u0, config: PlannerConfig):
    """L-BFGS from ``u0`` (T, 8); returns the best (u, cost, grad_norm) seen."""
    if config.optimizer == "jaxopt":
        return _refine_jaxopt(objective, u0, config)
    lbfgs = lbfgs_unrolled if config.unrolled_lbfgs else optax.lbfgs
    if config.linesearch == "none":
        opt = lbfgs(learning_rate=config.learning_rate, memory_size=config.memory, linesearch=None)
    else:
        opt = lbfgs(memory_size=config.memory, linesearch=_linesearch(config))
    if config.linesearch == "none":
        value_and_grad = lambda u, state: jax.value_and_grad(objective)(u)  # noqa: E731
    else:  # the line search stores the value and gradient of the accepted point
        value_and_grad = optax.value_and_grad_from_state(objective)

    def body(_, carry):
        u, state, best_u, best_v, best_g = carry
        v, g = value_and_grad(u, state=state)
        # the optimiser's own work (the two-loop recursion, the line search's arithmetic;
        # a line search's evaluations of the objective carry the objective's scopes inside this one)
        with jax.named_scope("lbfgs"):
            gn = optax.tree.norm(g)
            better = v < best_v
            best_u = jnp.where(better, u, best_u)
            best_g = jnp.where(better, gn, best_g)
            best_v = jnp.where(better, v, best_v)
            updates, state = opt.update(g, state, u, value=v, grad=g, value_fn=objective)
            u = optax.apply_updates(u, updates)
            u = jnp.where(jnp.all(jnp.isfinite(u)), u, best_u)  # a bad step never poisons the search
        return u, state, best_u, best_v, best_g

    init = (u0, opt.init(u0), u0, jnp.asarray(jnp.inf, u0.dtype), jnp.asarray(jnp.inf, u0.dtype))
    u, state, best_u, best_v, best_g = jax.lax.fori_loop(0, config.lbfgs_steps, body, init, unroll=config.unroll_lbfgs)
    # the last iterate has not been evaluated yet
    v, g = jax.value_and_grad(objective)(u)
    better = v < best_v
    return (
        jnp.where(better, u, best_u),
        jnp.where(better, v, best_v),
        jnp.where(better, optax.tree.norm(g), best_g),
    )


def plan(
    dynamics: Dynamics,
    stage_cost: StageCost,
    state,
    grippers: jax.Array,
    target,
    key: jax.Array,
    config: PlannerConfig = PlannerConfig(),
    bounds: cons.Bounds = cons.Bounds(),
    warm_start: Optional[jax.Array] = None,
) -> PlanResult:
    """Plan ``config.horizon`` feasible actions from ``state`` towards ``target``.

    Args:
      dynamics: ``(state, action (8,)) -> state``, differentiable.
      stage_cost: ``(state, target) -> ()``, differentiable.
      state: the model's current state (any pytree).
      grippers: (2, 4) current gripper poses, for the constraints.
      target: whatever ``stage_cost`` compares against (e.g. (n, 3) particles).
      key: PRNG key for random shooting.
      config, bounds: planner settings and the constraint set (static under ``jit``).
      warm_start: (T, 8) previous plan shifted by one step (:func:`shift`); it
        replaces one random sample.

    Returns:
      :class:`PlanResult`.
    """
    dtype = grippers.dtype
    unroll = resolve_unroll(config.unroll_horizon)
    first_step = None
    if config.hoist:  # the action-independent work of the first step, once (hoist.py)
        with jax.named_scope("hoist"):
            first_step, _ = split_first_step(dynamics, state, jax.ShapeDtypeStruct((8,), dtype))

    def actions_of(u):
        with jax.named_scope("actions"):
            return feasible_actions(bounds, grippers, u)[0]

    def cost_of(actions):
        return trajectory_cost(
            dynamics, stage_cost, state, target, actions, config.terminal_only, unroll, first_step=first_step
        )

    def objective(u):
        return cost_of(actions_of(u))

    # the scopes name the solve's phases in a profile (benchmarks/trace_planner.py); names change no number
    with jax.named_scope("shoot"):
        u_samples = _sample_u(key, bounds, config, dtype)
        if warm_start is not None:
            u_samples = u_samples.at[0].set(unsquash(bounds, warm_start.astype(dtype)))
        if config.shooting_batch is None or config.shooting_batch >= config.samples:
            costs = jax.vmap(objective)(u_samples)
        else:
            costs = jax.lax.map(objective, u_samples, batch_size=config.shooting_batch)
        costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
        neg_best, idx = jax.lax.top_k(-costs, config.refine)
        shooting_cost = -neg_best[0]
    with jax.named_scope("refine"):
        u_best, v_best, g_best = jax.vmap(lambda u0: _refine(objective, u0, config))(u_samples[idx])
    with jax.named_scope("final"):
        v_best = jnp.where(jnp.isfinite(v_best), v_best, jnp.inf)
        i = jnp.argmin(v_best)
        # refinement starts from each sample, so it can only match or improve on it;
        # still guard against a NaN objective by falling back to the best sample
        use_refined = v_best[i] <= shooting_cost
        u = jnp.where(use_refined, u_best[i], u_samples[idx[0]])
        actions, grips = feasible_actions(bounds, grippers, u)
        cost = cost_of(actions)
        grad_norm = jnp.where(use_refined, g_best[i], jnp.inf)
    return PlanResult(
        actions=actions,
        cost=cost,
        shooting_cost=shooting_cost,
        grippers=grips,
        converged=grad_norm < config.tol,
        grad_norm=grad_norm,
        refined_costs=v_best,
    )


def shift(actions: jax.Array) -> jax.Array:
    """Warm start for the next control step: drop the executed action, repeat zero at the end."""
    return jnp.concatenate([actions[1:], jnp.zeros_like(actions[:1])], axis=0)
