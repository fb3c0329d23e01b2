"""Helpers shared by the benchmark scripts."""

import json
import os
from pathlib import Path

import jax


def device_name() -> str:
    """The accelerator's kind, or the CPU count (what a CPU number depends on)."""
    if jax.default_backend() == "cpu":
        return f"{len(os.sched_getaffinity(0))}-core CPU"
    return jax.devices()[0].device_kind


RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "RESULTS.md")


def record_row(section: str, header: str, key: str, cells: str) -> None:
    """Put the table row ``key + cells`` under ``section`` of RESULTS.md, replacing a row with the same key."""
    text = open(RESULTS).read() if os.path.exists(RESULTS) else "# Benchmark results\n"
    if section not in text:
        text = text.rstrip("\n") + "\n\n" + section + header
    text = "".join(ln for ln in text.splitlines(keepends=True) if not ln.startswith(key))
    i = text.index(header, text.index(section)) + len(header)
    with open(RESULTS, "w") as f:
        f.write(text[:i] + key + cells + text[i:])


def finish(args, result: dict, describe, write_results, summary: str) -> None:
    """Print, then write the JSON and the RESULTS.md row as the command line asks."""
    import json

    print(summary)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    if not args.no_write:
        write_results(result)


def add_output_args(ap) -> None:
    """``--json``, ``--no-write`` and ``--from-json``, the same in every benchmark."""
    ap.add_argument("--json", default=None, help="also write the result(s) here")
    ap.add_argument("--no-write", action="store_true", help="do not touch benchmarks/RESULTS.md")
    ap.add_argument("--from-json", nargs="+", default=None,
                    help="only record results measured elsewhere (e.g. on a GPU machine) into RESULTS.md")


def record_json(files, write_results, key=None) -> None:
    """Record results measured elsewhere: each file holds one result, a list of them, or a list under ``key``."""
    for f in files:
        data = json.loads(Path(f).read_text())
        data = data[key] if key else data
        for r in data if isinstance(data, list) else [data]:
            write_results(r)
