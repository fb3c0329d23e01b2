"""Soak: a long closed loop, re-reset between episodes, checked for recompiles, tail latency and memory.

The soak and its criteria are :mod:`soijax.tasks.soak`; this records its row in RESULTS.md.

    python benchmarks/bench_soak.py --json runs/soak.json --strict      # the issue's 10,000 steps, demo planner
    python benchmarks/bench_soak.py --steps 1000 --planner.samples 16 --planner.refine 1 \
        --planner.lbfgs_steps 2 --planner.horizon 3   # a lighter planner, a shorter run
    python benchmarks/bench_soak.py --from-json runs/soak.json --figure benchmarks/soak.png  # a run made elsewhere

The default takes hours on two CPU cores. ``--json`` is rewritten every ``--flush-s`` seconds, so
a run killed hard leaves its numbers (``complete: false``); Ctrl-C or SIGTERM also prints and
records them. Other processes on the same cores inflate the tail: the load average goes with
the result. ``--strict`` exits 1 when a criterion fails.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

from _common import ONE_CORE_ENV, add_output_args, pin_to_one_core, record_json, record_row

from soijax import config as config_lib
from soijax.tasks import servoing
from soijax.tasks.experiment import enable_cache
from soijax.tasks.soak import HEADER, SECTION, plot, results_row, soak, summary, write_json
from soijax.tasks.timing import DEFAULT_TASKS

FIGURE = Path(__file__).resolve().parent / "soak.png"


def write_results(r: dict) -> None:
    record_row(SECTION, HEADER, *results_row(r))


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000, help="control steps in all (the issue's 10,000)")
    ap.add_argument("--episode-steps", type=int, default=20, help="control steps an episode (a demo's, a trial's)")
    ap.add_argument("--model", default=None, help="model file (default: the demo's, bag-small)")
    ap.add_argument(
        "--targets", choices=("trials", "demo"), default="trials", help="the object's task trials or the demo's targets"
    )
    ap.add_argument("--tasks", default=",".join(DEFAULT_TASKS), help="trials' tasks, comma-separated")
    ap.add_argument("--trials-per-task", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--flush-s", type=float, default=60.0, help="rewrite --json this often, seconds")
    ap.add_argument(
        "--figure",
        default=None,
        help=f"RSS and solve time against step ('' for none; default {FIGURE.name}, or none with --no-write)",
    )
    ap.add_argument("--strict", action="store_true", help="exit 1 when a criterion fails")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument(
        "--one-core",
        action="store_true",
        help="XLA on one thread pinned to the last CPU (on a small VM: far less steal)",
    )
    config_lib.add_options(ap, "planner", servoing.DemoConfig().planner, "; default: the demo's")
    add_output_args(ap)
    args = ap.parse_args(argv)
    if args.from_json:
        record_json(args.from_json, write_results)
        if args.figure:
            print(f"figure: {plot(json.loads(Path(args.from_json[-1]).read_text()), args.figure)}")
        return 0
    if args.one_core and os.environ.get(ONE_CORE_ENV) != "1":
        pin_to_one_core(sys.argv[1:] if argv is None else argv, __file__)  # restarts the process: no return
    signal.signal(signal.SIGTERM, _interrupt)  # a plain kill ends the run as Ctrl-C does: numbers kept
    planner = config_lib.from_options(args, "planner", servoing.DemoConfig().planner)
    enable_cache()
    r = soak(
        args.steps,
        args.episode_steps,
        planner,
        args.model,
        args.targets,
        tuple(t for t in args.tasks.split(",") if t),
        args.trials_per_task,
        args.seed,
        progress=not args.no_progress,
        flush_s=args.flush_s,
        on_flush=(lambda res: write_json(args.json, res)) if args.json else None,
    )
    if r["steps_done"] < 2:
        print(f"soak stopped after {r['steps_done']} step(s): nothing to report")
        return 1
    print(summary(r))
    if not args.no_write:
        write_results(r)
    figure = args.figure if args.figure is not None else ("" if args.no_write else str(FIGURE))
    if figure and r["steps_done"] > 1:
        print(f"figure: {plot(r, figure)}")
    return 1 if args.strict and not r.get("passed") else 0


if __name__ == "__main__":
    sys.exit(main())
