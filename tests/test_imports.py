"""The package has no import cycles and no import that runs up a layer, function-level imports included.

Read from the source with ``ast``, nothing imported: every module of ``soijax`` (a
package's ``__init__`` is the package's module) and the ``soijax`` modules it imports
anywhere in its body. ``import a.b`` and ``from a.b import x`` are edges to ``a.b``;
``from a import b`` is an edge to ``a.b`` when that is a module, else to ``a``.
"""

from __future__ import annotations

import ast
import os
from typing import Dict, List, Set, Tuple

import pytest

ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "soijax")


def modules(root: str = ROOT) -> Dict[str, str]:
    """Module name → source path of every ``.py`` file under ``root``."""
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(d, f)
                rel = os.path.relpath(path, os.path.dirname(root))[:-3].replace(os.sep, ".")
                out[rel[: -len(".__init__")] if rel.endswith(".__init__") else rel] = path
    return out


def _base(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The absolute module a ``from ... import`` reads from (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    parts = module.split(".") if is_package else module.split(".")[:-1]
    parts = parts[: len(parts) - node.level + 1]
    return ".".join(parts + ([node.module] if node.module else []))


def imports_of(module: str, source: str, is_package: bool, mods) -> Set[str]:
    """The modules of ``mods`` that ``source`` (the text of ``module``) imports, anywhere in its body."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name in mods)
        elif isinstance(node, ast.ImportFrom):
            base = _base(node, module, is_package)
            for a in node.names:
                full = f"{base}.{a.name}"
                if full in mods:
                    out.add(full)
                elif base in mods:
                    out.add(base)
    out.discard(module)
    return out


def import_graph(mods: Dict[str, str]) -> Dict[str, Set[str]]:
    """Module → the modules of ``mods`` (name → path) it imports."""
    edges = {}
    for m, path in mods.items():
        with open(path) as f:
            edges[m] = imports_of(m, f.read(), path.endswith("__init__.py"), mods)
    return edges


def cycles(edges: Dict[str, Set[str]]) -> List[List[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on_stack: Set[str] = set()
    out: List[List[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(out)


# The layers, bottom first: a module imports from its own layer and those below, never from
# one above. A top-level module or package (with all its modules) sits in one layer. The
# root ``soijax`` imports nothing at module level (its names load on first use), so it is
# at the bottom, and any module may read ``soijax.__version__``; so is ``viz``, plain
# matplotlib that the tasks' figures use.
LAYERS = (
    ("soijax", "config", "fileio", "faults", "device", "graph", "costs", "constraints", "distributed", "scene", "viz"),
    ("sim",),
    ("data", "perception"),
    ("models",),
    ("planning",),
    ("control",),
    ("tasks",),
    ("viewer",),
    ("cli", "cli_tools"),
)


def layer_of(module: str, layers=LAYERS) -> int:
    """Index in ``layers`` of ``module``'s top-level module or package (``soijax.a.b`` → ``a``)."""
    parts = module.split(".")
    name = parts[1] if len(parts) > 1 else parts[0]
    for i, names in enumerate(layers):
        if name in names:
            return i
    raise KeyError(f"{module} is in no layer: add {name!r} to LAYERS in tests/test_imports.py")


def upward(edges: Dict[str, Set[str]], layers=LAYERS) -> List[Tuple[str, str]]:
    """The edges ``(a, b)`` of ``edges`` where ``b`` is in a higher layer than ``a``, sorted."""
    return sorted((a, b) for a in edges for b in edges[a] if layer_of(b, layers) > layer_of(a, layers))


def describe(edges: Dict[str, Set[str]], comp: List[str]) -> str:
    return (
        "cycle: " + ", ".join(comp) + "".join(f"\n    {a} -> {sorted(e for e in edges[a] if e in comp)}" for a in comp)
    )


def test_graph_reads_every_kind_of_import():
    sources = {
        "p": "",
        "p.a": "import p.b\nimport os\n",
        "p.b": "def f():\n    from p import c\n",  # function-level, of a module: an edge to p.c
        "p.c": "from p import something\n",  # not a module: an edge to the package
        "p.d": "from .a import x\nfrom numpy import y\n",
    }
    edges = {m: imports_of(m, src, m == "p", sources) for m, src in sources.items()}
    assert edges == {"p": set(), "p.a": {"p.b"}, "p.b": {"p.c"}, "p.c": {"p"}, "p.d": {"p.a"}}
    assert cycles(edges) == []
    edges["p"].add("p.a")
    assert cycles(edges) == [["p", "p.a", "p.b", "p.c"]]


def test_no_import_cycles():
    edges = import_graph(modules())
    found = cycles(edges)
    for comp in found:
        print(describe(edges, comp))
    assert not found, "\n".join(describe(edges, c) for c in found)


def test_layer_check_finds_an_upward_import():
    sources = {
        "soijax": "",
        "soijax.config": "",
        "soijax.sim": "from soijax import config\n",
        "soijax.sim.env": "from soijax.sim import scene\n",
        "soijax.sim.scene": "def f():\n    from soijax.data import writer\n",  # function-level, up a layer
        "soijax.data": "",
        "soijax.data.writer": "from soijax.sim import env\nimport soijax\n",
    }
    packages = {"soijax", "soijax.sim", "soijax.data"}
    edges = {m: imports_of(m, src, m in packages, sources) for m, src in sources.items()}
    assert upward(edges) == [("soijax.sim.scene", "soijax.data.writer")]
    edges["soijax.sim.scene"].discard("soijax.data.writer")
    assert upward(edges) == []
    edges["soijax.config"].add("soijax")  # the root is in the bottom layer: not an upward edge
    assert upward(edges) == []
    edges["soijax"].add("soijax.sim")
    assert upward(edges) == [("soijax", "soijax.sim")]
    with pytest.raises(KeyError, match="'newthing'"):
        layer_of("soijax.newthing.a")


def test_every_module_has_a_layer():
    names = [n for layer in LAYERS for n in layer]
    assert len(names) == len(set(names))
    for m in modules():
        layer_of(m)


def test_no_import_runs_up_a_layer():
    found = upward(import_graph(modules()))
    names = {i: "/".join(layer) for i, layer in enumerate(LAYERS)}
    assert not found, "imports that run up a layer:\n" + "\n".join(
        f"    {a} ({names[layer_of(a)]}) -> {b} ({names[layer_of(b)]})" for a, b in found
    )
