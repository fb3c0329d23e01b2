"""The paper's MPC study: mean hybrid distance error and solve time over horizon × L-BFGS steps.

Each cell of ``--horizons`` × ``--lbfgs`` runs ``--trials`` trials of one case and times one
solve (:mod:`soijax.tasks.heatmap`); ``<out>/mpc_heatmap.json`` gathers the cells of every
command (resumable; other settings are refused, ``--fresh`` starts over), and ``.md``, ``.csv``
and ``.png`` show them all. The rest of the planner: ``--planner.FIELD`` over the device's
preset (``paper`` or ``cpu``); the cost: ``--cost.FIELD`` over the model's own.

    python experiments/mpc_heatmap.py                        # both parts, the default grid
    python experiments/mpc_heatmap.py --time-only            # solve times alone (a command for any GPU host)
    python experiments/mpc_heatmap.py --error-only --trials 16 --horizons 1,2   # a row group
"""

from __future__ import annotations

import argparse
import sys

from soijax.config import add_options, from_options
from soijax.costs import CostConfig
from soijax.device import defaults
from soijax.planning import PlannerConfig
from soijax.tasks import heatmap
from soijax.tasks.experiment import enable_cache


def ints(text: str):
    return [int(v) for v in text.split(",") if v.strip()]


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="bag")
    ap.add_argument("--task", default="servo:LO-SO")
    ap.add_argument("--horizons", type=ints, default=[1, 2, 4, 6, 8, 10])
    ap.add_argument("--lbfgs", type=ints, default=[1, 3, 6, 11, 20], help="L-BFGS steps, comma-separated")
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--steps", type=int, default=20, help="control steps a trial")
    ap.add_argument("--threshold", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--perception", choices=("none", "gps", "lps"), default="none")
    ap.add_argument("--repeats", type=int, default=20, help="timed solves a cell (after the compiling one)")
    ap.add_argument("--model", default=None, metavar="PATH", help="the object's checkpoint (else the shipped one)")
    ap.add_argument("--model-size", choices=("paper", "small", "auto"), default="auto")
    ap.add_argument("--out", default="experiments/results/manipulation")
    ap.add_argument("--logs", default=None, help="the cells' JSONL logs (default OUT/logs/heatmap)")
    ap.add_argument("--batch", type=int, default=0)
    ap.add_argument("--backend", choices=("auto", "mujoco", "mjx"), default="auto")
    ap.add_argument(
        "--solver",
        choices=("auto", "batch", "each"),
        default="auto",
        help="one batched solve a step, or a solve per trial (auto: batch on an accelerator)",
    )
    part = ap.add_mutually_exclusive_group()
    part.add_argument("--time-only", action="store_true")
    part.add_argument("--error-only", action="store_true")
    ap.add_argument("--fresh", action="store_true", help="start the json (and the cells' logs) over")
    ap.add_argument("--quiet", action="store_true")
    add_options(ap, "planner", PlannerConfig(), "; default: the device's preset, paper or cpu")
    add_options(ap, "cost", CostConfig(), "; default: the model's own")
    args = ap.parse_args(argv)
    for swept in ("horizon", "lbfgs_steps"):
        if getattr(args, f"planner.{swept}") is not None:
            ap.error(f"--planner.{swept} is a dimension of the grid: use --horizons / --lbfgs")
    planner = from_options(args, "planner", PlannerConfig.preset(defaults().planner))
    enable_cache()
    heatmap.run(args, planner, argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
