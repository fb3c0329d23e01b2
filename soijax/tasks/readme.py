"""The README's results tables, rebuilt from the committed results so that none goes stale.

Two parts of the README are made here and nowhere else (``python scripts/readme_tables.py``
writes them, ``--check`` names each that differs):

- the table of ``## Manipulation results`` (between its ``<!-- manipulation table -->``
  markers), from the tables' JSON files in ``experiments/results/manipulation/cpu_trials4/``
  (``preserve-bag.json``, ``preserve-objects.json``, ``servo.json``, as
  ``experiments/manipulation_tables.py`` writes them from the trial logs);
- the ``## Benchmarks`` section (the README's last), an introduction and the first table of
  each section of ``benchmarks/RESULTS.md`` named in ``SECTIONS``.

``tests/test_readme.py`` checks that ``render(README) == README``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the repository
MANIPULATION = ROOT / "experiments" / "results" / "manipulation" / "cpu_trials4"
SECTIONS = (
    "MPC solve",
    "Soak",
    "Solve latency",
    "Training at the paper's scale",
    "GNN inference",
    "Data generation",
    "Perception",
)
INTRO = """## Benchmarks

The latest numbers, copied from `benchmarks/RESULTS.md` by `python scripts/readme_tables.py`
(device, versions and date with every row; compile time apart). RESULTS.md also holds the
note on what bounds the MPC solve on a GPU, the scaling over devices and how each number was
made. A compile time marked * was measured while other programs compiled beside it (an
upper bound; RESULTS.md says how). GPU machines were scarce on 2026-12-13; parts 2, 3 and 4
are not run yet (`bash benchmarks/gpu_suite.sh RESULTS_DIR 2`, then `3`, `4`, on a GPU host).
The solve's levers of 2026-12-16 (Sinkhorn as matrix scalings, a line search with one backward
pass a step, one-hot gathers) have CPU ratios only, in RESULTS.md's "Levers on the solve"; no
GPU host could be started that day, and `bash benchmarks/gpu_speed.sh RESULTS_DIR` times them
before and after on one. The 20 ms budget is still missed on a GPU (74.1 ms, H100).

![MPC solve time against samples, particles, horizon and L-BFGS steps, one H100](benchmarks/planner_scaling.png)
"""
BEGIN, END = "<!-- manipulation table: made by scripts/readme_tables.py -->", "<!-- end of manipulation table -->"
# the README's columns, in order; a method without results in a table file reads "not run"
COLUMNS = (("vs", "VS"), ("msm", "MSM"), ("fem", "FEM"), ("gdoom", "G-DOOM"), ("gnn", "GNN (ours)"))
CASE = {
    "preserve:LO": "bag LO",
    "preserve:RO": "bag RO",
    "preserve:SO": "bag SO",
    "servo:LO-SO": "bag LO→SO",
    "servo:SO-RO": "bag SO→RO",
    "servo:LO-RO": "bag LO→RO",
}
PAPER_NAMES = {"Ours": "ours"}


def tables(results: str) -> list[tuple[str, str]]:
    """``(heading, first table)`` for every ``## `` section of RESULTS.md with a table."""
    out = []
    for block in re.split(r"\n(?=## )", results):
        if not block.startswith("## "):
            continue
        heading = block.splitlines()[0][3:]
        table = re.search(r"(?m)(^\|.*\n?)+", block)  # the first run of table lines, not a later note's table
        if table:
            out.append((heading, table.group(0).rstrip("\n")))
    return out


def benchmarks_section(results: str) -> str:
    found = dict(tables(results))
    parts = [INTRO]
    for name in SECTIONS:
        for heading, table in found.items():
            if heading.startswith(name):
                parts.append(f"### {heading}\n\n{table}\n")
    return "\n".join(parts)


def _cell(summary: dict | None) -> str:
    """``mean ± std (success %)`` over the successful trials, as the paper writes its tables."""
    if not summary or not summary.get("trials"):
        return "not run"
    rate = f"{summary['success_rate']:.0f} %"
    if not summary.get("successes"):
        return f"— ({rate})"
    return f"{summary['mean_cm']:.2f} ± {summary['std_cm']:.2f} ({rate})"


def _paper(rows: dict, column: int) -> str:
    """The paper's means of one column: ``MSM 2.63, FEM 1.96, ours 1.69``."""
    return ", ".join(f"{PAPER_NAMES.get(k, k)} {v[column].split(' ±')[0]}" for k, v in rows.items())


def manipulation_table(directory: Path = MANIPULATION) -> str:
    """The README's one table of the three manipulation tables, from their JSON files."""
    load = lambda name: json.loads((directory / f"{name}.json").read_text())  # noqa: E731
    bag, objects, servo = load("preserve-bag"), load("preserve-objects"), load("servo")

    def case(table: dict, method: str, obj: str, task: str):
        for c in table["methods"].get(method, {}).get("cases", []):
            if c["object"] == obj and c["task"] == task:
                return c["summary"]
        return None

    def group(table: dict, method: str, name: str):
        return table["methods"].get(method, {}).get("groups", {}).get(name)

    rows = []
    for k, task in enumerate(("preserve:LO", "preserve:RO", "preserve:SO")):
        rows.append(
            ("preserving", CASE[task], [case(bag, m, "bag", task) for m, _ in COLUMNS], _paper(bag["paper"]["rows"], k))
        )
    paper = objects["paper"]["rows"]
    rows.append(("preserving", "bag (LO, RO, SO)", [group(objects, m, "Bag") for m, _ in COLUMNS], _paper(paper, 0)))
    rows.append(("preserving", "collar", [group(objects, m, "Collar") for m, _ in COLUMNS], _paper(paper, 2)))
    rows.append(("preserving", "hem", [group(objects, m, "Hem") for m, _ in COLUMNS], _paper(paper, 4)))
    for task in ("servo:LO-SO", "servo:SO-RO", "servo:LO-RO"):
        rows.append(("servoing", CASE[task], [case(servo, m, "bag", task) for m, _ in COLUMNS], "—"))
    paper = servo["paper"]["rows"]
    rows.append(("servoing", "bag (three cases)", [group(servo, m, "Bag") for m, _ in COLUMNS], _paper(paper, 0)))
    rows.append(("servoing", "hem LO→RO", [case(servo, m, "hem", "servo:LO-RO") for m, _ in COLUMNS], _paper(paper, 4)))
    rows.append(
        ("servoing", "collar SO→RO", [case(servo, m, "collar", "servo:SO-RO") for m, _ in COLUMNS], _paper(paper, 2))
    )
    header = ["table", "case"] + [label for _, label in COLUMNS] + ["the paper (real robot, mean cm)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join([t, c] + [_cell(s) for s in cells] + [p]) + " |" for t, c, cells, p in rows]
    return "\n".join(lines)


def render(readme: str, root: Path = ROOT) -> str:
    """``readme`` with its results tables rebuilt from the committed results."""
    i, j = readme.index(BEGIN) + len(BEGIN), readme.index(END)
    readme = readme[:i] + "\n" + manipulation_table(root / MANIPULATION.relative_to(ROOT)) + "\n" + readme[j:]
    k = readme.index("\n## Benchmarks\n")
    return readme[: k + 1] + benchmarks_section((root / "benchmarks" / "RESULTS.md").read_text())


def differences(old: str, new: str) -> list[str]:
    """The README's ``###``/``##`` headings under which ``old`` and ``new`` differ."""
    split = lambda text: dict(re.findall(r"(?ms)^(#{2,3} [^\n]*)\n(.*?)(?=^#{2,3} |\Z)", text))  # noqa: E731
    a, b = split(old), split(new)
    return [h for h in dict.fromkeys([*a, *b]) if a.get(h) != b.get(h)]


__all__ = [
    "MANIPULATION",
    "ROOT",
    "SECTIONS",
    "benchmarks_section",
    "differences",
    "manipulation_table",
    "render",
    "tables",
]
