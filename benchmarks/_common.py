"""What the benchmark scripts share, imported from the library for them: the planner's
configurations, scene and options (:mod:`soijax.tasks.planner_setup`, which ``bench_planner.py``,
``trace_planner.py``, ``count_planner.py``, ``plot_scaling.py`` and ``bench_gnn.py`` measure),
the RESULTS.md rows (:mod:`soijax.tasks.results`) and what they time and record alike
(:mod:`soijax.tasks.timing`); here, the command-line bookkeeping (:func:`finish`,
:func:`add_output_args`, :func:`record_json`), and :func:`pin_to_one_core`, which restarts
``bench_soak.py`` or ``bench_latency.py`` on one core.

It imports jax: ``bench_scaling.py`` imports it only after setting ``XLA_FLAGS``.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from soijax.tasks.planner_setup import (  # noqa: F401  (the benchmarks import these from here)
    PLANNER_VARIANTS,
    PRESETS,
    SETUP_FIELDS,
    VARIANTS,
    add_config_args,
    config_from_args,
    make_solve,
    planner_extras,
    planner_of,
    precision,
    scene,
)
from soijax.tasks.results import RESULTS, record_row  # noqa: F401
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


ONE_CORE_ENV = "SOIJAX_SOAK_ONE_CORE"


def pin_to_one_core(argv, script: str) -> None:
    """Start ``script argv`` again on the last CPU this process may use, with XLA on one thread.

    XLA reads its flags when its CPU client starts, which importing jax may already have
    prepared, so the flags go into a fresh process (``exec``), which keeps the affinity."""
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {ONE_THREAD_FLAGS}".strip()
    os.environ[ONE_CORE_ENV] = "1"
    os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    os.execv(sys.executable, [sys.executable, str(Path(script).resolve()), *argv])
