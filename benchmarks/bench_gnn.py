"""Inference time of one GNN dynamics step, one scene and a batch, against the paper's 0.37 ms.

Compile time is reported apart from run time; the device, versions and date go with
every number; rows land in ``benchmarks/RESULTS.md`` (``--no-write`` to skip).

    python benchmarks/bench_gnn.py                      # paper-sized GNN, 128 particles, 1 and 1024 scenes
    python benchmarks/bench_gnn.py --batch 1 64 --hidden 64
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _common import add_output_args, device_name, record_json, record_row, scene

from soijax.models import DynState, ModelConfig, init_params, step

SECTION = "## GNN inference (`benchmarks/bench_gnn.py`)\n\n"
HEADER = (
    "| configuration | device | median ms | p90 ms | scenes/s | compile s | jax | date |\n"
    "|---|---|---|---|---|---|---|---|\n"
)


def run(hidden: int, particles: int, batch: int, repeats: int) -> dict:
    cfg = ModelConfig(hidden=hidden)
    params = init_params(cfg, jax.random.PRNGKey(0), particles)
    p, _, grippers = scene(particles, jax.random.PRNGKey(1))
    state = DynState(jnp.broadcast_to(p, (cfg.history,) + p.shape), grippers)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), state)
    actions = 0.005 * jax.random.normal(jax.random.PRNGKey(2), (batch, 8))
    f = jax.jit(jax.vmap(functools.partial(step, cfg, params)))
    t0 = time.perf_counter()
    jax.block_until_ready(f(states, actions).particles)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(states, actions).particles)
        times.append((time.perf_counter() - t0) * 1e3)
    med = statistics.median(times)
    return {
        "hidden": hidden,
        "particles": particles,
        "batch": batch,
        "median_ms": med,
        "p90_ms": float(np.percentile(times, 90)),
        "scenes_per_s": batch / (med / 1e3),
        "compile_s": compile_s,
        "device": device_name(),
        "platform": jax.default_backend(),
        "jax": jax.__version__,
        "date": datetime.date.today().isoformat(),
    }


def describe(r: dict) -> str:
    return f"one step, hidden {r['hidden']}, {r['particles']} particles, batch {r['batch']}"


def write_results(r: dict) -> None:
    record_row(
        SECTION,
        HEADER,
        f"| {describe(r)} | {r['device']} ({r['platform']}) |",
        f" {r['median_ms']:.3f} | {r['p90_ms']:.3f} | {r['scenes_per_s']:.0f} | {r['compile_s']:.1f} |"
        f" {r['jax']} | {r['date']} |\n",
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hidden", type=int, default=300)
    ap.add_argument("--particles", type=int, default=128)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 1024])
    ap.add_argument("--repeats", type=int, default=50)
    add_output_args(ap)
    args = ap.parse_args(argv)
    if args.from_json:
        record_json(args.from_json, write_results)
        return
    results = [run(args.hidden, args.particles, b, args.repeats) for b in args.batch]
    for r in results:
        print(
            f"{describe(r)} on {r['device']}: median {r['median_ms']:.3f} ms, {r['scenes_per_s']:.0f} scenes/s,"
            f" compile {r['compile_s']:.1f} s"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if not args.no_write:
        for r in results:
            write_results(r)


if __name__ == "__main__":
    main()
