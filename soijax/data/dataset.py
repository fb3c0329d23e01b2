"""Episodes of the random policy on the MJX loop, and their on-disk format.

Generation
----------
:func:`generate_episode` rolls out ONE episode in pure JAX (a ``lax.scan`` over
actions: read the gripper poses, draw a feasible random action with
:func:`soijax.data.policy.random_action`, step the simulator with
:func:`soijax.sim.env.step_frames`, recording ``frames_per_action`` frames). :func:`generate` runs
batches of ``batch_size`` episodes, on one of two physics backends
(``GenerateConfig.backend``): ``"mjx"`` vmaps :func:`generate_episode` under one
``jax.jit`` (compiled once and reused for every batch; the last batch is padded, not
recompiled; episodes are vectorised ``vmap_width`` at a time, see
:func:`cholesky_safe_width` for why that width is capped on CPU), ``"mujoco"`` steps C
MuJoCo on the host with the same jitted policy (:mod:`soijax.data.host`). Episode ``i``
uses the key ``jax.random.fold_in(jax.random.PRNGKey(seed), i)``, so a seed fixes the
dataset whatever the batch size.

On-disk format ("soijax-dataset", version 2)
--------------------------------------------
A directory holding::

    meta.json
    episodes_00000.npz
    episodes_00001.npz
    ...

Frames and actions. An episode has ``A = actions_per_episode`` actions and
``F = A · fpa + 1`` frames, ``fpa = frames_per_action``. Each action moves the grippers
over ``move_steps`` physics steps and holds them for ``settle_steps``
(:func:`soijax.sim.step`); its ``T = move_steps + settle_steps`` steps are split into
``fpa`` chunks and a frame is recorded after each, at physics steps
``floor(j · T / fpa)``, ``j = 1 .. fpa`` (:func:`soijax.sim.env.frame_boundaries`), so
the last frame of each action is at its end. Action ``k`` starts at frame
``action_frame[k] = k · fpa`` and ends at frame ``(k + 1) · fpa``; frame 0 is the rest
state (the loop hanging settled under gravity, ``SimParams.rest_actions`` zero
actions from the flat circle it is built as). With ``fpa = 1`` (the default) every
frame is an action boundary, as in version 1. The paper's data is 600 episodes of 20
actions at 6 frames per action (121 frames with the rest frame).
:meth:`Dataset.action_frames` gives the action-boundary frames that dynamics training
uses. Every array of a frame is read from the kinematics of that frame's saved
``state`` (recomputed after the physics step, whose own body poses lag the
integration by one step), so ``HostLoop.set_state(state)`` reproduces the frame.

``meta.json`` (UTF-8 JSON object):

* ``format``: ``"soijax-dataset"``; ``version``: ``2`` (version 1, without states,
  frames per action or observations, still loads, as ``frames_per_action = 1``);
* ``n_episodes`` (E_total), ``n_frames`` (F), ``n_particles`` (N), ``n_actions`` (A),
  ``frames_per_action`` (fpa), ``action_frame`` (A ints: ``k · fpa``),
  ``frame_steps`` (fpa ints: the physics step into its action of each frame);
* ``state_size`` (S) and ``state_layout``: name → ``[start, stop)`` of ``qpos``,
  ``qvel``, ``mocap_pos`` (2 × 3, flattened) and ``mocap_quat`` (2 × 4) in a state
  vector: the layout of :meth:`soijax.sim.host.HostLoop.state`;
* ``cameras``: the rig of ``config.cameras`` (:func:`soijax.sim.cameras.camera_rig`),
  one ``{"name", "width", "height", "K", "T_world_cam"}`` per view (OpenCV
  conventions, see :mod:`soijax.sim.cameras`), written whether or not images are stored;
  ``observations``: ``null``, or ``{"camera_every", "obs_frame", "n_views", "height",
  "width", "depth_dtype"}`` when images are stored;
* ``config``: the full :class:`GenerateConfig` as nested dicts
  (``dataclasses.asdict``: ``loop``, ``sim``, ``bounds``, ``policy``, ``cameras`` are dicts);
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
``rgb``            uint8      (E, F_obs, V, H, W, 3) only with ``camera_every > 0``: the V = 4
                                                    views at frames ``obs_frame``
``depth``          float16    (E, F_obs, V, H, W)   noisy metric z-depth as the sensor gives it
                                                    (m, 0: no return), see below
``obs_frame``      int64      (F_obs,)              the frames observed: ``0, k, 2k, ... < F``
=================  =========  ====================  ==============================================

Camera observations. ``GenerateConfig.camera_every = k > 0`` renders the V views of
``GenerateConfig.cameras`` (:mod:`soijax.sim.cameras`) at every k-th frame, on the C
MuJoCo backend only (``"auto"`` then picks it; ``"mjx"`` is refused). The depth is the
sensor's: :func:`soijax.sim.cameras.apply_depth_noise` with seed ``cameras.seed`` on the
sub-stream ``(seed, episode, frame, view)`` (:func:`soijax.data.host.noise_stream`), so
it is reproducible; it is stored as float16 (spacing 0.5 mm below 1 m and 1 mm to 2 m,
under the 1.3 mm noise). The default is ``camera_every = 0``, no images, because they
dwarf everything else: at 640×480, four views of RGB (3 B) and depth (2 B) are
6.1 MB per frame, so every frame of the paper's 600 × 121 frames would be ≈ 450 GB,
the 21 action boundaries per episode (``camera_every = fpa``) still ≈ 77 GB, against
≈ 140 MB for all the rest. The saved states make images unnecessary to store:
:func:`render_observations` renders any frame of any dataset (either backend) from its
state, bit-identical to what ``camera_every`` would have stored (same renderer, same
noise stream). With images, a chunk of ``batch_size`` episodes is built in memory:
keep ``batch_size`` small.

Each chunk is written to a temporary file in the same directory and moved into place
with ``os.replace``, so a killed run never leaves a partial ``episodes_*.npz``. A rerun
into the same directory with the same config keeps the chunks that already exist and
load cleanly and only computes the rest (resuming a killed run; temporary files a
killed run left are removed); a directory holding a different config is refused
unless ``overwrite=True``. ``SOIJAX_GENERATE_SLEEP`` (seconds, test-only) sleeps after
each chunk is written, so that a test can kill a run between chunks.

:func:`load_dataset` checks all of this and returns a :class:`Dataset`;
:func:`split_episodes` splits episode indices into train / val / test.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import math
import os
import re
import time
import warnings
import zipfile
from typing import Any, Dict, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from soijax.config import from_dict
from soijax.constraints import Bounds
from soijax.data.host import generate_batch_host, obs_frames, render_frame
from soijax.data.policy import PolicyConfig, episode_keys, random_action
from soijax.fileio import atomic_write, atomic_write_bytes
from soijax.sim import env as sim_env
from soijax.sim.cameras import CameraConfig, camera_rig
from soijax.sim.scene import LoopParams, SceneSpec, SimParams

FORMAT_NAME = "soijax-dataset"
FORMAT_VERSION = 2
READ_VERSIONS = (1, 2)  # versions load_dataset reads
META_FILE = "meta.json"
CHUNK_PATTERN = "episodes_{:05d}.npz"
_CHUNK_RE = re.compile(r"^episodes_(\d{5,})\.npz$")
_TMP_RE = re.compile(r"^\.episodes_(\d{5,})\.npz\..*\.tmp$")  # what soijax.fileio.atomic_write leaves if killed

# arrays of every chunk (``state`` absent from version-1 datasets), loaded by load_dataset
ARRAY_NAMES = ("particles", "grippers", "handles", "actions", "residual", "state", "episode_index")
# arrays of chunks with camera observations; rgb and depth are read on demand (Dataset.observations)
OBS_ARRAY_NAMES = ("rgb", "depth", "obs_frame")
_LAZY = ("rgb", "depth")
SLEEP_ENV = "SOIJAX_GENERATE_SLEEP"  # test-only: seconds to sleep after each chunk is written


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    """What :func:`generate` produces.

    Attributes:
      n_episodes: number of episodes.
      actions_per_episode: actions per episode (the paper uses 20).
      n_particles: ground-truth particles per frame.
      seed: base PRNG seed; episode ``i`` uses ``fold_in(PRNGKey(seed), i)``.
      batch_size: episodes simulated at once (vmap); also the episodes per chunk file.
      loop, sim: the scene (see :mod:`soijax.sim.scene`).
      bounds: step / gripper-distance constraints of the policy.
      policy: rejection settings of the random policy.
      backend: physics: ``"mjx"`` (vmapped over the batch, for accelerators),
        ``"mujoco"`` (C MuJoCo on the host, several times faster on a CPU and free
        of the XLA CPU wedge, see :mod:`soijax.sim.host`) or ``"auto"`` (MJX when
        JAX has an accelerator, else C MuJoCo; C MuJoCo whenever ``camera_every > 0``).
      vmap_width: MJX backend: episodes vectorised together inside one call (``None``:
        the widest safe from a jaxlib 0.10 CPU deadlock, :func:`cholesky_safe_width`,
        4 for the default loop). Batches are padded to a multiple of it. At one width
        the arrays are bit-identical for any ``batch_size``; another width changes the
        simulated arrays at float32 rounding level (~1e-7 m).
      frames_per_action: frames recorded per action (the paper: 6), evenly spaced over
        its motion and settling, the last at its end; frames per episode
        ``actions_per_episode · frames_per_action + 1``. At most
        ``sim.move_steps + sim.settle_steps``.
      camera_every: ``0``: no images (the default: see the module docstring, they are
        ~6 MB a frame and can be rendered later from the saved states with
        :func:`render_observations`); ``k``: store the RGB-D views of ``cameras`` at
        every ``k``-th frame (C MuJoCo backend only).
      cameras: the camera rig and depth noise (:class:`soijax.sim.cameras.CameraConfig`).
      object: name of the preset (:mod:`soijax.sim.objects`) the scene came from, if any;
        informational, the scene itself is ``loop``/``sim``/``bounds``.
    """

    n_episodes: int = 8
    actions_per_episode: int = 10
    n_particles: int = 64
    seed: int = 0
    batch_size: int = 4
    loop: LoopParams = LoopParams()
    sim: SimParams = SimParams()
    bounds: Bounds = Bounds()
    policy: PolicyConfig = PolicyConfig()
    backend: str = "auto"
    object: str = ""
    vmap_width: Optional[int] = None
    frames_per_action: int = 1
    camera_every: int = 0
    cameras: CameraConfig = CameraConfig()

    def __post_init__(self):
        if self.backend not in ("auto", "mjx", "mujoco"):
            raise ValueError(f"backend must be 'auto', 'mjx' or 'mujoco', got {self.backend!r}")
        if self.vmap_width is not None and self.vmap_width < 1:
            raise ValueError(f"vmap_width must be at least 1, got {self.vmap_width}")
        for name in ("n_episodes", "actions_per_episode", "n_particles", "batch_size", "frames_per_action"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        sim_env.frame_boundaries(self.sim.move_steps + self.sim.settle_steps, self.frames_per_action)
        if int(self.camera_every) < 0:
            raise ValueError(f"camera_every must be 0 (no images) or positive, got {self.camera_every}")
        if self.camera_every and self.backend == "mjx":
            raise ValueError(
                "camera_every > 0 needs the C MuJoCo backend (backend='mujoco' or 'auto'); with MJX, "
                "render afterwards from the saved states (soijax.data.dataset.render_observations)"
            )

    @property
    def n_frames(self) -> int:
        return self.actions_per_episode * self.frames_per_action + 1

    @property
    def scene(self) -> SceneSpec:
        """The scene these episodes are made in (what a model trained on them learns)."""
        return SceneSpec(self.loop, self.sim, self.bounds, self.n_particles, self.object)

    @property
    def action_frame(self) -> np.ndarray:
        """(A,) the frame each action starts at: ``k · frames_per_action``."""
        return np.arange(self.actions_per_episode, dtype=np.int64) * self.frames_per_action

    @property
    def obs_frame(self) -> np.ndarray:
        """(F_obs,) the frames with camera observations (empty without)."""
        return obs_frames(self.n_frames, self.camera_every)


def config_to_dict(config: GenerateConfig) -> Dict[str, Any]:
    """The config as nested plain dicts (JSON-ready)."""
    return dataclasses.asdict(config)


def config_from_dict(d: Dict[str, Any]) -> GenerateConfig:
    """Inverse of :func:`config_to_dict` (fields missing from older datasets take their defaults)."""
    return from_dict(GenerateConfig, d)


# ----------------------------------------------------------------------------- generation


def resolve_backend(backend: str, cameras: bool = False) -> str:
    """``"auto"`` becomes ``"mjx"`` with an accelerator, ``"mujoco"`` on a CPU or with ``cameras``."""
    if backend == "auto":
        return "mujoco" if cameras or jax.default_backend() == "cpu" else "mjx"
    return backend


def _model_nv(loop: LoopParams) -> int:
    """Degrees of freedom of the scene: free joints on the two handles, ball joints elsewhere."""
    return 2 * 6 + 3 * (loop.n_links - 2)


def _model_nq(loop: LoopParams) -> int:
    return 2 * 7 + 4 * (loop.n_links - 2)


def state_layout(loop: LoopParams) -> Dict[str, Tuple[int, int]]:
    """``[start, stop)`` of each part of a state vector (the :meth:`HostLoop.state` layout)."""
    nq, nv = _model_nq(loop), _model_nv(loop)
    return {"qpos": (0, nq), "qvel": (nq, nq + nv), "mocap_pos": (nq + nv, nq + nv + 6),
            "mocap_quat": (nq + nv + 6, nq + nv + 14)}


def state_size(loop: LoopParams) -> int:
    return _model_nq(loop) + _model_nv(loop) + 14


def mjx_state(data) -> jax.Array:
    """(S,) the state vector of an ``mjx.Data``, in :meth:`HostLoop.state`'s layout."""
    return jnp.concatenate([data.qpos, data.qvel, data.mocap_pos.ravel(), data.mocap_quat.ravel()])


def _frame(loop, data, n_particles):
    """The records of one frame; positions from the kinematics of ``data``'s own qpos."""
    from mujoco import mjx

    kin = mjx.kinematics(loop.model, data)  # mjx.step leaves the poses of the previous qpos
    return dict(
        particles=sim_env.particles(loop, kin, n_particles),
        grippers=sim_env.gripper_pose(loop, data),
        handles=sim_env.handle_positions(loop, kin),
        residual=sim_env.closing_residual(loop, kin),
        state=mjx_state(data),
    )


def generate_episode(
    loop_model: sim_env.Loop,
    key: jax.Array,
    n_actions: int,
    n_particles: int,
    bounds: Bounds,
    policy: PolicyConfig = PolicyConfig(),
    data0=None,
    frames_per_action: int = 1,
) -> Dict[str, jax.Array]:
    """Roll out one random-policy episode. Pure JAX; the sizes are static.

    Args:
      loop_model: the compiled scene (:func:`soijax.sim.make_loop`).
      key: PRNG key of the episode.
      n_actions: actions in the episode (frames = ``n_actions · frames_per_action + 1``).
      n_particles: particles per frame.
      bounds, policy: constraints and settings of :func:`random_action`.
      data0: start state. :func:`generate` passes the settled rest pose
        (:func:`rest_data`); ``None`` starts from :func:`soijax.sim.reset`, the flat
        circle the scene is built as (traceable, but not where episodes start).
      frames_per_action: frames per action (:func:`soijax.sim.env.step_frames`).

    Returns:
      dict of ``particles (F, N, 3)``, ``grippers (F, 2, 4)``, ``handles (F, 2, 3)``,
      ``residual (F, 2)``, ``state (F, S)`` with frame 0 the start state, and
      ``actions (A, 8)``, action ``k`` taking frame ``k·fpa`` to ``(k+1)·fpa``.
    """
    if data0 is None:
        data0 = sim_env.reset(loop_model)
    fpa = int(frames_per_action)

    def body(data, k):
        grippers = sim_env.gripper_pose(loop_model, data)
        action = random_action(k, bounds, grippers, policy=policy)
        data, frames = sim_env.step_frames(
            loop_model, data, action, fpa, observe=lambda d: _frame(loop_model, d, n_particles)
        )
        return data, (action, frames)

    keys = jax.random.split(key, n_actions)
    _, (actions, frames) = jax.lax.scan(body, data0, keys)  # frames: (A, fpa, ...)
    first = _frame(loop_model, data0, n_particles)
    out = {
        k: jnp.concatenate([first[k][None], frames[k].reshape((-1,) + frames[k].shape[2:])], axis=0)
        for k in first
    }
    out["actions"] = actions
    return out


# jaxlib 0.10.x on CPU runs a batched Cholesky (``lapack_?potrf_ffi``; MJX factors the
# mass matrix, the implicit-integrator matrix and the Newton Hessian with it) in
# parallel chunks on XLA's intra-op thread pool once ``batch * n**3 // 3 >= 200_000`` and
# the batch is bigger than ``ceil(200_000 / (n**3 // 3))`` -- and the kernel BLOCKS its
# pool thread until its chunks are done. MJX issues two independent factorisations per
# step, so with a 2-thread pool both threads can end up waiting for chunks that nobody
# is left to run: a silent deadlock, every thread asleep (seen here with 16 episodes
# per vmap of the 16-link loop, nv = 54, also with ``--xla_cpu_multi_thread_eigen=false``).
# Keeping every vmap at most this wide keeps the kernel on its inline path.
_POTRF_PARALLEL_WORK = 200_000


def cholesky_safe_width(nv: int) -> int:
    """Widest vmap whose batched ``nv x nv`` Cholesky stays on jaxlib 0.10's inline CPU path."""
    cost = max(int(nv) ** 3 // 3, 1)
    return max(1, -(-_POTRF_PARALLEL_WORK // cost))


@functools.lru_cache(maxsize=8)
def make_batch_fn(
    n_actions: int, n_particles: int, bounds: Bounds, policy: PolicyConfig, vmap_width: int,
    frames_per_action: int = 1,
):
    """A jitted ``f(loop, data0, base_key, indices (P,)) -> dict of (P, ...) arrays``.

    ``P`` must be a multiple of ``vmap_width``: the episodes run ``vmap_width`` at a time
    (``vmap``) in a ``lax.map`` over the groups, so every episode is computed at the
    same vector width whatever ``P`` is (the same episode gives bit-identical arrays in
    any batch) and the batched Cholesky stays ``vmap_width`` wide (see
    :func:`cholesky_safe_width`). Memoised, so :func:`generate` calls that differ only in
    seed, episode count or batch size share one compiled function; the loop model, start
    state and base key are arguments, not constants.
    """

    def one(loop_model, data0, key):
        return generate_episode(
            loop_model, key, n_actions, n_particles, bounds, policy, data0=data0, frames_per_action=frames_per_action
        )

    def batch(loop_model, data0, base_key, indices):
        keys = episode_keys(base_key, indices)
        groups = keys.reshape((-1, vmap_width) + keys.shape[1:])
        vone = jax.vmap(one, in_axes=(None, None, 0))
        out = jax.lax.map(lambda k: vone(loop_model, data0, k), groups)
        return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), out)

    return jax.jit(batch)


def rest_data(mj_model, config: "GenerateConfig | None" = None):
    """``mjx.Data`` of the settled rest pose, computed in C MuJoCo (no XLA compile)."""
    from soijax.sim.host import rest_mjx_data

    config = config or GenerateConfig()
    return rest_mjx_data(config.loop, config.sim, mj_model)


def _write_json(path: str, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def _write_chunk(path: str, arrays: Dict[str, np.ndarray]) -> None:
    atomic_write(path, lambda f: np.savez(f, **arrays))


def _soijax_version() -> Optional[str]:
    try:
        from importlib.metadata import version

        return version("soijax")
    except Exception:
        import soijax

        return getattr(soijax, "__version__", None)


def _array_schema(camera_every: int = 0) -> Dict[str, Dict[str, Any]]:
    schema = {
        "particles": {"dtype": "float32", "shape": ["E", "F", "N", 3]},
        "grippers": {"dtype": "float32", "shape": ["E", "F", 2, 4]},
        "handles": {"dtype": "float32", "shape": ["E", "F", 2, 3]},
        "actions": {"dtype": "float32", "shape": ["E", "A", 8]},
        "residual": {"dtype": "float32", "shape": ["E", "F", 2]},
        "state": {"dtype": "float64", "shape": ["E", "F", "S"]},
        "episode_index": {"dtype": "int64", "shape": ["E"]},
    }
    if camera_every:
        schema.update({
            "rgb": {"dtype": "uint8", "shape": ["E", "F_obs", "V", "H", "W", 3]},
            "depth": {"dtype": "float16", "shape": ["E", "F_obs", "V", "H", "W"]},
            "obs_frame": {"dtype": "int64", "shape": ["F_obs"]},
        })
    return schema


def _rig_meta(cams: CameraConfig) -> list:
    return [
        {"name": c.name, "width": c.width, "height": c.height, "K": np.asarray(c.K).tolist(),
         "T_world_cam": np.asarray(c.T_world_cam).tolist()}
        for c in camera_rig(cams)
    ]


def _layout(n_frames, n_actions, n_particles, state_size=None, obs=None) -> Dict[str, Any]:
    """What every chunk of a dataset holds: sizes, and ``obs`` = (obs_frame, V, H, W) or None."""
    return {"F": int(n_frames), "A": int(n_actions), "N": int(n_particles),
            "S": None if state_size is None else int(state_size), "obs": obs}


def _config_layout(config: GenerateConfig) -> Dict[str, Any]:
    obs = None
    if config.camera_every:
        c = config.cameras
        obs = (config.obs_frame, len(c.azimuths), c.height, c.width)
    return _layout(config.n_frames, config.actions_per_episode, config.n_particles, state_size(config.loop), obs)


def generate(
    config: GenerateConfig,
    out_dir: str,
    progress: bool = True,
    overwrite: bool = False,
    devices: Optional[int] = 0,
) -> str:
    """Generate ``config.n_episodes`` episodes into ``out_dir`` (see the module docstring).

    One chunk per ``batch_size`` episodes. On the MJX backend one jitted batch function
    (memoised, :func:`make_batch_fn`) is compiled once and called per chunk, the last
    chunk padded rather than recompiled; on the C MuJoCo backend only the policy is
    jitted (:func:`soijax.data.host.generate_batch_host`). Chunks already present and
    valid from an earlier run with the same config are kept. Returns ``out_dir``.

    More than one device (:mod:`soijax.distributed`): on the MJX backend the episodes of
    a chunk are split over ``devices`` local devices (``0``: all, the default; ``1``: the
    single-device path) with :func:`soijax.data.sharded.make_sharded_batch_fn`, each
    device running ``vmap_width`` episodes at a time; ``meta.json`` records
    ``devices``. On an accelerator an unset ``vmap_width`` becomes the per-device share
    of the batch. The C MuJoCo backend runs on the host and ignores ``devices``. In a
    multi-process run (:func:`soijax.distributed.initialize`) chunk ``c`` is computed by
    process ``c mod process_count``, and process 0 writes ``meta.json``.

    Raises:
      ValueError: ``out_dir`` holds a dataset with another config and not ``overwrite``;
        camera observations asked of the MJX backend.
    """
    from tqdm.auto import tqdm

    backend = resolve_backend(config.backend, cameras=bool(config.camera_every))
    if backend == "mjx" and config.camera_every:
        raise ValueError("camera_every > 0 needs the C MuJoCo backend")
    from soijax import distributed as dist

    main_process, n_proc, proc = jax.process_index() == 0, jax.process_count(), jax.process_index()
    n_dev = dist.device_count(devices, local=True) if backend == "mjx" else 1
    os.makedirs(out_dir, exist_ok=True)
    meta_path = os.path.join(out_dir, META_FILE)
    cfg_dict = json.loads(json.dumps(config_to_dict(config)))  # JSON-normalised
    if os.path.exists(meta_path):
        try:
            with open(meta_path) as f:
                old = json.load(f)
        except (OSError, ValueError):
            old = None
        same = (
            isinstance(old, dict) and old.get("format") == FORMAT_NAME
            and old.get("version") == FORMAT_VERSION and old.get("config") == cfg_dict
        )
        if not same:
            if not overwrite:
                raise ValueError(
                    f"{out_dir} already holds a dataset with a different config (or an unreadable "
                    f"{META_FILE}); choose another directory or pass overwrite=True"
                )
            for name in os.listdir(out_dir) if main_process else ():
                if _CHUNK_RE.match(name):
                    os.remove(os.path.join(out_dir, name))
    for name in os.listdir(out_dir) if main_process else ():  # half-written chunks of a killed run
        if _TMP_RE.match(name):
            try:
                os.remove(os.path.join(out_dir, name))
            except OSError:
                pass

    n, bsz, F, N = config.n_episodes, config.batch_size, config.n_frames, config.n_particles
    layout = _config_layout(config)
    obs_frame = config.obs_frame
    schema = _array_schema(config.camera_every)
    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "n_episodes": n,
        "n_frames": F,
        "n_particles": N,
        "n_actions": config.actions_per_episode,
        "frames_per_action": config.frames_per_action,
        "action_frame": config.action_frame.tolist(),
        "frame_steps": list(sim_env.frame_boundaries(config.sim.move_steps + config.sim.settle_steps,
                                                     config.frames_per_action)),
        "state_size": state_size(config.loop),
        "state_layout": {k: list(v) for k, v in state_layout(config.loop).items()},
        "cameras": _rig_meta(config.cameras),
        "observations": None if not config.camera_every else {
            "camera_every": config.camera_every, "obs_frame": obs_frame.tolist(),
            "n_views": len(config.cameras.azimuths), "height": config.cameras.height,
            "width": config.cameras.width, "depth_dtype": "float16",
        },
        "config": cfg_dict,
        "scene": json.loads(json.dumps(config.scene.to_dict())),
        "arrays": schema,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "soijax_version": _soijax_version(),
        "complete": False,
        "backend": backend,
    }
    width, padded = 1, bsz
    if backend == "mjx":
        safe = cholesky_safe_width(_model_nv(config.loop))
        # the cap matters on a CPU only; an accelerator vectorises the whole batch
        width = config.vmap_width or (safe if jax.default_backend() == "cpu" else -(-bsz // n_dev))
        if width > safe and jax.default_backend() == "cpu":
            warnings.warn(
                f"vmap_width={width} > {safe}: jaxlib 0.10's parallel batched Cholesky can deadlock "
                "on CPU at this width (see soijax.data.dataset.cholesky_safe_width)",
                RuntimeWarning,
                stacklevel=2,
            )
        padded = -(-bsz // (width * n_dev)) * width * n_dev
        meta["vmap_width"] = width
        if n_dev > 1:
            meta["devices"] = n_dev
    if n_proc > 1:
        meta["processes"] = n_proc
    if main_process:
        _write_json(meta_path, meta)
    dist.barrier("soijax.generate.start")
    try:
        sleep = float(os.environ.get(SLEEP_ENV, "") or 0.0)
    except ValueError:
        sleep = 0.0
    n_chunks = math.ceil(n / bsz)
    chunks = []
    loop_model = mj_model = data0 = batch_fn = host_loops = None
    with tqdm(total=n, desc="episodes", unit="ep", disable=not progress) as bar:
        for c in range(n_chunks):
            first, count = c * bsz, min(bsz, n - c * bsz)
            name = CHUNK_PATTERN.format(c)
            path = os.path.join(out_dir, name)
            chunks.append({"file": name, "first_episode": first, "n_episodes": count})
            if c % n_proc != proc:  # another process's chunk
                bar.update(count)
                continue
            if os.path.exists(path):
                try:
                    _read_chunk(path, layout, expected_index=np.arange(first, first + count))
                    bar.update(count)
                    continue
                except ValueError:
                    pass  # recompute it
            idx = np.arange(first, first + padded)
            idx[count:] = first + count - 1  # pad by repeating the last episode
            if backend == "mujoco":
                if host_loops is None:
                    from soijax.sim.host import HostLoop

                    host_loops = [HostLoop(config.loop, config.sim) for _ in range(bsz)]
                out = generate_batch_host(config, idx[:count], loops=host_loops)
            else:
                if batch_fn is None:
                    loop_model, mj_model = sim_env.make_loop(config.loop, config.sim)
                    data0 = rest_data(mj_model, config)
                    base_key = jax.random.PRNGKey(config.seed)
                    if n_dev > 1:
                        from soijax.data.sharded import make_sharded_batch_fn

                        batch_fn = make_sharded_batch_fn(
                            config.actions_per_episode, config.n_particles, config.bounds, config.policy, width,
                            config.frames_per_action, dist.make_mesh(n_dev, local=True),
                        )
                    else:
                        batch_fn = make_batch_fn(
                            config.actions_per_episode, config.n_particles, config.bounds, config.policy, width,
                            config.frames_per_action,
                        )
                out = jax.device_get(batch_fn(loop_model, data0, base_key, jnp.asarray(idx, jnp.uint32)))
            arrays = {k: np.asarray(v[:count], dtype=schema[k]["dtype"]) for k, v in out.items()}
            arrays["episode_index"] = np.arange(first, first + count, dtype=np.int64)
            if config.camera_every:
                arrays["obs_frame"] = obs_frame.astype(np.int64)
            _write_chunk(path, {k: arrays[k] for k in schema})
            bar.update(count)
            if sleep > 0:
                time.sleep(sleep)

    dist.barrier("soijax.generate.done")
    meta["complete"] = True
    meta["chunks"] = chunks
    if main_process:
        _write_json(meta_path, meta)
    dist.barrier("soijax.generate.meta")
    return out_dir


# ----------------------------------------------------------------------------- loading


@dataclasses.dataclass
class Dataset:
    """A loaded dataset: numpy arrays stacked over all episodes, sorted by episode.

    Shapes as in the module docstring with ``E = n_episodes``; ``meta`` is the parsed
    ``meta.json``. ``state`` is ``None`` for version-1 datasets. Camera images are not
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
        """The :class:`~soijax.sim.scene.SceneSpec` the episodes were made in."""
        if "scene" in self.meta:
            return SceneSpec.from_dict(self.meta["scene"])
        return self.config.scene

    def arrays(self) -> Dict[str, np.ndarray]:
        """The loaded arrays by name (``state`` left out when the dataset has none)."""
        return {k: getattr(self, k) for k in ARRAY_NAMES if getattr(self, k) is not None}

    def action_frames(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``particles (E, A+1, N, 3)``, ``grippers (E, A+1, 2, 4)``, ``actions (E, A, 8)`` at
        the action boundaries (frames ``0, fpa, 2·fpa, ...``): action ``k`` takes entry ``k``
        to entry ``k+1``. What dynamics training uses; the frames in between are left out."""
        idx = np.arange(self.n_actions + 1) * self.frames_per_action
        return self.particles[:, idx], self.grippers[:, idx], self.actions

    def subset(self, indices) -> "Dataset":
        """The episodes at positions ``indices`` (e.g. one output of :func:`split_episodes`)."""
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
            raise ValueError("this dataset stores no camera observations (camera_every = 0); "
                             "render them from the saved states with render_observations")
        path = os.path.join(self.path, str(self.source_file[episode]))
        row = int(self.source_row[episode])
        with np.load(path, allow_pickle=False) as z:
            return {"rgb": z["rgb"][row], "depth": z["depth"][row], "obs_frame": np.asarray(z["obs_frame"], np.int64)}


def _npy_header(zf: zipfile.ZipFile, name: str):
    """(shape, dtype) of member ``name`` of an npz, read from its header only."""
    with zf.open(name + ".npy") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    return tuple(shape), np.dtype(dtype)


def _read_chunk(path: str, layout: Dict[str, Any], expected_index=None) -> Dict[str, np.ndarray]:
    """Load and check one chunk (``rgb`` / ``depth`` checked from their headers, not
    loaded); ValueError naming the file on any problem."""
    name = os.path.basename(path)
    obs = layout["obs"]
    need = [k for k in ARRAY_NAMES if k != "state" or layout["S"] is not None]
    if obs is not None:
        need += list(OBS_ARRAY_NAMES)
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            arrays = {k: np.asarray(z[k]) for k in z.files if k not in _LAZY}
        headers = {}
        if obs is not None:
            with zipfile.ZipFile(path) as zf:
                headers = {k: _npy_header(zf, k) for k in _LAZY if k in files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, OSError, ValueError, zlib.error, ...
        raise ValueError(f"corrupt chunk {name}: {type(e).__name__}: {e}") from e
    missing = [k for k in need if k not in files]
    if missing:
        raise ValueError(f"chunk {name} lacks arrays {missing}")

    E = arrays["episode_index"].shape[0] if arrays["episode_index"].ndim == 1 else -1
    F, A, N, S = layout["F"], layout["A"], layout["N"], layout["S"]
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


def _meta_layout(meta: Dict[str, Any], meta_path: str) -> Dict[str, Any]:
    try:
        F, N = int(meta["n_frames"]), int(meta["n_particles"])
        fpa = int(meta.get("frames_per_action", 1))
        A = int(meta.get("n_actions", (F - 1) // fpa))
        S = int(meta["state_size"]) if meta.get("version", 1) >= 2 else None
        obs = meta.get("observations")
        if obs:
            obs = (np.asarray(obs["obs_frame"], np.int64), int(obs["n_views"]), int(obs["height"]), int(obs["width"]))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{meta_path}: missing or bad sizes ({type(e).__name__}: {e})") from e
    if F != A * fpa + 1:
        raise ValueError(f"{meta_path}: n_frames {F} != n_actions {A} · frames_per_action {fpa} + 1")
    return _layout(F, A, N, S, obs or None)


def load_dataset(path: str) -> Dataset:
    """Load and validate a dataset directory written by :func:`generate`.

    Reads format versions 1 and 2 (a version-1 dataset has ``state = None`` and one frame
    per action). Camera images stay on disk (:meth:`Dataset.observations`); their shapes
    are checked.

    Raises:
      FileNotFoundError: no such directory, or no ``meta.json`` in it.
      ValueError: unreadable meta, wrong format or version; a chunk that cannot be read,
        has wrong shapes or dtypes, or holds NaN (the message names the file); episodes
        missing or duplicated.
    """
    if not os.path.isdir(path):
        raise FileNotFoundError(f"no dataset directory at {path!r}")
    meta_path = os.path.join(path, META_FILE)
    if not os.path.isfile(meta_path):
        raise FileNotFoundError(f"{path!r} is not a soijax dataset: it has no {META_FILE}")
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
    try:
        n_eps = int(meta["n_episodes"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{meta_path}: missing or bad n_episodes ({e})") from e
    layout = _meta_layout(meta, meta_path)
    names = [k for k in ARRAY_NAMES if k != "state" or layout["S"] is not None]

    files = sorted(n for n in os.listdir(path) if _CHUNK_RE.match(n))
    parts = [_read_chunk(os.path.join(path, n), layout) for n in files]
    if parts:
        stacked = {k: np.concatenate([p[k] for p in parts], axis=0) for k in names}
    else:
        F, A, N, S = layout["F"], layout["A"], layout["N"], layout["S"]
        empty = {
            "particles": np.zeros((0, F, N, 3), np.float32),
            "grippers": np.zeros((0, F, 2, 4), np.float32),
            "handles": np.zeros((0, F, 2, 3), np.float32),
            "actions": np.zeros((0, A, 8), np.float32),
            "residual": np.zeros((0, F, 2), np.float32),
            "state": np.zeros((0, F, S or 0), np.float64),
            "episode_index": np.zeros((0,), np.int64),
        }
        stacked = {k: empty[k] for k in names}
    source_file = np.asarray([n for n, p in zip(files, parts) for _ in range(len(p["episode_index"]))], dtype=object)
    source_row = np.asarray([r for p in parts for r in range(len(p["episode_index"]))], np.int64)

    idx = stacked["episode_index"].astype(np.int64)
    uniq, counts = np.unique(idx, return_counts=True)
    dup = uniq[counts > 1]
    if dup.size:
        raise ValueError(f"{path}: duplicated episodes {dup[:10].tolist()}")
    out_of_range = uniq[(uniq < 0) | (uniq >= n_eps)]
    if out_of_range.size:
        raise ValueError(f"{path}: episode indices {out_of_range[:10].tolist()} outside [0, {n_eps})")
    missing = np.setdiff1d(np.arange(n_eps), uniq)
    if missing.size:
        note = "" if meta.get("complete") else " (meta.json says the run did not complete)"
        raise ValueError(f"{path}: {missing.size} episodes missing, e.g. {missing[:10].tolist()}{note}")

    order = np.argsort(idx, kind="stable")
    stacked = {k: v[order] for k, v in stacked.items()}
    stacked["episode_index"] = stacked["episode_index"].astype(np.int64)
    return Dataset(**stacked, meta=meta, path=os.path.abspath(path),
                   source_file=source_file[order] if len(files) else None,
                   source_row=source_row[order] if len(files) else None)


def render_observations(dataset: Dataset, episode: int, frame: int, config: Optional[CameraConfig] = None):
    """Render the camera views of one saved frame: the regenerate-from-state path.

    Restores ``dataset.state[episode, frame]`` on a C MuJoCo scene of the dataset's
    config (:func:`soijax.sim.cameras.render_state` on a :class:`HostLoop`) and renders
    the rig of ``config`` (default: the dataset's ``config.cameras``), with the depth
    noise of episode ``dataset.episode_index[episode]`` and ``frame``
    (:func:`soijax.data.host.noise_stream`). Works for datasets of either backend; on a
    dataset that stores images, the same camera config gives exactly the stored ones.

    Args:
      dataset: a loaded dataset (format version 2: it needs the states).
      episode: position of the episode in ``dataset`` (its arrays' first axis).
      frame: frame index, ``0 <= frame < n_frames``.

    Returns:
      dict of ``rgb (V, H, W, 3)`` uint8 and ``depth (V, H, W)`` float16, metres.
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


# ----------------------------------------------------------------------------- splits


def split_episodes(
    n_episodes: int,
    fractions: Sequence[float] = (0.7, 0.15, 0.15),
    seed: int = 0,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split episode indices ``0 .. n_episodes-1`` into (train, val, test), by episode.

    The three index arrays are disjoint, cover every episode, are sorted, and depend
    only on ``(n_episodes, fractions, seed)``. Sizes follow ``fractions`` (largest
    remainder rounding) with every split holding at least one episode.

    Raises:
      ValueError: ``n_episodes < 3``, or ``fractions`` not three positive numbers summing to 1.
    """
    n = int(n_episodes)
    f = np.asarray(fractions, dtype=np.float64)
    if f.shape != (3,) or not np.all(f > 0) or abs(f.sum() - 1.0) > 1e-6:
        raise ValueError(f"fractions must be three positive numbers summing to 1, got {tuple(fractions)}")
    if n < 3:
        raise ValueError(f"need at least 3 episodes for a train/val/test split, got {n}")
    raw = f * n
    counts = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    for i in range(3):  # every split non-empty: take from the largest
        while counts[i] < 1:
            counts[np.argmax(counts)] -= 1
            counts[i] += 1
    perm = np.random.default_rng(seed).permutation(n)
    a, b = counts[0], counts[0] + counts[1]
    return np.sort(perm[:a]), np.sort(perm[a:b]), np.sort(perm[b:])
