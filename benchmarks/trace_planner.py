"""Where an MPC solve spends its time on a GPU: kernels launched, GPU busy time, top kernels, phases.

Traces a few solves of ``bench_planner``'s configuration with ``jax.profiler`` (a
Perfetto trace), then counts the device kernels of one solve and sums their
durations. Kernel count × launch cost and the GPU-busy fraction of the wall time
are what bound a latency-critical solve made of many small kernels; this script
gives the numbers behind the note in ``benchmarks/RESULTS.md``.

Each kernel is also put in a phase of the solve (``phases``): the planner and the GNN name
their parts with ``jax.named_scope`` (hoist, shoot, refine, final; graph, gnn, cost;
lbfgs), XLA keeps the names in each instruction's ``op_name``, and a kernel's event names
its instruction (``hlo_op``), which the compiled program's text maps to its ``op_name``
(:func:`phase_of`). A backward pass is named by jax's ``transpose(...)``. On a CPU the
events are XLA's thunks, which the same grouping reads.

    python benchmarks/trace_planner.py --planner.linesearch none --json trace.json
    python benchmarks/trace_planner.py --raw DIR ...   # also keep the trace and the program's text
    python benchmarks/trace_planner.py --from-raw DIR  # group a kept trace again
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import shutil
import tempfile
import time

import jax
from _common import add_config_args, config_from_args, make_solve, precision


def kernel_events(trace: dict):
    """Kernel events of the device streams, and a {process/thread: events} summary.

    A GPU process of a jax trace holds "XLA Modules" and "XLA Ops" lines as well as one
    line per CUDA stream; only the stream lines are kernels (the others would count
    every kernel again), so they are kept when present. A trace without a device (a CPU
    run) gives XLA's thunks instead: the events naming an ``hlo_op``, less those that
    hold others (a ``while`` thunk spans its body's).
    """
    procs, threads = {}, {}
    for ev in trace.get("traceEvents", []):
        if ev.get("ph") == "M" and ev.get("name") == "process_name":
            procs[ev["pid"]] = ev.get("args", {}).get("name", "")
        elif ev.get("ph") == "M" and ev.get("name") == "thread_name":
            threads[(ev["pid"], ev.get("tid"))] = ev.get("args", {}).get("name", "")
    device = {pid for pid, n in procs.items() if "gpu" in n.lower() or "device" in n.lower()}
    if device:
        complete = [ev for ev in trace.get("traceEvents", []) if ev.get("ph") == "X" and ev.get("pid") in device]
    else:
        thunks = [ev for ev in trace.get("traceEvents", []) if ev.get("ph") == "X" and "hlo_op" in ev.get("args", {})]
        complete = leaf_events(thunks)
    lines = {}
    for ev in complete:
        key = f"{procs.get(ev['pid'], ev['pid'])} / {threads.get((ev['pid'], ev.get('tid')), ev.get('tid'))}"
        lines[key] = lines.get(key, 0) + 1
    streams = {k for k, name in threads.items() if k[0] in device and "stream" in name.lower()}
    if streams:
        complete = [ev for ev in complete if (ev["pid"], ev.get("tid")) in streams]
    return complete, lines


def leaf_events(events: list) -> list:
    """The events that contain no other event of their line (events of a line nest, like calls)."""
    by_line = collections.defaultdict(list)
    for ev in events:
        by_line[(ev.get("pid"), ev.get("tid"))].append(ev)
    leaves = []
    for evs in by_line.values():
        evs = sorted(evs, key=lambda e: (e.get("ts", 0.0), -e.get("dur", 0.0)))
        for ev, nxt in zip(evs, evs[1:] + [None]):
            if nxt is None or nxt.get("ts", 0.0) >= ev.get("ts", 0.0) + ev.get("dur", 0.0):
                leaves.append(ev)
    return leaves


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


_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s*\(.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s+(?:ROOT\s+)?%?([\w.\-]+)\s*=")
_OP_NAME = re.compile(r'\bmetadata=\{[^}]*?op_name="([^"]*)"')
_CALLERS = ("condition", "body", "calls", "to_apply", "branch_computations", "called_computations")
_CALLS = re.compile(r"\b(?:" + "|".join(_CALLERS) + r")=(\{[^}]*\}|%?[\w.\-]+)")


def hlo_op_names(hlo_text: str) -> dict:
    """``{instruction name: op_name}`` of a compiled program's text (``Compiled.as_text()``).

    An instruction without an ``op_name`` (a copy that XLA inserted) takes that of the
    instruction whose computation holds it (a ``while`` its body's). Each name is also
    entered as a kernel spells it (``fusion.12`` -> ``fusion_12``)."""
    own, home, caller = {}, {}, {}
    computation = None
    for line in hlo_text.splitlines():
        m = _COMPUTATION.match(line)
        if m:
            computation = m.group(1)
            continue
        m = _INSTRUCTION.match(line)
        if not m:
            continue
        name = m.group(1)
        home[name] = computation
        op = _OP_NAME.search(line)
        if op:
            own[name] = op.group(1)
        for calls in _CALLS.findall(line):
            for callee in calls.strip("{}").split(","):
                caller.setdefault(callee.strip().lstrip("%"), name)

    def op_name(name, depth=0):
        if name in own or depth > 50:
            return own.get(name)
        up = caller.get(home.get(name))
        return None if up is None else op_name(up, depth + 1)

    names = {}
    for name in home:
        op = op_name(name)
        if op is not None:
            names.setdefault(name, op)
            names.setdefault(name.replace(".", "_").replace("-", "_"), op)
    return names


# the scopes the planner (soijax/planning/mpc.py) and the GNN (soijax/models/gnn.py) name
STAGES = ("hoist", "shoot", "refine", "final")  # where in the solve, outermost first
PARTS = ("actions", "graph", "gnn", "cost")  # what inside an evaluation of the objective
_WRAPPED = re.compile(r"^((?:[\w.\-]+\()*)([^()]*)\)*$")


def _scopes(op_name: str) -> list:
    """``[(name, transforms)]`` of an ``op_name`` path (``transpose(jvp(cost))``: ``cost``, transposed)."""
    out = []
    for part in op_name.split("/"):
        m = _WRAPPED.match(part)
        if m:
            out.append((m.group(2), [t for t in m.group(1).split("(") if t]))
        else:
            out.append((part, []))
    return out


def phase_of(op_name: str) -> str:
    """The solve's phase that an instruction of ``op_name`` belongs to.

    ``STAGE/forward/PART`` or ``STAGE/backward/PART`` (PART one of :data:`PARTS`, ``rollout``
    for the rest of the dynamics' scan, ``other`` elsewhere in the stage), ``refine/lbfgs``
    for the optimiser's own work, or ``other`` outside every stage (e.g. the inputs' checks)."""
    scopes = _scopes(op_name)
    names = [n for n, _ in scopes]
    stage = next((n for n in names if n in STAGES), None)
    if stage is None:
        return "other"
    inner = names[names.index(stage) + 1 :]
    part = next((n for n in reversed(inner) if n in PARTS), None)
    if part is None:
        if "rollout" in inner:
            part = "rollout"
        elif "lbfgs" in inner:
            return f"{stage}/lbfgs"
        else:
            part = "other"
    backward = any(n == "transpose" or "transpose" in t for n, t in scopes)
    return f"{stage}/{'backward' if backward else 'forward'}/{part}"


def event_op_name(ev: dict, op_names: dict):
    """The ``op_name`` of a kernel event: one its args carry, else its instruction's (by ``hlo_op``
    or the kernel's name) in ``op_names``; None where neither says."""
    args = ev.get("args", {})
    for k in ("tf_op", "op_name", "long_name"):
        v = args.get(k)
        if isinstance(v, str) and "/" in v and any(s in v for s in STAGES):
            return v
    for v in (args.get("hlo_op"), ev.get("name")):
        if isinstance(v, str) and v in op_names:
            return op_names[v]
    return None


def hlo_module_name(hlo_text: str):
    """The module's name in a compiled program's text (``HloModule jit__solve, ...``)."""
    m = re.match(r"\s*HloModule\s+([\w.\-]+)", hlo_text)
    return m.group(1) if m else None


def phases(events: list, op_names: dict, solves: int = 1, module=None) -> dict:
    """``{phase: {"kernels", "ms"}}`` per solve (:func:`phase_of`), the longest first; events
    whose instruction is unknown go to ``unattributed``, those of another program than
    ``module`` (where the events name theirs) to ``other programs``."""
    acc = collections.defaultdict(lambda: [0, 0.0])
    for ev in events:
        other = module is not None and ev.get("args", {}).get("hlo_module", module) != module
        op = None if other else event_op_name(ev, op_names)
        key = "other programs" if other else "unattributed" if op is None else phase_of(op)
        acc[key][0] += 1
        acc[key][1] += ev.get("dur", 0.0)
    rows = {k: {"kernels": c / solves, "ms": d / 1e3 / solves} for k, (c, d) in acc.items()}
    return dict(sorted(rows.items(), key=lambda kv: -kv[1]["ms"]))


def rollup(rows: dict, level: int) -> dict:
    """:func:`phases`' rows summed over their path's first ``level`` parts (1: per stage)."""
    acc = collections.defaultdict(lambda: {"kernels": 0.0, "ms": 0.0})
    for k, v in rows.items():
        key = "/".join(k.split("/")[:level])
        acc[key]["kernels"] += v["kernels"]
        acc[key]["ms"] += v["ms"]
    return dict(sorted(acc.items(), key=lambda kv: -kv[1]["ms"]))


def summarize(trace: dict, hlo_text: str, solves: int) -> dict:
    """Kernels, busy time, kinds, top kernels and phases of ``solves`` solves' trace, per solve."""
    evs, lines = kernel_events(trace)
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for ev in evs:
        by_name[ev.get("name", "?")][0] += 1
        by_name[ev.get("name", "?")][1] += ev.get("dur", 0.0)
    busy_ms = sum(ev.get("dur", 0.0) for ev in evs) / 1e3
    kinds = collections.defaultdict(lambda: [0, 0.0])
    for name, (count, dur) in by_name.items():
        kinds[kernel_kind(name)][0] += count / solves
        kinds[kernel_kind(name)][1] += dur / 1e3 / solves
    rows = phases(evs, hlo_op_names(hlo_text), solves, hlo_module_name(hlo_text))
    return {
        "trace_lines": lines,
        "kernels_per_solve": len(evs) / solves,
        "gpu_busy_ms_per_solve": busy_ms / solves,
        "by_kind": {k: {"kernels": v[0], "ms": v[1]} for k, v in sorted(kinds.items(), key=lambda kv: -kv[1][1])},
        "by_stage": rollup(rows, 1),
        "phases": rows,
        "kernel_args_sample": [ev.get("args", {}) for ev in evs[:3]],  # what a kernel's event carried
        "top_kernels": sorted(
            ([k, v[0] / solves, v[1] / 1e3 / solves] for k, v in by_name.items()), key=lambda r: -r[2]
        )[:25],
    }


def compile_ahead(controller) -> list:
    """Make ``controller``'s solve compile ahead of its first call, keeping the executable
    (whose text maps the trace's instructions to their scopes): one compile, as before."""
    jitted, kept = controller._solve, []

    def first(*args):
        kept.append(jitted.lower(*args).compile())
        controller._solve = kept[0]
        return kept[0](*args)

    controller._solve = first
    return kept


def _print(out: dict) -> None:
    long = ("top_kernels", "phases", "kernel_args_sample")
    print(json.dumps({k: v for k, v in out.items() if k not in long}, indent=1))
    for row in out.get("top_kernels", [])[:12]:
        print(f"  {row[1]:8.0f} x  {row[2]:8.3f} ms  {row[0][:90]}")
    for k, v in out.get("phases", {}).items():
        print(f"  {v['kernels']:8.0f} kernels  {v['ms']:8.3f} ms  {k}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_args(ap, linesearch="none")
    ap.add_argument("--solves", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--raw", default=None, help="keep the trace and the program's text in this folder")
    ap.add_argument("--from-raw", default=None, help="group a --raw folder's trace again (no solve)")
    args = ap.parse_args(argv)
    if args.from_raw:
        with open(os.path.join(args.from_raw, "meta.json")) as f:
            out = json.load(f)
        with gzip.open(os.path.join(args.from_raw, "trace.json.gz"), "rt") as f:
            trace = json.load(f)
        with gzip.open(os.path.join(args.from_raw, "hlo.txt.gz"), "rt") as f:
            out.update(summarize(trace, f.read(), len(out["wall_ms"])))
        _finish(out, args.json)
        return
    cfg, variant, planner = config_from_args(args)
    solve, controller, variant = make_solve(cfg, planner, 0, variant)
    kept = compile_ahead(controller)
    ctx = precision(variant)
    ctx.__enter__()  # traced (and timed) under the variant's matmul precision
    t0 = time.perf_counter()
    jax.block_until_ready(solve(jax.random.PRNGKey(0)).actions)
    first_s = time.perf_counter() - t0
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
        "hoist": planner.hoist,
        "variant": variant,
        "wall_ms": walls,
        "first_call_s": first_s,
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    hlo = kept[0].as_text() if kept else ""
    if args.raw:
        os.makedirs(args.raw, exist_ok=True)
        with open(os.path.join(args.raw, "meta.json"), "w") as f:
            json.dump(out, f, indent=1)
        with gzip.open(os.path.join(args.raw, "hlo.txt.gz"), "wt") as f:
            f.write(hlo)
        if files:
            shutil.copy(files[0], os.path.join(args.raw, "trace.json.gz"))
    if files:
        with gzip.open(files[0], "rt") as f:
            out.update(summarize(json.load(f), hlo, args.solves))
    else:
        out["error"] = f"no perfetto trace under {d}"
    _finish(out, args.json)


def _finish(out: dict, path) -> None:
    _print(out)
    if path:
        with open(path, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
