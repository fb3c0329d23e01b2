"""The paper's sampling table: GPS against LPS in CD, EMD and GD, over 90 frames (:mod:`soijax.tasks.sampling`).

    python experiments/sampling_table.py                     # bag, 90 frames, ~1-2 min on 2 CPU cores
    python experiments/sampling_table.py --objects bag,collar,hem --frames 90

Writes ``experiments/results/sampling_table.md`` (the tables, the configuration and the
seed), ``sampling_table.json`` (per-frame values) and ``sampling_frames.png`` (cloud,
GPS mesh particles and LPS particles of a few frames).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

from soijax.perception import PerceptionConfig
from soijax.tasks import sampling

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="bag", help="comma-separated presets (bag, collar, hem)")
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--voxel-size", type=float, default=None, help="override PerceptionConfig.voxel_size, m")
    ap.add_argument("--show", default="0,89", help="frames drawn in the figure (of each object)")
    ap.add_argument("--out", default=RESULTS)
    args = ap.parse_args(argv)
    show = {int(s) for s in args.show.split(",") if s}
    config = PerceptionConfig()
    if args.voxel_size:
        config = dataclasses.replace(config, voxel_size=args.voxel_size)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    results = []
    for name in [s.strip() for s in args.objects.split(",") if s.strip()]:
        results.append(sampling.run_object(name, config, args.frames, args.episodes, args.seed, show))
        rows = results[-1]["rows"]
        print(
            f"{name}: {len(rows['gps'])} GPS / {len(rows['lps'])} LPS frames ({time.perf_counter() - t0:.0f} s)",
            file=sys.stderr,
        )
    wall = time.perf_counter() - t0
    command = "python experiments/sampling_table.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md = sampling.report(results, config, command, args.frames, args.episodes, args.seed, wall)
    with open(os.path.join(args.out, "sampling_table.md"), "w") as f:
        f.write(md + "\n")
    with open(os.path.join(args.out, "sampling_table.json"), "w") as f:
        json.dump(sampling.record(results, config, args.frames, args.episodes, args.seed, wall), f)
    sampling.figure(results, os.path.join(args.out, "sampling_frames.png"))
    print(md)


if __name__ == "__main__":
    main()
