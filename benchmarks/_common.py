"""What the benchmark scripts share: the planner's configurations and scene, and the bookkeeping.

The planner set-up (:data:`PRESETS`, :data:`VARIANTS`, :func:`scene`, :func:`make_solve`,
:func:`precision`, the ``--preset`` options of :func:`add_config_args`) is what
``bench_planner.py``, ``trace_planner.py``, ``count_planner.py``, ``plot_scaling.py`` and
``bench_gnn.py`` measure, so one definition keeps their numbers about the same program.
The bookkeeping (:func:`record_row`, :func:`finish`, :func:`add_output_args`,
:func:`record_json`, :func:`device_name`) writes ``RESULTS.md`` the same way from every script.
The closed-loop part (:func:`trial_episodes`, :func:`cpu_ticks`, :func:`timed_call`,
:func:`solve_stats`, :func:`pin_to_one_core`, :func:`versions`) is what ``bench_soak.py`` and
``bench_latency.py`` run and record alike.

It imports jax: ``bench_scaling.py`` imports it only after setting ``XLA_FLAGS``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from soijax.models import DynState, ModelConfig, init_params
from soijax.planning import Controller, CostConfig, PlannerConfig
from soijax.tasks import trials as trials_lib


def load_test_module(name: str):
    """A test module of ``tests/`` loaded by its path: a tolerance benchmark measures the very
    constants and fixtures its test compares."""
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "tests" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def device_name() -> str:
    """The accelerator's kind, or the CPU count (what a CPU number depends on)."""
    if jax.default_backend() == "cpu":
        return f"{len(os.sched_getaffinity(0))}-core CPU"
    return jax.devices()[0].device_kind


RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "RESULTS.md")


def record_row(section: str, header: str, key: str, cells: str) -> None:
    """Put the table row ``key + cells`` under ``section`` of RESULTS.md, replacing a row with the same key."""
    text = open(RESULTS).read() if os.path.exists(RESULTS) else "# Benchmark results\n"
    if section not in text:
        text = text.rstrip("\n") + "\n\n" + section + header
    text = "".join(ln for ln in text.splitlines(keepends=True) if not ln.startswith(key))
    i = text.index(header, text.index(section)) + len(header)
    with open(RESULTS, "w") as f:
        f.write(text[:i] + key + cells + text[i:])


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

PRESETS = {
    # the paper: horizon 6, 11 L-BFGS steps, 300-unit GNN; 128 particles, 256 samples
    "paper": dict(hidden=300, particles=128, samples=256, refine=8, horizon=6, lbfgs_steps=11, sinkhorn=30),
    "demo": dict(hidden=64, particles=64, samples=128, refine=4, horizon=6, lbfgs_steps=11, sinkhorn=30),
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


# ----------------------------------------------------------------------------- closed loops on a small machine

# the soak's tasks: servoing and preserving, as `soijax evaluate` names them
DEFAULT_TASKS = ("servo:LO-SO", "servo:SO-RO", "servo:LO-RO", "preserve:LO", "preserve:RO", "preserve:SO")


@dataclasses.dataclass(frozen=True)
class Episode:
    """What an episode starts from and servoes to: ``start_state`` (S,) or None (the rest pose),
    ``target`` (n, 3) particles, and a label."""

    start_state: np.ndarray | None
    target: np.ndarray
    label: str


def trial_episodes(obj: str, tasks, per_task: int, n: int, seed: int = 0) -> list["Episode"]:
    """The first ``per_task`` trials of each task, drawn as ``soijax evaluate`` draws them."""
    out = []
    for name in tasks:
        task = trials_lib.Task(name)
        for i in range(per_task):
            t = trials_lib.draw_trial(task, obj, i, seed, n)
            out.append(Episode(t.start_state, np.asarray(t.target_particles), f"{name}#{i}"))
    return out


def cpu_ticks() -> tuple[float, float]:
    """(busy, stolen) CPU time of the whole machine so far, ms: ``/proc/stat``'s first line.

    busy is user + nice + system + irq + softirq of every process; stolen is the time a
    hypervisor ran something else while this machine wanted its cores (a virtual
    machine's neighbours, which no process here can see)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:9]]
    tick = 1e3 / os.sysconf("SC_CLK_TCK")
    return tick * (v[0] + v[1] + v[2] + v[5] + v[6]), tick * v[7]


def timed_call(fn, *args):
    """``fn(*args)`` blocked until ready, and what it cost: ``(result, {"solve_ms", "cpu_ms",
    "steal_ms", "others_ms"})``: wall and this process's CPU time, and from :func:`cpu_ticks`
    the hypervisor's steal and other processes' CPU time meanwhile (clock ticks: 10 ms)."""
    busy0, steal0 = cpu_ticks()
    t0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn(*args))
    wall, cpu = 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)
    busy1, steal1 = cpu_ticks()
    return out, {
        "solve_ms": wall,
        "cpu_ms": cpu,
        "steal_ms": steal1 - steal0,
        "others_ms": max(0.0, busy1 - busy0 - cpu),
    }


def solve_stats(solve_ms, skip: int = 1) -> dict:
    """Median, p90, p99, max (ms) and p99/median of the solves after the first ``skip`` (by default
    the first, which compiles)."""
    t = np.asarray(solve_ms, np.float64)[skip:]
    if t.size == 0:
        return {
            "median_ms": float("nan"),
            "p90_ms": float("nan"),
            "p99_ms": float("nan"),
            "max_ms": float("nan"),
            "p99_over_median": float("nan"),
        }
    med = float(np.median(t))
    p99 = float(np.percentile(t, 99))
    return {
        "median_ms": med,
        "p90_ms": float(np.percentile(t, 90)),
        "p99_ms": p99,
        "max_ms": float(t.max()),
        "p99_over_median": p99 / med,
    }


ONE_CORE_ENV = "SOIJAX_SOAK_ONE_CORE"
ONE_THREAD_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def pin_to_one_core(argv, script: str) -> None:
    """Start ``script argv`` again on the last CPU this process may use, with XLA on one thread.

    XLA reads its flags when its CPU client starts, which importing jax may already have
    prepared, so the flags go into a fresh process (``exec``), which keeps the affinity."""
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {ONE_THREAD_FLAGS}".strip()
    os.environ[ONE_CORE_ENV] = "1"
    os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    os.execv(sys.executable, [sys.executable, str(Path(script).resolve()), *argv])


def one_thread(r: dict) -> bool:
    """Whether a result was measured with XLA on one thread (its recorded ``xla_flags``)."""
    return "intra_op_parallelism_threads=1" in r.get("xla_flags", "")


def versions() -> str:
    """jax, flax, optax, ott and mujoco's versions, as a RESULTS row gives them."""
    import flax
    import mujoco
    import optax
    import ott

    return (
        f"jax {jax.__version__}, flax {flax.__version__}, optax {optax.__version__}, ott {ott.__version__}, "
        f"mujoco {mujoco.__version__}"
    )
