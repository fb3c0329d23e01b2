"""experiments/manipulation_tables.py and mpc_heatmap.py end to end on a CPU: tiny random models of
the bag, collar and hem, 2 trials of 1 step a case, a tiny planner; the files, the tables against
the JSONL logs, the figures, resuming."""

import csv
import importlib.util
import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from soijax.costs import CostConfig
from soijax.models import ModelConfig
from soijax.models.checkpoint import save_checkpoint
from soijax.models.gnn import init_params
from soijax.scene import SceneSpec
from soijax.sim.objects import preset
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
    "--samples",
    "4",
    "--refine",
    "1",
    "--linesearch",
    "none",
    "--threshold",
    "0.08",
    "--quiet",
]


def _script(name: str):
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _models(d: Path) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    mcfg = ModelConfig(hidden=16, propagation_steps=1)
    params = init_params(mcfg, jax.random.PRNGKey(0), N)
    for obj in ("bag", "collar", "hem"):
        p = preset(obj)
        scene = SceneSpec(loop=p.loop, sim=p.sim, bounds=p.bounds, n_particles=N, object=obj)
        save_checkpoint(d / f"{obj}.msgpack", params, mcfg, scene=scene, cost=CostConfig(sinkhorn_iterations=5))
    return d


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    d = tmp_path_factory.mktemp("tables")
    models = _models(d / "models")
    mt = _script("manipulation_tables")
    args = [
        "--table",
        "all",
        "--models",
        str(models),
        "--out",
        str(d / "out"),
        "--horizon",
        "1",
        "--lbfgs-steps",
        "1",
    ] + TINY
    assert mt.main(args) == 0
    return mt, d / "out", models, args


@pytest.fixture(scope="module")
def heatmap(tmp_path_factory):
    d = tmp_path_factory.mktemp("heatmap")
    models = _models(d / "models")
    hm = _script("mpc_heatmap")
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
    assert hm.main(args) == 0
    return hm, d / "out", models, args


def _csv(path: Path):
    with open(path) as f:
        reader = csv.DictReader(f)
        return reader.fieldnames, list(reader)


def _records(log) -> list:
    return [r for _, r in sorted(read_log(log)["trials"].items())]


def test_tables_files_and_csv_match_the_logs(tables):
    mt, out, models, _ = tables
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
    mt, out, models, _ = tables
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
    mt, out, models, args = tables
    before = (out / "logs" / "gnn" / "bag_preserve_LO.jsonl").read_bytes()
    assert mt.main(["--table", "preserve-bag"] + args[2:]) == 0
    assert (out / "logs" / "gnn" / "bag_preserve_LO.jsonl").read_bytes() == before
    info = json.loads((out / "preserve-bag.json").read_text())
    assert [c["ran_this_call"] for c in info["methods"]["gnn"]["cases"]] == [0, 0, 0]


def test_heatmap(heatmap):
    hm, out, models, args = heatmap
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
    hm, out, models, args = heatmap
    before = json.loads((out / "mpc_heatmap.json").read_text())
    assert hm.main(args + ["--time-only"]) == 0  # every cell timed already: nothing runs
    after = json.loads((out / "mpc_heatmap.json").read_text())
    assert after["cells"] == before["cells"] and len(after["calls"]) == len(before["calls"]) + 1
    with pytest.raises(SystemExit, match="other settings"):
        hm.main(args + ["--seed", "1"])


def test_tables_from_logs_alone(tables, tmp_path):
    """--from-logs tables the logs as they are (e.g. a GPU host's), running nothing: same numbers."""
    mt, out, models, args = tables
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
    assert mt.main(cli) == 0
    timing = {"solve_ms", "scenes_per_s", "wall_s"}
    strip = lambda rows: [{k: v for k, v in r.items() if k not in timing} for r in rows]  # noqa: E731
    assert strip(_csv(again / "servo.csv")[1]) == strip(_csv(out / "servo.csv")[1])
    with pytest.raises(SystemExit, match="holds 2 of the 3 trials"):
        mt.main(cli[:-5] + ["--trials", "3", "--quiet"])
