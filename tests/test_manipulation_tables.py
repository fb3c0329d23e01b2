"""experiments/manipulation_tables.py and mpc_heatmap.py end to end on a CPU, each run as a command:
tiny random models of the bag, collar and hem, 2 trials of 1 step a case, a tiny planner; the
files, the tables (:mod:`soijax.tasks.tables`) against the JSONL logs, the figures, resuming."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from soijax.costs import CostConfig
from soijax.models import GNN, ModelConfig, save_model
from soijax.models.gnn import init_params
from soijax.scene import SceneSpec
from soijax.sim.objects import preset
from soijax.tasks import tables as mt
from soijax.tasks.evaluation import file_digest, read_log

ROOT = Path(__file__).resolve().parent.parent
N = 16
PNG = b"\x89PNG\r\n\x1a\n"
# the smallest planner that still refines; a random model, so the threshold is raised to 8 cm
# (trials start 6 cm or more from their targets) to have successes and failures to count
TINY = [
    "--trials",
    "2",
    "--steps",
    "1",
    "--batch",
    "2",
    "--backend",
    "mujoco",
    "--planner.samples",
    "4",
    "--planner.refine",
    "1",
    "--planner.linesearch",
    "none",
    "--threshold",
    "0.08",
    "--quiet",
]


def _run(name: str, args, status: int = 0) -> subprocess.CompletedProcess:
    """``python experiments/<name>.py args``, with the tests' compile cache; its exit status checked."""
    env = dict(os.environ, SOIJAX_JAX_CACHE=os.environ.get("SOIJAX_JAX_CACHE", "/tmp/soijax_jax_cache"))
    cmd = [sys.executable, str(ROOT / "experiments" / f"{name}.py"), *args]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    assert p.returncode == status, p.stdout[-4000:] + p.stderr[-4000:]
    return p


def _models(d: Path) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    mcfg = ModelConfig(hidden=16, propagation_steps=1)
    params = init_params(mcfg, jax.random.PRNGKey(0), N)
    for obj in ("bag", "collar", "hem"):
        p = preset(obj)
        scene = SceneSpec(loop=p.loop, sim=p.sim, bounds=p.bounds, n_particles=N, object=obj)
        save_model(d / f"{obj}.msgpack", GNN(mcfg, N), params, scene=scene, cost=CostConfig(sinkhorn_iterations=5))
    return d


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    d = tmp_path_factory.mktemp("tables")
    models = _models(d / "models")
    args = [
        "--table",
        "all",
        "--models",
        str(models),
        "--out",
        str(d / "out"),
        "--planner.horizon",
        "1",
        "--planner.lbfgs_steps",
        "1",
    ] + TINY
    _run("manipulation_tables", args)
    return d / "out", models, args


@pytest.fixture(scope="module")
def heatmap(tmp_path_factory):
    d = tmp_path_factory.mktemp("heatmap")
    models = _models(d / "models")
    args = [
        "--model",
        str(models / "bag.msgpack"),
        "--out",
        str(d / "out"),
        "--horizons",
        "1",
        "--lbfgs",
        "1,2",
        "--repeats",
        "2",
    ] + TINY
    _run("mpc_heatmap", args)
    return d / "out", models, args


def _csv(path: Path):
    with open(path) as f:
        reader = csv.DictReader(f)
        return reader.fieldnames, list(reader)


def _records(log) -> list:
    return [r for _, r in sorted(read_log(log)["trials"].items())]


def test_tables_files_and_csv_match_the_logs(tables):
    out, models, _ = tables
    for table in ("preserve-bag", "preserve-objects", "servo"):
        for ext in ("md", "csv", "json", "png"):
            assert (out / f"{table}.{ext}").stat().st_size > 0, f"{table}.{ext}"
        assert (out / f"{table}.png").read_bytes()[:8] == PNG
        fields, rows = _csv(out / f"{table}.csv")
        assert fields == mt.CSV_COLUMNS
        cases = [r for r in rows if r["kind"] == "case"]
        assert [(r["object"], r["task"]) for r in cases] == list(mt.TABLES[table])
        pooled = {}
        for r in cases:
            recs = _records(out / "logs" / "gnn" / f"{r['object']}_{r['task'].replace(':', '_')}.jsonl")
            ok = [x for x in recs if x["success"]]
            assert int(r["trials"]) == len(recs) == 2 and int(r["successes"]) == len(ok)
            assert float(r["success_rate"]) == pytest.approx(100 * len(ok) / len(recs))
            assert float(r["median_initial_cm"]) == pytest.approx(np.median([x["initial_cm"] for x in recs]))
            assert float(r["median_final_cm"]) == pytest.approx(np.median([x["final_cm"] for x in recs]))
            if ok:
                assert float(r["mean_cm"]) == pytest.approx(np.mean([x["error_cm"] for x in ok]))
            else:
                assert r["mean_cm"] == ""
            pooled.setdefault(r["object"], []).extend(recs)
        groups = {r["row"]: r for r in rows if r["kind"] == "group"}
        if table == "preserve-bag":
            assert not groups
            continue
        assert set(groups) == {mt.OBJECT_LABELS[o] for o in pooled} | {"Total"}
        everything = [x for recs in pooled.values() for x in recs]
        assert float(groups["Total"]["success_rate"]) == pytest.approx(
            100 * np.mean([x["success"] for x in everything])
        )
        assert int(groups["Bag"]["trials"]) == len(pooled["bag"]) == 6


def test_tables_markdown_and_json(tables):
    out, models, _ = tables
    md = (out / "servo.md").read_text()
    assert "| GNN (ours) | bag servo:LO-SO | 2 |" in md and "| Ours | 2.27 ± 0.24 | 96.67 % |" in md
    assert "Bag (6 trials): mean HD error" in md and "median" in md.lower()
    pb = (out / "preserve-bag.md").read_text()
    assert "| MSM | 2.63 ± 0.31 | 2.82 ± 0.38 | 2.94 ± 0.41 |" in pb
    row = next(line for line in pb.splitlines() if line.startswith("| GNN (ours) |"))
    assert row.count("%") == 3
    info = json.loads((out / "servo.json").read_text())
    assert info["seed"] == 0 and info["device"] and info["jax"] == jax.__version__
    cases = info["methods"]["gnn"]["cases"]
    assert len(cases) == 5 and all(c["config"]["trials"] == 2 and c["config"]["planner"]["horizon"] == 1 for c in cases)
    for c in cases:
        assert c["model"]["sha256"] == file_digest(models / f"{c['object']}.msgpack")
        assert c["wall_s"] >= 0 and c["calls"] and c["run_config"]["backend"] == "mujoco"
    picked = info["figure"]["trials"]
    assert len(picked) == 5 and all(p["index"] in (0, 1) for p in picked)


def test_tables_resume_runs_nothing(tables):
    out, models, args = tables
    before = (out / "logs" / "gnn" / "bag_preserve_LO.jsonl").read_bytes()
    _run("manipulation_tables", ["--table", "preserve-bag"] + args[2:])
    assert (out / "logs" / "gnn" / "bag_preserve_LO.jsonl").read_bytes() == before
    info = json.loads((out / "preserve-bag.json").read_text())
    assert [c["ran_this_call"] for c in info["methods"]["gnn"]["cases"]] == [0, 0, 0]


def test_heatmap(heatmap):
    out, models, args = heatmap
    for ext in ("md", "csv", "json", "png"):
        assert (out / f"mpc_heatmap.{ext}").stat().st_size > 0
    assert (out / "mpc_heatmap.png").read_bytes()[:8] == PNG
    info = json.loads((out / "mpc_heatmap.json").read_text())
    assert sorted(info["cells"]) == ["h1_l1", "h1_l2"]
    for key, cell in info["cells"].items():
        recs = _records(cell["error"]["log"])
        assert len(recs) == 2 == cell["error"]["trials"]
        assert cell["error"]["success_rate"] == pytest.approx(100 * np.mean([r["success"] for r in recs]))
        assert cell["error"]["mean_final_cm"] == pytest.approx(np.mean([r["final_cm"] for r in recs]))
        assert cell["planner"]["horizon"] == cell["horizon"] and cell["planner"]["lbfgs_steps"] == cell["lbfgs_steps"]
        t = cell["timing"]
        assert len(t["times_ms"]) == 2 and t["median_ms"] > 0 and t["compile_s"] >= 0 and t["device"]
    fields, rows = _csv(out / "mpc_heatmap.csv")
    assert len(rows) == 2 and "solve_median_ms" in fields and "mean_final_cm" in fields
    md = (out / "mpc_heatmap.md").read_text()
    assert "| horizon \\ L-BFGS steps | 1 | 2 |" in md


def test_heatmap_resumes_and_refuses_other_settings(heatmap):
    out, models, args = heatmap
    before = json.loads((out / "mpc_heatmap.json").read_text())
    _run("mpc_heatmap", args + ["--time-only"])  # every cell timed already: nothing runs
    after = json.loads((out / "mpc_heatmap.json").read_text())
    assert after["cells"] == before["cells"] and len(after["calls"]) == len(before["calls"]) + 1
    assert "other settings" in _run("mpc_heatmap", args + ["--seed", "1"], status=1).stderr
    # the swept fields are the grid's, not the planner options'
    assert "dimension of the grid" in _run("mpc_heatmap", args + ["--planner.horizon", "2"], status=2).stderr


def test_tables_from_logs_alone(tables, tmp_path):
    """--from-logs tables the logs as they are (e.g. a GPU host's), running nothing: same numbers."""
    out, models, args = tables
    logs = out / "logs"
    again = tmp_path / "again"
    cli = [
        "--table",
        "servo",
        "--from-logs",
        "--logs",
        str(logs),
        "--out",
        str(again),
        "--trials",
        "2",
        "--steps",
        "1",
        "--threshold",
        "0.08",
        "--quiet",
    ]
    _run("manipulation_tables", cli)
    timing = {"solve_ms", "scenes_per_s", "wall_s"}
    strip = lambda rows: [{k: v for k, v in r.items() if k not in timing} for r in rows]  # noqa: E731
    assert strip(_csv(again / "servo.csv")[1]) == strip(_csv(out / "servo.csv")[1])
    assert "holds 2 of the 3 trials" in _run("manipulation_tables", cli[:-5] + ["--trials", "3", "--quiet"], 1).stderr
