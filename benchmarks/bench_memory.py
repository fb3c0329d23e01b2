"""How much each object remembers its path, and what each term of the physics adds.

For every object preset and its on-a-table variant (:data:`soijax.sim.objects.ON_TABLE`),
:func:`soijax.tasks.memory.path_memory` (C MuJoCo) with all terms, with the bending friction
only, with the table only, and with neither; the median two-path hybrid distance over
``--draws`` draws of each of ``--seeds`` seeds, the interquartile range, the largest closing
gap, and C MuJoCo's time per physics step. Rows go to ``benchmarks/RESULTS.md``.

    python benchmarks/bench_memory.py                      # 32 draws x 2 seeds, three objects
    python benchmarks/bench_memory.py --objects bag --draws 8 --seeds 1 --no-write
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import time

import mujoco
import numpy as np
from _common import add_output_args, finish, record_json, record_row

from soijax.sim.objects import preset
from soijax.tasks.memory import path_memory

SECTION = "## Path memory (`benchmarks/bench_memory.py`)\n\n"
HEADER = (
    "| object | terms | median cm | IQR cm | max cm | max gap mm | C µs/step | draws | mujoco | date |\n"
    "|---|---|---|---|---|---|---|---|---|---|\n"
)
TERMS = {
    "both": {},
    "bending friction": {"table_below": 0.0},
    "table": {"bend_friction": 0.0},
    "neither": {"bend_friction": 0.0, "table_below": 0.0},
}


def step_us(p, actions: int = 40) -> float:
    """C MuJoCo's time per physics step of ``p`` under random small actions, µs."""
    plant = p.plant("mujoco")
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (actions, 8)) * np.array([0.01, 0.01, 0.005, 0.05] * 2)
    t = time.perf_counter()
    for a in acts:
        plant.step(a)
    return (time.perf_counter() - t) / (actions * (p.sim.move_steps + p.sim.settle_steps)) * 1e6


def measure(name: str, terms: str, draws: int, seeds: int) -> dict:
    base = preset(name)
    p = dataclasses.replace(base, loop=dataclasses.replace(base.loop, **TERMS[terms]))
    runs = [path_memory(p, draws, seed=s) for s in range(seeds)]
    d = np.concatenate([r.distances for r in runs])
    q1, q3 = np.quantile(d, [0.25, 0.75])
    return {
        "object": name,
        "terms": terms,
        "median_cm": float(np.median(d) * 100),
        "iqr_cm": [float(q1 * 100), float(q3 * 100)],
        "max_cm": float(d.max() * 100),
        "max_gap_mm": float(max(r.gaps.max() for r in runs) * 1e3),
        "step_us": step_us(p),
        "draws": int(d.size),
        "mujoco": mujoco.__version__,
        "date": datetime.date.today().isoformat(),
    }


def write_results(r: dict) -> None:
    q1, q3 = r["iqr_cm"]
    record_row(
        SECTION,
        HEADER,
        f"| {r['object']} | {r['terms']} |",
        f" {r['median_cm']:.3f} | {q1:.2f}-{q3:.2f} | {r['max_cm']:.2f} | {r['max_gap_mm']:.2f} | "
        f"{r['step_us']:.0f} | {r['draws']} | {r['mujoco']} | {r['date']} |\n",
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", nargs="+", default=["bag", "collar", "hem"])
    ap.add_argument("--draws", type=int, default=32)
    ap.add_argument("--seeds", type=int, default=2)
    add_output_args(ap)
    args = ap.parse_args(argv)
    if args.from_json:
        return record_json(args.from_json, write_results)
    results = []
    for obj in args.objects:
        results.append(measure(obj, "neither", args.draws, args.seeds))  # the preset as it is
        for terms in TERMS:
            results.append(measure(f"{obj}-table", terms, args.draws, args.seeds))
        for r in results[-5:]:
            print(f"{r['object']:>13} {r['terms']:>16}: median {r['median_cm']:.3f} cm, step {r['step_us']:.0f} µs")
    summary = ", ".join(f"{r['object']} {r['median_cm']:.2f} cm" for r in results if r["terms"] == "both")
    finish(args, results, None, lambda rs: [write_results(r) for r in rs], f"path memory: {summary}")



if __name__ == "__main__":
    main()
