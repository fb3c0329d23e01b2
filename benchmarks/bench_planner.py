"""Time one MPC solve (random shooting + L-BFGS through the GNN) against the 20 ms budget.

Compile time is reported apart from run time; the device, versions and date go with
every number, and the result is written to ``benchmarks/RESULTS.md`` (one row per
configuration and device, replaced when rerun) and as JSON to ``--json``.

    python benchmarks/bench_planner.py                       # the paper's configuration
    python benchmarks/bench_planner.py --preset demo         # the demo's configuration
    python benchmarks/bench_planner.py --samples 1024 --repeats 50

At the paper's size one solve takes about 1.5 minutes to compile on a GPU machine (jax
0.11, an H200), which makes a sweep of ten configurations mostly compile time. ``--compile-only`` compiles
 (and runs once) into JAX's persistent
compilation cache and writes only the compile time, so that several configurations can
compile in parallel processes on a many-core host; the timed run then loads the
executable from the cache and ``--compile-from`` carries the real compile time over
(``run_planner_suite.sh`` does this with ``PRECOMPILE=N``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time

import jax
import numpy as np
from _common import (
    VARIANTS,
    add_config_args,
    add_output_args,
    config_from_args,
    device_name,
    finish,
    make_solve,
    precision,
    record_json,
    record_row,
)

SECTION = "## MPC solve (`benchmarks/bench_planner.py`)\n\n"
HEADER = "| configuration | device | median ms | p90 ms | compile s | jax | date |\n|---|---|---|---|---|---|---|\n"


def versions() -> str:
    import flax
    import optax
    import ott

    return f"jax {jax.__version__}, flax {flax.__version__}, optax {optax.__version__}, ott {ott.__version__}"


def run(
    cfg: dict, repeats: int, linesearch: str, batch: int = 0, optimizer: str = "optax", variant: dict | None = None
) -> dict:
    solve, controller, variant = make_solve(cfg, linesearch, batch, optimizer, variant)
    with precision(variant):
        return _time(solve, controller, cfg, repeats, linesearch, batch, optimizer, variant)


def first_call(solve) -> float:
    """Seconds of the first solve: tracing, compiling (or loading from the cache) and one run."""
    t0 = time.perf_counter()
    jax.block_until_ready(solve(jax.random.PRNGKey(2)).actions)
    return time.perf_counter() - t0


def compile_only(
    cfg: dict, linesearch: str, batch: int = 0, optimizer: str = "optax", variant: dict | None = None
) -> dict:
    """Compile (into the persistent cache, if one is set) and run once: ``{"compile_s", ...}``."""
    solve, _, variant = make_solve(cfg, linesearch, batch, optimizer, variant)
    with precision(variant):
        compile_s = first_call(solve)
    return {
        "config": cfg,
        "linesearch": linesearch,
        "batch": batch,
        "optimizer": optimizer,
        "variant": variant,
        "compile_s": compile_s,
        "device": device_name(),
        "cache_dir": jax.config.jax_compilation_cache_dir,
        "date": datetime.date.today().isoformat(),
    }


def take_compile_time(r: dict, path: str) -> dict:
    """``r`` with the compile time measured by :func:`compile_only` in ``path`` (if it is there).

    The timed run's own first call, a cache hit, is kept as ``compile_cached_s``.
    """
    if not path or not os.path.exists(path):
        return r
    with open(path) as f:
        c = json.load(f)
    same = {k: c[k] for k in ("config", "linesearch", "batch", "optimizer", "variant")}
    if same != {k: r[k] for k in same}:
        raise ValueError(f"{path} was compiled for another configuration: {same}")
    return {**r, "compile_s": c["compile_s"], "compile_cached_s": r["compile_s"], "compiled_apart": True}


def _time(solve, controller, cfg, repeats, linesearch, batch, optimizer, variant) -> dict:
    compile_s = first_call(solve)
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(solve(jax.random.PRNGKey(3 + i)).actions)
        times.append((time.perf_counter() - t0) * 1e3)
    return {
        "batch": batch,
        "optimizer": optimizer,
        "variant": variant,
        "scenes_per_s": (batch or 1) / (statistics.median(times) / 1e3),
        "config": cfg,
        "linesearch": linesearch,
        "median_ms": statistics.median(times),
        "p90_ms": float(np.percentile(times, 90)),
        "compile_s": compile_s,
        "repeats": repeats,
        "device": device_name(),
        "platform": jax.default_backend(),
        "versions": versions(),
        "python": platform.python_version(),
        "date": datetime.date.today().isoformat(),
        "traces": controller.traces,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def describe(r: dict) -> str:
    c = r["config"]
    opt = "jaxopt" if r.get("optimizer") == "jaxopt" else "optax"
    text = (
        f"hidden {c['hidden']}, {c['particles']} particles, {c['samples']} samples, best {c['refine']} refined, "
        f"T={c['horizon']}, {c['lbfgs_steps']} L-BFGS steps ({opt}, {r['linesearch']}), Sinkhorn {c['sinkhorn']} it."
    )
    changed = {k: v for k, v in r.get("variant", VARIANTS).items() if VARIANTS[k] != v}
    if changed:
        text += "; " + ", ".join(f"{k}={v}" for k, v in changed.items())
    if r.get("xla_flags"):
        text += f"; XLA_FLAGS={r['xla_flags']}"
    if r.get("batch"):
        text += f"; batch of {r['batch']} scenes"
    return text


def rate(r: dict) -> str:
    """`` (x scenes/s)`` for a batch, else empty: it goes with the time, not into the row's key."""
    return f" ({r['scenes_per_s']:.3g} scenes/s)" if r.get("batch") else ""


def write_results(r: dict) -> None:
    key = f"| {describe(r)} | {r['device']} ({r['platform']}) |"  # a rerun replaces the row
    jax_version = r["versions"].split(",")[0].removeprefix("jax ")
    record_row(
        SECTION,
        HEADER,
        key,
        f" {r['median_ms']:.1f}{rate(r)} | {r['p90_ms']:.1f} | "
        f"{r['compile_s']:.1f}{'*' if r.get('compiled_apart') else ''} | {jax_version} | {r['date']} |\n",
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_args(ap)
    ap.add_argument("--linesearch", default="backtracking", choices=["backtracking", "parallel", "zoom", "none"])
    ap.add_argument("--optimizer", default="optax", choices=["optax", "jaxopt"])
    ap.add_argument("--batch", type=int, default=0, help="solve this many independent scenes in one call")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument(
        "--compile-only",
        action="store_true",
        help="compile into the persistent cache and write only the compile time to --json",
    )
    ap.add_argument(
        "--compile-from", default=None, help="a --compile-only JSON of this configuration: report its compile time"
    )
    add_output_args(ap)
    args = ap.parse_args(argv)
    if args.from_json:
        record_json(args.from_json, write_results)
        return
    cfg, variant = config_from_args(args)
    if args.compile_only:
        r = compile_only(cfg, args.linesearch, args.batch, args.optimizer, variant)
        print(f"compiled {describe(r)} in {r['compile_s']:.1f} s (cache {r['cache_dir']})")
        if args.json:
            with open(args.json, "w") as f:
                json.dump(r, f, indent=2)
        return
    r = run(cfg, args.repeats, args.linesearch, args.batch, args.optimizer, variant)
    r = take_compile_time(r, args.compile_from)
    finish(
        args,
        r,
        describe,
        write_results,
        f"{describe(r)} on {r['device']}: median {r['median_ms']:.1f} ms{rate(r)}, p90 {r['p90_ms']:.1f} ms, "
        f"compile {r['compile_s']:.1f} s ({r['versions']}, {r['date']})",
    )


if __name__ == "__main__":
    main()
