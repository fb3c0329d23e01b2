"""What the benchmark scripts share: the planner's configurations and scene, and the bookkeeping.

The planner set-up (:data:`PRESETS`, :data:`VARIANTS`, :func:`scene`, :func:`make_solve`,
:func:`precision`, the ``--preset`` options of :func:`add_config_args`) is what
``bench_planner.py``, ``trace_planner.py``, ``count_planner.py``, ``plot_scaling.py`` and
``bench_gnn.py`` measure, so one definition keeps their numbers about the same program.
The bookkeeping (:func:`record_row`, :func:`finish`, :func:`add_output_args`,
:func:`record_json`, :func:`device_name`) writes ``RESULTS.md`` the same way from every script.
:func:`pin_to_one_core` restarts ``bench_soak.py`` or ``bench_latency.py`` on one core; what they
time and record alike is :mod:`soijax.tasks.timing` (imported here for them).

It imports jax: ``bench_scaling.py`` imports it only after setting ``XLA_FLAGS``.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

from soijax.control import Controller
from soijax.models import DynState, ModelConfig, init_params
from soijax.planning import CostConfig, PlannerConfig
from soijax.tasks.tables import upsert_row
from soijax.tasks.timing import (  # noqa: F401  (the benchmarks import these from here)
    DEFAULT_TASKS,
    ONE_THREAD_FLAGS,
    cpu_ticks,
    device_name,
    one_thread,
    solve_stats,
    timed_call,
    trial_episodes,
    versions,
)


def load_test_module(name: str):
    """A test module of ``tests/`` loaded by its path: a tolerance benchmark measures the very
    constants and fixtures its test compares."""
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "tests" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "RESULTS.md")


def record_row(section: str, header: str, key: str, cells: str) -> None:
    """Put the table row ``key + cells`` under ``section`` of RESULTS.md, replacing a row with the same key."""
    text = open(RESULTS).read() if os.path.exists(RESULTS) else "# Benchmark results\n"
    with open(RESULTS, "w") as f:
        f.write(upsert_row(text, section, header, key, cells))


def finish(args, result: dict, describe, write_results, summary: str) -> None:
    """Print, then write the JSON and the RESULTS.md row as the command line asks."""
    print(summary)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    if not args.no_write:
        write_results(result)


def add_output_args(ap) -> None:
    """``--json``, ``--no-write`` and ``--from-json``, the same in every benchmark."""
    ap.add_argument("--json", default=None, help="also write the result(s) here")
    ap.add_argument("--no-write", action="store_true", help="do not touch benchmarks/RESULTS.md")
    ap.add_argument(
        "--from-json",
        nargs="+",
        default=None,
        help="only record results measured elsewhere (e.g. on a GPU machine) into RESULTS.md",
    )


def record_json(files, write_results, key=None) -> None:
    """Record results measured elsewhere: each file holds one result, a list of them, or a list under ``key``."""
    for f in files:
        data = json.loads(Path(f).read_text())
        data = data[key] if key else data
        for r in data if isinstance(data, list) else [data]:
            write_results(r)


# ----------------------------------------------------------------------------- the planner's set-up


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


def make_solve(cfg: dict, linesearch: str, batch: int = 0, optimizer: str = "optax", variant: dict | None = None):
    """``(solve(key) -> PlanResult, controller, variant)`` for one benchmark configuration."""
    variant = {**VARIANTS, **(variant or {})}
    mcfg = ModelConfig(hidden=cfg["hidden"], compute_dtype=variant["compute_dtype"], gather=variant["gather"])
    params = init_params(mcfg, jax.random.PRNGKey(0), cfg["particles"])
    planner = PlannerConfig(
        horizon=cfg["horizon"],
        samples=cfg["samples"],
        refine=cfg["refine"],
        lbfgs_steps=cfg["lbfgs_steps"],
        linesearch=linesearch,
        optimizer=optimizer,
        unroll_horizon=variant["unroll_horizon"],
        unroll_lbfgs=variant["unroll_lbfgs"],
        shooting_batch=variant["shooting_batch"] or None,
    )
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


def add_config_args(ap, variants: bool = True) -> None:
    """``--preset``, one option per preset field, and (``variants``) the compiled-program variants."""
    ap.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    for k in PRESETS["paper"]:
        ap.add_argument(f"--{k.replace('_', '-')}", dest=k, type=int, default=None)
    if variants:
        for k, v in VARIANTS.items():
            parse = (
                str
                if isinstance(v, str)
                else int
                if isinstance(v, int) and not isinstance(v, bool)
                else (lambda x: x.lower() in ("1", "true", "yes"))
            )
            ap.add_argument(
                f"--{k.replace('_', '-')}",
                dest=k,
                default=None,
                type=parse,
                help=f"compiled-program variant (default {v})",
            )


def config_from_args(args) -> tuple[dict, dict]:
    """``(configuration, variant overrides)`` from :func:`add_config_args`'s options."""
    cfg = dict(PRESETS[args.preset])
    cfg.update({k: v for k, v in vars(args).items() if k in cfg and v is not None})
    variant = {k: getattr(args, k) for k in VARIANTS if getattr(args, k, None) is not None}
    return cfg, variant


ONE_CORE_ENV = "SOIJAX_SOAK_ONE_CORE"


def pin_to_one_core(argv, script: str) -> None:
    """Start ``script argv`` again on the last CPU this process may use, with XLA on one thread.

    XLA reads its flags when its CPU client starts, which importing jax may already have
    prepared, so the flags go into a fresh process (``exec``), which keeps the affinity."""
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {ONE_THREAD_FLAGS}".strip()
    os.environ[ONE_CORE_ENV] = "1"
    os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    os.execv(sys.executable, [sys.executable, str(Path(script).resolve()), *argv])
