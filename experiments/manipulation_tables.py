"""The paper's manipulation tables: shape preserving (the bag by shape; bag, collar, hem) and shape servoing.

One command per table; each runs :func:`soijax.tasks.evaluation.evaluate` on the table's
cases (:mod:`soijax.tasks.trials`: ``PRESERVE_BAG_TABLE``, ``PRESERVE_OBJECT_TABLE``,
``SERVO_TABLE``), one resumable JSONL log per case under ``--logs``, and writes
``<out>/<table>.md`` (our table in the paper's layout, every case's numbers, then the
paper's own table), ``<out>/<table>.csv`` (one row per case and per group),
``<out>/<table>.json`` (every summary, the seed, each case's EvaluateConfig, the model
paths and sha256 from the log headers, device, jax version, date, wall time per case)
and ``<out>/<table>.png`` (for each case the median-error successful trial: start,
target and achieved loops from above and from the side).

    python experiments/manipulation_tables.py --table all                    # 60 trials a case
    python experiments/manipulation_tables.py --table servo --perception gps # perceived particles in the loop
    python experiments/manipulation_tables.py --table preserve-bag --trials 8 --model-size small

Tables
------
``preserve-bag``: the paper's "Mean hybrid distance error for SOI shape preserving by
  different dynamics modeling methods": rows are methods, columns LO, RO, SO, each
  "mean ± std (success %)".
``preserve-objects``: the paper's "SOI shape preserving on different deformable
  objects": Bag (its three preserving cases pooled, 3 × N trials), Collar, Hem, each
  mean HD error ± std and success rate, and the total success rate (all trials pooled,
  as the paper's Total is).
``servo``: the five servoing cases, then the paper's grouping (the bag's three cases
  pooled, collar, hem, total).

The error is what :func:`~soijax.tasks.evaluation.summarize` averages: over the
*successful* trials only (as the paper reports it), the final hybrid distance for
servoing and the episode-mean shape error for preserving; success is a final distance
to the target under the threshold (5 cm). Every table also gives, per case, the trial
count and the median initial and final distances and final/initial ratio over *all*
trials, which the paper does not (a mean over the successes alone hides the failures).

Methods
-------
Each row of a table is a method of :data:`METHODS` (``--method``, repeatable; ``--method
paper`` is the paper's rows of each table): ``gnn``, the learned model with the MPC; the
baselines ``msm``, ``fem`` and ``gdoom``, each a fitted model file planned by the same MPC
on the same cost (:mod:`soijax.models`); and ``vs``, model-free visual servoing. Each
method's logs go to ``<logs>/<method>/`` and its row appears in every table it is run for.

Models: ``--model OBJ=PATH`` (repeatable), else ``--models DIR`` (``DIR/<obj>.msgpack``
or ``DIR/<obj>-<size>.msgpack``), else the shipped ``soijax/assets/models/<obj>-<size>``
(``--model-size``: ``auto`` is the paper-sized model on an accelerator, the small one on
a CPU). One controller is built per (method, object) and reused across that object's
cases, so each compiles once.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import io
import json
import math
import sys
import time
from pathlib import Path
from typing import Dict, List, NamedTuple

import jax
import numpy as np

from soijax.tasks import trials as trials_lib
from soijax.tasks.evaluation import (
    EvaluateConfig,
    build_controller,
    default_model,
    evaluate,
    format_summary,
    read_log,
    summarize,
)
from soijax.tasks.experiment import (
    add_planner_args,
    base_planner,
    clean,
    device_kind,
    enable_cache,
    model_path,
    parse_models,
    planning_cost,
)

OBJECT_LABELS = {"bag": "Bag", "collar": "Collar", "hem": "Hem"}
CATEGORY_LABELS = {"LO": "Long Oval (LO)", "RO": "Round Oval (RO)", "SO": "Short Oval (SO)"}
TABLES = {
    "preserve-bag": trials_lib.PRESERVE_BAG_TABLE,
    "preserve-objects": trials_lib.PRESERVE_BAG_TABLE + trials_lib.PRESERVE_OBJECT_TABLE,
    "servo": trials_lib.SERVO_TABLE,
}
TITLES = {
    "preserve-bag": "Shape preserving on the bag rim, by shape",
    "preserve-objects": "Shape preserving on the bag rim, the T-shirt collar and the T-shirt hem",
    "servo": "Shape servoing on the bag rim, the T-shirt collar and the T-shirt hem",
}


# ----------------------------------------------------------------------------- methods


class Method(NamedTuple):
    """A row of the tables: its label, the controller (``mpc`` or ``vs``) and the MPC's model kind."""

    label: str
    controller: str = "mpc"
    model: str = "gnn"  # a kind of soijax.models.base.KINDS; ignored by vs


METHODS: Dict[str, Method] = {
    "gnn": Method("GNN (ours)"),
    "msm": Method("MSM", model="msm"),
    "fem": Method("FEM", model="fem"),
    "gdoom": Method("G-DOOM (keypoints)", model="gdoom"),
    "vs": Method("VS", controller="vs"),
}
# the paper's rows, in its order, for each table ("--method paper")
PAPER_METHODS = {
    "preserve-bag": ["msm", "fem", "gnn"],
    "preserve-objects": ["vs", "msm", "fem", "gdoom", "gnn"],
    "servo": ["vs", "msm", "fem", "gdoom", "gnn"],
}


# ----------------------------------------------------------------------------- the paper's numbers

# the paper's tables (real robot; mean HD error in cm ± std over the successful trials,
# success rate in %); tab_soi_perserve gives no success rates
PAPER = {
    "preserve-bag": {
        "caption": "the paper's Table (tab_soi_perserve): mean hybrid distance error (cm) for shape preserving "
        "on the real fabric bag, 60 trials a shape; no success rates given",
        "columns": ["LO", "RO", "SO"],
        "rows": {
            "MSM": ["2.63 ± 0.31", "2.82 ± 0.38", "2.94 ± 0.41"],
            "FEM": ["1.96 ± 0.27", "2.13 ± 0.36", "2.42 ± 0.38"],
            "Ours": ["1.69 ± 0.18", "1.84 ± 0.22", "2.08 ± 0.21"],
        },
    },
    "preserve-objects": {
        "caption": "the paper's Table (tab_soi_preserve): shape preserving on the real objects: bag opening rim "
        "(180 trials), soft T-shirt collar (60), stiff T-shirt bottom hem (60)",
        "columns": [
            "Bag HD error",
            "Bag success",
            "Collar HD error",
            "Collar success",
            "Hem HD error",
            "Hem success",
            "Total success",
        ],
        "rows": {
            "VS": ["3.20 ± 0.20", "71.11 %", "3.41 ± 0.21", "76.67 %", "3.28 ± 0.29", "68.33 %", "71.67 %"],
            "MSM": ["2.80 ± 0.37", "73.89 %", "2.48 ± 0.40", "71.67 %", "3.06 ± 0.48", "65.00 %", "71.67 %"],
            "FEM": ["2.17 ± 0.34", "83.33 %", "2.23 ± 0.33", "80.00 %", "2.64 ± 0.38", "86.67 %", "83.33 %"],
            "G-DOOM": ["3.07 ± 0.32", "79.44 %", "2.64 ± 0.34", "75.00 %", "3.31 ± 0.43", "71.67 %", "77.00 %"],
            "Ours": ["1.86 ± 0.23", "98.33 %", "1.65 ± 0.27", "95.00 %", "2.43 ± 0.26", "86.67 %", "95.33 %"],
        },
    },
    "servo": {
        "caption": "the paper's Table (tab_soi_servo): shape servoing on the real objects: bag opening rim (its "
        "three cases, 180 trials), soft T-shirt collar (60), stiff T-shirt bottom hem (60); no "
        "per-case numbers given",
        "columns": [
            "Bag HD error",
            "Bag success",
            "Collar HD error",
            "Collar success",
            "Hem HD error",
            "Hem success",
            "Total success",
        ],
        "rows": {
            "VS": ["3.76 ± 0.21", "68.89 %", "3.75 ± 0.19", "71.67 %", "3.84 ± 0.27", "70.00 %", "69.67 %"],
            "MSM": ["3.29 ± 0.45", "70.00 %", "2.94 ± 0.42", "66.67 %", "3.57 ± 0.47", "63.33 %", "68.00 %"],
            "FEM": ["2.70 ± 0.35", "78.89 %", "2.62 ± 0.37", "76.67 %", "2.88 ± 0.39", "80.00 %", "78.67 %"],
            "G-DOOM": ["3.48 ± 0.33", "75.56 %", "3.11 ± 0.37", "68.33 %", "3.87 ± 0.41", "66.67 %", "72.33 %"],
            "Ours": ["2.27 ± 0.24", "96.67 %", "1.87 ± 0.26", "91.67 %", "2.68 ± 0.29", "90.00 %", "94.33 %"],
        },
    },
}


# ----------------------------------------------------------------------------- running the cases


def case_name(obj: str, task: str) -> str:
    return f"{obj} {task}"


def log_path(logs: Path, method: str, obj: str, task: str, perception: str) -> Path:
    tail = "" if perception == "none" else f"_{perception}"
    return logs / method / f"{obj}_{task.replace(':', '_')}{tail}.jsonl"


def _calls_path(log: Path) -> Path:
    return log.with_suffix(".calls.json")


def _read_calls(log: Path) -> List[dict]:
    p = _calls_path(log)
    return json.loads(p.read_text()) if p.exists() else []


class Runner:
    """Runs the cases of the tables, one controller per (method, object), each case once a process."""

    def __init__(self, args):
        self.args = args
        self.explicit = parse_models(args.model)
        self.controllers: Dict[tuple, object] = {}
        self.done: Dict[Path, dict] = {}

    def case(self, method: str, obj: str, task: str) -> dict:
        from soijax.models.base import load_model

        a = self.args
        log = log_path(Path(a.logs), method, obj, task, a.perception)
        if log in self.done:
            return self.done[log]
        if a.from_logs:
            return self._from_log(method, obj, task, log)
        m = METHODS[method]
        if m.controller == "vs":
            path, cost = "", planning_cost(a, None)
        else:
            path = (
                model_path(obj, self.explicit, a.models, a.model_size)
                if m.model == "gnn"
                else default_model(obj, kind=m.model)
            )
            cost = planning_cost(a, load_model(path))
        planner = base_planner(a)
        cfg = EvaluateConfig(
            task=task,
            object=obj,
            trials=a.trials,
            steps=a.steps,
            threshold=a.threshold,
            seed=a.seed,
            model=str(path),
            out=str(log),
            batch=a.batch,
            backend=a.backend,
            solver=a.solver,
            perception=a.perception,
            planner=planner,
            cost=cost,
            controller=m.controller,
        )
        key = (method, obj, str(path), planner, cost)
        if key not in self.controllers:
            self.controllers[key] = build_controller(cfg)[0]
        if a.fresh and _calls_path(log).exists():
            _calls_path(log).unlink()
        t0 = time.time()
        res = evaluate(cfg, progress=not a.quiet, fresh=a.fresh, echo=print, controller=self.controllers[key])
        wall = time.time() - t0
        full = read_log(log)
        header = full["header"]
        # the wall time of every call that ran trials into this log (a log made anew drops the old ones)
        calls = [c for c in _read_calls(log) if c.get("log_created") == header["created"]]
        if res.ran:
            calls.append(
                {
                    "wall_s": round(wall, 2),
                    "ran": res.ran,
                    "device": device_kind(),
                    "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                    "log_created": header["created"],
                }
            )
            _calls_path(log).write_text(json.dumps(calls, indent=1))
        print(f"[{METHODS[method].label}] {format_summary(res.summary)}")
        out = {
            "method": method,
            "object": obj,
            "task": task,
            "log": str(log),
            "records": res.records,
            "summary": res.summary,
            "config": dataclasses.asdict(cfg),
            "run_config": header["config"],
            "model": {
                "path": header["model"]["path"],
                "sha256": header["model"]["sha256"],
                "config": header["model"]["config"],
            },
            "log_runs": full["runs"],
            "calls": calls,
            "wall_s": round(sum(c["wall_s"] for c in calls), 2),
            "ran_this_call": res.ran,
            "wall_s_this_call": round(wall, 2),
            "device": full["runs"][-1]["device"] if full["runs"] else device_kind(),
        }
        self.done[log] = out
        return out

    def _from_log(self, method: str, obj: str, task: str, log: Path) -> dict:
        """A case read from its log alone (``--from-logs``): e.g. a GPU host's logs tabled here."""
        full = read_log(log)
        header = full["header"]
        if header is None:
            raise SystemExit(f"--from-logs: {log} is missing or has no header")
        records = [full["trials"][i] for i in sorted(full["trials"]) if i < self.args.trials]
        if len(records) < self.args.trials:
            raise SystemExit(
                f"--from-logs: {log} holds {len(records)} of the {self.args.trials} trials; "
                f"run the table without --from-logs (where the log was made) to finish it"
            )
        calls = [c for c in _read_calls(log) if c.get("log_created") == header["created"]]
        out = {
            "method": method,
            "object": obj,
            "task": task,
            "log": str(log),
            "records": records,
            "summary": summarize(records),
            "config": header["config"],
            "run_config": header["config"],
            "model": {
                "path": header["model"]["path"],
                "sha256": header["model"]["sha256"],
                "config": header["model"]["config"],
            },
            "log_runs": full["runs"],
            "calls": calls,
            "wall_s": round(sum(c["wall_s"] for c in calls), 2),
            "ran_this_call": 0,
            "wall_s_this_call": 0.0,
            "device": full["runs"][-1]["device"] if full["runs"] else "?",
        }
        self.done[log] = out
        return out


# ----------------------------------------------------------------------------- numbers and tables


def pooled(cases: List[dict], task: str, obj: str) -> dict:
    """:func:`summarize` of the trials of ``cases`` together (the paper's 180-trial bag column)."""
    recs = [r for c in cases for r in c["records"]]
    s = summarize(recs)
    if recs:
        s["task"], s["object"] = task, obj
    return s


def fmt_err(s: dict) -> str:
    if not s.get("trials") or not s.get("successes"):
        return "—"
    return f"{s['mean_cm']:.2f} ± {s['std_cm']:.2f}"


def fmt_rate(s: dict) -> str:
    return f"{s['success_rate']:.2f} %" if s.get("trials") else "—"


def md_table(header: List[str], rows: List[List[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


DETAIL_HEADER = [
    "Method",
    "Case",
    "Trials",
    "Success",
    "Mean HD error (successful), cm",
    "Median initial, cm",
    "Median final, cm",
    "Median final/initial",
    "Median shape error, cm",
    "Solve a step, ms (trials)",
]


def detail_row(label: str, name: str, s: dict) -> List[str]:
    if not s.get("trials"):
        return [label, name, "0"] + ["—"] * (len(DETAIL_HEADER) - 3)
    shape = f"{s['median_shape_error_cm']:.2f}" if "median_shape_error_cm" in s else "—"
    return [
        label,
        name,
        str(s["trials"]),
        f"{s['successes']}/{s['trials']} ({s['success_rate']:.1f} %)",
        fmt_err(s),
        f"{s['median_initial_cm']:.2f}",
        f"{s['median_final_cm']:.2f}",
        f"{s['median_ratio']:.3f}",
        shape,
        f"{s['solve_ms']:.0f} ({s['batch']})",
    ]


CSV_COLUMNS = [
    "table",
    "method",
    "row",
    "kind",
    "object",
    "task",
    "perception",
    "trials",
    "successes",
    "success_rate",
    "mean_cm",
    "std_cm",
    "median_initial_cm",
    "min_initial_cm",
    "median_final_cm",
    "median_ratio",
    "median_shape_error_cm",
    "solve_ms",
    "batch",
    "scenes_per_s",
]


def csv_row(table: str, method: str, row: str, kind: str, obj: str, task: str, perception: str, s: dict) -> dict:
    out = {
        "table": table,
        "method": method,
        "row": row,
        "kind": kind,
        "object": obj,
        "task": task,
        "perception": perception,
    }
    for k in CSV_COLUMNS[7:]:
        v = s.get(k, "")
        out[k] = "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v
    return out


def groups_of(table: str, cases: List[dict]) -> List[tuple]:
    """``(name, object label, [cases])`` of the paper's columns for a table (bag pooled, collar, hem)."""
    if table == "preserve-bag":
        return []
    out = []
    for obj in ("bag", "collar", "hem"):
        mine = [c for c in cases if c["object"] == obj]
        if mine:
            out.append((OBJECT_LABELS[obj], obj, mine))
    return out


def build_tables(table: str, results: Dict[str, List[dict]], perception: str):
    """(markdown body, csv rows, groups json) of a table from each method's case results."""
    md, rows, groups_json = [], [], {}
    methods = list(results)
    if table == "preserve-bag":
        header = ["Method"] + [CATEGORY_LABELS[trials_lib.parse(t)[1]] for _, t in TABLES[table]]
        body = []
        for m in methods:
            cells = []
            for c in results[m]:
                s = c["summary"]
                cells.append(f"{fmt_err(s)} ({s['success_rate']:.1f} %)" if s.get("trials") else "—")
            body.append([METHODS[m].label] + cells)
        md.append(
            "Mean HD error (the episode-mean shape error over the successful trials, cm) ± std "
            "(success rate):\n\n" + md_table(header, body)
        )
    else:
        for m in methods:
            groups = groups_of(table, results[m])
            allc = [c for _, _, cs in groups for c in cs]
            groups_json[m] = {}
            for name, obj, cs in groups:
                s = pooled(cs, "+".join(c["task"] for c in cs), obj)
                groups_json[m][name] = s
                rows.append(csv_row(table, m, name, "group", obj, s.get("task", ""), perception, s))
            tot = pooled(allc, "all", "all")
            groups_json[m]["Total"] = tot
            rows.append(csv_row(table, m, "Total", "group", "all", "all", perception, tot))
        header = ["Method"]
        first = groups_of(table, results[methods[0]])
        for name, obj, cs in first:
            n = sum(c["summary"].get("trials", 0) for c in cs)
            header += [f"{name} ({n} trials): mean HD error", f"{name}: success rate"]
        header += ["Total success rate"]
        body = []
        for m in methods:
            g = groups_json[m]
            row = [METHODS[m].label]
            for name, _, _ in first:
                row += [fmt_err(g[name]), fmt_rate(g[name])]
            body.append(row + [fmt_rate(g["Total"])])
        what = "final hybrid distance to the target" if table == "servo" else "episode-mean shape error"
        md.append(
            f"The paper's layout: mean HD error (the {what} over the successful trials, cm) ± std, and "
            f"success rate (final distance under the threshold); the bag's cases pooled, Total over all "
            f"trials:\n\n" + md_table(header, body)
        )
    detail = []
    for m in methods:
        for c in results[m]:
            detail.append(detail_row(METHODS[m].label, case_name(c["object"], c["task"]), c["summary"]))
            rows.append(
                csv_row(
                    table,
                    m,
                    case_name(c["object"], c["task"]),
                    "case",
                    c["object"],
                    c["task"],
                    perception,
                    c["summary"],
                )
            )
    md.append(
        "Every case (medians over all trials; the error over the successful ones):\n\n"
        + md_table(DETAIL_HEADER, detail)
    )
    paper = PAPER[table]
    md.append(
        f"For comparison, {paper['caption']} (not comparable trial for trial: a real robot, real "
        f"perception and the paper's own trial draws):\n\n"
        + md_table(["Method (paper)"] + paper["columns"], [[k] + v for k, v in paper["rows"].items()])
    )
    # cases first, then groups, in the CSV
    rows.sort(key=lambda r: r["kind"] != "case")
    return "\n".join(md), rows, groups_json


def representative(records: List[dict]) -> tuple:
    """(record, why): the median-error successful trial, else the median-final-distance trial."""
    ok = sorted((r for r in records if r["success"]), key=lambda r: (r["error_cm"], r["index"]))
    if ok:
        return ok[(len(ok) - 1) // 2], "median-error successful trial"
    every = sorted(records, key=lambda r: (r["final_cm"], r["index"]))
    return every[(len(every) - 1) // 2], "no success: median final distance"


def figure(path: Path, cases: List[dict], title: str) -> List[dict]:
    """Start, target and achieved loops (top and side views) of each case's representative trial."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = [c for c in cases if c["records"]]
    chosen = []
    ncol = max(1, len(cases))
    fig, axes = plt.subplots(2, ncol, figsize=(3.3 * ncol, 6.6), squeeze=False)
    styles = [
        ("start", "start_grippers", "o", "tab:gray"),
        ("target", "target_grippers", "s", "tab:green"),
        ("final", "final_grippers", "^", "tab:red"),
    ]
    for k, c in enumerate(cases):
        rec, why = representative(c["records"])
        chosen.append(
            {
                "object": c["object"],
                "task": c["task"],
                "index": rec["index"],
                "why": why,
                "initial_cm": rec["initial_cm"],
                "final_cm": rec["final_cm"],
                "error_cm": rec["error_cm"],
            }
        )
        for row, (i, j), view in ((0, (0, 1), "top"), (1, (0, 2), "side")):
            ax = axes[row, k]
            for name, gname, marker, color in styles:
                p, g = np.asarray(rec[name]), np.asarray(rec[gname])
                label = {"final": "achieved"}.get(name, name)
                ax.plot(np.append(p[:, i], p[0, i]), np.append(p[:, j], p[0, j]), "-", lw=0.8, color=color, alpha=0.6)
                ax.plot(p[:, i], p[:, j], marker, ms=3, color=color, label=label, alpha=0.85)
                ax.plot(g[:, i], g[:, j], "x", ms=8, mew=2, color=color)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]" if view == "top" else "z [m]")
            ax.tick_params(labelsize=7)
            ax.xaxis.set_major_locator(plt.MaxNLocator(5))
            if row == 0:
                err = "" if c["task"].startswith("servo") else f", shape error {rec['error_cm']:.2f} cm"
                ax.set_title(
                    f"{c['object']} {c['task']}\ntrial {rec['index']} ({why})\n"
                    f"{rec['initial_cm']:.2f} → {rec['final_cm']:.2f} cm{err}",
                    fontsize=8,
                )
            else:
                ax.set_title("side view", fontsize=8)
    axes[0, 0].legend(loc="upper left", fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.7 / (3.3 * ncol), right=0.99, top=0.84, bottom=0.07, wspace=0.35, hspace=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return chosen


def describe_planner(p: dict) -> str:
    return (
        f"horizon {p['horizon']}, {p['samples']} samples, {p['refine']} refined by {p['lbfgs_steps']} "
        f"L-BFGS steps ({p['linesearch']} line search)"
    )


def _shown(path: str) -> str:
    """A path as the tables print it: relative to the working directory when inside it."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def write_table(table: str, runner: Runner, methods: List[str]) -> dict:
    a = runner.args
    t0 = time.time()
    results = {m: [runner.case(m, obj, task) for obj, task in TABLES[table]] for m in methods}
    suffix = "" if a.perception == "none" else f"_{a.perception}"
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    body, rows, groups = build_tables(table, results, a.perception)
    first = results[methods[0]]
    models = {}
    for m in methods:
        for c in results[m]:
            models.setdefault(f"{m}/{c['object']}", c["model"])
    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    cfg0 = first[0]["run_config"]  # as the log's header resolved it (backend, solver, batch)
    model_line = "; ".join(
        f"{k}: `{_shown(v['path'])}` (sha256 {v['sha256'][:12]}…)" if v.get("path") else f"{k}: none (model-free)"
        for k, v in models.items()
    )
    png = out / f"{table}{suffix}.png"
    device = first[0]["device"]  # where the trials ran (the log's), not where the table is written
    title = (
        f"{TITLES[table]} ({METHODS[methods[0]].label}, perception {a.perception}, {a.trials} trials a case, {device})"
    )
    chosen = figure(png, first, title)
    md = (
        f"# {TITLES[table]}{'' if a.perception == 'none' else f' (perception: {a.perception})'}\n\n"
        f"Simulation: {a.trials} trials a case, {a.steps} control step{'' if a.steps == 1 else 's'}, "
        f"success threshold {100 * a.threshold:.1f} cm, seed {a.seed}, perception {a.perception}, simulator "
        f"{cfg0['backend']}, {cfg0['batch']} trials at once, solver {cfg0.get('solver', 'batch')}; planner "
        f"{describe_planner(cfg0['planner'])}, Sinkhorn iterations {cfg0['cost']['sinkhorn_iterations']}; "
        f"models {model_line}; device {device}, jax "
        f"{first[0]['log_runs'][-1]['jax'] if first[0]['log_runs'] else jax.__version__}, {date}. "
        f"Made by `python experiments/manipulation_tables.py "
        f"{' '.join(a.argv)}`; the per-case logs are in `{a.logs}`.\n\n"
        + body
        + f"\nThe figure `{png.name}`: for each case, the "
        + "median-error successful trial (else the "
        "median-final-distance one): start (grey), target (green) and achieved (red) loops, grippers as "
        "crosses, from above and from the side.\n"
    )
    (out / f"{table}{suffix}.md").write_text(md)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    (out / f"{table}{suffix}.csv").write_text(buf.getvalue())
    info = {
        "table": table,
        "argv": a.argv,
        "args": {k: v for k, v in vars(a).items() if k != "argv"},
        "seed": a.seed,
        "perception": a.perception,
        "device": device,
        "written_on": device_kind(),
        "jax": jax.__version__,
        "date": date,
        "wall_s": round(time.time() - t0, 2),
        "models": models,
        "methods": {
            m: {
                "label": METHODS[m].label,
                "cases": [{k: v for k, v in c.items() if k != "records"} for c in results[m]],
                "groups": groups.get(m, {}),
            }
            for m in methods
        },
        "figure": {"path": png.name, "method": methods[0], "trials": chosen},
        "paper": PAPER[table],
    }
    (out / f"{table}{suffix}.json").write_text(json.dumps(clean(info), indent=1))
    print(md)
    return info


def table_methods(table: str, asked) -> List[str]:
    """The rows of ``table``: ``--method`` in the order given, ``paper`` expanded to the paper's rows."""
    out = []
    for m in asked or ["gnn"]:
        for k in PAPER_METHODS[table] if m == "paper" else [m]:
            if k not in out:
                out.append(k)
    return out


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--table", choices=sorted(TABLES) + ["all"], required=True)
    ap.add_argument(
        "--method",
        action="append",
        choices=sorted(METHODS) + ["paper"],
        default=None,
        help="a row of the tables (repeatable); paper: each table's rows in the paper (MSM, FEM and "
        "GNN; VS, MSM, FEM, G-DOOM and GNN); default: gnn",
    )
    ap.add_argument("--trials", type=int, default=60, help="trials a case (the paper: 60)")
    ap.add_argument("--steps", type=int, default=20, help="control steps a trial")
    ap.add_argument("--threshold", type=float, default=0.05, help="success threshold, m")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--perception", choices=("none", "gps", "lps"), default="none")
    ap.add_argument("--model-size", choices=("paper", "small", "auto"), default="auto")
    ap.add_argument("--model", action="append", default=[], metavar="OBJ=PATH", help="a checkpoint for an object")
    ap.add_argument("--models", default=None, metavar="DIR", help="DIR/<obj>.msgpack or DIR/<obj>-<size>.msgpack")
    ap.add_argument("--out", default="experiments/results/manipulation")
    ap.add_argument("--logs", default=None, help="the per-case JSONL logs (default OUT/logs)")
    ap.add_argument("--batch", type=int, default=0, help="trials at once (0: all on an accelerator, 4 on a CPU)")
    ap.add_argument("--backend", choices=("auto", "mujoco", "mjx"), default="auto")
    ap.add_argument(
        "--solver",
        choices=("auto", "batch", "each"),
        default="auto",
        help="one batched solve a step, or a solve per trial (auto: batch on an accelerator)",
    )
    ap.add_argument("--fresh", action="store_true", help="start the cases' logs over")
    ap.add_argument(
        "--from-logs",
        action="store_true",
        help="run nothing: table the complete logs already in --logs (e.g. made on a GPU host)",
    )
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    add_planner_args(ap)
    args = ap.parse_args(argv)
    args.argv = argv
    args.logs = args.logs or str(Path(args.out) / "logs")
    enable_cache()
    runner = Runner(args)
    for table in sorted(TABLES, key=list(TABLES).index) if args.table == "all" else [args.table]:
        write_table(table, runner, table_methods(table, args.method))
    return 0


if __name__ == "__main__":
    sys.exit(main())
