"""The on-disk dataset format ("soijax-dataset", version 3): its files, metadata and chunks.

A directory holding::

    meta.json
    episodes_00000.npz
    episodes_00001.npz
    ...

Frames and actions. An episode has ``A = actions_per_episode`` actions and
``F = A · fpa + 1`` frames, ``fpa = frames_per_action``: an action's
``T = move_steps + settle_steps`` physics steps are split into ``fpa`` chunks, a frame
recorded after each at step ``floor(j · T / fpa)``, ``j = 1 .. fpa``
(:func:`soijax.sim.scene.frame_boundaries`). Action ``k`` takes frame
``action_frame[k] = k · fpa`` to ``(k + 1) · fpa``; frame 0 is the rest state. With
``fpa = 1`` (the default) every frame is an action boundary, as in version 1; the
paper's data is 600 episodes of 20 actions at 6 frames per action (121 frames).
:meth:`soijax.data.Dataset.action_frames` gives the action boundaries that dynamics
training uses. Every array of a frame is read from that frame's saved ``state``, so
that ``HostLoop.set_state(state)`` reproduces the frame.

``meta.json`` (UTF-8 JSON object):

* ``format``: ``"soijax-dataset"``; ``version``: ``3`` (version 2, without ``physics``,
  loads with every episode in the scene's physics; version 1, without states, frames per
  action or observations, as ``frames_per_action = 1``);
* ``physics_fields``: the :class:`~soijax.scene.LoopParams` fields of a ``physics`` row
  (:data:`PHYSICS_FIELDS`);
* ``n_episodes`` (E_total), ``n_frames`` (F), ``n_particles`` (N), ``n_actions`` (A),
  ``frames_per_action`` (fpa), ``action_frame`` (A ints: ``k · fpa``),
  ``frame_steps`` (fpa ints: the physics step into its action of each frame);
* ``state_size`` (S) and ``state_layout``: name → ``[start, stop)`` of ``qpos``,
  ``qvel``, ``mocap_pos`` (2 × 3, flattened) and ``mocap_quat`` (2 × 4) in a state
  vector: :func:`soijax.sim.scene.state_layout`, the layout of
  :meth:`soijax.sim.host.HostLoop.state`;
* ``cameras``: the rig of ``config.cameras`` (:func:`soijax.sim.cameras.camera_rig`),
  one ``{"name", "width", "height", "K", "T_world_cam"}`` per view (OpenCV
  conventions, see :mod:`soijax.sim.cameras`), written whether or not images are stored;
  ``observations``: ``null``, or ``{"camera_every", "obs_frame", "n_views", "height",
  "width", "depth_dtype"}`` when images are stored;
* ``config``: the full :class:`~soijax.data.GenerateConfig` as nested dicts
  (``dataclasses.asdict``: ``loop``, ``sim``, ``bounds``, ``policy``, ``cameras`` are dicts);
* ``scene``: the :class:`~soijax.scene.SceneSpec` the episodes are made in
  (``SceneSpec.to_dict``: ``loop``, ``sim``, ``bounds`` as dicts, ``n_particles``,
  ``object``), the typed answer to "which scene is this"; datasets written before it
  lack it, and :attr:`soijax.data.Dataset.scene` then derives it from ``config``;
* ``arrays``: name → ``{"dtype", "shape"}`` (symbolic shape per chunk, see below);
* ``backend``: the physics that ran (``"mjx"`` or ``"mujoco"``), and for MJX
  ``vmap_width``; ``devices`` when MJX was sharded over several devices and
  ``processes`` for a multi-process run (informational: the arrays do not depend on them);
* ``created``: ISO-8601 UTC time the run started; ``soijax_version``: package version or
  ``null``; ``complete``: ``false`` while generating, ``true`` once every chunk is written;
* when complete, ``chunks``: a list of ``{"file", "first_episode", "n_episodes"}``.

``meta.json`` is written first (``complete: false``) and rewritten at the end
(``complete: true``); both writes are atomic.

Chunk ``episodes_KKKKK.npz`` (``numpy.savez``, uncompressed) holds the contiguous block
of episodes ``[K·batch_size, min((K+1)·batch_size, n_episodes))``; with E episodes in
the chunk its arrays are:

=================  =========  ====================  ==============================================
name               dtype      shape                 meaning
=================  =========  ====================  ==============================================
``particles``      float32    (E, F, N, 3)          points evenly spaced along the loop, world, m
``grippers``       float32    (E, F, 2, 4)          gripper poses ``(x, y, z, yaw)``, m and rad
``handles``        float32    (E, F, 2, 3)          centres of the two handle links, m
``actions``        float32    (E, A, 8)             action ``k`` takes frame ``k·fpa`` to frame
                                                    ``(k+1)·fpa``: ``(dx, dy, dz, drz)`` of arm
                                                    0 then arm 1
``residual``       float32    (E, F, 2)             gap at the two closing connects, m
``state``          float64    (E, F, S)             full physics state (qpos, qvel, mocap_pos,
                                                    mocap_quat), ``HostLoop.state()`` layout;
                                                    the MJX backend's float32 values widened
``episode_index``  int64      (E,)                  global index of each episode
``physics``        float64    (E, P)                the :data:`PHYSICS_FIELDS` values each
                                                    episode was simulated with (its
                                                    ``LoopParams``, :meth:`GenerateConfig.episode_loop`)
``rgb``            uint8      (E, F_obs, V, H, W, 3) only with ``camera_every > 0``: the V = 4
                                                    views at frames ``obs_frame``
``depth``          float16    (E, F_obs, V, H, W)   noisy metric z-depth as the sensor gives it
                                                    (m, 0: no return), see below
``obs_frame``      int64      (F_obs,)              the frames observed: ``0, k, 2k, ... < F``
=================  =========  ====================  ==============================================

Camera observations. ``GenerateConfig.camera_every = k > 0`` renders the V views of
``GenerateConfig.cameras`` at every k-th frame, on the C MuJoCo backend only. The depth
is the sensor's (:func:`soijax.sim.cameras.apply_depth_noise` on the sub-stream
:func:`soijax.data.host.noise_stream`, reproducible), stored as float16 (its spacing,
0.5 mm below 1 m and 1 mm to 2 m, is under the noise). The default is no images: they
dwarf everything else (sizes in ``benchmarks/RESULTS.md``), and
:func:`soijax.data.render_observations` renders any frame from its saved state,
bit-identical to what ``camera_every`` would have stored. With images, a chunk of
``batch_size`` episodes is built in memory: keep ``batch_size`` small.

Each chunk is written to a temporary file in the same directory and moved into place
with ``os.replace`` (:func:`soijax.fileio.atomic_write`), so a killed run never leaves
a partial ``episodes_*.npz``; :mod:`soijax.data.writer` resumes such a run.

This module holds the names, the schema, ``meta.json``, reading a chunk (with every
check above) and writing one; :mod:`soijax.data.writer` and :mod:`soijax.data.reader`
build on it.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import re
import sys
import zipfile
from typing import Any, Dict, NamedTuple, Optional, Tuple

import numpy as np

from soijax.data.config import GenerateConfig, config_to_dict
from soijax.fileio import atomic_write, atomic_write_bytes
from soijax.sim.cameras import CameraConfig, camera_rig
from soijax.sim.scene import frame_boundaries, state_layout, state_size

FORMAT_NAME = "soijax-dataset"
FORMAT_VERSION = 3
READ_VERSIONS = (1, 2, 3)  # versions load_dataset reads
META_FILE = "meta.json"
CHUNK_PATTERN = "episodes_{:05d}.npz"
CHUNK_RE = re.compile(r"^episodes_(\d{5,})\.npz$")
TMP_RE = re.compile(r"^\.episodes_(\d{5,})\.npz\..*\.tmp$")  # what soijax.fileio.atomic_write leaves if killed

# arrays of every chunk (``state`` absent from version 1, ``physics`` from versions 1-2), loaded by load_dataset
ARRAY_NAMES = ("particles", "grippers", "handles", "actions", "residual", "state", "episode_index", "physics")
# the LoopParams fields of a ``physics`` row, in order (those PhysicsRanges varies)
PHYSICS_FIELDS = ("bend_stiffness", "damping", "bend_friction", "mass", "table_friction", "table_below")
# arrays of chunks with camera observations; rgb and depth are read on demand (Dataset.observations)
OBS_ARRAY_NAMES = ("rgb", "depth", "obs_frame")
LAZY_ARRAY_NAMES = ("rgb", "depth")


class ChunkLayout(NamedTuple):
    """What every chunk of a dataset holds.

    Attributes:
      F, A, N: frames, actions and particles per episode.
      S: state size, ``None`` for version-1 datasets (no states).
      P: physics values per episode, ``None`` before version 3 (no ``physics``).
      obs: ``(obs_frame (F_obs,), V, H, W)`` when camera observations are stored, else ``None``.
    """

    F: int
    A: int
    N: int
    S: Optional[int] = None
    obs: Optional[Tuple[np.ndarray, int, int, int]] = None
    P: Optional[int] = None

    @property
    def names(self) -> Tuple[str, ...]:
        """The arrays of :data:`ARRAY_NAMES` a chunk of this layout holds."""
        absent = {"state": self.S is None, "physics": self.P is None}
        return tuple(k for k in ARRAY_NAMES if not absent.get(k, False))


def array_schema(camera_every: int = 0) -> Dict[str, Dict[str, Any]]:
    """``meta.json``'s ``arrays``: name → ``{"dtype", "shape"}`` with symbolic sizes."""
    schema = {
        "particles": {"dtype": "float32", "shape": ["E", "F", "N", 3]},
        "grippers": {"dtype": "float32", "shape": ["E", "F", 2, 4]},
        "handles": {"dtype": "float32", "shape": ["E", "F", 2, 3]},
        "actions": {"dtype": "float32", "shape": ["E", "A", 8]},
        "residual": {"dtype": "float32", "shape": ["E", "F", 2]},
        "state": {"dtype": "float64", "shape": ["E", "F", "S"]},
        "episode_index": {"dtype": "int64", "shape": ["E"]},
        "physics": {"dtype": "float64", "shape": ["E", len(PHYSICS_FIELDS)]},
    }
    if camera_every:
        schema.update(
            {
                "rgb": {"dtype": "uint8", "shape": ["E", "F_obs", "V", "H", "W", 3]},
                "depth": {"dtype": "float16", "shape": ["E", "F_obs", "V", "H", "W"]},
                "obs_frame": {"dtype": "int64", "shape": ["F_obs"]},
            }
        )
    return schema


def empty_arrays(layout: ChunkLayout) -> Dict[str, np.ndarray]:
    """Zero-episode arrays of ``layout`` (a dataset without chunks)."""
    F, A, N, S, P = layout.F, layout.A, layout.N, layout.S, layout.P
    empty = {
        "particles": np.zeros((0, F, N, 3), np.float32),
        "grippers": np.zeros((0, F, 2, 4), np.float32),
        "handles": np.zeros((0, F, 2, 3), np.float32),
        "actions": np.zeros((0, A, 8), np.float32),
        "residual": np.zeros((0, F, 2), np.float32),
        "state": np.zeros((0, F, S or 0), np.float64),
        "episode_index": np.zeros((0,), np.int64),
        "physics": np.zeros((0, P or 0), np.float64),
    }
    return {k: empty[k] for k in layout.names}


def physics_row(loop) -> np.ndarray:
    """(P,) float64: the :data:`PHYSICS_FIELDS` values of a :class:`~soijax.scene.LoopParams`."""
    return np.array([getattr(loop, k) for k in PHYSICS_FIELDS], np.float64)


def physics_loop(loop, row):
    """``loop`` with the :data:`PHYSICS_FIELDS` values of ``row`` (P,): an episode's :class:`LoopParams`."""
    return dataclasses.replace(loop, **{k: float(v) for k, v in zip(PHYSICS_FIELDS, np.asarray(row))})


def config_layout(config: GenerateConfig) -> ChunkLayout:
    """The layout of the chunks that ``config`` generates."""
    obs = None
    if config.camera_every:
        c = config.cameras
        obs = (config.obs_frame, len(c.azimuths), c.height, c.width)
    return ChunkLayout(
        int(config.n_frames),
        int(config.actions_per_episode),
        int(config.n_particles),
        int(state_size(config.loop)),
        obs,
        len(PHYSICS_FIELDS),
    )


def meta_layout(meta: Dict[str, Any], meta_path: str) -> ChunkLayout:
    """The layout a ``meta.json`` promises (``meta_path`` names it in errors)."""
    try:
        F, N = int(meta["n_frames"]), int(meta["n_particles"])
        fpa = int(meta.get("frames_per_action", 1))
        A = int(meta.get("n_actions", (F - 1) // fpa))
        S = int(meta["state_size"]) if meta.get("version", 1) >= 2 else None
        P = len(meta["physics_fields"]) if meta.get("version", 1) >= 3 else None
        obs = meta.get("observations")
        if obs:
            obs = (np.asarray(obs["obs_frame"], np.int64), int(obs["n_views"]), int(obs["height"]), int(obs["width"]))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{meta_path}: missing or bad sizes ({type(e).__name__}: {e})") from e
    if F != A * fpa + 1:
        raise ValueError(f"{meta_path}: n_frames {F} != n_actions {A} · frames_per_action {fpa} + 1")
    if P is not None and list(meta["physics_fields"]) != list(PHYSICS_FIELDS):
        raise ValueError(f"{meta_path}: physics_fields {meta['physics_fields']} != {list(PHYSICS_FIELDS)}")
    return ChunkLayout(F, A, N, S, obs or None, P)


def _soijax_version() -> Optional[str]:
    try:
        from importlib.metadata import version

        return version("soijax")
    except Exception:
        # not installed (run from a source tree): the package, imported before any of its
        # modules, has the version; looked up rather than imported, which would be a cycle
        return getattr(sys.modules.get("soijax"), "__version__", None)


def _rig_meta(cams: CameraConfig) -> list:
    return [
        {
            "name": c.name,
            "width": c.width,
            "height": c.height,
            "K": np.asarray(c.K).tolist(),
            "T_world_cam": np.asarray(c.T_world_cam).tolist(),
        }
        for c in camera_rig(cams)
    ]


def json_config(config: GenerateConfig) -> Dict[str, Any]:
    """``meta.json``'s ``config``: :func:`config_to_dict`, JSON-normalised (tuples become lists)."""
    return json.loads(json.dumps(config_to_dict(config)))


def build_meta(config: GenerateConfig, backend: str) -> Dict[str, Any]:
    """The ``meta.json`` of a run of ``config`` on ``backend`` as it starts (``complete: false``).

    The writer adds ``vmap_width`` / ``devices`` / ``processes``, then ``chunks``.
    """
    obs_frame = config.obs_frame
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "n_episodes": config.n_episodes,
        "n_frames": config.n_frames,
        "n_particles": config.n_particles,
        "n_actions": config.actions_per_episode,
        "frames_per_action": config.frames_per_action,
        "action_frame": config.action_frame.tolist(),
        "frame_steps": list(
            frame_boundaries(config.sim.move_steps + config.sim.settle_steps, config.frames_per_action)
        ),
        "state_size": state_size(config.loop),
        "state_layout": {k: list(v) for k, v in state_layout(config.loop).items()},
        "physics_fields": list(PHYSICS_FIELDS),
        "cameras": _rig_meta(config.cameras),
        "observations": None
        if not config.camera_every
        else {
            "camera_every": config.camera_every,
            "obs_frame": obs_frame.tolist(),
            "n_views": len(config.cameras.azimuths),
            "height": config.cameras.height,
            "width": config.cameras.width,
            "depth_dtype": "float16",
        },
        "config": json_config(config),
        "scene": json.loads(json.dumps(config.scene.to_dict())),
        "arrays": array_schema(config.camera_every),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "soijax_version": _soijax_version(),
        "complete": False,
        "backend": backend,
    }


def write_meta(path: str, meta: Dict[str, Any]) -> None:
    """Write ``meta.json`` atomically."""
    atomic_write_bytes(path, (json.dumps(meta, indent=2) + "\n").encode())


def read_meta(path: str) -> Dict[str, Any]:
    """The parsed ``meta.json`` of the dataset directory ``path``, format and version checked.

    Raises:
      FileNotFoundError: no such directory, or no ``meta.json`` in it.
      ValueError: unreadable JSON, another format, or a version not in :data:`READ_VERSIONS`.
    """
    if os.path.isfile(path):
        raise FileNotFoundError(
            f"{path!r} is a file, not a dataset: a dataset is the directory `soijax generate "
            f"DIR` writes ({META_FILE} and episodes_*.npz)"
        )
    if not os.path.isdir(path):
        raise FileNotFoundError(f"no dataset directory at {path!r}; make one with `soijax generate {path}`")
    meta_path = os.path.join(path, META_FILE)
    if not os.path.isfile(meta_path):
        raise FileNotFoundError(
            f"{path!r} is not a soijax dataset: it has no {META_FILE} (a dataset is the "
            f"directory `soijax generate DIR` writes)"
        )
    try:
        with open(meta_path) as f:
            meta = json.load(f)
    except ValueError as e:
        raise ValueError(f"unreadable {meta_path}: {e}") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        fmt = meta.get("format") if isinstance(meta, dict) else None
        raise ValueError(f"{meta_path}: format {fmt!r}, expected {FORMAT_NAME!r}")
    if meta.get("version") not in READ_VERSIONS:
        raise ValueError(f"{meta_path}: format version {meta.get('version')!r}, this code reads {READ_VERSIONS}")
    return meta


def chunk_files(path: str) -> list:
    """Sorted names of the chunk files in the directory ``path``."""
    return sorted(n for n in os.listdir(path) if CHUNK_RE.match(n))


def write_chunk(path: str, arrays: Dict[str, np.ndarray]) -> None:
    """Write one chunk atomically (``numpy.savez``, uncompressed)."""
    atomic_write(path, lambda f: np.savez(f, **arrays))


def _npy_header(zf: zipfile.ZipFile, name: str):
    """(shape, dtype) of member ``name`` of an npz, read from its header only."""
    with zf.open(name + ".npy") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    return tuple(shape), np.dtype(dtype)


def read_chunk(path: str, layout: ChunkLayout, expected_index=None) -> Dict[str, np.ndarray]:
    """Load and check one chunk (``rgb`` / ``depth`` checked from their headers, not
    loaded); ValueError naming the file on any problem."""
    name = os.path.basename(path)
    obs = layout.obs
    need = list(layout.names)
    if obs is not None:
        need += list(OBS_ARRAY_NAMES)
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            arrays = {k: np.asarray(z[k]) for k in z.files if k not in LAZY_ARRAY_NAMES}
        headers = {}
        if obs is not None:
            with zipfile.ZipFile(path) as zf:
                headers = {k: _npy_header(zf, k) for k in LAZY_ARRAY_NAMES if k in files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, OSError, ValueError, zlib.error, ...
        raise ValueError(f"corrupt chunk {name}: {type(e).__name__}: {e}") from e
    missing = [k for k in need if k not in files]
    if missing:
        raise ValueError(f"chunk {name} lacks arrays {missing}")

    E = arrays["episode_index"].shape[0] if arrays["episode_index"].ndim == 1 else -1
    F, A, N, S = layout.F, layout.A, layout.N, layout.S
    expected = {
        "particles": (E, F, N, 3),
        "grippers": (E, F, 2, 4),
        "handles": (E, F, 2, 3),
        "actions": (E, A, 8),
        "residual": (E, F, 2),
        "episode_index": (E,),
    }
    if S is not None:
        expected["state"] = (E, F, S)
    if layout.P is not None:
        expected["physics"] = (E, layout.P)
    for k, shape in expected.items():
        if arrays[k].shape != shape:
            raise ValueError(f"chunk {name}: array {k} has shape {arrays[k].shape}, expected {shape}")
        if k == "episode_index":
            if not np.issubdtype(arrays[k].dtype, np.integer):
                raise ValueError(f"chunk {name}: episode_index has dtype {arrays[k].dtype}, expected int")
        else:
            if not np.issubdtype(arrays[k].dtype, np.floating):
                raise ValueError(f"chunk {name}: array {k} has dtype {arrays[k].dtype}, expected float")
            if not np.all(np.isfinite(arrays[k])):
                raise ValueError(f"chunk {name}: array {k} holds NaN or infinite values")
    if obs is not None:
        frames, V, H, W = obs
        if not np.array_equal(arrays["obs_frame"], frames):
            raise ValueError(f"chunk {name}: obs_frame {arrays['obs_frame'].tolist()} != {list(frames)}")
        for k, shape, kind in (("rgb", (E, len(frames), V, H, W, 3), "u"), ("depth", (E, len(frames), V, H, W), "f")):
            got, dtype = headers[k]
            if got != shape:
                raise ValueError(f"chunk {name}: array {k} has shape {got}, expected {shape}")
            if dtype.kind != kind:
                raise ValueError(f"chunk {name}: array {k} has dtype {dtype}")
    if E < 1:
        raise ValueError(f"chunk {name} holds no episodes")
    if expected_index is not None and not np.array_equal(arrays["episode_index"], expected_index):
        raise ValueError(f"chunk {name}: episode_index {arrays['episode_index']} != {expected_index}")
    return arrays


__all__ = [
    "ARRAY_NAMES",
    "CHUNK_PATTERN",
    "CHUNK_RE",
    "ChunkLayout",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "LAZY_ARRAY_NAMES",
    "META_FILE",
    "OBS_ARRAY_NAMES",
    "PHYSICS_FIELDS",
    "READ_VERSIONS",
    "TMP_RE",
    "array_schema",
    "build_meta",
    "chunk_files",
    "config_layout",
    "empty_arrays",
    "json_config",
    "meta_layout",
    "physics_loop",
    "physics_row",
    "read_chunk",
    "read_meta",
    "write_chunk",
    "write_meta",
]
