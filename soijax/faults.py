"""Deterministic fault injection: a kill at a named point of the work, for the kill tests.

The library calls :func:`checkpoint` at the points of :data:`POINTS` (right after a unit of
work is durably on disk, or mid-write). With ``SOIJAX_KILL_AT="POINT:N"`` (e.g.
``evaluate.chunk:1``) the process SIGKILLs itself the ``N``-th time (1-based) it reaches
``POINT``, so a test kills a run at an exact place instead of racing it. Unset (read once, at
import), :func:`checkpoint` does nothing; a malformed value is a ``ValueError`` naming the
variable, at the first point reached.
"""

from __future__ import annotations

import os
import signal

ENV = "SOIJAX_KILL_AT"

POINTS = {
    "generate.chunk": "a dataset chunk is on disk (soijax.data.writer.generate)",
    "train.epoch": "an epoch's resumable state is on disk (soijax.models.training.train)",
    "evaluate.chunk": "a chunk of trials is appended to the log (soijax.tasks.evaluation.evaluate)",
    "evaluate.append": "part of an append's text is in the log, the rest not yet: a torn last line",
    "fileio.write": "an atomic write's temporary file is on disk, not yet renamed over its path",
}


def parse(value: str) -> tuple[str, int]:
    """``(point, n)`` of a ``POINT:N`` value; ``ValueError`` (one line, naming the variable) if malformed."""
    point, _, n = value.strip().rpartition(":")
    if point in POINTS and n.isdigit() and int(n) >= 1:
        return point, int(n)
    raise ValueError(
        f"{ENV}={value!r} is not POINT:N (N >= 1, the N-th time POINT is reached; POINT one of {', '.join(POINTS)})"
    )


_VALUE = os.environ.get(ENV) or None
_hits = 0


def armed(point: str) -> bool:
    """Whether this process is set to be killed at ``point`` (a caller may then make the state
    in the middle of a write observable at that point)."""
    return _VALUE is not None and _VALUE.strip().rpartition(":")[0] == point


def checkpoint(point: str) -> None:
    """``point`` is reached: SIGKILL this process if it is the ``N``-th time of ``SOIJAX_KILL_AT``."""
    if _VALUE is None:
        return
    global _hits
    target, n = parse(_VALUE)
    if point not in POINTS:
        raise ValueError(f"soijax.faults.checkpoint: unknown point {point!r}")
    if point == target:
        _hits += 1
        if _hits == n:
            os.kill(os.getpid(), signal.SIGKILL)


__all__ = ["ENV", "POINTS", "armed", "checkpoint", "parse"]
