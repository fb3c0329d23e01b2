"""One table and one horizon figure from several ``evaluate_checkpoint.py`` results.

Each JSON holds a model's metrics and its dataset's no-motion reference; the table keeps every
model's row and each dataset's reference (renamed by the dataset), the figure their curves:

    python experiments/horizon_summary.py experiments/results/dynamics/table/small_bag.json \\
        experiments/results/dynamics/table/small_bag-table.json --out experiments/results/dynamics/table/horizon
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from soijax.models import evaluation as ev

REFERENCE = "no motion (reference)"


def merge(paths) -> tuple[dict, int]:
    """``({label: result}, windows)``: every model's result and, after it, the no-motion reference
    on its dataset's test windows (named after the model)."""
    results, windows = {}, 0
    for p in paths:
        d = json.loads(Path(p).read_text())
        windows = max(windows, len(d["windows"]))
        models = [label for label in d["results"] if label != REFERENCE]
        for label in models:
            results[label] = d["results"][label]
        results[f"no motion, the test windows of {models[0]}"] = d["results"][REFERENCE]
    return results, windows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="+", help="JSON files written by experiments/evaluate_checkpoint.py")
    ap.add_argument("--out", required=True, help="path prefix of the .md and _horizon.png written")
    args = ap.parse_args(argv)
    results, windows = merge(args.results)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    sources = ", ".join(f"`{p}`" for p in args.results)
    md = f"# One step and ten steps ahead\n\nFrom {sources}.\n\n" + ev.metrics_table("model", results, windows)
    out.with_suffix(".md").write_text(md)
    ev.horizon_png(results, out.with_name(out.name + "_horizon.png"))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
