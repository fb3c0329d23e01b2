"""The README's Python examples run as written.

Every fenced ``python`` block of README.md runs, top to bottom, in a fresh namespace of
one interpreter (so the blocks may not lean on each other), from a scratch directory.
"""

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import pytest

ROOT = Path(__file__).resolve().parent.parent

RUNNER = textwrap.dedent(
    """
    import json, sys, traceback
    blocks = json.load(open(sys.argv[1]))
    out = []
    for i, code in enumerate(blocks):
        try:
            exec(compile(code, f"README.md python block {i}", "exec"), {"__name__": "__readme__"})
            out.append(None)
        except BaseException:
            out.append(traceback.format_exc())
    json.dump(out, open(sys.argv[2], "w"))
    """
)


def python_blocks(text: str) -> list[str]:
    """The bodies of the fenced ``python`` blocks of a markdown text."""
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.M | re.S)


BLOCKS = python_blocks((ROOT / "README.md").read_text())


def test_the_readme_has_examples():
    assert len(BLOCKS) >= 3, "the README's Python API section should show at least three examples"


def test_block_extraction_can_fail():
    assert python_blocks("```python\nx = 1\n```\n```bash\nls\n```\n") == ["x = 1\n"]


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme")
    (d / "blocks.json").write_text(json.dumps(BLOCKS))
    (d / "runner.py").write_text(RUNNER)
    # the suite's persistent compile cache (conftest.py), so a solve the demo's test compiled is reused;
    # the examples' own code is as the README has it
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir)
    r = subprocess.run(
        [sys.executable, str(d / "runner.py"), str(d / "blocks.json"), str(d / "out.json")],
        cwd=d,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-4000:]
    return json.loads((d / "out.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("i", range(len(BLOCKS)))
def test_readme_example_runs(outcomes, i):
    assert outcomes[i] is None, f"README python block {i}:\n{BLOCKS[i]}\nfailed:\n{outcomes[i]}"
