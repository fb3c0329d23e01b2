"""One control step's latency for every method of the manipulation tables, and each model's fitting time.

For each method (the GNN and the baselines MSM, FEM and G-DOOM planned by the same MPC, and
model-free visual servoing) this builds the controller ``soijax evaluate`` builds for the
bag (the shipped model files), observes the first trial of ``servo:LO-SO``, and times
``act`` (one solve, for VS one control-law step): compile apart from run, median and p90
over ``--repeats``. The fitting time is the one recorded in the model file (where and
when it was fitted). Rows land in ``benchmarks/RESULTS.md`` (``--no-write`` to skip).

    python benchmarks/bench_baselines.py                       # the paper's planner (256 samples, ...)
    python benchmarks/bench_baselines.py --preset cpu          # evaluate's light CPU planner
    python benchmarks/bench_baselines.py --methods msm fem --repeats 5
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import add_output_args, device_name, finish, record_json, record_row

from soijax.config import add_options, from_options
from soijax.models import load_model
from soijax.models.gnn import DynState
from soijax.planning.mpc import PlannerConfig
from soijax.tasks import trials as trials_lib
from soijax.tasks.evaluation import EvaluateConfig, build_controller, default_model

SECTION = "## Baselines: one control step and fitting (`benchmarks/bench_baselines.py`)\n\n"
HEADER = (
    "| method | planner | device | median ms | p90 ms | compile s | fitting s (where) | jax | date |\n"
    "|---|---|---|---|---|---|---|---|---|\n"
)
METHODS = {
    "gnn": ("mpc", "gnn"),
    "msm": ("mpc", "msm"),
    "fem": ("mpc", "fem"),
    "gdoom": ("mpc", "gdoom"),
    "vs": ("vs", ""),
}
PLANNERS = {name: PlannerConfig.preset(name) for name in ("paper", "cpu")}


def fitting_seconds(method: str, obj: str, size: str):
    """``(seconds, where)`` the model file records for its fitting or training, else (None, "")."""
    if method == "vs":
        return None, "no model"
    path = default_model(obj, size, kind=method)
    extra = load_model(path).extra or {}
    if method == "gnn":
        hist = extra.get("history") or []
        seconds = sum(h.get("seconds", 0.0) for h in hist) or None
    else:
        seconds = extra.get("seconds")
    return seconds, extra.get("device") or "not recorded"


def run(method: str, planner_name: str, planner: PlannerConfig, obj: str, size: str, repeats: int) -> dict:
    controller_kind, model = METHODS[method]
    cfg = EvaluateConfig(
        task="servo:LO-SO",
        object=obj,
        trials=1,
        controller=controller_kind,
        model=str(default_model(obj, size, kind=model)) if model else "",
        planner=planner,
    )
    controller, info, scene, n, planner, cost = build_controller(cfg)
    trial = trials_lib.draw_trial(cfg.task_spec, obj, 0, 0, n)
    obs = DynState(
        jnp.asarray(np.repeat(trial.start_particles[None], controller.history, 0), jnp.float32),
        jnp.asarray(trial.start_grippers, jnp.float32),
    )
    target = jnp.asarray(trial.target_particles, jnp.float32)
    memory = controller.initial_memory()
    t0 = time.perf_counter()
    jax.block_until_ready(controller.act(obs, target, jax.random.PRNGKey(0), memory)[0].actions)
    compile_s = time.perf_counter() - t0
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(controller.act(obs, target, jax.random.PRNGKey(k + 1), memory)[0].actions)
        times.append(1e3 * (time.perf_counter() - t0))
    fit_s, where = fitting_seconds(method, obj, size)
    return {
        "method": method,
        "object": obj,
        "planner": planner_name,
        "planner_config": dataclasses.asdict(planner),
        "model": info.get("path"),
        "particles": n,
        "median_ms": statistics.median(times),
        "p90_ms": float(np.percentile(times, 90)),
        "compile_s": compile_s,
        "fit_s": fit_s,
        "fit_where": where,
        "traces": controller.traces,
        "device": device_name(),
        "platform": jax.default_backend(),
        "jax": jax.__version__,
        "date": datetime.date.today().isoformat(),
    }


def describe(r: dict) -> str:
    p = r["planner_config"]
    plan = (
        "control law"
        if r["method"] == "vs"
        else f"{r['planner']} ({p.get('samples')} samples, horizon {p.get('horizon')}, {p.get('refine')} refined × "
        f"{p.get('lbfgs_steps')} L-BFGS)"
    )
    return f"{r['method']} ({r['object']}, {r['particles']} particles)", plan


def write_results(r: dict) -> None:
    name, plan = describe(r)
    fit = "—" if r["fit_s"] is None else f"{r['fit_s']:.0f} ({r['fit_where'] or '?'})"
    record_row(
        SECTION,
        HEADER,
        f"| {name} | {plan} | {r['device']} ({r['platform']}) |",
        f" {r['median_ms']:.1f} | {r['p90_ms']:.1f} | {r['compile_s']:.1f} | {fit} | {r['jax']} | {r['date']} |\n",
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", nargs="+", choices=sorted(METHODS), default=list(METHODS))
    ap.add_argument("--preset", choices=sorted(PLANNERS), default="paper", help="the planner --planner.FIELD changes")
    add_options(ap, "planner", PLANNERS["paper"], "; defaults shown: --preset paper's")
    ap.add_argument("--object", default="bag")
    ap.add_argument(
        "--gnn-size",
        choices=("paper", "small", "auto"),
        default="auto",
        help="which shipped GNN (auto: paper-sized on an accelerator)",
    )
    ap.add_argument("--repeats", type=int, default=10)
    add_output_args(ap)
    args = ap.parse_args()
    if args.from_json:
        record_json(args.from_json, write_results)
        return
    from soijax.tasks.experiment import enable_cache

    enable_cache()
    planner = from_options(args, "planner", PLANNERS[args.preset])
    results = []
    for m in args.methods:
        r = run(m, args.preset, planner, args.object, args.gnn_size, args.repeats)
        results.append(r)
        print(
            f"{m:6s} median {r['median_ms']:8.1f} ms  p90 {r['p90_ms']:8.1f} ms  compile {r['compile_s']:6.1f} s  "
            f"fit {r['fit_s']} s ({r['fit_where']})",
            flush=True,
        )
    finish(
        args, results, describe, lambda rs: [write_results(r) for r in rs], f"{len(results)} methods on {device_name()}"
    )


if __name__ == "__main__":
    main()
