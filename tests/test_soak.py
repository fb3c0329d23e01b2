"""The soak and the latency benchmark (:mod:`soijax.tasks.soak`, ``.latency``), short: episodes of a few steps.

A tiny model (16 particles, hidden 16) planned by the smallest planner keeps the compile
short; the episodes re-reset the plant to drawn trials' starts and change the target
each episode (the third comes back to the first target), which is what could make a
closed loop retrace, recompile or grow. No timing is asserted (shared CI cores are
noisy): the statistics are checked against numpy on synthetic series instead, and the
compile counter against a function made to recompile.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax.costs import CostConfig
from soijax.models import GNN, ModelConfig, init_params, save_model
from soijax.planning import PlannerConfig
from soijax.scene import SceneSpec
from soijax.sim.objects import preset
from soijax.tasks import latency as latency_lib
from soijax.tasks import soak as soak_lib
from soijax.tasks.tables import upsert_row
from soijax.tasks.timing import solve_stats

ROOT = Path(__file__).resolve().parent.parent

N = 16
PLANNER = PlannerConfig(horizon=2, samples=8, refine=1, lbfgs_steps=1, linesearch="none")
COST = CostConfig(sinkhorn_iterations=5)
STEPS, EPISODE = 7, 3  # episodes of 3, 3 and 1 steps
TASKS = ("servo:LO-SO", "preserve:RO")


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    p = preset("bag")
    mcfg = ModelConfig(hidden=16, propagation_steps=1)
    path = tmp_path_factory.mktemp("soak") / "bag.msgpack"
    scene = SceneSpec(loop=p.loop, sim=p.sim, bounds=p.bounds, n_particles=N, object="bag")
    save_model(path, GNN(mcfg, N), init_params(mcfg, jax.random.PRNGKey(0), N), scene=scene, cost=COST)
    return path


@pytest.fixture(scope="module")
def run(model_path):
    path = model_path
    flushes = []
    r = soak_lib.soak(
        STEPS,
        EPISODE,
        PLANNER,
        path,
        "trials",
        TASKS,
        1,
        cost=COST,
        progress=False,
        on_flush=flushes.append,
        flush_s=0.0,
        baseline_step=4,
    )
    return r, flushes


def test_the_loop_never_recompiles(run):
    r, _ = run
    assert r["steps_done"] == STEPS and r["episodes_done"] == 3 and r["complete"]
    assert r["traces"] == 1 and r["series"]["traces"] == [1] * STEPS
    assert r["compiles_after_first_solve"] == 0, r["compiled_after_first_solve"]
    assert r["criteria"]["no_recompiles"]
    # the counter saw the first solve compile (or load from the cache): it is counting
    assert r["compiles_by_first_solve"] >= 1
    assert r["series"]["compiles"][1:] == [r["compiles_total"]] * (STEPS - 1)


def test_the_series_and_fields(run):
    r, _ = run
    s = r["series"]
    for name in ("solve_ms", "cpu_ms", "rss_mb", "compiles", "compiles_before", "traces"):
        assert len(s[name]) == STEPS, name
    assert all(v > 100 for v in s["rss_mb"])  # MB: jax alone holds more
    assert r["rss_baseline_step"] == 4 and r["rss_baseline_mb"] == pytest.approx(s["rss_mb"][3], abs=1e-3)
    assert r["rss_end_mb"] == pytest.approx(s["rss_mb"][-1], abs=1e-3)
    assert r["median_ms"] == pytest.approx(np.median(s["solve_ms"][1:]), rel=1e-3)
    assert r["cpu_median_ms"] == pytest.approx(np.median(s["cpu_ms"][1:]), rel=1e-3)
    for key in (
        "p90_ms",
        "p99_ms",
        "max_ms",
        "p99_over_median",
        "cpu_p99_over_median",
        "rss_growth_pct",
        "wall_s",
        "s_per_step",
        "load_avg_start",
        "load_avg_end",
        "first_solve_s",
        "success_rate",
        "device",
        "versions",
        "date",
    ):
        assert key in r, key
    assert set(r["criteria"]) == {"no_recompiles", "p99_within_1.5x_median", "rss_flat_5pct"}
    assert r["passed"] == all(r["criteria"].values())
    assert r["target_labels"] == ["servo:LO-SO#0", "preserve:RO#0"]
    json.dumps(r)  # what --json writes


def test_partial_results_are_flushed(run):
    r, flushes = run
    partial = [f for f in flushes if not f["complete"]]
    assert [f["steps_done"] for f in partial] == [3, 6, 7]
    assert flushes[-1] is r


def test_statistics_against_numpy():
    rng = np.random.default_rng(0)
    t = np.concatenate([[40_000.0], rng.gamma(20, 10, 999)])  # the first solve compiles: left out
    s = solve_stats(t)
    rest = t[1:]
    assert s["median_ms"] == pytest.approx(np.median(rest))
    assert s["p99_ms"] == pytest.approx(np.percentile(rest, 99))
    assert s["p99_over_median"] == pytest.approx(np.percentile(rest, 99) / np.median(rest))
    assert s["max_ms"] == rest.max() < 40_000
    rss = np.concatenate([np.linspace(800, 1000, 500), np.linspace(1000, 1060, 500)])
    m = soak_lib.rss_stats(rss)
    assert (m["rss_baseline_step"], m["rss_baseline_mb"], m["rss_end_mb"]) == (500, 1000.0, 1060.0)
    assert m["rss_growth_pct"] == pytest.approx(6.0)
    ok = {"compiles_after_first_solve": 0, "traces": 1, "p99_over_median": 1.4, "rss_growth_pct": 4.9}
    assert all(soak_lib.criteria(ok).values())
    for change, failed in (
        (dict(compiles_after_first_solve=1), "no_recompiles"),
        (dict(traces=2), "no_recompiles"),
        (dict(p99_over_median=1.6), "p99_within_1.5x_median"),
        (dict(rss_growth_pct=5.1), "rss_flat_5pct"),
    ):
        c = soak_lib.criteria({**ok, **change})
        assert [k for k, v in c.items() if not v] == [failed]


def test_the_counter_sees_a_recompile():
    f = jax.jit(lambda x: jnp.sin(x) * 3.0)
    x3, x5, x7 = (jnp.asarray(np.ones(k, np.float32)) for k in (3, 5, 7))  # made outside: no eager op counted
    with soak_lib.CompileCounter() as counter:
        f(x3).block_until_ready()
        assert counter.names == ["jit(<lambda>)"]
        f(x3).block_until_ready()
        assert counter.count == 1  # cached: nothing built
        f(x5).block_until_ready()  # a new shape: a recompile
    assert counter.names == ["jit(<lambda>)"] * 2
    f(x7).block_until_ready()
    assert counter.count == 2  # uninstalled
    split = soak_lib.compile_stats(["a", "b", "c", "d", "e"], compiles=[2, 3, 5], compiles_before=[0, 3, 3])
    assert split["compiled_in_first_step_after_solve"] == {"c": 1}
    assert (split["compiles_after_first_solve"], split["compiled_after_first_solve"]) == (2, {"d": 1, "e": 1})


def test_the_row_and_the_figure(run, tmp_path):
    r, flushes = run
    text = "# Benchmark results\n"
    for res in (flushes[0], r, r):  # a partial run, then the whole one: two rows; a rerun replaces its row
        text = upsert_row(text, soak_lib.SECTION, soak_lib.HEADER, *soak_lib.results_row(res))
    assert soak_lib.SECTION in text
    rows = [ln for ln in text.splitlines() if ln.startswith("| 7 steps")]
    assert len(rows) == 2 and sum("stopped at 3" in ln for ln in rows) == 1
    assert "8 samples, best 1 refined, T=2, 1 L-BFGS steps" in rows[0]
    png = soak_lib.plot(r, tmp_path / "soak.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_machine_is_measured_during_each_solve(run):
    """Steal and other processes' CPU time come from /proc/stat's clock ticks: whole ticks, never negative."""
    r, _ = run
    tick = 1e3 / os.sysconf("SC_CLK_TCK")
    for name in ("steal_ms", "others_ms"):
        v = np.asarray(r["series"][name])
        assert len(v) == STEPS and np.all(v >= 0), name
    assert np.allclose(np.asarray(r["series"]["steal_ms"]) / tick, np.round(np.asarray(r["series"]["steal_ms"]) / tick))
    assert r["xla_flags"] == os.environ.get("XLA_FLAGS", "") and r["cpus"]


def test_latency_by_line_search(model_path):
    """soijax.tasks.latency: every recorded state solved by each line search, the summary against numpy, a row each."""
    r = latency_lib.latency(
        PLANNER, ["backtracking", "parallel"], episodes=2, episode_steps=2, model=model_path, cost=COST, progress=False
    )
    assert r["states"] == 4 and r["states_from"] == "backtracking"
    for name in ("backtracking", "parallel"):
        s, series = r["linesearches"][name], r["series"][name]
        assert len(series["solve_ms"]) == len(series["cpu_ms"]) == len(series["steal_ms"]) == 4
        assert s["median_ms"] == pytest.approx(np.median(series["solve_ms"]))
        assert s["p99_over_median"] == pytest.approx(
            np.percentile(series["solve_ms"], 99) / np.median(series["solve_ms"])
        )
    text = "# Benchmark results\n"
    for res in (json.loads(json.dumps(r)), r):  # a rerun replaces its rows
        for key, cells in latency_lib.results_rows(res):
            text = upsert_row(text, latency_lib.SECTION, latency_lib.HEADER, key, cells)
    rows = [ln for ln in text.splitlines() if ln.startswith("| 8 samples")]
    assert len(rows) == 2 and {ln.split(" | ")[1] for ln in rows} == {"backtracking", "parallel"}


def test_the_fixed_step_divides_the_drift_out():
    """A machine twice as slow for the second half of the states: the ratio to the fixed step stays flat."""
    drift = np.repeat([1.0, 2.0], 50)
    trials = np.tile([1.0, 1.0, 1.0, 2.0], 25)  # a sequential search's one or two trials
    series = {
        "none": {"cpu_ms": list(100 * drift)},
        "parallel": {"cpu_ms": list(180 * drift)},
        "backtracking": {"cpu_ms": list(100 * drift * (0.3 + 0.7 * trials))},
    }
    par, back = (
        latency_lib.relative_to_fixed_step(series, "parallel"),
        latency_lib.relative_to_fixed_step(series, "backtracking"),
    )
    assert par["x_none_median"] == pytest.approx(1.8) and par["x_none_p99_over_median"] == pytest.approx(1.0)
    assert back["x_none_median"] == pytest.approx(1.0) and back["x_none_p99"] == pytest.approx(1.7)
    assert latency_lib.relative_to_fixed_step(series, "none") == {}
    assert latency_lib.relative_to_fixed_step({"parallel": series["parallel"]}, "parallel") == {}


@pytest.mark.parametrize("script", ["bench_soak.py", "bench_latency.py"])
def test_the_command_takes_the_planners_options(script):
    """The scripts themselves: commands over :mod:`soijax.tasks.soak` and ``.latency``, planner ``--planner.FIELD``."""
    cmd = [sys.executable, str(ROOT / "benchmarks" / script), "--help"]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "--planner.horizon" in p.stdout and "--from-json" in p.stdout
