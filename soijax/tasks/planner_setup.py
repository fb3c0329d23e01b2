"""The planner benchmarks' set-up: the configurations they time, the scene, the solve, and
the command-line options that choose them.

``bench_planner.py``, ``trace_planner.py``, ``count_planner.py``, ``plot_scaling.py`` and
``bench_gnn.py`` measure this one definition, so their numbers are about the same program.
A configuration is a dict of :data:`PRESETS`' fields (the model's ``hidden``, the loop's
``particles``, the cost's ``sinkhorn`` iterations and the planner's four sized fields);
:data:`VARIANTS` are the compiled-program choices a GPU timing depends on. The planner's
fields are set as ``--planner.FIELD`` (:func:`soijax.config.add_options`) over the preset's.
"""

from __future__ import annotations

import contextlib
import dataclasses

import jax
import jax.numpy as jnp

from soijax.config import add_options, from_options
from soijax.control import Controller
from soijax.models import DynState, ModelConfig, init_params
from soijax.planning import CostConfig, PlannerConfig


def _planner_fields(planner: PlannerConfig, **over) -> dict:
    """The planner fields a benchmark set-up varies, from a named planner (``PlannerConfig.preset``)."""
    fields = {k: getattr(planner, k) for k in ("samples", "refine", "horizon", "lbfgs_steps")}
    return {**fields, **over}


PRESETS = {
    # the paper: its planner (horizon 6, 256 samples, 8 refined by 11 L-BFGS steps), a 300-unit GNN, 128 particles
    "paper": dict(hidden=300, particles=128, **_planner_fields(PlannerConfig.preset("paper")), sinkhorn=30),
    # the demo's model size, with twice the demo's samples and refinement and the paper's L-BFGS steps
    "demo": dict(
        hidden=64, particles=64, **_planner_fields(PlannerConfig.preset("paper"), samples=128, refine=4), sinkhorn=30
    ),
}


def scene(n: int, key):
    """A loop of ``n`` particles at rest and a squeezed target (shapes are what matter)."""
    t = jnp.linspace(0, 2 * jnp.pi, n, endpoint=False)
    p = jnp.stack([0.15 * jnp.cos(t), 0.15 * jnp.sin(t), 0.5 + 0.0 * t], -1)
    target = p * jnp.array([0.7, 1.1, 1.0]) + 0.01 * jax.random.normal(key, p.shape)
    grippers = jnp.array([[0.147, 0.0, 0.5, 1.5708], [-0.147, 0.0, 0.5, -1.5708]])
    return p, target, grippers


# the compiled-program variants that a GPU timing depends on (defaults are the library's)
# (matmul_precision: jax.default_matmul_precision while tracing; "default" is XLA's choice,
# TF32 on recent NVIDIA GPUs; "BF16_BF16_F32" rounds matmul inputs to bf16 and accumulates in
# f32. Note that the name "bfloat16" means Precision.DEFAULT in jax, i.e. the default program:
# measured, it compiled to the same executable.)
# (compute_dtype: ModelConfig.compute_dtype, the GNN's matrix products in bf16 with f32 sums)
# (shooting_batch, scene_batch: lax.map over chunks of this many samples / scenes; 0: one vmap)
# (gather: ModelConfig.gather, "onehot" differentiates the edges' gathers as dense products)
VARIANTS = dict(
    unroll_horizon=None,
    unroll_lbfgs=False,
    sinkhorn_unroll=None,
    sinkhorn_solver="fused",
    matmul_precision="default",
    compute_dtype="float32",
    shooting_batch=0,
    scene_batch=0,
    gather="index",
)


# the VARIANTS that are planner fields: set as --planner.FIELD, recorded in the variant
PLANNER_VARIANTS = ("unroll_horizon", "unroll_lbfgs", "shooting_batch")
# the PRESETS fields that are not the planner's: options of their own (--hidden, ...)
SETUP_FIELDS = ("hidden", "particles", "sinkhorn")


def planner_of(cfg: dict, linesearch: str = "backtracking") -> PlannerConfig:
    """The planner of a benchmark configuration: its four varied fields, the library's defaults else."""
    return PlannerConfig(
        horizon=cfg["horizon"],
        samples=cfg["samples"],
        refine=cfg["refine"],
        lbfgs_steps=cfg["lbfgs_steps"],
        linesearch=linesearch,
    )


def make_solve(cfg: dict, planner: PlannerConfig, batch: int = 0, variant: dict | None = None):
    """``(solve(key) -> PlanResult, controller, variant)`` for one benchmark configuration.

    ``planner`` is the solve's planner as it stands (:func:`config_from_args` made it
    agree with ``cfg`` and ``variant``); ``cfg`` sizes the model and the cost."""
    variant = {**VARIANTS, **(variant or {})}
    mcfg = ModelConfig(hidden=cfg["hidden"], compute_dtype=variant["compute_dtype"], gather=variant["gather"])
    params = init_params(mcfg, jax.random.PRNGKey(0), cfg["particles"])
    cost = CostConfig(
        sinkhorn_iterations=cfg["sinkhorn"],
        sinkhorn_unroll=variant["sinkhorn_unroll"],
        sinkhorn_solver=variant["sinkhorn_solver"],
    )
    controller = Controller(mcfg, params, planner, cost=cost, scene_batch=variant["scene_batch"] or None)
    p, target, grippers = scene(cfg["particles"], jax.random.PRNGKey(1))
    state = DynState(jnp.broadcast_to(p, (mcfg.history,) + p.shape), grippers)
    if batch:
        states = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), state)
        targets = target[None] + 0.01 * jax.random.normal(jax.random.PRNGKey(4), (batch,) + target.shape)
        solve = lambda k: controller.solve_batch(states, targets, jax.random.split(k, batch))  # noqa: E731
    else:
        solve = lambda k: controller.solve(state, target, k)  # noqa: E731
    return solve, controller, variant


def precision(variant: dict):
    """The matmul-precision context a variant is traced under."""
    v = variant.get("matmul_precision", "default")
    return contextlib.nullcontext() if v == "default" else jax.default_matmul_precision(v)


def _variant_parser(v):
    if isinstance(v, str):
        return str
    if isinstance(v, int) and not isinstance(v, bool):
        return int
    return lambda x: x.lower() in ("1", "true", "yes")


def add_config_args(ap, variants: bool = True, linesearch: str = "backtracking") -> None:
    """``--preset``, ``--hidden`` / ``--particles`` / ``--sinkhorn``, the planner's
    ``--planner.FIELD`` (:func:`soijax.config.add_options`; unset fields are the preset's,
    and ``linesearch`` the script's default line search) and (``variants``) the other
    compiled-program variants."""
    ap.add_argument("--preset", choices=sorted(PRESETS), default="paper", help="the configuration options change")
    for k in SETUP_FIELDS:
        ap.add_argument(f"--{k}", dest=k, type=int, default=None, help="default: the preset's")
    add_options(ap, "planner", planner_of(PRESETS["paper"], linesearch), "; defaults shown: --preset paper's")
    ap.set_defaults(default_linesearch=linesearch)
    if variants:
        for k, v in VARIANTS.items():
            if k in PLANNER_VARIANTS:
                continue
            ap.add_argument(
                f"--{k.replace('_', '-')}",
                dest=k,
                default=None,
                type=_variant_parser(v),
                help=f"compiled-program variant (default {v})",
            )


def config_from_args(args) -> tuple[dict, dict, PlannerConfig]:
    """``(configuration, variant overrides, planner)`` from :func:`add_config_args`'s options.

    The configuration and the variant record the planner's fields they name, as set."""
    cfg = dict(PRESETS[args.preset])
    cfg.update({k: getattr(args, k) for k in SETUP_FIELDS if getattr(args, k, None) is not None})
    planner = from_options(args, "planner", planner_of(cfg, args.default_linesearch))
    cfg.update({k: getattr(planner, k) for k in ("samples", "refine", "horizon", "lbfgs_steps")})
    variant = {k: getattr(args, k) for k in VARIANTS if getattr(args, k, None) is not None}
    for k in PLANNER_VARIANTS:
        v = getattr(planner, k) if k != "shooting_batch" else planner.shooting_batch or 0
        if v != VARIANTS[k]:
            variant[k] = v
    return cfg, variant, planner


def planner_extras(planner: PlannerConfig) -> dict:
    """The planner's fields that neither the configuration nor the variant records, where set
    away from the library's defaults (e.g. ``--planner.memory 10``): they go into a result's key."""
    shown = {"samples", "refine", "horizon", "lbfgs_steps", "linesearch", "optimizer", *PLANNER_VARIANTS}
    default = PlannerConfig()
    return {
        f.name: getattr(planner, f.name)
        for f in dataclasses.fields(planner)
        if f.name not in shown and getattr(planner, f.name) != getattr(default, f.name)
    }


__all__ = [
    "PLANNER_VARIANTS",
    "PRESETS",
    "SETUP_FIELDS",
    "VARIANTS",
    "add_config_args",
    "config_from_args",
    "make_solve",
    "planner_extras",
    "planner_of",
    "precision",
    "scene",
]
