"""The paper's manipulation tables in simulation: shape preserving and shape servoing.

One resumable JSONL log per case, then ``<out>/<table>.md``, ``.csv``, ``.json`` and ``.png``
(:mod:`soijax.tasks.table_runs`; the tables themselves: :mod:`soijax.tasks.tables`).

    python experiments/manipulation_tables.py --table all                    # 60 trials a case
    python experiments/manipulation_tables.py --table servo --perception gps # perceived particles in the loop
    python experiments/manipulation_tables.py --table preserve-bag --trials 8 --model-size small
    python experiments/manipulation_tables.py --table all --from-logs        # table the logs only

Each row is a method (``--method``: gnn, msm, fem, gdoom, vs; ``paper``: the paper's rows).
Planner: ``--planner.FIELD`` over the device's preset (:func:`soijax.device.defaults`: ``paper`` or
``cpu``); cost: ``--cost.FIELD`` over each model's own. Models: ``--model OBJ=PATH``, else
``--models DIR``, else the shipped ones of ``--model-size``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from soijax.config import add_options, from_options
from soijax.costs import CostConfig
from soijax.device import defaults
from soijax.planning import PlannerConfig
from soijax.tasks.experiment import enable_cache
from soijax.tasks.table_runs import Runner, write_table
from soijax.tasks.tables import METHODS, TABLES, table_methods


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--table", choices=sorted(TABLES) + ["all"], required=True)
    ap.add_argument(
        "--method",
        action="append",
        choices=sorted(METHODS) + ["paper"],
        default=None,
        help="a row of the tables (repeatable); paper: each table's rows in the paper (MSM, FEM and "
        "GNN; VS, MSM, FEM, G-DOOM and GNN); default: gnn",
    )
    ap.add_argument("--trials", type=int, default=60, help="trials a case (the paper: 60)")
    ap.add_argument("--steps", type=int, default=20, help="control steps a trial")
    ap.add_argument("--threshold", type=float, default=0.05, help="success threshold, m")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--perception", choices=("none", "gps", "lps"), default="none")
    ap.add_argument("--model-size", choices=("paper", "small", "auto"), default="auto")
    ap.add_argument("--model", action="append", default=[], metavar="OBJ=PATH", help="a checkpoint for an object")
    ap.add_argument("--models", default=None, metavar="DIR", help="DIR/<obj>.msgpack or DIR/<obj>-<size>.msgpack")
    ap.add_argument("--out", default="experiments/results/manipulation")
    ap.add_argument("--logs", default=None, help="the per-case JSONL logs (default OUT/logs)")
    ap.add_argument("--batch", type=int, default=0, help="trials at once (0: all on an accelerator, 4 on a CPU)")
    ap.add_argument("--backend", choices=("auto", "mujoco", "mjx"), default="auto")
    ap.add_argument(
        "--solver",
        choices=("auto", "batch", "each"),
        default="auto",
        help="one batched solve a step, or a solve per trial (auto: batch on an accelerator)",
    )
    ap.add_argument("--fresh", action="store_true", help="start the cases' logs over")
    ap.add_argument(
        "--from-logs",
        action="store_true",
        help="run nothing: table the complete logs already in --logs (e.g. made on a GPU host)",
    )
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    add_options(ap, "planner", PlannerConfig(), "; default: the device's preset, paper or cpu")
    add_options(ap, "cost", CostConfig(), "; default: each model's own")
    args = ap.parse_args(argv)
    args.argv = argv
    args.logs = args.logs or str(Path(args.out) / "logs")
    enable_cache()
    runner = Runner(args, from_options(args, "planner", PlannerConfig.preset(defaults().planner)))
    for table in sorted(TABLES, key=list(TABLES).index) if args.table == "all" else [args.table]:
        write_table(table, runner, table_methods(table, args.method))
    return 0


if __name__ == "__main__":
    sys.exit(main())
