"""The README's layout section lists every module of the package, and nothing that is gone."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _layout_block() -> str:
    text = (ROOT / "README.md").read_text()
    start = text.index("## Layout")
    body = text[start:]
    return body[body.index("```") + 3 : body.index("```", body.index("```") + 3)]


def test_readme_layout_lists_every_module():
    block = _layout_block()
    listed = set(re.findall(r"^\s+([\w/]+\.py)\b", block, flags=re.M))
    modules = {
        p.relative_to(ROOT / "soijax").as_posix()
        for p in (ROOT / "soijax").rglob("*.py")
        if p.name != "__init__.py" or p.parent == ROOT / "soijax"
    }
    # the layout names soijax/ modules by their path inside the package, others by their folder
    scripts = {p.relative_to(ROOT).as_posix() for d in ("experiments", "benchmarks") for p in (ROOT / d).glob("*.py")}
    missing = sorted(m for m in modules if m not in listed)
    assert not missing, f"modules missing from the README's layout: {missing}"
    gone = sorted(m for m in listed if "/" in m and m not in modules and m.split("/")[0] not in ("scripts",))
    assert not gone, f"the README's layout lists modules that do not exist: {gone}"
    named_scripts = {m for m in listed if "/" not in m}
    unlisted = sorted(s for s in scripts if Path(s).name not in named_scripts)
    assert not unlisted, f"scripts missing from the README's layout: {unlisted}"
