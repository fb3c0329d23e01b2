"""The perception methods by name, GPS (the paper's) and LPS (the baseline), and RGB-D frames on disk.

A frames file is one ``.npz`` (:func:`save_frames`, :func:`load_frames`; what ``soijax
perceive`` reads and ``--save-frames`` writes), in the conventions of :mod:`soijax.sim.cameras`:

* ``rgb`` uint8 (V, H, W, 3): the V views' colour images;
* ``depth`` float (V, H, W): metric z-depth, m (0 or NaN: no return);
* ``K`` float (V, 3, 3) or (3, 3): pinhole intrinsics (OpenCV: pixel centres at integers);
* ``T_world_cam`` float (V, 4, 4): camera-to-world poses (OpenCV axes: x right, y down, z forward);
* ``grippers`` float (2, 4), optional: gripper poses (x, y, z, yaw), which order the handles
  and stand in for unseen ones;
* ``particles`` float (n, 3), optional: reference particles, to report the perceived ones' error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from soijax.perception.gps import Perception, PerceptionConfig, as_views, checked_views, global_particle_sampling
from soijax.perception.lps import local_particle_sampling
from soijax.perception.stages import PerceptionError

METHODS = {"gps": global_particle_sampling, "lps": local_particle_sampling}
FRAME_ARRAYS = ("rgb", "depth", "K", "T_world_cam")


def perceive(views, config: PerceptionConfig = PerceptionConfig(), method: str = "gps", grippers=None) -> Perception:
    """SOI particles from ``views`` by ``method`` (``"gps"`` or ``"lps"``)."""
    try:
        fn = METHODS[method]
    except KeyError:
        raise ValueError(f"unknown perception method {method!r} (want one of {sorted(METHODS)})") from None
    return fn(views, config, grippers)


def save_frames(path, frames, grippers=None, particles=None) -> Path:
    """Write ``frames`` (:class:`~soijax.sim.cameras.Frame` s or ``(rgb, depth, K, T_world_cam)``
    tuples) to the ``.npz`` of the module docstring, with the optional ``grippers`` (2, 4)
    and reference ``particles`` (n, 3); written atomically. Returns the path."""
    import io

    from soijax.fileio import atomic_write_bytes

    views = [(f.rgb, f.depth, f.K, f.T_world_cam) if hasattr(f, "rgb") else tuple(f) for f in frames]
    arrays = {
        "rgb": np.stack([np.asarray(v[0], np.uint8) for v in views]),
        "depth": np.stack([np.asarray(v[1], np.float32) for v in views]),
        "K": np.stack([np.asarray(v[2], np.float64) for v in views]),
        "T_world_cam": np.stack([np.asarray(v[3], np.float64) for v in views]),
    }
    for name, value in (("grippers", grippers), ("particles", particles)):
        if value is not None:
            arrays[name] = np.asarray(value, np.float64)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _extra(data, path, name: str, shape: tuple):
    """Optional array ``name`` of ``data``: None if absent, else finite and of ``shape`` (-1: any length)."""
    if name not in data.files:
        return None
    a = np.asarray(data[name])
    if a.ndim != len(shape) or any(w != -1 and s != w for s, w in zip(a.shape, shape)) or a.dtype.kind not in "fiu":
        want = ", ".join("n" if w == -1 else str(w) for w in shape)
        raise PerceptionError(f"{path}: {name} must be a ({want}) array of numbers, got {a.shape} {a.dtype}")
    if not np.all(np.isfinite(a)):
        raise PerceptionError(f"{path}: {name} holds NaN or infinite values")
    return a.astype(np.float64)


def load_frames(path) -> tuple[list[tuple], dict]:
    """``(views, extras)`` of a frames ``.npz``: checked ``(rgb, depth, K, T_world_cam)`` tuples, and
    ``grippers`` / ``particles`` when the file has them.

    Raises FileNotFoundError, or :class:`PerceptionError` for a file that is not an ``.npz``
    or an array missing, of the wrong shape or type, or not finite where it must be.
    """
    from soijax.fileio import looks_like

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no frames file at {path}" + (" (it is a directory)" if path.is_dir() else ""))
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, EOFError, ValueError) as e:
        with open(path, "rb") as f:
            kind = looks_like(f.read(4096))
        raise PerceptionError(
            f"{path} is not a frames .npz ({f'it is {kind}' if kind else type(e).__name__}); "
            f"write one with numpy.savez(path, rgb=..., depth=..., K=..., T_world_cam=...) or "
            f"`soijax perceive --scene OBJ --save-frames PATH`"
        ) from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise PerceptionError(f"{path} is one array, not a frames .npz with {', '.join(FRAME_ARRAYS)}")
    missing = [k for k in FRAME_ARRAYS if k not in data.files]
    if missing:
        raise PerceptionError(
            f"{path} lacks {', '.join(missing)} (a frames .npz holds {', '.join(FRAME_ARRAYS)}; "
            f"it holds {', '.join(sorted(data.files)) or 'nothing'})"
        )
    try:
        views = as_views(*(data[k] for k in FRAME_ARRAYS))
        checked_views(views)  # every view's dtype, shapes and calibration, named by view
    except PerceptionError as e:
        raise PerceptionError(f"{path}: {e}") from None
    extras = {}
    for name, shape in (("grippers", (2, 4)), ("particles", (-1, 3))):
        a = _extra(data, path, name, shape)
        if a is not None:
            extras[name] = a
    return views, extras


__all__ = ["FRAME_ARRAYS", "METHODS", "load_frames", "perceive", "save_frames"]
