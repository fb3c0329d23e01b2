"""Where an MPC solve spends its time on a GPU: kernels launched, GPU busy time, top kernels.

Traces a few solves of ``bench_planner``'s configuration with ``jax.profiler`` (a
Perfetto trace), then counts the device kernels of one solve and sums their
durations. Kernel count × launch cost and the GPU-busy fraction of the wall time
are what bound a latency-critical solve made of many small kernels; this script
gives the numbers behind the note in ``benchmarks/RESULTS.md``.

    python benchmarks/trace_planner.py --planner.linesearch none --json trace.json
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import tempfile
import time

import jax
from _common import add_config_args, config_from_args, make_solve, precision


def kernel_events(trace: dict):
    """Kernel events of the device streams, and a {process/thread: events} summary.

    A GPU process of a jax trace holds "XLA Modules" and "XLA Ops" lines as well as one
    line per CUDA stream; only the stream lines are kernels (the others would count
    every kernel again), so they are kept when present.
    """
    procs, threads = {}, {}
    for ev in trace.get("traceEvents", []):
        if ev.get("ph") == "M" and ev.get("name") == "process_name":
            procs[ev["pid"]] = ev.get("args", {}).get("name", "")
        elif ev.get("ph") == "M" and ev.get("name") == "thread_name":
            threads[(ev["pid"], ev.get("tid"))] = ev.get("args", {}).get("name", "")
    device = {pid for pid, n in procs.items() if "gpu" in n.lower() or "device" in n.lower()}
    complete = [ev for ev in trace.get("traceEvents", []) if ev.get("ph") == "X" and ev.get("pid") in device]
    lines = {}
    for ev in complete:
        key = f"{procs.get(ev['pid'], ev['pid'])} / {threads.get((ev['pid'], ev.get('tid')), ev.get('tid'))}"
        lines[key] = lines.get(key, 0) + 1
    streams = {k for k, name in threads.items() if k[0] in device and "stream" in name.lower()}
    if streams:
        complete = [ev for ev in complete if (ev["pid"], ev.get("tid")) in streams]
    return complete, lines


def kernel_kind(name: str) -> str:
    """A coarse class of a GPU kernel from its name (XLA's fusion names, cuBLAS/CUTLASS names)."""
    n = name.lower()
    for kind, keys in (
        ("matmul", ("gemm", "xmma", "cutlass", "cublas", "dot")),
        ("scatter", ("scatter",)),
        ("sort/top-k", ("sort", "topk", "top_k")),
        ("reduce", ("reduce", "reduction")),
        ("copy/memset", ("memcpy", "memset", "copy")),
        ("concatenate/pad", ("concatenate", "pad")),
        ("elementwise", ("loop_", "input_", "fusion")),
    ):
        if any(k in n for k in keys):
            return kind
    return "other"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_args(ap, linesearch="none")
    ap.add_argument("--solves", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    cfg, variant, planner = config_from_args(args)
    solve, _, variant = make_solve(cfg, planner, 0, variant)
    ctx = precision(variant)
    ctx.__enter__()  # traced (and timed) under the variant's matmul precision
    jax.block_until_ready(solve(jax.random.PRNGKey(0)).actions)
    d = tempfile.mkdtemp(prefix="soijax_trace_")
    walls = []
    with jax.profiler.trace(d, create_perfetto_trace=True):
        for i in range(args.solves):
            t0 = time.perf_counter()
            jax.block_until_ready(solve(jax.random.PRNGKey(1 + i)).actions)
            walls.append((time.perf_counter() - t0) * 1e3)
    files = glob.glob(os.path.join(d, "**", "*perfetto_trace.json.gz"), recursive=True)
    out = {
        "config": cfg,
        "linesearch": planner.linesearch,
        "variant": variant,
        "wall_ms": walls,
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    if files:
        with gzip.open(files[0], "rt") as f:
            trace = json.load(f)
        evs, lines = kernel_events(trace)
        by_name = collections.defaultdict(lambda: [0, 0.0])
        for ev in evs:
            by_name[ev.get("name", "?")][0] += 1
            by_name[ev.get("name", "?")][1] += ev.get("dur", 0.0)
        busy_ms = sum(ev.get("dur", 0.0) for ev in evs) / 1e3
        kinds = collections.defaultdict(lambda: [0, 0.0])
        for name, (count, dur) in by_name.items():
            kinds[kernel_kind(name)][0] += count / args.solves
            kinds[kernel_kind(name)][1] += dur / 1e3 / args.solves
        out.update(
            {
                "trace_lines": lines,
                "kernels_per_solve": len(evs) / args.solves,
                "gpu_busy_ms_per_solve": busy_ms / args.solves,
                "by_kind": {
                    k: {"kernels": v[0], "ms": v[1]} for k, v in sorted(kinds.items(), key=lambda kv: -kv[1][1])
                },
                "top_kernels": sorted(
                    ([k, v[0] / args.solves, v[1] / 1e3 / args.solves] for k, v in by_name.items()), key=lambda r: -r[2]
                )[:25],
            }
        )
    else:
        out["error"] = f"no perfetto trace under {d}"
    print(json.dumps({k: v for k, v in out.items() if k != "top_kernels"}, indent=1))
    for row in out.get("top_kernels", [])[:12]:
        print(f"  {row[1]:8.0f} x  {row[2]:8.3f} ms  {row[0][:90]}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
