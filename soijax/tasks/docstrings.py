"""How much of a package is docstring: :func:`docstring_lines` of a source, :func:`shares` per module.

A docstring is the string literal that opens a module, class or function body; its lines
are counted from its first to its last line. ``scripts/docstring_share.py`` prints the
table; ``tests/test_docstrings.py`` bounds ``soijax/``'s share and its modules' length.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent  # soijax/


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


def shares(root: Path = PACKAGE) -> dict[str, tuple[int, int]]:
    """Module path (relative to ``root``) -> (docstring lines, lines)."""
    out = {}
    for p in sorted(Path(root).rglob("*.py")):
        text = p.read_text()
        out[p.relative_to(root).as_posix()] = (docstring_lines(text), len(text.splitlines()))
    return out


def share_table(found: dict[str, tuple[int, int]]) -> str:
    """:func:`shares`' result as text: a line a module, the largest share first, then the package."""
    lines = [
        f"{name:32s} {d:5d} / {n:5d}  {d / max(n, 1):6.1%}"
        for name, (d, n) in sorted(found.items(), key=lambda kv: -kv[1][0] / max(kv[1][1], 1))
    ]
    d, n = sum(v[0] for v in found.values()), sum(v[1] for v in found.values())
    return "\n".join(lines + [f"{'soijax/':32s} {d:5d} / {n:5d}  {d / n:6.1%}"])


__all__ = ["PACKAGE", "docstring_lines", "share_table", "shares"]
