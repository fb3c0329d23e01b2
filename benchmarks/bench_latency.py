"""The solve's latency over closed-loop states, by line search: the median and the tail.

What it measures and why is :mod:`soijax.tasks.latency`; this records its rows in RESULTS.md.

    python benchmarks/bench_latency.py --one-core                      # 100 states, the soak's light planner
    python benchmarks/bench_latency.py --episodes 2 --episode-steps 5 --no-write   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from _common import ONE_CORE_ENV, add_output_args, pin_to_one_core, record_json, record_row

from soijax import config as config_lib
from soijax.tasks.experiment import enable_cache
from soijax.tasks.latency import HEADER, LIGHT, SECTION, describe, latency, results_rows, with_relative
from soijax.tasks.timing import one_thread


def write_results(r: dict) -> None:
    for key, cells in results_rows(r):
        record_row(SECTION, HEADER, key, cells)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=5, help="closed-loop episodes whose states are solved")
    ap.add_argument("--episode-steps", type=int, default=20)
    ap.add_argument("--linesearches", default="backtracking,parallel,none")
    ap.add_argument("--model", default=None, help="model file (default: the demo's, bag-small)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--one-core", action="store_true", help="XLA on one thread pinned to one CPU (as bench_soak)")
    ap.add_argument("--no-progress", action="store_true")
    config_lib.add_options(ap, "planner", LIGHT, "; default: the soak's light planner")
    add_output_args(ap)
    args = ap.parse_args(argv)
    if args.from_json:
        record_json(args.from_json, lambda r: write_results(with_relative(r)))
        return 0
    if args.one_core and os.environ.get(ONE_CORE_ENV) != "1":
        pin_to_one_core(sys.argv[1:] if argv is None else argv, __file__)
    planner = config_lib.from_options(args, "planner", LIGHT)
    enable_cache()
    r = latency(
        planner,
        [x for x in args.linesearches.split(",") if x],
        args.episodes,
        args.episode_steps,
        args.model,
        seed=args.seed,
        progress=not args.no_progress,
    )
    print(
        f"{r['states']} closed-loop states ({describe(r['planner'])}; states from the {r['states_from']} loop), "
        f"{r['device']}{', XLA on one thread' if one_thread(r) else ''}"
    )
    for name, s in r["linesearches"].items():
        print(
            f"  {name:12s} wall median {s['median_ms']:7.1f} ms, p90 {s['p90_ms']:7.1f}, p99 {s['p99_ms']:7.1f}, "
            f"p99/median {s['p99_over_median']:.2f}; CPU median {s['cpu_median_ms']:7.1f} ms, p99/median "
            f"{s['cpu_p99_over_median']:.2f}; steal {s['steal_s']:.1f} s"
            + (
                f"; ÷ fixed step: median {s['x_none_median']:.2f}, p99 {s['x_none_p99']:.2f}, p99/median "
                f"{s['x_none_p99_over_median']:.2f}"
                if "x_none_median" in s
                else ""
            )
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(r))
    if not args.no_write:
        write_results(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
