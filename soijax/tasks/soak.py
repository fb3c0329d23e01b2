"""The soak: a long closed loop of re-reset episodes, checked for recompiles, tail latency and memory.

Episodes run one after another through :func:`soijax.control.run_episode` on one C MuJoCo
plant, each from a re-reset simulator and a new target, as an evaluation runs them (the
object's task trials, cycled; or the demo's scripted targets). Every control step records the
solve's wall and CPU time (:func:`~soijax.tasks.timing.timed_call`), the resident memory, the
controller's trace count and the XLA executables built so far (:class:`CompileCounter`). Issue
18's criteria (:func:`criteria`):

1. no compile after the first solve, and the solve traced once (the loop's eager
   ``res.actions[0]`` builds two small executables right after the first solve: first uses,
   listed apart, not recompiles);
2. p99 solve time <= 1.5 × the median (the first, compiling, solve excluded);
3. resident memory flat: the end within 5 % of what it was at step 500.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import sys
import time
from collections import Counter
from pathlib import Path

import jax
import numpy as np

from soijax import constraints as cons
from soijax import sim as sim_lib
from soijax.control import Controller, run_episode
from soijax.planning import PlannerConfig
from soijax.tasks import servoing
from soijax.tasks.timing import (
    DEFAULT_TASKS,
    EpisodeSpec,
    device_name,
    one_thread,
    solve_stats,
    timed_call,
    trial_episodes,
    versions,
)

SECTION = "## Soak: a long closed loop (`benchmarks/bench_soak.py`)\n\n"
HEADER = (
    "| configuration | device | steps (episodes) | median ms | p90 ms | p99 ms | max ms | p99/median "
    "| CPU time: median ms, p99/median "
    "| compiles after first solve | RSS MB at baseline → end (growth) | criteria "
    "| steal s (corr. with solve) | load avg start → end | wall s | jax | date |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
)
BASELINE_STEP = 500  # the issue's: memory is judged from here on (warm-up, allocator pools)
P99_LIMIT = 1.5
RSS_LIMIT_PCT = 5.0
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


# ----------------------------------------------------------------------------- probes


def rss_bytes() -> int:
    """Resident set size of this process, bytes (``/proc/self/statm``'s second field, in pages)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class CompileCounter:
    """Counts the XLA executables jax builds while installed (a context manager), with their names.

    jax 0.10 records ``COMPILE_EVENT`` around ``compile_or_get_cached`` for every jitted
    function or eager primitive whose executable is not in memory yet: a real compile or a
    load from the persistent cache. Either is what a recompile costs in a control loop.
    """

    def __init__(self):
        self.names: list[str] = []

    def _listen(self, event: str, duration: float, **kwargs) -> None:
        if event == COMPILE_EVENT:
            self.names.append(str(kwargs.get("fun_name", "?")))

    @property
    def count(self) -> int:
        return len(self.names)

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc) -> None:
        jax.monitoring.unregister_event_duration_listener(self._listen)


class Probe:
    """A closed-loop controller that passes each step to ``inner`` and records it.

    Per control step ``i``: ``solve_ms[i]`` (the act, blocked until its result is ready),
    ``cpu_ms[i]`` (the CPU time all of the process's threads spent in it: what other
    processes on the same cores inflate far less than the wall time),
    ``others_ms[i]`` (the machine's busy CPU time during the solve less this process's:
    other processes on the same cores) and ``steal_ms[i]`` (the hypervisor's steal time
    during the solve), both from ``/proc/stat`` in its clock ticks (10 ms),
    ``rss_mb[i]`` (after the solve), ``trace_counts[i]`` (``inner.traces``), and
    ``compiles_before[i]`` and ``compiles[i]`` (``counter.count`` as the solve starts and
    ends: what was built between two solves, by the loop's own bookkeeping, lies between
    ``compiles[i - 1]`` and ``compiles_before[i]``). The series are preallocated arrays of
    ``capacity`` steps, so the soak's own records do not grow.
    """

    def __init__(self, inner, counter: CompileCounter, capacity: int, on_step=None):
        self.inner, self.counter, self.on_step = inner, counter, on_step
        self.planner, self.bounds = inner.planner, inner.bounds
        self.solve_ms = np.full(capacity, np.nan)
        self.cpu_ms = np.full(capacity, np.nan)
        self.others_ms = np.full(capacity, np.nan)
        self.steal_ms = np.full(capacity, np.nan)
        self.rss_mb = np.full(capacity, np.nan)
        self.trace_counts = np.zeros(capacity, np.int64)
        self.compiles = np.zeros(capacity, np.int64)
        self.compiles_before = np.zeros(capacity, np.int64)
        self.done = 0

    @property
    def traces(self) -> int:
        return self.inner.traces

    @property
    def history(self) -> int:
        return self.inner.history

    @property
    def horizon(self) -> int:
        return self.inner.horizon

    def initial_memory(self):
        return self.inner.initial_memory()

    def act(self, obs, target, key, memory):
        self.compiles_before[self.done] = self.counter.count
        (res, memory), cost = timed_call(self.inner.act, obs, target, key, memory)
        i = self.done
        for name, value in cost.items():  # solve_ms, cpu_ms, steal_ms, others_ms
            getattr(self, name)[i] = value
        self.rss_mb[i] = rss_bytes() / 2**20
        self.trace_counts[i] = self.inner.traces
        self.compiles[i] = self.counter.count
        self.done = i + 1
        if self.on_step is not None:
            self.on_step()
        return res, memory

    def act_batch(self, obs, targets, keys, memory):
        raise NotImplementedError("the soak runs one scene")


# ----------------------------------------------------------------------------- targets


def demo_episodes(plant, bounds, n: int, lengths=(4, 6, 8, 10, 12)) -> list[EpisodeSpec]:
    """The demo's scripted targets (``squeeze_and_turn``) of several lengths, from the rest pose."""
    out = []
    for k in lengths:
        actions = servoing.squeeze_and_turn(k)
        plant.reset()
        if not cons.is_feasible(bounds, plant.gripper_pose(), actions):
            raise ValueError(f"the demo's target of {k} steps breaks the constraint set; use shorter lengths")
        target, _ = servoing.rollout_target(plant, actions, n)
        out.append(EpisodeSpec(None, np.asarray(target), f"demo-{k}"))
    return out


# ----------------------------------------------------------------------------- statistics


def rss_stats(rss_mb, baseline_step: int = BASELINE_STEP) -> dict:
    """RSS at ``baseline_step`` (1-based; the middle step of a run shorter than that) and at the end, MB, and
    the growth in % of the baseline."""
    r = np.asarray(rss_mb, np.float64)
    step = baseline_step if r.size > baseline_step else max(1, r.size // 2)
    base, end = float(r[step - 1]), float(r[-1])
    return {
        "rss_baseline_step": int(step),
        "rss_baseline_mb": base,
        "rss_end_mb": end,
        "rss_max_mb": float(r.max()),
        "rss_growth_pct": 100.0 * (end - base) / base,
    }


def compile_stats(names, compiles, compiles_before) -> dict:
    """Split the executables built (``names``, in order) at the first solve.

    ``compiles[i]`` / ``compiles_before[i]``: how many were built when solve ``i`` ended /
    began (:class:`Probe`). Those built after the second solve began are the recompiles;
    those between the first solve's end and the second's start are the loop's first uses
    of its eager operations, listed apart.
    """
    k = len(compiles)
    first = int(compiles[0]) if k else 0
    second = int(compiles_before[1]) if k > 1 else len(names)
    return {
        "compiles_total": len(names),
        "compiles_by_first_solve": first,
        "compiled_in_first_step_after_solve": dict(Counter(names[first:second])),
        "compiles_after_first_solve": len(names) - second,
        "compiled_after_first_solve": dict(Counter(names[second:])),
    }


def criteria(r: dict) -> dict:
    """Issue 18's three criteria, each True when met."""
    return {
        "no_recompiles": r["compiles_after_first_solve"] == 0 and r["traces"] == 1,
        "p99_within_1.5x_median": bool(r["p99_over_median"] <= P99_LIMIT),
        "rss_flat_5pct": bool(r["rss_growth_pct"] <= RSS_LIMIT_PCT),
    }


def machine_stats(r: dict) -> dict:
    """What the machine did during the solves (the first excluded), from the per-step series:
    ``steal_s`` (the hypervisor's steal, summed over cores), ``others_s`` (other processes' CPU
    time) and ``steal_corr`` (correlation of a solve's wall time with the steal during it).
    Empty for a run recorded before these were measured."""
    s = r.get("series", {})
    if "steal_ms" not in s or len(s["steal_ms"]) < 3:
        return {}
    steal, others = np.asarray(s["steal_ms"][1:], float), np.asarray(s["others_ms"][1:], float)
    wall = np.asarray(s["solve_ms"][1:], float)
    corr = float(np.corrcoef(wall, steal)[0, 1]) if steal.std() > 0 and wall.std() > 0 else float("nan")
    return {"steal_s": float(steal.sum() / 1e3), "others_s": float(others.sum() / 1e3), "steal_corr": corr}


# ----------------------------------------------------------------------------- the soak


def soak(
    steps: int = 10_000,
    episode_steps: int = 20,
    planner: PlannerConfig | None = None,
    model: str | os.PathLike | None = None,
    targets: str = "trials",
    tasks=DEFAULT_TASKS,
    trials_per_task: int = 2,
    seed: int = 0,
    cost=None,
    progress: bool = True,
    on_flush=None,
    flush_s: float = 60.0,
    baseline_step: int = BASELINE_STEP,
) -> dict:
    """Run the soak; return its result (summary, criteria, per-step series; see the module docstring).

    ``planner``: None means the demo's. ``model``: a model file; None means the demo's.
    ``cost``: the planning cost; None means the model's own (as the demo plans).
    ``on_flush(result)`` is called with the result so far every ``flush_s`` seconds and at
    the end (``result["complete"]`` tells which).
    """
    from soijax.models import load_model

    if steps < 1 or episode_steps < 1:
        raise ValueError(f"steps and episode_steps must be >= 1, got {steps} and {episode_steps}")
    if targets not in ("trials", "demo"):
        raise ValueError(f"targets must be trials or demo, got {targets!r}")
    planner = planner or servoing.DemoConfig().planner
    path = Path(model) if model else servoing.DEMO_CHECKPOINT
    ckpt = load_model(path)
    if ckpt.scene is None:
        raise ValueError(f"{path} records no scene: the soak cannot know which loop to servo")
    scene = ckpt.scene
    n, bounds = scene.n_particles, scene.bounds
    cost = cost or servoing.planning_cost(servoing.DemoConfig(), ckpt)
    plant = sim_lib.make_plant("mujoco", scene.loop, scene.sim)
    if targets == "trials":
        pool = trial_episodes(scene.object or "bag", tasks, trials_per_task, n, seed)
    else:
        pool = demo_episodes(plant, bounds, n)
    load_start = os.getloadavg()
    episodes = -(-steps // episode_steps)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, desc="soak", unit="step", file=sys.stderr)
    t_start = time.perf_counter()
    finals, initials = [], []
    last_flush = [time.perf_counter()]

    def result(complete: bool) -> dict:
        k = probe.done
        stats = solve_stats(probe.solve_ms[:k]) if k else solve_stats([])
        cpu = {f"cpu_{key}": v for key, v in solve_stats(probe.cpu_ms[:k] if k else []).items()}
        compiles = compile_stats(counter.names, probe.compiles[:k], probe.compiles_before[:k])
        r = {
            "steps": steps,
            "steps_done": int(k),
            "episode_steps": episode_steps,
            "episodes": episodes,
            "episodes_done": len(finals),
            "complete": complete,
            "first_solve_s": float(probe.solve_ms[0] / 1e3) if k else float("nan"),
            **stats,
            **cpu,
            "traces": int(controller.traces),
            **compiles,
            **(rss_stats(probe.rss_mb[:k], baseline_step) if k else {}),
            "wall_s": time.perf_counter() - t_start,
            "load_avg_start": list(load_start),
            "load_avg_end": list(os.getloadavg()),
            "success_rate": float(np.mean(np.array(finals) < 0.05)) if finals else float("nan"),
            "final_cm_median": 100 * float(np.median(finals)) if finals else float("nan"),
            "initial_cm_median": 100 * float(np.median(initials)) if initials else float("nan"),
            "model": str(path),
            "model_kind": ckpt.model.kind,
            "object": scene.object,
            "planner": dataclasses.asdict(planner),
            "cost": dataclasses.asdict(cost),
            "targets": targets,
            "target_labels": [e.label for e in pool],
            "seed": seed,
            "device": device_name(),
            "platform": jax.default_backend(),
            "versions": versions(),
            "python": platform.python_version(),
            "date": datetime.date.today().isoformat(),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "cpus": sorted(os.sched_getaffinity(0)),
            "series": {
                "solve_ms": np.round(probe.solve_ms[:k], 3).tolist(),
                "cpu_ms": np.round(probe.cpu_ms[:k], 3).tolist(),
                "others_ms": np.round(probe.others_ms[:k], 1).tolist(),
                "steal_ms": np.round(probe.steal_ms[:k], 1).tolist(),
                "rss_mb": np.round(probe.rss_mb[:k], 3).tolist(),
                "compiles": probe.compiles[:k].tolist(),
                "compiles_before": probe.compiles_before[:k].tolist(),
                "traces": probe.trace_counts[:k].tolist(),
            },
        }
        r["s_per_step"] = r["wall_s"] / max(k, 1)
        if k > 1:
            r["criteria"] = criteria(r)
            r["passed"] = all(r["criteria"].values())
        return r

    controller = Controller(ckpt.model, ckpt.params, planner, bounds, cost)
    with CompileCounter() as counter:
        probe = Probe(controller, counter, steps, on_step=None if bar is None else (lambda: bar.update(1)))
        interrupted = False
        try:
            for e in range(episodes):
                episode = pool[e % len(pool)]
                plant.reset()  # re-reset as an evaluation does, then the trial's start
                if episode.start_state is not None:
                    plant.set_state(episode.start_state)
                log = run_episode(
                    plant, probe, episode.target, min(episode_steps, steps - probe.done), n, seed=seed + e
                )
                initials.append(float(log.distance[0]))
                finals.append(float(log.distance[-1]))
                del log  # the episode's arrays go: the soak keeps only its preallocated series
                if on_flush is not None and time.perf_counter() - last_flush[0] >= flush_s:
                    on_flush(result(complete=False))
                    last_flush[0] = time.perf_counter()
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM (main): keep what was measured, as a partial run
            interrupted = True
        out = result(complete=not interrupted)
    if bar is not None:
        bar.close()
    if on_flush is not None:
        on_flush(out)
    return out


# ----------------------------------------------------------------------------- output


def plot(r: dict, path) -> Path:
    """RSS and solve time against the control step (the first solve, which compiles, left out)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = r["series"]
    steps = np.arange(1, len(s["rss_mb"]) + 1)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    ax0.plot(steps, s["rss_mb"], lw=1)
    base = r["rss_baseline_mb"]
    ax0.axvline(r["rss_baseline_step"], color="0.5", ls=":", lw=1)
    ax0.axhline(
        base * (1 + RSS_LIMIT_PCT / 100),
        color="C3",
        ls="--",
        lw=1,
        label=f"+{RSS_LIMIT_PCT:.0f} % of step {r['rss_baseline_step']}",
    )
    ax0.set_ylabel("resident memory, MB")
    ax0.legend(loc="lower right", fontsize=8)
    ax1.plot(steps[1:], s["solve_ms"][1:], lw=0.6)
    ax1.axhline(r["median_ms"], color="C2", lw=1, label=f"median {r['median_ms']:.0f} ms")
    ax1.axhline(r["p99_ms"], color="C1", lw=1, label=f"p99 {r['p99_ms']:.0f} ms")
    ax1.axhline(P99_LIMIT * r["median_ms"], color="C3", ls="--", lw=1, label=f"{P99_LIMIT} × median")
    ax1.set_yscale("log")
    ax1.set_ylabel("solve, ms")
    ax1.set_xlabel("control step")
    ax1.legend(loc="upper right", fontsize=8)
    fig.suptitle(
        f"soak: {describe(r)}\n{r['device']}, load avg {r['load_avg_start'][0]:.1f} → "
        f"{r['load_avg_end'][0]:.1f}, {r['date']}",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def describe(r: dict) -> str:
    p = r["planner"]
    text = (
        f"{Path(r['model']).name}, {p['samples']} samples, best {p['refine']} refined, T={p['horizon']}, "
        f"{p['lbfgs_steps']} L-BFGS steps ({p['linesearch']}), Sinkhorn {r['cost']['sinkhorn_iterations']} it.; "
        f"{r['targets']} targets, episodes of {r['episode_steps']}"
    )
    if one_thread(r):
        text += f"; XLA on one thread, pinned to CPU {','.join(map(str, r.get('cpus', [])))}"
    return text


def _verdict(r: dict) -> str:
    if "criteria" not in r:
        return "—"
    c = r["criteria"]
    marks = [("recompiles", c["no_recompiles"]), ("p99", c["p99_within_1.5x_median"]), ("RSS", c["rss_flat_5pct"])]
    text = ", ".join(f"{name} {'pass' if ok else 'FAIL'}" for name, ok in marks)
    return text if r["complete"] else text + " (partial run)"


def results_row(r: dict) -> tuple[str, str]:
    """``(key, cells)`` of the result's RESULTS.md row under :data:`SECTION`: a rerun of the same
    run (steps, planner, device) has the same key and replaces the row."""
    planned = f"{r['steps']:,} steps" + ("" if r["complete"] else f", stopped at {r['steps_done']:,}")
    key = f"| {planned}: {describe(r)} | {r['device']} ({r['platform']}) |"
    jax_version = r["versions"].split(",")[0].removeprefix("jax ")
    la0, la1 = r["load_avg_start"][0], r["load_avg_end"][0]
    cpu = f"{r['cpu_median_ms']:.1f}, {r['cpu_p99_over_median']:.2f}" if "cpu_median_ms" in r else "—"
    m = machine_stats(r)
    steal = f"{m['steal_s']:.1f} ({m['steal_corr']:.2f})" if m else "—"
    return (
        key,
        f" {r['steps_done']:,} ({r['episodes_done']}) | {r['median_ms']:.1f} | {r['p90_ms']:.1f} "
        f"| {r['p99_ms']:.1f} | {r['max_ms']:.1f} | {r['p99_over_median']:.2f} "
        f"| {cpu} "
        f"| {r['compiles_after_first_solve']} (traces {r['traces']}) "
        f"| {r['rss_baseline_mb']:.0f} at {r['rss_baseline_step']} → {r['rss_end_mb']:.0f} "
        f"({r['rss_growth_pct']:+.1f} %) | {_verdict(r)} | {steal} | {la0:.2f} → {la1:.2f} | {r['wall_s']:.0f} "
        f"| {jax_version} | {r['date']} |\n",
    )


def summary(r: dict) -> str:
    lines = [
        f"soak: {describe(r)} on {r['device']}",
        f"  {r['steps_done']} steps in {r['episodes_done']} episodes, {r['wall_s']:.0f} s wall "
        f"({r['s_per_step']:.2f} s a step; 10,000 steps ≈ {r['s_per_step'] * 10_000 / 3600:.1f} h); "
        f"first solve {r['first_solve_s']:.1f} s (compile)",
        f"  solve ms: median {r['median_ms']:.1f}, p90 {r['p90_ms']:.1f}, "
        f"p99 {r['p99_ms']:.1f}, max {r['max_ms']:.1f}; "
        f"p99/median {r['p99_over_median']:.2f} (limit {P99_LIMIT}); CPU time a solve: median "
        f"{r['cpu_median_ms']:.1f}, p99 {r['cpu_p99_ms']:.1f}, p99/median {r['cpu_p99_over_median']:.2f}",
        f"  compiles after the first solve: {r['compiles_after_first_solve']} {r['compiled_after_first_solve'] or ''}"
        f" (total {r['compiles_total']}, {r['compiles_by_first_solve']} by the end of the first solve; the first "
        f"step's first use of the loop's eager ops: {r['compiled_in_first_step_after_solve'] or 'none'}); "
        f"solve traced {r['traces']} time(s)",
        f"  RSS: {r['rss_baseline_mb']:.1f} MB at step {r['rss_baseline_step']} → {r['rss_end_mb']:.1f} MB at the end "
        f"({r['rss_growth_pct']:+.2f} %, limit {RSS_LIMIT_PCT:.0f} %); max {r['rss_max_mb']:.1f} MB",
        *(
            [
                f"  machine during the solves: {m['steal_s']:.1f} s stolen by the hypervisor (correlation with the "
                f"solve's wall time {m['steal_corr']:.2f}), {m['others_s']:.1f} s of other processes' CPU time"
            ]
            if (m := machine_stats(r))
            else []
        ),
        f"  load average (1 min) {r['load_avg_start'][0]:.2f} → {r['load_avg_end'][0]:.2f}; servoing: median "
        f"{r['initial_cm_median']:.2f} → {r['final_cm_median']:.2f} cm, success {100 * r['success_rate']:.0f} %",
        f"  criteria: {_verdict(r)} -> {'PASS' if r.get('passed') else 'FAIL'}",
    ]
    return "\n".join(lines)


def write_json(path, r: dict) -> None:
    """Write atomically: a kill mid-write leaves the previous flush."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(r, f)
    os.replace(tmp, path)
