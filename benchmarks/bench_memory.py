"""How much each object remembers its path, and what each term of the physics adds.

For every object preset and its on-a-table variant (:data:`soijax.sim.objects.ON_TABLE`),
:func:`soijax.tasks.memory.path_memory` (C MuJoCo) with all terms, with the bending friction
only, with the table only, and with neither; the median two-path hybrid distance over
``--draws`` draws of each of ``--seeds`` seeds, the interquartile range, the largest closing
gap, and C MuJoCo's time per physics step. Rows go to ``benchmarks/RESULTS.md``.

    python benchmarks/bench_memory.py                      # 32 draws x 2 seeds, three objects
    python benchmarks/bench_memory.py --objects bag --draws 8 --seeds 1 --no-write
    python benchmarks/bench_memory.py --mjx-cost --batch 600     # what each term costs MJX (a GPU)

``--mjx-cost`` times one action (``jit(vmap(step))``, ``--batch`` scenes) of each variant in
MJX instead, compile apart, with its constraint rows; it prints and writes JSON only.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import time
from pathlib import Path

import mujoco
import numpy as np
from _common import add_output_args, device_name, finish, record_json, record_row

from soijax.sim.objects import preset
from soijax.tasks.memory import path_memory

SECTION = "## Path memory (`benchmarks/bench_memory.py`)\n\n"
HEADER = (
    "| object | terms | median cm | IQR cm | max cm | max gap mm | C µs/step | C ms/action | draws | mujoco | date |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|\n"
)
TERMS = {
    "both": {},
    "bending friction": {"table_below": 0.0},
    "table": {"bend_friction": 0.0},
    "neither": {"bend_friction": 0.0, "table_below": 0.0},
}


def random_actions(n: int, seed: int = 0) -> np.ndarray:
    """(n, 8) small random gripper motions: up to 1 cm across, 5 mm up or down, 0.05 rad a step."""
    return np.random.default_rng(seed).uniform(-1, 1, (n, 8)) * np.array([0.01, 0.01, 0.005, 0.05] * 2)


def step_us(p, actions: int = 40) -> float:
    """C MuJoCo's time per physics step of ``p`` under random small actions, µs (an action is
    ``move_steps + settle_steps`` of them: 50 at the 2 ms step, 100 at 1 ms)."""
    plant = p.plant("mujoco")
    acts = random_actions(actions)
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
        "step_us": (us := step_us(p)),
        "action_ms": us * (p.sim.move_steps + p.sim.settle_steps) / 1e3,
        "draws": int(d.size),
        "mujoco": mujoco.__version__,
        "date": datetime.date.today().isoformat(),
    }


def mjx_cost(name: str, terms: str, batch: int, repeats: int = 5) -> dict:
    """Median time of one action of ``batch`` scenes in MJX, compile apart, and the constraint rows."""
    import jax
    import jax.numpy as jnp

    from soijax.sim import env
    from soijax.sim.cphysics import rest_mjx_data

    base = preset(name)
    loop = dataclasses.replace(base.loop, **TERMS[terms])
    model, mj_model = env.make_loop(loop, base.sim)
    data = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), rest_mjx_data(loop, base.sim, mj_model))
    actions = jnp.asarray(random_actions(batch), jnp.float32)
    step = jax.jit(jax.vmap(env.step, in_axes=(None, 0, 0)))
    t = time.perf_counter()
    data = jax.block_until_ready(step(model, data, actions))
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        data = jax.block_until_ready(step(model, data, actions))
        times.append(time.perf_counter() - t)
    return {
        "object": name,
        "terms": terms,
        "batch": batch,
        "action_ms": float(np.median(times) * 1e3),
        "compile_s": compile_s,
        "rows": int(data.efc_J.shape[-2]),
        "device": device_name(),
        "jax": jax.__version__,
        "date": datetime.date.today().isoformat(),
    }


def write_results(r: dict) -> None:
    q1, q3 = r["iqr_cm"]
    record_row(
        SECTION,
        HEADER,
        f"| {r['object']} | {r['terms']} |",
        f" {r['median_cm']:.3f} | {q1:.2f}-{q3:.2f} | {r['max_cm']:.2f} | {r['max_gap_mm']:.2f} | "
        f"{r['step_us']:.0f} | {r.get('action_ms', r['step_us'] * 0.05):.1f} | "  # older records: 50 steps an action
        f"{r['draws']} | {r['mujoco']} | {r['date']} |\n",
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", nargs="+", default=["bag", "collar", "hem"])
    ap.add_argument("--draws", type=int, default=32)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--mjx-cost", action="store_true", help="time each variant's MJX step instead")
    ap.add_argument("--batch", type=int, default=8, help="--mjx-cost: scenes stepped at once")
    add_output_args(ap)
    args = ap.parse_args(argv)
    if args.from_json:
        return record_json(args.from_json, write_results)
    if args.mjx_cost:
        costs = []
        for obj in args.objects:
            for name, terms in [(obj, "neither"), *((f"{obj}-table", t) for t in TERMS)]:
                costs.append(mjx_cost(name, terms, args.batch))
                c = costs[-1]
                print(
                    f"{name:>13} {terms:>16}: {c['action_ms']:.1f} ms an action of {args.batch} scenes, "
                    f"{c['rows']} rows, compile {c['compile_s']:.1f} s, {c['device']}",
                    flush=True,
                )
        if args.json:
            Path(args.json).write_text(json.dumps(costs, indent=2))
        return None
    results = []
    for obj in args.objects:
        results.append(measure(obj, "neither", args.draws, args.seeds))  # the preset as it is
        for terms in TERMS:
            results.append(measure(f"{obj}-table", terms, args.draws, args.seeds))
        for r in results[-5:]:
            print(
                f"{r['object']:>13} {r['terms']:>16}: median {r['median_cm']:.3f} cm, "
                f"step {r['step_us']:.0f} µs, action {r['action_ms']:.1f} ms, gap {r['max_gap_mm']:.2f} mm"
            )
    summary = ", ".join(f"{r['object']} {r['median_cm']:.2f} cm" for r in results if r["terms"] == "both")
    finish(args, results, None, lambda rs: [write_results(r) for r in rs], f"path memory: {summary}")


if __name__ == "__main__":
    main()
