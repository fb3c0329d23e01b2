"""Throughput against device count: MJX generation, data-parallel training, sharded batched planning.

For each device count of ``--devices`` (the first ``n`` devices; counts above what
exists are skipped) it measures, compile time apart (a first call, then timed calls):

* generation: :func:`soijax.data.generate` on the MJX backend with ``devices=n``, in
  frames/s (episodes × frames per episode / seconds);
* training: the data-parallel step (:mod:`soijax.models.parallel`; one device:
  :func:`soijax.models.training.make_steps`) at a fixed global batch, in steps/s;
* planning: :class:`soijax.planning.ShardedController` (one device:
  :meth:`Controller.solve_batch`) on a fixed batch of scenes, in scenes/s.

On a machine without accelerators the script gives the CPU ``max(--devices)``
devices with ``XLA_FLAGS=--xla_force_host_platform_device_count`` (set before JAX
starts): those devices share the same cores, so the CPU rows test that sharding
works and what it costs, not a speed-up. On GPUs the same command uses the real
devices (the flag only adds host devices, which the script does not use)::

    python benchmarks/bench_scaling.py                          # 1 2 4 forced CPU devices
    python benchmarks/bench_scaling.py --devices 1 2 4 8 --gen-episodes 512 --gen-batch 512 \\
        --train-batch 256 --plan-batch 256 --hidden 300 --particles 128 --planner.samples 256   # a GPU host

Rows go to ``benchmarks/RESULTS.md`` (one per workload, configuration, device count
and device; replaced when rerun) and, with ``--json``, to a JSON file.
"""

from __future__ import annotations

import argparse
import os
import sys


def _parse(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="The planner: --planner.FIELD (every field of soijax.planning.PlannerConfig; "
        "defaults: the library's, but samples 64, refine 4, lbfgs_steps 6).",
    )
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--parts", nargs="+", default=["generate", "train", "plan"], choices=["generate", "train", "plan"])
    ap.add_argument("--gen-episodes", type=int, default=16)
    ap.add_argument("--gen-batch", type=int, default=16)
    ap.add_argument("--gen-actions", type=int, default=4)
    ap.add_argument("--links", type=int, default=16)
    ap.add_argument("--train-batch", type=int, default=32, help="global batch of windows")
    ap.add_argument("--train-steps", type=int, default=10)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--particles", type=int, default=64)
    ap.add_argument("--plan-batch", type=int, default=16, help="scenes per batched solve")
    ap.add_argument("--repeats", type=int, default=3)
    # (not _common.add_output_args: _common imports jax, which must wait for XLA_FLAGS)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--from-json", nargs="+", default=None, help="only record results measured elsewhere")
    return ap.parse_known_args(argv)  # the --planner.FIELD rest: parsed once jax may start, below


ARGS, PLANNER_ARGV = _parse(sys.argv[1:] if __name__ == "__main__" else [])
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={max(ARGS.devices)}"
    ).strip()

import datetime  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import device_name, finish, record_json, record_row, scene  # noqa: E402

from soijax import distributed as dist  # noqa: E402

SECTION = "## Scaling over devices (`benchmarks/bench_scaling.py`)\n\n"
HEADER = (
    "| workload | configuration | devices | device | throughput | run s | compile s | jax | date |\n"
    "|---|---|---|---|---|---|---|---|---|\n"
)


def _timed(fn, repeats: int):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(0))
    first = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(i + 1))
        times.append(time.perf_counter() - t0)
    run = statistics.median(times)
    return run, max(first - run, 0.0)


def bench_generate(n: int, a) -> dict:
    from soijax.data import GenerateConfig, generate
    from soijax.scene import LoopParams

    cfg = GenerateConfig(
        n_episodes=a.gen_episodes,
        actions_per_episode=a.gen_actions,
        batch_size=a.gen_batch,
        backend="mjx",
        loop=LoopParams(n_links=a.links),
    )
    meta = {}

    def once(i):
        d = tempfile.mkdtemp(prefix="soijax_scaling_")
        try:
            generate(cfg, d, progress=False, devices=n)
            meta.update(json.loads((Path(d) / "meta.json").read_text()))
        finally:
            shutil.rmtree(d, ignore_errors=True)

    run, compile_s = _timed(once, max(1, a.repeats - 2))
    frames = cfg.n_episodes * cfg.n_frames
    return {
        "throughput": frames / run,
        "unit": "frames/s",
        "run_s": run,
        "compile_s": compile_s,
        "config": f"MJX, {cfg.n_episodes} episodes × {cfg.n_frames} frames, batch {cfg.batch_size} "
        f"(vmap width {meta.get('vmap_width')} a device), {a.links} links",
    }


def bench_train(n: int, a) -> dict:
    import optax

    from soijax.data import windows
    from soijax.models import gnn as M
    from soijax.models import training as T
    from soijax.models.parallel import make_sharded_steps

    rng = np.random.default_rng(0)
    E, F, N = 8, 11, a.particles
    t = np.linspace(0, 2 * np.pi, N, endpoint=False)
    ring = np.stack([0.15 * np.cos(t), 0.15 * np.sin(t), 0.5 + np.zeros(N)], 1)
    particles = (ring + 0.003 * rng.normal(size=(E, F, N, 3))).astype(np.float32)
    grippers = np.zeros((E, F, 2, 4), np.float32)
    grippers[..., 0, :3], grippers[..., 1, :3] = particles[:, :, 0], particles[:, :, N // 2]
    actions = (0.005 * rng.normal(size=(E, F - 1, 8))).astype(np.float32)
    mcfg = M.ModelConfig(hidden=a.hidden)
    tcfg = T.TrainConfig(batch_size=a.train_batch, devices=n)
    opt = optax.adam(tcfg.learning_rate)
    params = M.init_params(mcfg, jax.random.PRNGKey(0), N)
    state = [params, opt.init(params)]
    data = T.device_data(particles, grippers, actions, mcfg.history)
    if n > 1:
        mesh = dist.make_mesh(n)
        step, _ = make_sharded_steps(M.GNN(mcfg, N), tcfg, opt, mesh)
        data, state[0], state[1] = dist.replicate((data, state[0], state[1]), mesh)
    else:
        step, _ = T.make_steps(M.GNN(mcfg, N), tcfg, opt)
    w = windows(np.arange(E), F, 1)
    batches = [w[np.random.default_rng(i).choice(len(w), a.train_batch)] for i in range(a.train_steps + 1)]

    def steps(i):
        loss = None
        for b in batches[:1] if i == 0 else batches[1:]:
            state[0], state[1], loss = step(state[0], state[1], data, b)
        return loss

    t0 = time.perf_counter()
    jax.block_until_ready(steps(0))  # one step: compile + run
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(steps(1))  # train_steps steps
    run = (time.perf_counter() - t0) / a.train_steps
    return {
        "throughput": 1.0 / run,
        "unit": "steps/s",
        "run_s": run,
        "compile_s": max(first - run, 0.0),
        "config": f"global batch {a.train_batch} windows, hidden {a.hidden}, {N} particles, "
        f"Sinkhorn {tcfg.cost.sinkhorn_iterations} it.",
    }


def _planner(argv):
    """The planner of the ``--planner.FIELD`` options (:func:`soijax.config.add_options`); others are an error."""
    from soijax.config import add_options, from_options
    from soijax.planning import PlannerConfig

    base = PlannerConfig(samples=64, refine=4, lbfgs_steps=6)
    ap = argparse.ArgumentParser(prog="bench_scaling.py")
    add_options(ap, "planner", base)
    return from_options(ap.parse_args(argv), "planner", base)


def bench_plan(n: int, a) -> dict:
    from soijax.control import Controller, ShardedController
    from soijax.models import gnn as M
    from soijax.planning import CostConfig

    N, B = a.particles, a.plan_batch
    mcfg = M.ModelConfig(hidden=a.hidden)
    planner = _planner(PLANNER_ARGV)
    ctrl = Controller(mcfg, M.init_params(mcfg, jax.random.PRNGKey(0), N), planner, cost=CostConfig())
    p, _, grip = scene(N, jax.random.PRNGKey(1))  # the planner benchmarks' loop and grippers
    states = M.DynState(jnp.broadcast_to(p, (B, mcfg.history, N, 3)), jnp.broadcast_to(grip, (B, 2, 4)))
    targets = p[None] * jnp.array([0.7, 1.1, 1.0]) + 0.01 * jax.random.normal(jax.random.PRNGKey(1), (B, N, 3))
    solver = ShardedController(ctrl, mesh=dist.make_mesh(n)) if n > 1 else ctrl

    def solve(i):
        return solver.solve_batch(states, targets, jax.random.split(jax.random.PRNGKey(i), B)).actions

    run, compile_s = _timed(solve, a.repeats)
    return {
        "throughput": B / run,
        "unit": "scenes/s",
        "run_s": run,
        "compile_s": compile_s,
        "config": f"batch of {B} scenes, hidden {a.hidden}, {N} particles, {planner.samples} samples, "
        f"best {planner.refine} refined, "
        f"T={planner.horizon}, {planner.lbfgs_steps} L-BFGS steps ({planner.linesearch})",
    }


def describe(r: dict) -> str:
    return f"{r['workload']}: {r['config']}"


def write_results(r: dict) -> None:
    key = f"| {r['workload']} | {r['config']} | {r['devices']} | {r['device']} ({r['platform']}) |"
    record_row(
        SECTION,
        HEADER,
        key,
        f" {r['throughput']:.1f} {r['unit']} | {r['run_s']:.2f} | {r['compile_s']:.1f} | {r['jax']} | {r['date']} |\n",
    )


def main(a) -> None:
    _planner(PLANNER_ARGV)  # an unknown option fails before any work
    if a.from_json:
        record_json(a.from_json, write_results, key="rows")
        return
    avail = len(jax.devices())
    rows = []
    common = {
        "device": device_name(),
        "platform": jax.default_backend(),
        "jax": jax.__version__,
        "date": datetime.date.today().isoformat(),
        "available_devices": avail,
    }
    if jax.default_backend() == "cpu":
        common["device"] += f", {avail} forced devices sharing it"
    for part in a.parts:
        for n in a.devices:
            if n > avail:
                print(f"{part}: skipping {n} devices ({avail} exist)")
                continue
            r = {"workload": part, "devices": n, **common, **globals()[f"bench_{part}"](n, a)}
            rows.append(r)
            print(
                f"{part:8s} {n} devices: {r['throughput']:9.1f} {r['unit']:9s} (run {r['run_s']:.2f} s, "
                f"compile {r['compile_s']:.1f} s) {r['config']}",
                flush=True,
            )
            if a.json:  # after every row: a run cut short keeps what it measured
                Path(a.json).write_text(json.dumps({"rows": rows}, indent=2))
    finish(
        a,
        {"rows": rows},
        describe,
        lambda res: [write_results(r) for r in res["rows"]],
        f"{len(rows)} rows on {common['device']}; jax {common['jax']}, {common['date']}",
    )


if __name__ == "__main__":
    main(ARGS)
