"""Timing a closed loop's solves on a small shared machine, and the episodes it runs.

What the soak (:mod:`soijax.tasks.soak`) and the latency benchmark measure alike: a call's wall
and CPU time with the machine's other load and the hypervisor's steal meanwhile
(:func:`timed_call`), the solve-time percentiles (:func:`solve_stats`), where it ran
(:func:`device_name`, :func:`versions`, :func:`one_thread`) and the trials it servoes
(:func:`trial_episodes`, drawn as ``soijax evaluate`` draws them).
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import numpy as np

from soijax.tasks import trials as trials_lib

# the soak's tasks: servoing and preserving, as `soijax evaluate` names them
DEFAULT_TASKS = ("servo:LO-SO", "servo:SO-RO", "servo:LO-RO", "preserve:LO", "preserve:RO", "preserve:SO")


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """What an episode starts from and servoes to: ``start_state`` (S,) or None (the rest pose),
    ``target`` (n, 3) particles, and a label."""

    start_state: np.ndarray | None
    target: np.ndarray
    label: str


def trial_episodes(obj: str, tasks, per_task: int, n: int, seed: int = 0) -> list["EpisodeSpec"]:
    """The first ``per_task`` trials of each task, drawn as ``soijax evaluate`` draws them."""
    out = []
    for name in tasks:
        task = trials_lib.Task(name)
        for i in range(per_task):
            t = trials_lib.draw_trial(task, obj, i, seed, n)
            out.append(EpisodeSpec(t.start_state, np.asarray(t.target_particles), f"{name}#{i}"))
    return out


def cpu_ticks() -> tuple[float, float]:
    """(busy, stolen) CPU time of the whole machine so far, ms: ``/proc/stat``'s first line.

    busy is user + nice + system + irq + softirq of every process; stolen is the time a
    hypervisor ran something else while this machine wanted its cores (a virtual
    machine's neighbours, which no process here can see)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:9]]
    tick = 1e3 / os.sysconf("SC_CLK_TCK")
    return tick * (v[0] + v[1] + v[2] + v[5] + v[6]), tick * v[7]


def timed_call(fn, *args):
    """``fn(*args)`` blocked until ready, and what it cost: ``(result, {"solve_ms", "cpu_ms",
    "steal_ms", "others_ms"})``: wall and this process's CPU time, and from :func:`cpu_ticks`
    the hypervisor's steal and other processes' CPU time meanwhile (clock ticks: 10 ms)."""
    busy0, steal0 = cpu_ticks()
    t0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn(*args))
    wall, cpu = 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)
    busy1, steal1 = cpu_ticks()
    return out, {
        "solve_ms": wall,
        "cpu_ms": cpu,
        "steal_ms": steal1 - steal0,
        "others_ms": max(0.0, busy1 - busy0 - cpu),
    }


def solve_stats(solve_ms, skip: int = 1) -> dict:
    """Median, p90, p99, max (ms) and p99/median of the solves after the first ``skip`` (by default
    the first, which compiles)."""
    t = np.asarray(solve_ms, np.float64)[skip:]
    if t.size == 0:
        return {
            "median_ms": float("nan"),
            "p90_ms": float("nan"),
            "p99_ms": float("nan"),
            "max_ms": float("nan"),
            "p99_over_median": float("nan"),
        }
    med = float(np.median(t))
    p99 = float(np.percentile(t, 99))
    return {
        "median_ms": med,
        "p90_ms": float(np.percentile(t, 90)),
        "p99_ms": p99,
        "max_ms": float(t.max()),
        "p99_over_median": p99 / med,
    }


ONE_THREAD_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def device_name() -> str:
    """The accelerator's kind, or the CPU count (what a CPU number depends on)."""
    if jax.default_backend() == "cpu":
        return f"{len(os.sched_getaffinity(0))}-core CPU"
    return jax.devices()[0].device_kind


def one_thread(r: dict) -> bool:
    """Whether a result was measured with XLA on one thread (its recorded ``xla_flags``)."""
    return "intra_op_parallelism_threads=1" in r.get("xla_flags", "")


def versions() -> str:
    """jax, flax, optax, ott and mujoco's versions, as a RESULTS row gives them."""
    import flax
    import mujoco
    import optax
    import ott

    return (
        f"jax {jax.__version__}, flax {flax.__version__}, optax {optax.__version__}, ott {ott.__version__}, "
        f"mujoco {mujoco.__version__}"
    )
