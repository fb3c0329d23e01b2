"""The rows the benchmarks write into ``benchmarks/RESULTS.md``: one table per benchmark, one
row per configuration and device, replaced when rerun (:func:`record_row`).

The row formats that more than a script depend on live here: the planner's solve
(:func:`write_solve_row`, with :func:`take_compile_time` for a compile measured apart) and the
training summary (:func:`write_training_row`). A result is the JSON dict a benchmark writes,
so a result measured elsewhere (``--from-json``) gives the same row.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from soijax.tasks.planner_setup import VARIANTS
from soijax.tasks.tables import upsert_row

RESULTS = str(Path(__file__).resolve().parents[2] / "benchmarks" / "RESULTS.md")


def record_row(section: str, header: str, key: str, cells: str) -> None:
    """Put the table row ``key + cells`` under ``section`` of :data:`RESULTS`, replacing a row with the same key."""
    text = open(RESULTS).read() if os.path.exists(RESULTS) else "# Benchmark results\n"
    with open(RESULTS, "w") as f:
        f.write(upsert_row(text, section, header, key, cells))


# ----------------------------------------------------------------------------- the planner's solve

SOLVE_SECTION = "## MPC solve (`benchmarks/bench_planner.py`)\n\n"
SOLVE_HEADER = (
    "| configuration | device | median ms | p90 ms | compile s | jax | date |\n|---|---|---|---|---|---|---|\n"
)


def describe_solve(r: dict) -> str:
    """A solve's configuration in words, the row's key: the compiled-program variants and
    planner fields set away from their defaults are named."""
    c = r["config"]
    opt = "jaxopt" if r.get("optimizer") == "jaxopt" else "optax"
    text = (
        f"hidden {c['hidden']}, {c['particles']} particles, {c['samples']} samples, best {c['refine']} refined, "
        f"T={c['horizon']}, {c['lbfgs_steps']} L-BFGS steps ({opt}, {r['linesearch']}), Sinkhorn {c['sinkhorn']} it."
    )
    changed = {k: v for k, v in r.get("variant", VARIANTS).items() if VARIANTS[k] != v}
    changed.update({f"planner.{k}": v for k, v in r.get("planner_extras", {}).items()})
    if changed:
        text += "; " + ", ".join(f"{k}={v}" for k, v in changed.items())
    if r.get("xla_flags"):
        text += f"; XLA_FLAGS={r['xla_flags']}"
    if r.get("batch"):
        text += f"; batch of {r['batch']} scenes"
    return text


def solve_rate(r: dict) -> str:
    """`` (x scenes/s)`` for a batch, else empty: it goes with the time, not into the row's key."""
    return f" ({r['scenes_per_s']:.3g} scenes/s)" if r.get("batch") else ""


def write_solve_row(r: dict) -> None:
    """The solve's row; a compile time measured apart is marked ``*``."""
    key = f"| {describe_solve(r)} | {r['device']} ({r['platform']}) |"  # a rerun replaces the row
    jax_version = r["versions"].split(",")[0].removeprefix("jax ")
    record_row(
        SOLVE_SECTION,
        SOLVE_HEADER,
        key,
        f" {r['median_ms']:.1f}{solve_rate(r)} | {r['p90_ms']:.1f} | "
        f"{r['compile_s']:.1f}{'*' if r.get('compiled_apart') else ''} | {jax_version} | {r['date']} |\n",
    )


def take_compile_time(r: dict, path: str) -> dict:
    """``r`` with the compile time that a compile-only run of the same configuration wrote
    to ``path`` (if it is there); the timed run's own first call, a cache hit, is kept as
    ``compile_cached_s``. A file of another configuration is a ValueError."""
    if not path or not os.path.exists(path):
        return r
    with open(path) as f:
        c = json.load(f)
    same = {k: c.get(k) for k in ("config", "linesearch", "batch", "optimizer", "variant", "planner_extras")}
    if same != {k: r.get(k) for k in same}:
        raise ValueError(f"{path} was compiled for another configuration: {same}")
    return {**r, "compile_s": c["compile_s"], "compile_cached_s": r["compile_s"], "compiled_apart": True}


# ----------------------------------------------------------------------------- a training run

TRAINING_SECTION = "## Training at the paper's scale (`soijax train`; `benchmarks/train_summary.py`)\n\n"
TRAINING_HEADER = (
    "| configuration | device | epochs timed | seconds timed | first epoch s | later epochs, median s "
    "| all epochs s | best val. loss (epoch) | jax | date |\n"
    "|---|---|---|---|---|---|---|---|---|---|\n"
)


def sinkhorn_iterations(train_config: dict) -> int:
    """The loss's Sinkhorn iterations: under ``cost`` now, a top-level field in summaries written
    before the cost was its own configuration (``gpu_runs/train_summary.json``)."""
    return (
        train_config["cost"]["sinkhorn_iterations"] if "cost" in train_config else train_config["sinkhorn_iterations"]
    )


def write_training_row(r: dict) -> None:
    """A training summary's row; a run cut short gives its total as an estimate, marked ``(est.)``."""
    t = r["train_config"]
    text = (
        f"{r.get('dataset_note', 'dataset')}; Adam {t['learning_rate']:g}, batch {t['batch_size']}, "
        f"{t['epochs']} epochs, Sinkhorn {sinkhorn_iterations(t)} it., K={t['rollout_steps']}"
    )
    if r["complete"]:
        total = f"{r['seconds']:.1f}"
    else:  # the epochs not timed at the rate of the timed ones after the first
        total = f"≈ {r['first_epoch_s'] + (r['epochs'] - 1) * r['epoch_s_median']:.0f} (est.)"
    record_row(
        TRAINING_SECTION,
        TRAINING_HEADER,
        f"| {text} | {r['device']} |",
        f" {r['epochs_done']} of {r['epochs']} | {r['seconds']:.1f} | {r['first_epoch_s']:.1f} | "
        f"{r['epoch_s_median']:.2f} | {total} | {r['best_val']:.3e} ({r['best_epoch']}) | {r['jax']} | "
        f"{r.get('date', '')} |\n",
    )


__all__ = [
    "RESULTS",
    "SOLVE_HEADER",
    "SOLVE_SECTION",
    "TRAINING_HEADER",
    "TRAINING_SECTION",
    "describe_solve",
    "record_row",
    "sinkhorn_iterations",
    "solve_rate",
    "take_compile_time",
    "write_solve_row",
    "write_training_row",
]
