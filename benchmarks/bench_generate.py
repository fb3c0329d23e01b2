"""Simulated frames per second of the batched data generator, compile time apart.

Runs :func:`soijax.data.generate` twice on the same configuration into scratch
directories: the first call pays the compilation (MJX) and the second is timed as
the run. Reports frames/s (episodes × frames per episode / seconds) with the
device, versions and date, and records a row in ``benchmarks/RESULTS.md``.

    python benchmarks/bench_generate.py --backend mujoco                      # C MuJoCo on the host
    python benchmarks/bench_generate.py --backend mjx --episodes 600 --batch 600   # one GPU, MJX vmapped
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import shutil
import tempfile
import time
from pathlib import Path

import jax
from _common import add_output_args, device_name, finish, record_json, record_row

from soijax.data import GenerateConfig, generate
from soijax.sim.objects import preset

SECTION = "## Data generation (`benchmarks/bench_generate.py`)\n\n"
HEADER = "| configuration | device | frames/s | run s | compile s | jax | date |\n|---|---|---|---|---|---|---|\n"


def run(config: GenerateConfig) -> dict:
    times = []
    for _ in range(2):
        d = tempfile.mkdtemp(prefix="soijax_bench_")
        try:
            t0 = time.perf_counter()
            generate(config, d, progress=False)
            times.append(time.perf_counter() - t0)
            meta = json.loads((Path(d) / "meta.json").read_text())
        finally:
            shutil.rmtree(d, ignore_errors=True)
    frames = config.n_episodes * meta["n_frames"]
    return {
        "backend": meta.get("backend"),
        "episodes": config.n_episodes,
        "frames_per_episode": meta["n_frames"],
        "batch": config.batch_size,
        "vmap_width": meta.get("vmap_width"),
        "links": config.loop.n_links,
        "object": config.object or "bag",
        "run_s": times[1],
        "compile_s": max(times[0] - times[1], 0.0),
        "frames_per_s": frames / times[1],
        "device": device_name(),
        "platform": jax.default_backend(),
        "jax": jax.__version__,
        "date": datetime.date.today().isoformat(),
    }


def describe(r: dict) -> str:
    return (
        f"{r['backend']}, {r['episodes']} episodes × {r['frames_per_episode']} frames, batch {r['batch']}"
        f" (vmap width {r['vmap_width']}), {r['links']} links"
        + ("" if r.get("object", "bag") == "bag" else f", {r['object']}")
    )


def write_results(r: dict) -> None:
    key = f"| {describe(r)} | {r['device']} ({r['platform']}) |"
    record_row(
        SECTION,
        HEADER,
        key,
        f" {r['frames_per_s']:.0f} | {r['run_s']:.1f} | {r['compile_s']:.1f} | {r['jax']} | {r['date']} |\n",
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", default="auto", choices=["auto", "mjx", "mujoco"])
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--actions", type=int, default=20)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--frames-per-action", type=int, default=None, help="frames recorded per action, if supported")
    ap.add_argument("--object", default="bag", help="object preset whose scene is simulated (bag, bag-table, ...)")
    add_output_args(ap)
    args = ap.parse_args(argv)
    if args.from_json:
        record_json(args.from_json, write_results)
        return
    scene = preset(args.object).scene()
    cfg = GenerateConfig.in_scene(
        scene,
        n_episodes=args.episodes,
        actions_per_episode=args.actions,
        batch_size=args.batch,
        backend=args.backend,
    )
    if args.frames_per_action is not None:
        cfg = dataclasses.replace(cfg, frames_per_action=args.frames_per_action)
    r = run(cfg)
    finish(
        args,
        r,
        describe,
        write_results,
        f"{describe(r)} on {r['device']}: {r['frames_per_s']:.0f} frames/s "
        f"(run {r['run_s']:.1f} s, compile {r['compile_s']:.1f} s; jax {r['jax']}, {r['date']})",
    )


if __name__ == "__main__":
    main()
