"""Solve time against samples, particles, horizon and L-BFGS steps, from bench_planner JSONs.

python benchmarks/plot_scaling.py results/*.json [--out benchmarks/planner_scaling.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from _common import PRESETS, VARIANTS  # noqa: E402

KEYS = ("samples", "particles", "horizon", "lbfgs_steps")


def sweep(runs: list, key: str, base: dict) -> list:
    """``(value of key, median, p90)`` of the runs whose configuration is ``base`` but for ``key``, sorted."""
    return sorted(
        (r["config"][key], r["median_ms"], r["p90_ms"])
        for r in runs
        if all(r["config"][k] == v for k, v in base.items() if k != key)
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("files", nargs="+")
    ap.add_argument("--out", default=str(Path(__file__).with_name("planner_scaling.png")))
    ap.add_argument("--planner.linesearch", dest="linesearch", default="none", help="the runs' line search")
    ap.add_argument("--preset", choices=sorted(PRESETS), default="paper", help="the configuration the sweeps vary")
    args = ap.parse_args(argv)
    BASE = {k: PRESETS[args.preset][k] for k in KEYS}
    fixed = {k: v for k, v in PRESETS[args.preset].items() if k not in KEYS}
    runs = [json.loads(Path(f).read_text()) for f in args.files]
    runs = [r for r in runs if isinstance(r, dict) and "median_ms" in r and "linesearch" in r]  # planner timings only
    chunking = ("shooting_batch", "scene_batch")  # memory chunks: the same computation
    default = {k: v for k, v in VARIANTS.items() if k not in chunking}
    runs = [
        r
        for r in runs
        if not r.get("batch")
        and r["linesearch"] == args.linesearch
        and r.get("optimizer", "optax") == "optax"
        and {k: v for k, v in {**VARIANTS, **r.get("variant", {})}.items() if k not in chunking} == default
        and all(r["config"][k] == v for k, v in fixed.items())
    ]
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.4))
    device = runs[0]["device"] if runs else "?"
    for ax, key in zip(axes, BASE):
        pts = sweep(runs, key, BASE)
        if pts:
            x, med, p90 = zip(*pts)
            ax.plot(x, med, "o-", label="median")
            ax.plot(x, p90, "s--", alpha=0.6, label="p90")
        if key == "samples":  # what the samples cost: the random shooting alone, no refinement
            alone = sweep(runs, key, {**BASE, "lbfgs_steps": 0})
            if alone:
                ax.plot(
                    *list(zip(*alone))[:2], "^-", color="tab:green", label="median, shooting alone (0 L-BFGS steps)"
                )
        ax.axhline(20, color="tab:red", ls=":", label="20 ms budget")
        ax.set_xlabel(key.replace("_", " "))
        ax.set_ylabel("solve time [ms]")
        if key in ("samples", "particles"):
            ax.set_xscale("log", base=2)
        if key == "samples":
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(
        f"MPC solve time on {device} (others at the {args.preset} preset's values: {BASE}; "
        f"line search {args.linesearch})",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
