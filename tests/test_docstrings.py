"""soijax/'s docstrings stay a small share of its lines, and no module of it grows past 600 lines.

Docstrings say what the code does and why; measurements live in benchmarks/RESULTS.md and
history in CHANGELOG.md (`python scripts/docstring_share.py` prints the share per module).
"""

import functools

from soijax.tasks.docstrings import docstring_lines, shares

MAX_SHARE = 0.22  # of soijax/'s lines that are docstrings
MAX_LINES = 600  # per module


def test_docstring_lines_counts_docstrings_only():
    source = '''"""A module
docstring."""

x = "not a docstring"


def f():
    """One line."""
    return """not one either"""


class C:
    """Two
    lines."""

    def g(self):
        pass
'''
    assert docstring_lines(source) == 2 + 1 + 2


@functools.cache
def _shares():
    return shares()


def test_docstring_share_of_the_package():
    shares = _shares()
    doc = sum(d for d, _ in shares.values())
    lines = sum(n for _, n in shares.values())
    worst = sorted(shares, key=lambda m: -shares[m][0])[:5]
    assert doc / lines <= MAX_SHARE, (
        f"{doc} of soijax/'s {lines} lines are docstrings ({doc / lines:.1%} > {MAX_SHARE:.0%}); "
        f"the most docstring lines: {worst}"
    )


def test_no_module_over_600_lines():
    shares = _shares()
    long = {m: n for m, (_, n) in shares.items() if n > MAX_LINES}
    assert not long, f"modules of soijax/ over {MAX_LINES} lines: {long}"
