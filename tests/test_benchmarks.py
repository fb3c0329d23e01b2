"""The benchmark scripts' bookkeeping: RESULTS.md rows.

No timing here: these check that a rerun replaces its row, that an estimate is marked as
one (the README's copy of the tables is checked in ``tests/test_readme.py``), that the planner's command-line
configuration (:mod:`soijax.tasks.planner_setup`) parses as the scripts expect, and that the
benchmarks and experiments import only ``soijax`` and ``benchmarks/_common.py``.
"""

import argparse
import ast
from pathlib import Path

import pytest

from soijax.tasks import planner_setup
from soijax.tasks import results as results_lib

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def results(tmp_path, monkeypatch):
    path = tmp_path / "RESULTS.md"
    path.write_text("# Benchmark results\n")
    monkeypatch.setattr(results_lib, "RESULTS", str(path))
    return path


def _plan_result(median, rate):
    return {
        "config": {
            "hidden": 64,
            "particles": 64,
            "samples": 128,
            "refine": 4,
            "horizon": 6,
            "lbfgs_steps": 11,
            "sinkhorn": 30,
        },
        "linesearch": "none",
        "optimizer": "optax",
        "variant": {"scene_batch": 16},
        "batch": 64,
        "scenes_per_s": rate,
        "median_ms": median,
        "p90_ms": median,
        "compile_s": 1.0,
        "versions": "jax 0.10.2, flax x",
        "date": "2026-12-13",
        "device": "2-core CPU",
        "platform": "cpu",
    }


def test_a_rerun_replaces_its_planner_row(results):
    results_lib.write_solve_row(_plan_result(54000.0, 1.19))
    results_lib.write_solve_row(_plan_result(50000.0, 1.28))
    rows = [ln for ln in results.read_text().splitlines() if "batch of 64 scenes" in ln]
    assert len(rows) == 1 and "50000.0 (1.28 scenes/s)" in rows[0]


def test_train_summary_marks_an_estimate(results):
    base = {
        "train_config": {
            "learning_rate": 5e-4,
            "batch_size": 32,
            "epochs": 120,
            "sinkhorn_iterations": 50,
            "rollout_steps": 1,
        },
        "device": "NVIDIA H200",
        "jax": "0.11.2",
        "date": "2026-12-13",
        "best_val": 2e-3,
        "best_epoch": 30,
        "first_epoch_s": 18.7,
        "epoch_s_median": 0.57,
    }
    results_lib.write_training_row({**base, "complete": False, "epochs_done": 31, "epochs": 120, "seconds": 35.2})
    row = [ln for ln in results.read_text().splitlines() if "NVIDIA H200" in ln][0]
    assert "31 of 120" in row and "≈ 87 (est.)" in row
    results_lib.write_training_row({**base, "complete": True, "epochs_done": 120, "epochs": 120, "seconds": 86.4})
    rows = [ln for ln in results.read_text().splitlines() if "NVIDIA H200" in ln]
    assert len(rows) == 1 and "| 86.4 |" in rows[0] and "est." not in rows[0]


def test_train_summary_reads_the_cost_nested_or_flat(results):
    """Summaries from before the cost was its own configuration (flat ``sinkhorn_iterations``)
    and after (under ``cost``) give the same row."""
    flat = {"learning_rate": 5e-4, "batch_size": 32, "epochs": 120, "sinkhorn_iterations": 50, "rollout_steps": 1}
    nested = {**{k: v for k, v in flat.items() if k != "sinkhorn_iterations"}, "cost": {"sinkhorn_iterations": 50}}
    base = {
        "device": "NVIDIA H200",
        "jax": "0.11.2",
        "date": "2026-12-13",
        "best_val": 2e-3,
        "best_epoch": 30,
        "first_epoch_s": 18.7,
        "epoch_s_median": 0.57,
        "complete": True,
        "epochs_done": 120,
        "epochs": 120,
        "seconds": 86.4,
    }
    results_lib.write_training_row({**base, "train_config": flat})
    before = results.read_text()
    results_lib.write_training_row({**base, "train_config": nested})
    assert results.read_text() == before and "Sinkhorn 50 it." in before


def test_a_compile_time_measured_apart_is_taken_and_marked(results, tmp_path):
    import json

    r = _plan_result(54000.0, 1.19)
    apart = {k: r[k] for k in ("config", "linesearch", "batch", "optimizer", "variant")}
    path = tmp_path / "compile.json"
    path.write_text(json.dumps({**apart, "compile_s": 97.0}))
    taken = results_lib.take_compile_time(r, str(path))
    assert (taken["compile_s"], taken["compile_cached_s"]) == (97.0, 1.0)
    results_lib.write_solve_row(taken)
    assert "| 97.0* |" in results.read_text()
    assert results_lib.take_compile_time(r, str(tmp_path / "missing.json")) is r
    path.write_text(json.dumps({**apart, "linesearch": "zoom", "compile_s": 97.0}))
    with pytest.raises(ValueError, match="another configuration"):
        results_lib.take_compile_time(r, str(path))


def test_the_planner_configuration_parses_from_the_command_line():
    """The planner's fields are ``--planner.FIELD`` over the preset's; the configuration and the
    variant record those they name, the planner is the one the solve gets."""
    from soijax.planning import PlannerConfig

    ap = argparse.ArgumentParser()
    planner_setup.add_config_args(ap)
    cfg, variant, planner = planner_setup.config_from_args(
        ap.parse_args(
            ["--preset", "demo", "--planner.samples", "64", "--sinkhorn-solver", "ott", "--planner.unroll_lbfgs", "1"]
        )
    )
    assert cfg == {**planner_setup.PRESETS["demo"], "samples": 64}
    assert variant == {"sinkhorn_solver": "ott", "unroll_lbfgs": True}
    assert planner == PlannerConfig(samples=64, refine=4, unroll_lbfgs=True)  # the demo set-up: 128 samples, 4 refined
    ap = argparse.ArgumentParser()
    planner_setup.add_config_args(ap, variants=False)
    assert planner_setup.config_from_args(ap.parse_args([])) == (planner_setup.PRESETS["paper"], {}, PlannerConfig())
    ap = argparse.ArgumentParser()
    planner_setup.add_config_args(ap, linesearch="none")
    assert planner_setup.config_from_args(ap.parse_args([]))[2].linesearch == "none"
    with pytest.raises(SystemExit):  # the old spelling is gone
        ap.parse_args(["--samples", "64"])


def _imported_modules(path: Path) -> set:
    """Top-level names of every module ``path`` imports, at any depth of the file."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_benchmarks_and_experiments_import_only_soijax_and_the_common_module():
    scripts = sorted((ROOT / "benchmarks").glob("*.py")) + sorted((ROOT / "experiments").glob("*.py"))
    local = {p.stem for p in scripts} | {p.stem for p in (ROOT / "scripts").glob("*.py")}
    for path in scripts:
        allowed = {"_common"} if path.parent.name == "benchmarks" and path.stem != "_common" else set()
        assert _imported_modules(path) & local <= allowed, f"{path.name} imports another script"
        assert "sys.path" not in path.read_text(), f"{path.name} changes sys.path"


@pytest.fixture
def trace_planner(monkeypatch):
    """benchmarks/trace_planner.py as a module (it imports its neighbour _common)."""
    import importlib

    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    return importlib.import_module("trace_planner")


SYNTHETIC_HLO = """HloModule jit__solve, entry_computation_layout={()->f32[]}

%body.1 (p: (s32[], f32[4])) -> (s32[], f32[4]) {
  %copy.3 = f32[4]{0} copy(%gte.1)
  ROOT %fusion.2 = f32[4]{0} fusion(%copy.3), calls=%fc.2, metadata={op_name="jit(f)/refine/while/body/lbfgs/mul"}
}

ENTRY %main.9 () -> f32[] {
  %fusion.1 = f32[8,4]{1,0} fusion(), kind=kLoop, metadata={op_name="jit(f)/shoot/vmap()/rollout/gnn/dot"}
  %custom-call.4 = f32[8,4]{1,0} custom-call(), metadata={op_name="jit(f)/refine/transpose(jvp())/gnn/dot"}
  %while.5 = (s32[], f32[4]) while(%t), condition=%c.1, body=%body.1, metadata={op_name="jit(f)/refine/while"}
  ROOT %copy.6 = f32[] copy(%x)
}
"""


def test_kernels_are_grouped_by_the_solve_phases_their_scopes_name(trace_planner):
    """Events name their instruction (``hlo_op``, or a kernel's name); the program's text maps it
    to its scopes; a copy without metadata takes its while body's; unknown and foreign ones apart."""
    tp = trace_planner
    names = tp.hlo_op_names(SYNTHETIC_HLO)
    assert names["fusion.1"] == "jit(f)/shoot/vmap()/rollout/gnn/dot"
    assert names["copy.3"] == names["while.5"]  # from the computation that holds it
    assert "copy.6" not in names and tp.hlo_module_name(SYNTHETIC_HLO) == "jit__solve"
    assert tp.phase_of(names["fusion.1"]) == "shoot/forward/gnn"
    assert tp.phase_of(names["custom-call.4"]) == "refine/backward/gnn"
    assert tp.phase_of(names["fusion.2"]) == "refine/lbfgs"
    assert tp.phase_of("jit(_solve)/refine/vmap(jvp())/closed_call/actions/div") == "refine/forward/actions"
    assert tp.phase_of("jit(_solve)/hoist/graph/top_k") == "hoist/forward/graph"
    assert tp.phase_of("jit(_solve)/convert_element_type") == "other"

    def ev(name, ts, dur, module="jit__solve", hlo_op=None):
        return {"ph": "X", "pid": 1, "tid": 2, "name": name, "ts": ts, "dur": dur,
                "args": {"hlo_module": module, **({"hlo_op": hlo_op} if hlo_op else {})}}  # fmt: skip

    events = [
        ev("fusion_1", 0, 10.0),  # a GPU kernel's spelling of fusion.1
        ev("sm90_xmma_gemm", 10, 20.0, hlo_op="custom-call.4"),
        ev("x", 30, 1.0, hlo_op="fusion.2"),
        ev("x", 31, 1.0, hlo_op="fusion.2"),
        ev("x", 32, 3.0, hlo_op="copy.3"),
        ev("x", 35, 4.0, hlo_op="copy.6"),
        ev("x", 39, 5.0, module="jit_stage", hlo_op="fusion.1"),
    ]
    rows = tp.phases(events, names, solves=1, module="jit__solve")
    assert rows == {
        "refine/backward/gnn": {"kernels": 1, "ms": 0.02},
        "shoot/forward/gnn": {"kernels": 1, "ms": 0.01},
        "other programs": {"kernels": 1, "ms": 0.005},
        "unattributed": {"kernels": 1, "ms": 0.004},
        "refine/forward/other": {"kernels": 1, "ms": 0.003},  # the while's copy: in refine, no part named
        "refine/lbfgs": {"kernels": 2, "ms": 0.002},
    }
    assert list(rows)[0] == "refine/backward/gnn"  # the longest first
    assert tp.rollup(rows, 1)["refine"] == {"kernels": 4, "ms": pytest.approx(0.025)}
    # a thunk that holds others (a CPU while) is no kernel of its own
    outer, inner, after = ev("w", 100, 10.0, hlo_op="while.5"), ev("f", 101, 2.0), ev("c", 110, 1.0)
    assert tp.leaf_events([outer, inner, after]) == [inner, after]


def test_a_cpu_trace_is_grouped_by_the_scopes_of_its_program(trace_planner, tmp_path):
    """A real profile of a small jitted function on the CPU: its thunks carry ``hlo_op``, and the
    grouping finds the scopes it was written with, forward and backward."""
    import gzip
    import json

    import jax
    import jax.numpy as jnp

    tp = trace_planner

    def f(x, y):
        with jax.named_scope("shoot"):
            a = jnp.sin(x) @ y

        def objective(z):
            with jax.named_scope("cost"):
                return jnp.sum(jnp.tanh(z @ y) ** 2)

        with jax.named_scope("refine"):
            return jax.grad(objective)(a)

    x = y = jnp.ones((64, 64))
    compiled = jax.jit(f).lower(x, y).compile()
    compiled(x, y).block_until_ready()
    with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
        compiled(x, y).block_until_ready()
    (path,) = tmp_path.glob("**/*perfetto_trace.json.gz")
    with gzip.open(path, "rt") as fh:
        out = tp.summarize(json.load(fh), compiled.as_text(), solves=1)
    phases = out["phases"]
    assert {"shoot/forward/other", "refine/forward/cost", "refine/backward/cost"} <= set(phases), phases
    assert out["kernels_per_solve"] == sum(v["kernels"] for v in phases.values())
