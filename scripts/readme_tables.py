"""Copy the latest benchmark tables from benchmarks/RESULTS.md into the README's last section.

    python scripts/readme_benchmarks.py

The README's ``## Benchmarks`` section (its last) is rebuilt from an introduction and the
tables of the RESULTS.md sections named in ``SECTIONS``, so the two never disagree.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SECTIONS = ("MPC solve", "Soak", "Solve latency", "Training at the paper's scale", "GNN inference", "Data generation", "Perception")
INTRO = """## Benchmarks

The latest numbers, copied from `benchmarks/RESULTS.md` by `python scripts/readme_benchmarks.py`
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


def main() -> None:
    results = (ROOT / "benchmarks" / "RESULTS.md").read_text()
    found = dict(tables(results))
    parts = [INTRO]
    for name in SECTIONS:
        for heading, table in found.items():
            if heading.startswith(name):
                parts.append(f"### {heading}\n\n{table}\n")
    readme = (ROOT / "README.md").read_text()
    i = readme.index("\n## Benchmarks\n")
    (ROOT / "README.md").write_text(readme[: i + 1] + "\n".join(parts))
    print(f"README.md: {len(parts) - 1} tables")


if __name__ == "__main__":
    main()
