"""Atomic file writes, for everything soijax writes that a kill must not leave half-written.

A file is written to a temporary sibling ``.<name>.<random>.tmp`` in the same
directory, flushed to disk, then renamed over ``path``: a reader sees the old file or
the new one, never a part of it. A kill mid-write leaves only the temporary file,
which :mod:`soijax.data.dataset` recognises and removes when it resumes.
"""

from __future__ import annotations

import os
import tempfile
from typing import BinaryIO, Callable


def atomic_write(path, write: Callable[[BinaryIO], object]) -> None:
    """Write ``path`` atomically; ``write(f)`` fills the binary file ``f``."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    atomic_write(path, lambda f: f.write(data))
