"""Atomic file writes, and the one versioned msgpack container soijax's binary files use.

A file is written to a temporary sibling ``.<name>.<random>.tmp``, flushed, then renamed
over ``path``: a reader sees the old file or the new one, never part of one, and a kill
mid-write leaves only the temporary file, which :mod:`soijax.data` removes on resume.
:func:`check_writable` checks output locations before a command starts its work, so an
unwritable or full location is an :class:`OutputError` naming the path and the fix before
minutes of compute are spent; :func:`atomic_write` turns ``ENOSPC``, ``EDQUOT``, ``EROFS``
and ``EACCES`` into the same error, leaving the old file and no temporary behind.
Checkpoints and the training-resume state are msgpack maps ``{"format": kind, "version":
n, "payload": ...}`` whose arrays are restored bit-exactly.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable, Sequence

from soijax import faults


class OutputError(OSError, ValueError):
    """An output location soijax cannot write: read-only, not a directory, or out of space.

    An ``OSError`` (what it is) and a ``ValueError`` (so the command line prints its one-line
    message and exits 2, as for any bad argument).
    """


# write errors that are the location's fault, not soijax's: each gets a message with its fix
_WRITE_ERRNOS = {
    errno.ENOSPC: "the file system is full",
    errno.EDQUOT: "the disk quota is exceeded",
    errno.EROFS: "the file system is read-only",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
}

# room kept free beyond a command's own estimate (the estimate ignores file-format overhead,
# temporary copies and whatever else writes to the same disk meanwhile)
MARGIN_BYTES = 16 << 20


def _mb(n: float) -> str:
    return f"{n / 1e6:.1f} MB" if n < 1e9 else f"{n / 1e9:.2f} GB"


def _existing_dir(path: Path) -> Path:
    """``path`` if it is a directory, else its nearest existing ancestor (where ``makedirs`` writes)."""
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_writable(path, need_bytes: int = 0, what: str = "output") -> Path:
    """Check, before any work, that ``path`` (a directory, made if missing) can take ``need_bytes``.

    ``path`` need not exist: its nearest existing ancestor is checked. A probe file is
    created and removed there (permission bits say nothing for root or read-only mounts),
    and the free space must exceed ``need_bytes`` plus :data:`MARGIN_BYTES`. ``what``
    names the output in messages. Returns the directory checked; raises
    :class:`OutputError`.
    """
    path = Path(path)
    base = _existing_dir(path)
    if not base.is_dir():
        raise OutputError(f"cannot write the {what} to {path}: {base} is not a directory; choose another output path")
    if not os.access(base, os.W_OK | os.X_OK):
        raise OutputError(
            f"cannot write the {what} to {path}: {base} is not writable; choose a writable output "
            f"directory or fix its permissions"
        )
    try:
        fd, probe = tempfile.mkstemp(prefix=".soijax-write-check.", suffix=".tmp", dir=base)
        os.close(fd)
        os.remove(probe)
    except OSError as e:
        reason = _WRITE_ERRNOS.get(e.errno, e.strerror or type(e).__name__)
        raise OutputError(
            f"cannot write the {what} to {path}: {reason} ({base}); choose a writable output "
            f"directory or fix its permissions"
        ) from e
    free = shutil.disk_usage(base).free
    if free < need_bytes + MARGIN_BYTES:
        raise OutputError(
            f"not enough free disk space for the {what} at {path}: about {_mb(need_bytes)} to write "
            f"(+ {_mb(MARGIN_BYTES)} margin), {_mb(free)} free on {base}'s file system; free some "
            f"space or choose another output directory"
        )
    return base


def write_failed(path, e: OSError) -> OSError:
    """The error to raise for ``e``, an ``OSError`` met writing ``path``: an :class:`OutputError`
    naming the path and the fix when the location is at fault (full, read-only, forbidden),
    else ``e`` itself."""
    if isinstance(e, OutputError) or e.errno not in _WRITE_ERRNOS:
        return e
    fix = (
        "free some space and run the same command again (it resumes)"
        if e.errno in (errno.ENOSPC, errno.EDQUOT)
        else "choose a writable output location and run the command again"
    )
    return OutputError(f"could not write {path}: {_WRITE_ERRNOS[e.errno]}; {fix}")


def raise_write_error(path, e: OSError):
    """Raise :func:`write_failed`'s error for ``e`` (chained to it), or ``e`` itself."""
    err = write_failed(path, e)
    if err is e:
        raise e
    raise err from e


def atomic_write(path, write: Callable[[BinaryIO], object]) -> None:
    """Write ``path`` atomically; ``write(f)`` fills the binary file ``f``.

    Raises:
      OutputError: the location is full, read-only or forbidden (:func:`write_failed`);
        ``path`` keeps its old content.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=directory)
    except OSError as e:
        raise_write_error(path, e)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        faults.checkpoint("fileio.write")  # the temporary file whole on disk, not yet renamed
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        if isinstance(e, OSError):
            raise_write_error(path, e)
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    atomic_write(path, lambda f: f.write(data))


class UnsupportedVersion(ValueError):
    """A file of the right kind in a version this soijax does not read.

    Attributes: ``path``, ``kind`` (format name), ``found`` (its version), ``supported``.
    """

    def __init__(self, path, kind: str, found, supported: Sequence[int], what: str):
        self.path, self.kind, self.found, self.supported = Path(path), kind, found, tuple(supported)
        newer = isinstance(found, int) and found > max(self.supported)
        fix = (
            "it was written by a newer soijax: upgrade soijax to read it"
            if newer
            else "it was written by an older soijax: make it again with this one"
        )
        super().__init__(
            f"{path}: {what} version {found} is not supported (this soijax reads version "
            f"{', '.join(map(str, self.supported))}); {fix}"
        )


_MAGIC = (
    (b"\x89PNG", "a PNG image"),
    (b"GIF8", "a GIF image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"\x93NUMPY", "a NumPy .npy array"),
    (b"PK\x03\x04", "a zip archive (a NumPy .npz?)"),
    (b"\x1f\x8b", "gzip-compressed"),
    (b"%PDF", "a PDF document"),
)


def looks_like(data: bytes) -> str:
    """What a file of another format seems to be from its first bytes (``""``: can't tell), for messages."""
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

    ``what`` names the file in messages (default ``kind``); ``fix`` ends the message of a
    file that is not one. Arrays come back as NumPy. Raises FileNotFoundError, ValueError
    (truncated, corrupted or another kind) and :class:`UnsupportedVersion` (not in ``versions``).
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
