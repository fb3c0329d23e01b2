"""The solve's latency over closed-loop states, by line search: the median and the tail.

A closed loop with the demo's model (episodes as the soak runs them: bag trials from a
re-reset C MuJoCo plant, :mod:`bench_soak`) records the planner's input at every control
step. Then one controller per line search solves every recorded state, the line searches
taking turns state by state (their order rotated), so that whatever the machine does
meanwhile falls on all of them alike. Per line search: wall and CPU time of a solve,
median, p90, p99, max and p99/median, and the machine's steal time during its solves.

What it shows: ``"backtracking"`` tries steps one after another until one passes, so a
solve's work follows the data; ``"parallel"`` spends the same trials every time, batched;
``"none"`` takes a fixed step. On a small virtual machine the speed of the cores drifts over
minutes whatever the program does, so with ``"none"`` among them each solve's CPU time is
also given divided by the fixed step's on the same state, solved beside it: the drift
divides out and what is left is the line search's own work.

    python benchmarks/bench_latency.py --one-core                      # 100 states, the soak's light planner
    python benchmarks/bench_latency.py --episodes 2 --episode-steps 5 --no-write   # a smoke run
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys
from pathlib import Path

import jax
import numpy as np
from _common import (
    DEFAULT_TASKS,
    ONE_CORE_ENV,
    add_output_args,
    device_name,
    one_thread,
    pin_to_one_core,
    record_json,
    record_row,
    solve_stats,
    timed_call,
    trial_episodes,
    versions,
)

from soijax import config as config_lib
from soijax import sim as sim_lib
from soijax.planning import Controller, PlannerConfig, run_closed_loop
from soijax.tasks import servoing
from soijax.tasks.experiment import enable_cache

SECTION = "## Solve latency by line search (`benchmarks/bench_latency.py`)\n\n"
HEADER = (
    "| planner | line search | device | states | wall median ms | p90 | p99 | max | p99/median "
    "| CPU median ms | CPU p99/median | CPU time ÷ the fixed step's on the same state: median, p99, p99/median "
    "| steal s | jax | date |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
)
LIGHT = PlannerConfig(horizon=3, samples=16, refine=1, lbfgs_steps=2)  # the soak's planner


def record_states(controller, plant, episodes, episode_steps: int, n: int, seed: int) -> list:
    """(DynState, target) at every control step of the episodes' closed loops."""
    states = []
    for e, episode in enumerate(episodes):
        plant.reset()
        if episode.start_state is not None:
            plant.set_state(episode.start_state)
        run_closed_loop(
            plant,
            controller,
            episode.target,
            episode_steps,
            n,
            seed=seed + e,
            on_step=lambda v: states.append((v.state, v.target)),
        )
    return states


def time_solves(controllers: dict, states, seed: int = 0, progress: bool = True) -> dict:
    """Per line search: wall and CPU ms and steal ms of each state's solve (a warm-up solve first)."""
    names = list(controllers)
    out = {k: {"solve_ms": [], "cpu_ms": [], "steal_ms": []} for k in names}
    key = jax.random.PRNGKey(seed)
    for c in controllers.values():  # compile (or load) each before anything is timed
        jax.block_until_ready(c.act(states[0][0], states[0][1], key, c.initial_memory()))
    it = range(len(states))
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="solves", unit="state", file=sys.stderr)
    for i in it:
        state, target = states[i]
        k = jax.random.fold_in(key, i)
        for name in names[i % len(names) :] + names[: i % len(names)]:
            c = controllers[name]
            _, cost = timed_call(c.act, state, target, k, c.initial_memory())
            for field, series in out[name].items():
                series.append(cost[field])
    return out


def summarise(series: dict) -> dict:
    """:func:`solve_stats` of the wall times (every solve: all are warm), the CPU times' median and
    p99/median, the steal in all."""
    cpu = solve_stats(series["cpu_ms"], skip=0)
    return {
        **solve_stats(series["solve_ms"], skip=0),
        "cpu_median_ms": cpu["median_ms"],
        "cpu_p99_over_median": cpu["p99_over_median"],
        "steal_s": float(np.sum(series["steal_ms"]) / 1e3),
        "states": len(series["solve_ms"]),
    }


def latency(
    planner: PlannerConfig,
    linesearches,
    episodes: int = 5,
    episode_steps: int = 20,
    model=None,
    cost=None,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """Record closed-loop states with the first line search's controller, then time every one on them.

    ``model``: a model file (None: the demo's); ``cost``: the planning cost (None: the
    model's own, as the demo plans). Returns the summary per line search and the series.
    """
    from soijax.models.base import load_model

    if not linesearches or episodes < 1 or episode_steps < 1:
        raise ValueError("give at least one line search, one episode and one step an episode")
    ckpt = load_model(Path(model) if model else servoing.DEMO_CHECKPOINT)
    scene = ckpt.scene
    cost = cost or servoing.planning_cost(servoing.DemoConfig(), ckpt)
    controllers = {
        name: Controller(ckpt.model, ckpt.params, dataclasses.replace(planner, linesearch=name), scene.bounds, cost)
        for name in linesearches
    }
    plant = sim_lib.make_plant("mujoco", scene.loop, scene.sim)
    pool = trial_episodes(scene.object or "bag", DEFAULT_TASKS, 1, scene.n_particles, seed)
    chosen = [pool[e % len(pool)] for e in range(episodes)]
    states = record_states(controllers[linesearches[0]], plant, chosen, episode_steps, scene.n_particles, seed)
    series = time_solves(controllers, states, seed, progress=progress)
    return {
        "planner": dataclasses.asdict(planner),
        "linesearches": {k: {**summarise(v), **relative_to_fixed_step(series, k)} for k, v in series.items()},
        "series": series,
        "states": len(states),
        "states_from": linesearches[0],
        "device": device_name(),
        "cpus": sorted(os.sched_getaffinity(0)),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "versions": versions(),
        "date": datetime.date.today().isoformat(),
    }


def relative_to_fixed_step(series: dict, name: str) -> dict:
    """CPU time of ``name``'s solves divided by ``"none"``'s on the same states, which ran beside them:
    what the line search itself adds, with the machine's drift (the same on both) divided out."""
    if "none" not in series or name == "none":
        return {}
    q = np.asarray(series[name]["cpu_ms"], float) / np.asarray(series["none"]["cpu_ms"], float)
    med, p99 = float(np.median(q)), float(np.percentile(q, 99))
    return {"x_none_median": med, "x_none_p99": p99, "x_none_p99_over_median": p99 / med}


def describe(p: dict) -> str:
    return f"{p['samples']} samples, best {p['refine']} refined, T={p['horizon']}, {p['lbfgs_steps']} L-BFGS steps"


def with_relative(r: dict) -> dict:
    """``r`` with :func:`relative_to_fixed_step` in every line search's summary (a result from elsewhere)."""
    return {
        **r,
        "linesearches": {k: {**v, **relative_to_fixed_step(r["series"], k)} for k, v in r["linesearches"].items()},
    }


def write_results(r: dict) -> None:
    jax_version = r["versions"].split(",")[0].removeprefix("jax ")
    where = r["device"] + (f", XLA on one thread, CPU {','.join(map(str, r['cpus']))}" if one_thread(r) else "")
    for name, s in r["linesearches"].items():
        key = f"| {describe(r['planner'])} | {name} | {where} |"
        rel = (
            f"{s['x_none_median']:.2f}, {s['x_none_p99']:.2f}, {s['x_none_p99_over_median']:.2f}"
            if "x_none_median" in s
            else "—"
        )
        record_row(
            SECTION,
            HEADER,
            key,
            f" {s['states']} | {s['median_ms']:.1f} | {s['p90_ms']:.1f} | {s['p99_ms']:.1f} | {s['max_ms']:.1f} "
            f"| {s['p99_over_median']:.2f} | {s['cpu_median_ms']:.1f} | {s['cpu_p99_over_median']:.2f} "
            f"| {rel} | {s['steal_s']:.1f} | {jax_version} | {r['date']} |\n",
        )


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
