"""Reading a dataset: :func:`load_dataset` checks a directory of :mod:`soijax.data.format`
and returns a :class:`Dataset`; :func:`render_observations` renders any saved frame."""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Dict, Optional, Tuple

import numpy as np

from soijax.data import format as fmt
from soijax.data.config import GenerateConfig, config_from_dict
from soijax.data.host import render_frame
from soijax.scene import LoopParams, SceneSpec
from soijax.sim.cameras import CameraConfig


@dataclasses.dataclass
class Dataset:
    """A loaded dataset: numpy arrays stacked over all episodes, sorted by episode.

    Shapes as in :mod:`soijax.data.format` with ``E = n_episodes``; ``meta`` is the parsed
    ``meta.json``. ``state`` is ``None`` for version-1 datasets; ``physics`` (E, P) is each
    episode's :data:`~soijax.data.format.PHYSICS_FIELDS` values (before version 3 the scene's,
    repeated), :meth:`episode_loop` its ``LoopParams``. Camera images are not
    loaded (they can be tens of GB): :meth:`observations` reads one episode's from its
    chunk, :func:`render_observations` renders any frame from its state.
    """

    particles: np.ndarray  # (E, F, N, 3)
    grippers: np.ndarray  # (E, F, 2, 4)
    handles: np.ndarray  # (E, F, 2, 3)
    actions: np.ndarray  # (E, A, 8)
    residual: np.ndarray  # (E, F, 2)
    episode_index: np.ndarray  # (E,)
    meta: Dict[str, Any]
    state: Optional[np.ndarray] = None  # (E, F, S) float64
    physics: Optional[np.ndarray] = None  # (E, P) float64
    path: Optional[str] = None  # the dataset directory
    source_file: Optional[np.ndarray] = dataclasses.field(default=None, repr=False)  # (E,) chunk of each episode
    source_row: Optional[np.ndarray] = dataclasses.field(default=None, repr=False)  # (E,) its row there

    @property
    def n_episodes(self) -> int:
        return int(self.particles.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.particles.shape[1])

    @property
    def n_particles(self) -> int:
        return int(self.particles.shape[2])

    @property
    def n_actions(self) -> int:
        return int(self.actions.shape[1])

    @property
    def frames_per_action(self) -> int:
        """Frames per action (1 for datasets written before the field existed)."""
        return int(self.meta.get("frames_per_action", 1))

    @property
    def action_frame(self) -> np.ndarray:
        """(A,) int64: the frame each action starts at, ``k · frames_per_action``."""
        return np.arange(self.n_actions, dtype=np.int64) * self.frames_per_action

    @property
    def obs_frame(self) -> np.ndarray:
        """(F_obs,) int64: the frames with stored camera observations (empty without)."""
        obs = self.meta.get("observations")
        return np.asarray(obs["obs_frame"] if obs else [], np.int64)

    @property
    def config(self) -> GenerateConfig:
        return config_from_dict(self.meta["config"])

    @property
    def scene(self) -> SceneSpec:
        """The :class:`~soijax.scene.SceneSpec` the episodes were made in."""
        if "scene" in self.meta:
            return SceneSpec.from_dict(self.meta["scene"])
        return self.config.scene

    def episode_loop(self, episode: int) -> LoopParams:
        """The :class:`~soijax.scene.LoopParams` the episode at position ``episode`` was simulated with."""
        if self.physics is None:
            return self.scene.loop
        return fmt.physics_loop(self.scene.loop, self.physics[episode])

    def arrays(self) -> Dict[str, np.ndarray]:
        """The loaded arrays by name (``state`` left out when the dataset has none)."""
        return {k: getattr(self, k) for k in fmt.ARRAY_NAMES if getattr(self, k) is not None}

    def action_frames(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``particles (E, A+1, N, 3)``, ``grippers (E, A+1, 2, 4)``, ``actions (E, A, 8)`` at
        the action boundaries (frames ``0, fpa, 2·fpa, ...``): action ``k`` takes entry ``k``
        to entry ``k+1``. What dynamics training uses; the frames in between are left out."""
        idx = np.arange(self.n_actions + 1) * self.frames_per_action
        return self.particles[:, idx], self.grippers[:, idx], self.actions

    def subset(self, indices) -> "Dataset":
        """The episodes at positions ``indices`` (e.g. one output of :func:`soijax.data.split_episodes`)."""
        idx = np.asarray(indices, dtype=np.int64)
        rows = {k: v[idx] for k, v in self.arrays().items()}
        src = {k: None if getattr(self, k) is None else getattr(self, k)[idx] for k in ("source_file", "source_row")}
        return Dataset(**rows, meta=self.meta, path=self.path, **src)

    def observations(self, episode: int) -> Dict[str, np.ndarray]:
        """Stored camera observations of the episode at position ``episode``: ``rgb
        (F_obs, V, H, W, 3)`` uint8, ``depth (F_obs, V, H, W)`` float16, ``obs_frame (F_obs,)``.

        Raises:
          ValueError: the dataset stores no images (render them with :func:`render_observations`).
        """
        if not self.meta.get("observations") or self.path is None or self.source_file is None:
            raise ValueError(
                "this dataset stores no camera observations (camera_every = 0); "
                "render them from the saved states with render_observations"
            )
        path = os.path.join(self.path, str(self.source_file[episode]))
        row = int(self.source_row[episode])
        with np.load(path, allow_pickle=False) as z:
            return {"rgb": z["rgb"][row], "depth": z["depth"][row], "obs_frame": np.asarray(z["obs_frame"], np.int64)}


def _check_episodes(path: str, idx: np.ndarray, n_eps: int, complete: bool) -> None:
    """ValueError unless ``idx`` holds every episode ``0 .. n_eps-1`` exactly once."""
    uniq, counts = np.unique(idx, return_counts=True)
    dup = uniq[counts > 1]
    if dup.size:
        raise ValueError(f"{path}: duplicated episodes {dup[:10].tolist()}")
    out_of_range = uniq[(uniq < 0) | (uniq >= n_eps)]
    if out_of_range.size:
        raise ValueError(f"{path}: episode indices {out_of_range[:10].tolist()} outside [0, {n_eps})")
    missing = np.setdiff1d(np.arange(n_eps), uniq)
    if missing.size:
        note = "" if complete else " (meta.json says the run did not complete)"
        raise ValueError(f"{path}: {missing.size} episodes missing, e.g. {missing[:10].tolist()}{note}")


def load_dataset(path: str) -> Dataset:
    """Load and validate a dataset directory written by :func:`soijax.data.generate`.

    Reads format versions 1 to 3 (a version-1 dataset has ``state = None`` and one frame
    per action; before version 3 ``physics`` is the scene's). Camera images stay on disk
    (:meth:`Dataset.observations`); their shapes are checked.

    Raises:
      FileNotFoundError: no such directory, or no ``meta.json`` in it.
      ValueError: unreadable meta, wrong format or version; a chunk that cannot be read,
        has wrong shapes or dtypes, or holds NaN (the message names the file); episodes
        missing or duplicated.
    """
    meta = fmt.read_meta(path)
    meta_path = os.path.join(path, fmt.META_FILE)
    try:
        n_eps = int(meta["n_episodes"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{meta_path}: missing or bad n_episodes ({e})") from e
    layout = fmt.meta_layout(meta, meta_path)

    files = fmt.chunk_files(path)
    parts = [fmt.read_chunk(os.path.join(path, n), layout) for n in files]
    if parts:
        stacked = {k: np.concatenate([p[k] for p in parts], axis=0) for k in layout.names}
    else:
        stacked = fmt.empty_arrays(layout)
    source_file = np.asarray([n for n, p in zip(files, parts) for _ in range(len(p["episode_index"]))], dtype=object)
    source_row = np.asarray([r for p in parts for r in range(len(p["episode_index"]))], np.int64)

    idx = stacked["episode_index"].astype(np.int64)
    _check_episodes(path, idx, n_eps, bool(meta.get("complete")))
    order = np.argsort(idx, kind="stable")
    stacked = {k: v[order] for k, v in stacked.items()}
    stacked["episode_index"] = stacked["episode_index"].astype(np.int64)
    if "physics" not in stacked:  # before version 3: every episode in the scene's physics
        scene = SceneSpec.from_dict(meta["scene"]) if "scene" in meta else config_from_dict(meta["config"]).scene
        stacked["physics"] = np.tile(fmt.physics_row(scene.loop), (n_eps, 1))
    return Dataset(
        **stacked,
        meta=meta,
        path=os.path.abspath(path),
        source_file=source_file[order] if len(files) else None,
        source_row=source_row[order] if len(files) else None,
    )


def render_observations(dataset: Dataset, episode: int, frame: int, config: Optional[CameraConfig] = None):
    """``rgb (V, H, W, 3)`` uint8 and ``depth (V, H, W)`` float16 (m) of one saved frame, rendered from its state.

    ``dataset.state[episode, frame]`` (format version 2) is restored in C MuJoCo and the
    rig of ``config`` (default: the dataset's cameras) rendered with the frame's depth
    noise (:func:`soijax.data.host.noise_stream`); on a dataset that stores images, the
    same camera config gives exactly the stored ones. ``episode`` is a position in ``dataset``.
    """
    if dataset.state is None:
        raise ValueError("this dataset has no saved states (format version 1); regenerate it")
    if not 0 <= frame < dataset.n_frames:
        raise ValueError(f"frame {frame} outside [0, {dataset.n_frames})")
    cfg = dataset.config
    if config is not None:
        cfg = dataclasses.replace(cfg, cameras=config)
    rgb, depth = render_frame(cfg, dataset.state[episode, frame], int(dataset.episode_index[episode]), int(frame))
    return {"rgb": rgb, "depth": depth}


__all__ = ["Dataset", "load_dataset", "render_observations"]
