"""Atomic file writes, and the one versioned msgpack container soijax's binary files use.

A file is written to a temporary sibling ``.<name>.<random>.tmp`` in the same
directory, flushed to disk, then renamed over ``path``: a reader sees the old file or
the new one, never a part of it. A kill mid-write leaves only the temporary file,
which :mod:`soijax.data` recognises and removes when it resumes.

Checkpoints and the training-resume state are msgpack maps ``{"format": kind,
"version": n, "payload": ...}`` (:func:`write_msgpack` / :func:`read_msgpack`): arrays
in the payload (any pytree of dicts, lists, strings, numbers and NumPy arrays) are
restored bit-exactly, and a reader names what is wrong with a file it refuses.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable, Sequence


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


class UnsupportedVersion(ValueError):
    """A file of the right kind in a version this soijax does not read.

    Attributes:
      path, kind: the file and its format name.
      found: the version in the file.
      supported: the versions this soijax reads.
    """

    def __init__(self, path, kind: str, found, supported: Sequence[int], what: str):
        self.path, self.kind, self.found, self.supported = Path(path), kind, found, tuple(supported)
        newer = isinstance(found, int) and found > max(self.supported)
        fix = ("it was written by a newer soijax: upgrade soijax to read it" if newer else
               "it was written by an older soijax: make it again with this one")
        super().__init__(f"{path}: {what} version {found} is not supported (this soijax reads version "
                         f"{', '.join(map(str, self.supported))}); {fix}")


_MAGIC = ((b"\x89PNG", "a PNG image"), (b"GIF8", "a GIF image"), (b"\xff\xd8\xff", "a JPEG image"),
          (b"\x93NUMPY", "a NumPy .npy array"), (b"PK\x03\x04", "a zip archive (a NumPy .npz?)"),
          (b"\x1f\x8b", "gzip-compressed"), (b"%PDF", "a PDF document"))


def looks_like(data: bytes) -> str:
    """What a file of other format seems to be, from its first bytes (``""``: can't tell).

    For messages that name the mistake: an image or an array passed where soijax wants
    one of its own files.
    """
    if not data:
        return "empty (0 bytes)"
    for magic, name in _MAGIC:
        if data.startswith(magic):
            return name
    # soijax's msgpack files start with a map's byte (0x80-0x8f, 0xde, 0xdf), never with text
    head = data[:512]
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return ""
    if text.lstrip()[:1] in ("{", "["):
        return "JSON text"
    return "a text file" if all(c.isprintable() or c in "\n\r\t" for c in text) else ""


def write_msgpack(path, kind: str, version: int, payload: Any) -> Path:
    """Write ``payload`` atomically as a ``kind`` file of ``version``; returns the path.

    ``payload``: a pytree of dicts (string keys), lists, strings, numbers, None and
    NumPy / JAX arrays (stored with their dtype and shape).
    """
    from flax import serialization

    path = Path(path)
    state = {"format": kind, "version": int(version), "payload": payload}
    atomic_write_bytes(path, serialization.msgpack_serialize(state))
    return path


def read_msgpack(path, kind: str, versions: Sequence[int], what: str = "", fix: str = "") -> Any:
    """The payload of the ``kind`` file at ``path`` written by :func:`write_msgpack`.

    ``what`` names the file in messages (default ``kind``); ``fix``, if given, ends the
    message of a file that is not one (what to pass instead). Arrays come back as NumPy.

    Raises:
      FileNotFoundError: no file at ``path``.
      ValueError: a truncated or corrupted file, or one of another kind.
      UnsupportedVersion: (a ValueError) the file's version is not in ``versions``.
    """
    from flax import serialization

    path = Path(path)
    what = what or kind
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {path}" + (" (it is a directory)" if path.is_dir() else ""))
    data = path.read_bytes()
    tail = f"; {fix}" if fix else ""
    foreign = looks_like(data) if data else ""  # an empty file is a write cut short, not another kind
    if foreign:  # say what it is: the likeliest mistake is passing another file
        raise ValueError(f"{path} is not a {what}: it is {foreign}{tail}")
    try:
        state = serialization.msgpack_restore(data)
    except Exception as e:  # msgpack raises several types on truncated input
        why = "the file is empty" if not data else f"{type(e).__name__}: {e}"
        raise ValueError(f"{path} is not a readable {what} (truncated or corrupted: {why}){tail}") from e
    found = state.get("format") if isinstance(state, dict) else None
    if found != kind:
        tag = f"its format is {found!r}" if isinstance(found, str) else "it carries no soijax format tag"
        raise ValueError(f"{path} is not a {what}: {tag}, a {what} is {kind!r}{tail}")
    if state.get("version") not in tuple(versions):
        raise UnsupportedVersion(path, kind, state.get("version"), versions, what)
    if "payload" not in state:
        raise ValueError(f"{path}: damaged {what} (no payload)")
    return state["payload"]
