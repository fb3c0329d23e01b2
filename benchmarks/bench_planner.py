"""Time one MPC solve (random shooting + L-BFGS through the GNN) against the 20 ms budget.

Compile time is reported apart from run time; the device, versions and date go with
every number, and the result is written to ``benchmarks/RESULTS.md`` (one row per
configuration and device, replaced when rerun) and as JSON to ``--json``.

    python benchmarks/bench_planner.py                       # the paper's configuration
    python benchmarks/bench_planner.py --preset demo         # the demo's configuration
    python benchmarks/bench_planner.py --planner.samples 1024 --repeats 50
    python benchmarks/bench_planner.py --preset demo --alternate hoist=false,true  # A/B in one process

``--alternate FIELD=A,B`` times the planner with the field at each value, one solve of
each in turn (the order reversed every round), in one process: a comparison that the
machine's drift and its other load reach alike; each result also holds its median's
ratio to the first value's.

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
import dataclasses
import datetime
import json
import os
import platform
import statistics
import time

import jax
import numpy as np
from _common import (
    add_config_args,
    add_output_args,
    config_from_args,
    device_name,
    finish,
    make_solve,
    planner_extras,
    precision,
    record_json,
)

from soijax.planning import PlannerConfig
from soijax.tasks.results import describe_solve, solve_rate, take_compile_time, write_solve_row


def versions() -> str:
    import flax
    import optax
    import ott

    return f"jax {jax.__version__}, flax {flax.__version__}, optax {optax.__version__}, ott {ott.__version__}"


def run(cfg: dict, planner: PlannerConfig, repeats: int, batch: int = 0, variant: dict | None = None) -> dict:
    solve, controller, variant = make_solve(cfg, planner, batch, variant)
    with precision(variant):
        return {**_time(solve, controller, cfg, repeats, planner, batch, variant), **_planner_record(planner)}


def _planner_record(planner: PlannerConfig) -> dict:
    """The planner's fields outside ``config`` and ``variant`` that were set, if any."""
    extras = planner_extras(planner)
    return {"planner_extras": extras} if extras else {}


def first_call(solve) -> float:
    """Seconds of the first solve: tracing, compiling (or loading from the cache) and one run."""
    t0 = time.perf_counter()
    jax.block_until_ready(solve(jax.random.PRNGKey(2)).actions)
    return time.perf_counter() - t0


def compile_only(cfg: dict, planner: PlannerConfig, batch: int = 0, variant: dict | None = None) -> dict:
    """Compile (into the persistent cache, if one is set) and run once: ``{"compile_s", ...}``."""
    solve, _, variant = make_solve(cfg, planner, batch, variant)
    with precision(variant):
        compile_s = first_call(solve)
    return {
        **_planner_record(planner),
        "config": cfg,
        "linesearch": planner.linesearch,
        "batch": batch,
        "optimizer": planner.optimizer,
        "variant": variant,
        "compile_s": compile_s,
        "device": device_name(),
        "cache_dir": jax.config.jax_compilation_cache_dir,
        "date": datetime.date.today().isoformat(),
    }


def _time(solve, controller, cfg, repeats, planner, batch, variant) -> dict:
    compile_s = first_call(solve)
    times = []
    for i in range(repeats):
        times.append(_timed(solve, i))
    return _record(times, compile_s, controller, cfg, planner, batch, variant)


def _timed(solve, i: int) -> float:
    """Milliseconds of solve ``i`` (its own key)."""
    t0 = time.perf_counter()
    jax.block_until_ready(solve(jax.random.PRNGKey(3 + i)).actions)
    return (time.perf_counter() - t0) * 1e3


def parse_alternate(text: str) -> tuple[str, list]:
    """``"hoist=false,true"`` -> ``("hoist", [False, True])``: a planner field and its values, typed as its default."""
    field, _, values = text.partition("=")
    names = {f.name for f in dataclasses.fields(PlannerConfig)}
    if field not in names or not values:
        raise ValueError(f"--alternate takes FIELD=A,B with FIELD a planner field ({', '.join(sorted(names))})")
    default = getattr(PlannerConfig(), field)

    def typed(v: str):
        if v.lower() == "none":
            return None
        if isinstance(default, bool):
            return v.lower() in ("1", "true", "yes", "on")
        return type(default)(v) if default is not None else v

    return field, [typed(v) for v in values.split(",")]


def alternate(cfg: dict, planner: PlannerConfig, field: str, values: list, repeats: int, variant=None) -> list:
    """One result per value of the planner's ``field``, timed one solve of each in turn."""
    runs = []
    for v in values:
        p = dataclasses.replace(planner, **{field: v})
        solve, controller, var = make_solve(cfg, p, 0, variant)
        runs.append((p, solve, controller, var))
    with precision(runs[0][3]):
        compile_s = [first_call(solve) for _, solve, _, _ in runs]
        times = [[] for _ in runs]
        for i in range(repeats):
            order = range(len(runs)) if i % 2 == 0 else reversed(range(len(runs)))
            for j in order:
                times[j].append(_timed(runs[j][1], i))
    out = [
        {
            **_record(t, c, controller, cfg, p, 0, var),
            **_planner_record(p),
            "alternated": {"field": field, "value": getattr(p, field), "values": values},
        }
        for t, c, (p, _, controller, var) in zip(times, compile_s, runs)
    ]
    for r in out:
        r["ratio_to_first"] = r["median_ms"] / out[0]["median_ms"]
    return out


def _record(times, compile_s, controller, cfg, planner, batch, variant) -> dict:
    return {
        "batch": batch,
        "optimizer": planner.optimizer,
        "variant": variant,
        "scenes_per_s": (batch or 1) / (statistics.median(times) / 1e3),
        "config": cfg,
        "linesearch": planner.linesearch,
        "median_ms": statistics.median(times),
        "p90_ms": float(np.percentile(times, 90)),
        "compile_s": compile_s,
        "repeats": len(times),
        "device": device_name(),
        "platform": jax.default_backend(),
        "versions": versions(),
        "python": platform.python_version(),
        "date": datetime.date.today().isoformat(),
        "traces": controller.traces,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_args(ap, linesearch="backtracking")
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
    ap.add_argument(
        "--alternate", default=None, metavar="FIELD=A,B", help="time the planner with FIELD at each value, in turn"
    )
    add_output_args(ap)
    args = ap.parse_args(argv)
    if args.from_json:
        record_json(args.from_json, write_solve_row)
        return
    cfg, variant, planner = config_from_args(args)
    if args.compile_only:
        r = compile_only(cfg, planner, args.batch, variant)
        print(f"compiled {describe_solve(r)} in {r['compile_s']:.1f} s (cache {r['cache_dir']})")
        if args.json:
            with open(args.json, "w") as f:
                json.dump(r, f, indent=2)
        return
    if args.alternate:
        field, values = parse_alternate(args.alternate)
        rs = alternate(cfg, planner, field, values, args.repeats, variant)
        for r in rs:
            print(
                f"{describe_solve(r)} on {r['device']}: median {r['median_ms']:.1f} ms, p90 {r['p90_ms']:.1f} ms, "
                f"compile {r['compile_s']:.1f} s; {field}={r['alternated']['value']}: "
                f"{r['ratio_to_first']:.3f} of the first"
            )
        if args.json:
            with open(args.json, "w") as f:
                json.dump(rs, f, indent=2)
        if not args.no_write:
            for r in rs:
                write_solve_row(r)
        return
    r = run(cfg, planner, args.repeats, args.batch, variant)
    r = take_compile_time(r, args.compile_from)
    finish(
        args,
        r,
        describe_solve,
        write_solve_row,
        f"{describe_solve(r)} on {r['device']}: median {r['median_ms']:.1f} ms{solve_rate(r)}, "
        f"p90 {r['p90_ms']:.1f} ms, "
        f"compile {r['compile_s']:.1f} s ({r['versions']}, {r['date']})",
    )


if __name__ == "__main__":
    main()
