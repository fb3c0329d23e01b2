"""The share of ``soijax/``'s lines that are docstrings, per module and in all (:mod:`soijax.tasks.docstrings`).

python scripts/docstring_share.py            # the table, largest share first
python scripts/docstring_share.py --max 0.22 # exit 1 if the package's share is above 22 %
"""

from __future__ import annotations

import argparse
import sys

from soijax.tasks.docstrings import share_table, shares


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max", type=float, default=None, help="fail if the package's share is above this fraction")
    args = ap.parse_args(argv)
    found = shares()
    print(share_table(found))
    d, n = sum(v[0] for v in found.values()), sum(v[1] for v in found.values())
    return 1 if args.max is not None and d / n > args.max else 0


if __name__ == "__main__":
    sys.exit(main())
