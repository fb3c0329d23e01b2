"""The paper's manipulation tables as data: their cases, methods and published numbers, the
statistics pooled over cases, and the markdown and CSV they are written as.

Pure functions of case results (``{"object", "task", "summary", "records", ...}``, as
:mod:`soijax.tasks.table_runs` makes them from the trial logs), so a table rebuilt from the
logs alone is the same table. The error is what :func:`~soijax.tasks.evaluation.summarize`
averages over the *successful* trials (as the paper reports it); every table also gives the
medians over *all* trials, which a mean over the successes alone would hide.
"""

from __future__ import annotations

import math
from typing import Dict, List, NamedTuple

from soijax.tasks import trials as trials_lib
from soijax.tasks.evaluation import summarize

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


def case_name(obj: str, task: str) -> str:
    return f"{obj} {task}"


def table_methods(table: str, asked) -> List[str]:
    """The rows of ``table``: ``asked`` in the order given, ``paper`` expanded to the paper's rows."""
    out = []
    for m in asked or ["gnn"]:
        for k in PAPER_METHODS[table] if m == "paper" else [m]:
            if k not in out:
                out.append(k)
    return out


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


def upsert_row(text: str, section: str, header: str, key: str, cells: str) -> str:
    """``text`` with the table row ``key + cells`` under ``section``'s ``header`` (both added when
    missing), replacing any row that starts with ``key``: a rerun replaces its row."""
    if section not in text:
        text = text.rstrip("\n") + "\n\n" + section + header
    text = "".join(ln for ln in text.splitlines(keepends=True) if not ln.startswith(key))
    i = text.index(header, text.index(section)) + len(header)
    return text[:i] + key + cells + text[i:]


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


def describe_planner(p: dict) -> str:
    return (
        f"horizon {p['horizon']}, {p['samples']} samples, {p['refine']} refined by {p['lbfgs_steps']} "
        f"L-BFGS steps ({p['linesearch']} line search)"
    )
