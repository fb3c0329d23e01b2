"""The share of ``soijax/``'s lines that are docstrings, per module and in all.

    python scripts/docstring_share.py            # the table, largest share first
    python scripts/docstring_share.py --max 0.22 # exit 1 if the package's share is above 22 %

A docstring is the string literal that opens a module, class or function body; its lines
are counted from its first to its last line.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "soijax"


def docstring_lines(source: str) -> int:
    """Lines of ``source`` that belong to docstrings."""
    n = 0
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if (
                isinstance(first, ast.Expr)
                and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)
            ):
                n += first.end_lineno - first.lineno + 1
    return n


def shares(root: Path = ROOT) -> dict[str, tuple[int, int]]:
    """Module path (relative to ``root``) -> (docstring lines, lines)."""
    out = {}
    for p in sorted(root.rglob("*.py")):
        text = p.read_text()
        out[p.relative_to(root).as_posix()] = (docstring_lines(text), len(text.splitlines()))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max", type=float, default=None, help="fail if the package's share is above this fraction")
    args = ap.parse_args(argv)
    s = shares()
    for name, (d, n) in sorted(s.items(), key=lambda kv: -kv[1][0] / max(kv[1][1], 1)):
        print(f"{name:32s} {d:5d} / {n:5d}  {d / max(n, 1):6.1%}")
    d, n = sum(v[0] for v in s.values()), sum(v[1] for v in s.values())
    print(f"{'soijax/':32s} {d:5d} / {n:5d}  {d / n:6.1%}")
    return 1 if args.max is not None and d / n > args.max else 0


if __name__ == "__main__":
    sys.exit(main())
