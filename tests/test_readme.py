"""The README against the code: the demo prints the numbers the README gives, every results
table is what ``scripts/readme_tables.py`` makes from the committed results, and the versions
it names are the lock's, which ``pyproject.toml``'s ranges admit."""

import re
from pathlib import Path

import pytest

from soijax.tasks import readme as rt

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
LOCKS = {v: ROOT / "requirements" / f"lock-py{v}.txt" for v in ("3.11", "3.12")}


def _locked(path: Path) -> dict:
    return dict(re.findall(r"(?m)^([A-Za-z0-9_.-]+)==([^ \\\n]+)", path.read_text()))


def test_the_default_demo_prints_the_readmes_numbers(readme_demo):
    """``soijax demo`` exactly as the README runs it (its embedded defaults), with the locked
    versions: the initial and final distances printed to 0.01 cm are the README's. The
    demo's actions are the same bit for bit from run to run (tests/test_determinism.py), so
    any change here is a change of the code, the model or a dependency: then rerun the demo
    and update the README's sentence."""
    want = re.search(r"it servoes (\d+\.\d\d) cm → (\d+\.\d\d) cm", README)
    assert want, "the README no longer says what the demo servoes ('it servoes X cm → Y cm')"
    code, out, png, _ = readme_demo  # ``soijax demo --demo.out PNG --strict``, run once for the suite (conftest.py)
    assert code == 0
    assert "SUCCESS" in out
    assert png.stat().st_size > 10_000
    assert png.with_suffix(".gif").stat().st_size > 10_000
    got = re.search(r"initial (\d+\.\d\d) cm, final (\d+\.\d\d) cm", out)
    assert got, out
    # the numbers are the hybrid metric in cm, and the final one is below the 5 cm threshold
    assert float(got[2]) < 5.0 < float(got[1])
    assert (got[1], got[2]) == (want[1], want[2]), (
        f"the demo servoes {got[1]} cm → {got[2]} cm, the README says {want[1]} cm → {want[2]} cm"
    )


def test_every_results_table_is_made_from_the_committed_results():
    stale = rt.differences(README, rt.render(README))
    assert not stale, f"README sections that differ from the results: {stale}; run python scripts/readme_tables.py"


def test_a_changed_result_is_a_stale_table(tmp_path):
    """The check can fail: one number changed in a committed table file shows up."""
    import json
    import shutil

    root = tmp_path / "repo"
    shutil.copytree(
        ROOT / "experiments" / "results" / "manipulation", root / "experiments" / "results" / "manipulation"
    )
    (root / "benchmarks").mkdir()
    shutil.copy(ROOT / "benchmarks" / "RESULTS.md", root / "benchmarks" / "RESULTS.md")
    assert rt.render(README, root) == rt.render(README)
    path = root / rt.MANIPULATION.relative_to(ROOT) / "servo.json"
    table = json.loads(path.read_text())
    hem = next(c for c in table["methods"]["gnn"]["cases"] if c["object"] == "hem")
    hem["summary"]["mean_cm"] += 0.01
    path.write_text(json.dumps(table))
    assert rt.differences(README, rt.render(README, root)) == ["## Manipulation results"]


def test_a_sections_later_note_table_is_not_copied():
    text = "## A\n\n| a |\n|---|\n| 1 |\n\n### note\n\n| bound |\n|---|\n| 2 |\n## B\n\n| b |\n"
    assert rt.tables(text) == [("A", "| a |\n|---|\n| 1 |"), ("B", "| b |")]


def test_the_two_locks_hold_the_same_versions_inside_pyprojects_ranges():
    from packaging.requirements import Requirement

    tomllib = pytest.importorskip("tomllib")
    locks = {v: _locked(p) for v, p in LOCKS.items()}
    assert locks["3.11"] == locks["3.12"], "lock-py3.11.txt and lock-py3.12.txt disagree: run bash scripts/lock.sh"
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = project["dependencies"] + [r for r in project["optional-dependencies"]["test"] if "soijax" not in r]
    reqs += project["optional-dependencies"]["viewer"]
    norm = lambda n: re.sub(r"[-_.]+", "-", n).lower()  # noqa: E731
    locked = {norm(k): v for k, v in locks["3.11"].items()}
    for line in reqs:
        r = Requirement(line)
        assert norm(r.name) in locked, f"{r.name} is required but not locked"
        assert r.specifier.contains(locked[norm(r.name)]), f"locked {r.name} {locked[norm(r.name)]} outside {r}"
    for text in LOCKS.values():
        assert all(
            "--hash=sha256:" in block for block in re.split(r"(?m)^(?=[A-Za-z])", text.read_text()) if "==" in block
        ), "every locked package carries its hashes"


def test_the_readme_names_the_locked_versions_and_the_venv_holds_them():
    import importlib.metadata as md

    locked = _locked(LOCKS["3.11"])
    for name in ("jax", "mujoco", "flax", "optax", "ott-jax"):
        assert f"{name} {locked[name]}" in README, f"the README does not name the locked {name} {locked[name]}"
        assert md.version(name) == locked[name], f"installed {name} {md.version(name)}, locked {locked[name]}"
