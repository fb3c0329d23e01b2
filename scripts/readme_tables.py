"""Rebuild the README's results tables from the committed results (:mod:`soijax.tasks.readme`).

python scripts/readme_tables.py           # rewrite README.md
python scripts/readme_tables.py --check   # exit 1, naming each table that differs
"""

from __future__ import annotations

import sys

from soijax.tasks.readme import ROOT, differences, render


def main(argv: list[str]) -> int:
    path = ROOT / "README.md"
    old = path.read_text()
    new = render(old)
    if "--check" in argv:
        stale = differences(old, new)
        for heading in stale:
            print(f"README.md: {heading.lstrip('# ')!r} differs from the committed results")
        return 1 if stale else 0
    path.write_text(new)
    print(f"README.md: the manipulation table and {new.count(chr(10) + '### ')} benchmark tables")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
