"""Per-stage time of Global Particle Sampling, in the rows of the paper's computation-time table.

Renders ``--frames`` noisy four-camera views (640×480) of the bag after random feasible
actions, runs GPS once on each as the warm-up (Open3D's first calls, page faults:
reported apart), then ``--repeats`` timed passes over all frames. Each stage is timed
inside :func:`soijax.perception.global_particle_sampling`; the rows are the paper's
(``PAPER_ROWS``: its "Ball Pivoting" row is taken to hold normals, ball pivoting and
the non-manifold cleanup), each the median ± std over the timed calls, and the total
is the median of the per-call sums (handle detection, which the paper has no row
for, is given apart). Two orders are measured: the HSV filter on the images before
back-projection (the default, same points) and Algorithm 1's order, registering the
full clouds and filtering their colours. LPS is timed and printed too.

    python benchmarks/bench_perception.py                 # records rows in benchmarks/RESULTS.md
    python benchmarks/bench_perception.py --no-write --json out.json
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import time

import jax
import numpy as np
from _common import add_output_args, device_name, finish, record_json, record_row

from soijax.constraints import Bounds
from soijax.data import random_action
from soijax.perception import (
    PAPER_MS,
    PAPER_ROWS,
    PerceptionConfig,
    global_particle_sampling,
    local_particle_sampling,
    paper_rows,
)
from soijax.sim import HostLoop
from soijax.sim import cameras as C  # noqa: I001  (GL backend before mujoco renders)

SECTION = (
    "## Perception, Global Particle Sampling (`benchmarks/bench_perception.py`)\n\n"
    "Stage times in ms, median ± std over the calls, in the rows of the paper's computation-time\n"
    'table (its "Ball Pivoting" holds normals + ball pivoting + non-manifold cleanup here); total:\n'
    "median of the per-call sums; paper: 24-core i9-14900K; whole call: median wall time of one\n"
    "`global_particle_sampling` call, which adds input checks and handle detection (no paper row).\n"
    "`load`: the machine's 1-minute load average when the run started (on 2 cores, above ~1 means\n"
    "other work shared them: read the row as an upper bound).\n\n"
)
ROWS = list(PAPER_ROWS)
HEADER = (
    "| configuration | device | "
    + " | ".join(ROWS)
    + " | total ms | paper total | whole call ms | warm-up ms | load | open3d | date |\n"
    "|---|---|" + "---|" * len(ROWS) + "---|---|---|---|---|---|---|\n"
)


def make_frames(n: int, seed: int):
    host = HostLoop()
    rig = C.camera_rig()
    cam = C.CameraConfig()
    policy = jax.jit(lambda k, g: random_action(k, Bounds(), g))
    key = jax.random.PRNGKey(seed)
    frames = []
    for i in range(n):
        key, sub = jax.random.split(key)
        host.step(np.asarray(policy(sub, host.gripper_pose()), np.float64))
        frames.append(C.add_noise(C.render(host.model, host.data, rig), seed * 1000 + i, cam))
    return frames


def bench(frames, config: PerceptionConfig, repeats: int, fn=global_particle_sampling) -> dict:
    t0 = time.perf_counter()
    fn(frames[0], config)
    warm = (time.perf_counter() - t0) * 1e3
    for f in frames[1:]:
        fn(f, config)
    per_call = []
    for _ in range(repeats):
        for f in frames:
            t = time.perf_counter()
            r = fn(f, config)
            wall = (time.perf_counter() - t) * 1e3
            per_call.append((r.timings, wall))
    rows = [paper_rows(t) for t, _ in per_call]
    out = {
        "rows_median": {k: float(np.median([r[k] for r in rows])) for k in ROWS},
        "rows_std": {k: float(np.std([r[k] for r in rows])) for k in ROWS},
        "stages_median": {k: float(np.median([t.get(k, 0.0) for t, _ in per_call])) for k in per_call[0][0]},
        "total_ms": float(np.median([sum(r.values()) for r in rows])),
        "wall_ms": float(np.median([w for _, w in per_call])),
        "handles_ms": float(np.median([t.get("handles", 0.0) for t, _ in per_call])),
        "checks_ms": float(np.median([t.get("input_checks", 0.0) for t, _ in per_call])),
        "warmup_ms": warm,
        "calls": len(per_call),
    }
    return out


def describe(r: dict) -> str:
    order = (
        "HSV on images, then back-projection"
        if r["filter_in_image"]
        else "full clouds registered, then HSV (Algorithm 1 order)"
    )
    return (
        f"GPS, bag, 4 × 640×480 noisy views, {order}, "
        f"v_s {r['voxel_size'] * 1000:g} mm, N {r['n_particles']}, {r['calls']} calls"
    )


def write_results(r: dict) -> None:
    for m in r["modes"]:
        key = f"| {describe(m)} | {m['device']} ({m['platform']}) |"
        cells = " " + " | ".join(f"{m['rows_median'][k]:.2f} ± {m['rows_std'][k]:.2f}" for k in ROWS)
        record_row(
            SECTION,
            HEADER,
            key,
            cells + f" | {m['total_ms']:.1f} | {sum(PAPER_MS.values()):.1f} | {m['wall_ms']:.1f} | "
            f"{m['warmup_ms']:.0f} | {m['load']:.1f} | {m['open3d']} | {m['date']} |\n",
        )


def main(argv=None) -> None:
    import open3d

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    add_output_args(ap)
    args = ap.parse_args(argv)
    if args.from_json:
        record_json(args.from_json, write_results)
        return
    load = os.getloadavg()[0]
    frames = make_frames(args.frames, args.seed)
    modes = []
    for in_image in (True, False):
        cfg = dataclasses.replace(PerceptionConfig(), filter_in_image=in_image)
        m = bench(frames, cfg, args.repeats)
        m.update(
            filter_in_image=in_image,
            load=load,
            voxel_size=cfg.voxel_size,
            n_particles=cfg.n_particles,
            device=device_name(),
            platform=jax.default_backend(),
            open3d=open3d.__version__,
            date=datetime.date.today().isoformat(),
        )
        modes.append(m)
    lps = bench(frames, PerceptionConfig(), args.repeats, local_particle_sampling)
    result = {"modes": modes, "lps": {"wall_ms": lps["wall_ms"], "stages_median": lps["stages_median"]}}
    lines = []
    for m in modes:
        lines.append(describe(m) + f" on {m['device']}:")
        lines += [
            f"  {k:26s} {m['rows_median'][k]:7.2f} ± {m['rows_std'][k]:5.2f} ms   (paper {PAPER_MS[k]:6.2f})"
            for k in ROWS
        ]
        lines.append(
            f"  {'total (paper rows)':26s} {m['total_ms']:7.2f} ms   (paper {sum(PAPER_MS.values()):6.2f}); "
            f"input checks {m['checks_ms']:.2f} ms, handles {m['handles_ms']:.2f} ms; "
            f"whole call {m['wall_ms']:.2f} ms; warm-up {m['warmup_ms']:.0f} ms"
        )
    lines.append(
        f"LPS: whole call {lps['wall_ms']:.2f} ms, stages "
        + ", ".join(f"{k} {v:.2f}" for k, v in lps["stages_median"].items())
    )
    finish(args, result, describe, write_results, "\n".join(lines))


if __name__ == "__main__":
    main()
