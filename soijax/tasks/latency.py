"""The solve's latency over closed-loop states, by line search: the median and the tail.

A closed loop (episodes as the soak runs them: the bag's trials from a re-reset C MuJoCo
plant) records the planner's input at every control step; then one controller per line
search solves every recorded state, the line searches taking turns state by state (their
order rotated), so that whatever the machine does meanwhile falls on all of them alike
(:func:`latency`). Per line search: wall and CPU time of a solve (median, p90, p99, max,
p99/median) and the steal during its solves. ``"backtracking"`` tries steps one after
another, so its work follows the data; ``"parallel"`` spends the same trials every time;
``"none"`` takes a fixed step. The cores' speed drifts over minutes on a small virtual
machine, so with ``"none"`` among them each CPU time is also divided by the fixed step's on
the same state (:func:`relative_to_fixed_step`): the drift divides out.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import sys
from pathlib import Path

import jax
import numpy as np

from soijax import sim as sim_lib
from soijax.control import Controller, run_episode
from soijax.planning import PlannerConfig
from soijax.tasks import servoing
from soijax.tasks.timing import (
    DEFAULT_TASKS,
    device_name,
    one_thread,
    solve_stats,
    timed_call,
    trial_episodes,
    versions,
)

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
        run_episode(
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
    from soijax.models import load_model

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


def results_rows(r: dict) -> list[tuple[str, str]]:
    """``(key, cells)`` of the result's RESULTS.md rows under :data:`SECTION`, one a line search;
    a rerun (same planner, line search and device) has the same key and replaces its row."""
    jax_version = r["versions"].split(",")[0].removeprefix("jax ")
    where = r["device"] + (f", XLA on one thread, CPU {','.join(map(str, r['cpus']))}" if one_thread(r) else "")
    rows = []
    for name, s in r["linesearches"].items():
        key = f"| {describe(r['planner'])} | {name} | {where} |"
        rel = (
            f"{s['x_none_median']:.2f}, {s['x_none_p99']:.2f}, {s['x_none_p99_over_median']:.2f}"
            if "x_none_median" in s
            else "—"
        )
        rows.append(
            (
                key,
                f" {s['states']} | {s['median_ms']:.1f} | {s['p90_ms']:.1f} | {s['p99_ms']:.1f} | {s['max_ms']:.1f} "
                f"| {s['p99_over_median']:.2f} | {s['cpu_median_ms']:.1f} | {s['cpu_p99_over_median']:.2f} "
                f"| {rel} | {s['steal_s']:.1f} | {jax_version} | {r['date']} |\n",
            )
        )
    return rows
