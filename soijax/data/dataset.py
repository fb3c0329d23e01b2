"""Episodes of the random policy on the MJX loop, and their on-disk format.

Generation
----------
:func:`generate_episode` rolls out ONE episode in pure JAX (a ``lax.scan`` over
actions: read the gripper poses, draw a feasible random action with
:func:`soijax.data.policy.random_action`, step the simulator). :func:`generate` runs
batches of ``batch_size`` episodes, on one of two physics backends
(``GenerateConfig.backend``): ``"mjx"`` vmaps :func:`generate_episode` under one
``jax.jit`` (compiled once and reused for every batch; the last batch is padded, not
recompiled; episodes are vectorised ``vmap_width`` at a time, see
:func:`cholesky_safe_width` for why that width is capped on CPU), ``"mujoco"`` steps C
MuJoCo on the host with the same jitted policy (:mod:`soijax.data.host`). Episode ``i``
uses the key ``jax.random.fold_in(jax.random.PRNGKey(seed), i)``, so a seed fixes the
dataset whatever the batch size.

On-disk format ("soijax-dataset", version 1)
--------------------------------------------
A directory holding::

    meta.json
    episodes_00000.npz
    episodes_00001.npz
    ...

``meta.json`` (UTF-8 JSON object):

* ``format``: ``"soijax-dataset"``; ``version``: ``1``;
* ``n_episodes`` (E_total), ``n_frames`` (F = actions_per_episode + 1),
  ``n_particles`` (N), ``n_actions`` (F − 1);
* ``config``: the full :class:`GenerateConfig` as nested dicts
  (``dataclasses.asdict``: ``loop``, ``sim``, ``bounds`` and ``policy`` are dicts);
* ``arrays``: name → ``{"dtype", "shape"}`` (symbolic shape per chunk, see below);
* ``backend``: the physics that ran (``"mjx"`` or ``"mujoco"``), and for MJX
  ``vmap_width``;
* ``created``: ISO-8601 UTC time the run started; ``soijax_version``: package version or
  ``null``; ``complete``: ``false`` while generating, ``true`` once every chunk is written;
* when complete, ``chunks``: a list of ``{"file", "first_episode", "n_episodes"}``.

``meta.json`` is written first (``complete: false``) and rewritten at the end
(``complete: true``); both writes are atomic.

Chunk ``episodes_KKKKK.npz`` (``numpy.savez``, uncompressed) holds the contiguous block
of episodes ``[K·batch_size, min((K+1)·batch_size, n_episodes))``; with E episodes in
the chunk its arrays are:

=================  =========  ==============  ==================================================
name               dtype      shape           meaning
=================  =========  ==============  ==================================================
``particles``      float32    (E, F, N, 3)    points evenly spaced along the loop, world frame, m
``grippers``       float32    (E, F, 2, 4)    gripper poses ``(x, y, z, yaw)``, m and rad
``handles``        float32    (E, F, 2, 3)    centres of the two handle links, m
``actions``        float32    (E, F-1, 8)     action ``t`` takes frame ``t`` to frame ``t+1``:
                                              ``(dx, dy, dz, drz)`` of arm 0 then arm 1
``residual``       float32    (E, F, 2)       gap at the two closing connects, m
``episode_index``  int64      (E,)            global index of each episode
=================  =========  ==============  ==================================================

Frame 0 is the rest state: the loop hanging settled under gravity
(``SimParams.rest_actions`` zero actions from the flat circle it is built as). Each
chunk is written to a temporary file in the same
directory and moved into place with ``os.replace``, so a killed run never leaves a
partial ``episodes_*.npz``. A rerun into the same directory with the same config
keeps the chunks that already exist and load cleanly and only computes the rest (the
seam for resuming a killed run); a directory holding a different config is refused
unless ``overwrite=True``.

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
import tempfile
import warnings
from typing import Any, Dict, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from soijax.constraints import Bounds
from soijax.data.host import generate_batch_host
from soijax.data.policy import PolicyConfig, random_action
from soijax.sim import env as sim_env
from soijax.sim.scene import LoopParams, SimParams

FORMAT_NAME = "soijax-dataset"
FORMAT_VERSION = 1
META_FILE = "meta.json"
CHUNK_PATTERN = "episodes_{:05d}.npz"
_CHUNK_RE = re.compile(r"^episodes_(\d{5,})\.npz$")

ARRAY_NAMES = ("particles", "grippers", "handles", "actions", "residual", "episode_index")


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    """What :func:`generate` produces.

    Attributes:
      n_episodes: number of episodes.
      actions_per_episode: actions per episode (the paper uses 20); frames = actions + 1.
      n_particles: ground-truth particles per frame.
      seed: base PRNG seed; episode ``i`` uses ``fold_in(PRNGKey(seed), i)``.
      batch_size: episodes simulated at once (vmap); also the episodes per chunk file.
      loop, sim: the scene (see :mod:`soijax.sim.scene`).
      bounds: step / gripper-distance constraints of the policy.
      policy: rejection settings of the random policy.
      backend: physics: ``"mjx"`` (vmapped over the batch, for accelerators),
        ``"mujoco"`` (C MuJoCo on the host, several times faster on a CPU and free
        of the XLA CPU wedge, see :mod:`soijax.sim.host`) or ``"auto"`` (MJX when
        JAX has an accelerator, else C MuJoCo).
      vmap_width: MJX backend: episodes vectorised together inside one call (``None``:
        the widest safe from a jaxlib 0.10 CPU deadlock, :func:`cholesky_safe_width`,
        4 for the default loop). Batches are padded to a multiple of it. At one width
        the arrays are bit-identical for any ``batch_size``; another width changes the
        simulated arrays at float32 rounding level (~1e-7 m).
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
    vmap_width: Optional[int] = None

    def __post_init__(self):
        if self.backend not in ("auto", "mjx", "mujoco"):
            raise ValueError(f"backend must be 'auto', 'mjx' or 'mujoco', got {self.backend!r}")
        if self.vmap_width is not None and self.vmap_width < 1:
            raise ValueError(f"vmap_width must be at least 1, got {self.vmap_width}")
        for name in ("n_episodes", "actions_per_episode", "n_particles", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")

    @property
    def n_frames(self) -> int:
        return self.actions_per_episode + 1


def config_to_dict(config: GenerateConfig) -> Dict[str, Any]:
    """The config as nested plain dicts (JSON-ready)."""
    return dataclasses.asdict(config)


def config_from_dict(d: Dict[str, Any]) -> GenerateConfig:
    """Inverse of :func:`config_to_dict`."""
    d = dict(d)
    d["loop"] = LoopParams(**d.get("loop", {}))
    d["sim"] = SimParams(**d.get("sim", {}))
    d["bounds"] = Bounds(**d.get("bounds", {}))
    d["policy"] = PolicyConfig(**d.get("policy", {}))
    return GenerateConfig(**d)


# ----------------------------------------------------------------------------- generation


def resolve_backend(backend: str) -> str:
    """``"auto"`` becomes ``"mjx"`` with an accelerator, ``"mujoco"`` on a CPU."""
    if backend == "auto":
        return "mujoco" if jax.default_backend() == "cpu" else "mjx"
    return backend


def _frame(loop, data, n_particles):
    return dict(
        particles=sim_env.particles(loop, data, n_particles),
        grippers=sim_env.gripper_pose(loop, data),
        handles=sim_env.handle_positions(loop, data),
        residual=sim_env.closing_residual(loop, data),
    )


def generate_episode(
    loop_model: sim_env.Loop,
    key: jax.Array,
    n_actions: int,
    n_particles: int,
    bounds: Bounds,
    policy: PolicyConfig = PolicyConfig(),
    data0=None,
) -> Dict[str, jax.Array]:
    """Roll out one random-policy episode. Pure JAX; ``n_actions`` and ``n_particles`` static.

    Args:
      loop_model: the compiled scene (:func:`soijax.sim.make_loop`).
      key: PRNG key of the episode.
      n_actions: actions in the episode (frames = ``n_actions + 1``).
      n_particles: particles per frame.
      bounds, policy: constraints and settings of :func:`random_action`.
      data0: start state. :func:`generate` passes the settled rest pose
        (:func:`rest_data`); ``None`` starts from :func:`soijax.sim.reset`, the flat
        circle the scene is built as (traceable, but not where episodes start).

    Returns:
      dict of ``particles (F, N, 3)``, ``grippers (F, 2, 4)``, ``handles (F, 2, 3)``,
      ``residual (F, 2)`` with frame 0 the start state, and ``actions (F-1, 8)``.
    """
    if data0 is None:
        data0 = sim_env.reset(loop_model)

    def body(data, k):
        grippers = sim_env.gripper_pose(loop_model, data)
        action = random_action(k, bounds, grippers, policy=policy)
        data = sim_env.step(loop_model, data, action)
        return data, (action, _frame(loop_model, data, n_particles))

    keys = jax.random.split(key, n_actions)
    _, (actions, frames) = jax.lax.scan(body, data0, keys)
    first = _frame(loop_model, data0, n_particles)
    out = {k: jnp.concatenate([first[k][None], frames[k]], axis=0) for k in first}
    out["actions"] = actions
    return out


def episode_keys(seed, indices) -> jax.Array:
    """Keys of episodes ``indices``: ``fold_in(PRNGKey(seed), i)`` each.

    ``seed`` is an int or an already made base key (traceable then).
    """
    base = jax.random.PRNGKey(seed) if isinstance(seed, (int, np.integer)) else seed
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(indices, jnp.uint32))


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
def make_batch_fn(n_actions: int, n_particles: int, bounds: Bounds, policy: PolicyConfig, vmap_width: int):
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
        return generate_episode(loop_model, key, n_actions, n_particles, bounds, policy, data0=data0)

    def batch(loop_model, data0, base_key, indices):
        keys = episode_keys(base_key, indices)
        groups = keys.reshape((-1, vmap_width) + keys.shape[1:])
        vone = jax.vmap(one, in_axes=(None, None, 0))
        out = jax.lax.map(lambda k: vone(loop_model, data0, k), groups)
        return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), out)

    return jax.jit(batch)


def _model_nv(loop: LoopParams) -> int:
    """Degrees of freedom of the scene: free joints on the two handles, ball joints elsewhere."""
    return 2 * 6 + 3 * (loop.n_links - 2)


def rest_data(mj_model, config: "GenerateConfig | None" = None):
    """``mjx.Data`` of the settled rest pose, computed in C MuJoCo (no XLA compile)."""
    from soijax.sim.host import rest_mjx_data

    config = config or GenerateConfig()
    return rest_mjx_data(config.loop, config.sim, mj_model)


def _atomic_write_bytes(path: str, write) -> None:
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


def _write_json(path: str, obj) -> None:
    _atomic_write_bytes(path, lambda f: f.write((json.dumps(obj, indent=2) + "\n").encode()))


def _write_chunk(path: str, arrays: Dict[str, np.ndarray]) -> None:
    _atomic_write_bytes(path, lambda f: np.savez(f, **arrays))


def _soijax_version() -> Optional[str]:
    try:
        from importlib.metadata import version

        return version("soijax")
    except Exception:
        import soijax

        return getattr(soijax, "__version__", None)


def _array_schema() -> Dict[str, Dict[str, Any]]:
    return {
        "particles": {"dtype": "float32", "shape": ["E", "F", "N", 3]},
        "grippers": {"dtype": "float32", "shape": ["E", "F", 2, 4]},
        "handles": {"dtype": "float32", "shape": ["E", "F", 2, 3]},
        "actions": {"dtype": "float32", "shape": ["E", "F-1", 8]},
        "residual": {"dtype": "float32", "shape": ["E", "F", 2]},
        "episode_index": {"dtype": "int64", "shape": ["E"]},
    }


def generate(
    config: GenerateConfig,
    out_dir: str,
    progress: bool = True,
    overwrite: bool = False,
) -> str:
    """Generate ``config.n_episodes`` episodes into ``out_dir`` (see the module docstring).

    One chunk per ``batch_size`` episodes. On the MJX backend one jitted batch function
    (memoised, :func:`make_batch_fn`) is compiled once and called per chunk, the last
    chunk padded rather than recompiled; on the C MuJoCo backend only the policy is
    jitted (:func:`soijax.data.host.generate_batch_host`). Chunks already present and
    valid from an earlier run with the same config are kept. Returns ``out_dir``.

    Raises:
      ValueError: ``out_dir`` holds a dataset with another config and not ``overwrite``.
    """
    from tqdm.auto import tqdm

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
            for name in os.listdir(out_dir):
                if _CHUNK_RE.match(name):
                    os.remove(os.path.join(out_dir, name))

    n, bsz, F, N = config.n_episodes, config.batch_size, config.n_frames, config.n_particles
    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "n_episodes": n,
        "n_frames": F,
        "n_particles": N,
        "n_actions": config.actions_per_episode,
        "config": cfg_dict,
        "arrays": _array_schema(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "soijax_version": _soijax_version(),
        "complete": False,
    }
    _write_json(meta_path, meta)

    backend = resolve_backend(config.backend)
    meta["backend"] = backend
    width, padded = 1, bsz
    if backend == "mjx":
        safe = cholesky_safe_width(_model_nv(config.loop))
        width = config.vmap_width or safe
        if width > safe and jax.default_backend() == "cpu":
            warnings.warn(
                f"vmap_width={width} > {safe}: jaxlib 0.10's parallel batched Cholesky can deadlock "
                "on CPU at this width (see soijax.data.dataset.cholesky_safe_width)",
                RuntimeWarning,
                stacklevel=2,
            )
        padded = -(-bsz // width) * width
        meta["vmap_width"] = width
    _write_json(meta_path, meta)
    n_chunks = math.ceil(n / bsz)
    chunks = []
    loop_model = mj_model = data0 = batch_fn = None
    with tqdm(total=n, desc="episodes", unit="ep", disable=not progress) as bar:
        for c in range(n_chunks):
            first, count = c * bsz, min(bsz, n - c * bsz)
            name = CHUNK_PATTERN.format(c)
            path = os.path.join(out_dir, name)
            chunks.append({"file": name, "first_episode": first, "n_episodes": count})
            if os.path.exists(path):
                try:
                    _read_chunk(path, F, N, expected_index=np.arange(first, first + count))
                    bar.update(count)
                    continue
                except ValueError:
                    pass  # recompute it
            idx = np.arange(first, first + padded)
            idx[count:] = first + count - 1  # pad by repeating the last episode
            if backend == "mujoco":
                out = generate_batch_host(config, idx[:count])
            else:
                if batch_fn is None:
                    loop_model, mj_model = sim_env.make_loop(config.loop, config.sim)
                    data0 = rest_data(mj_model, config)
                    base_key = jax.random.PRNGKey(config.seed)
                    batch_fn = make_batch_fn(
                        config.actions_per_episode, config.n_particles, config.bounds, config.policy, width
                    )
                out = jax.device_get(batch_fn(loop_model, data0, base_key, jnp.asarray(idx, jnp.uint32)))
            arrays = {k: np.asarray(v[:count], np.float32) for k, v in out.items()}
            arrays["episode_index"] = np.arange(first, first + count, dtype=np.int64)
            _write_chunk(path, {k: arrays[k] for k in ARRAY_NAMES})
            bar.update(count)

    meta["complete"] = True
    meta["chunks"] = chunks
    _write_json(meta_path, meta)
    return out_dir


# ----------------------------------------------------------------------------- loading


@dataclasses.dataclass
class Dataset:
    """A loaded dataset: numpy arrays stacked over all episodes, sorted by episode.

    Shapes as in the module docstring with ``E = n_episodes``; ``meta`` is the parsed
    ``meta.json``.
    """

    particles: np.ndarray  # (E, F, N, 3)
    grippers: np.ndarray  # (E, F, 2, 4)
    handles: np.ndarray  # (E, F, 2, 3)
    actions: np.ndarray  # (E, F-1, 8)
    residual: np.ndarray  # (E, F, 2)
    episode_index: np.ndarray  # (E,)
    meta: Dict[str, Any]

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
    def config(self) -> GenerateConfig:
        return config_from_dict(self.meta["config"])

    def arrays(self) -> Dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ARRAY_NAMES}

    def subset(self, indices) -> "Dataset":
        """The episodes at positions ``indices`` (e.g. one output of :func:`split_episodes`)."""
        idx = np.asarray(indices, dtype=np.int64)
        return Dataset(**{k: v[idx] for k, v in self.arrays().items()}, meta=self.meta)


def _read_chunk(path: str, n_frames: int, n_particles: int, expected_index=None) -> Dict[str, np.ndarray]:
    """Load and check one chunk; ValueError naming the file on any problem."""
    name = os.path.basename(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, OSError, ValueError, zlib.error, ...
        raise ValueError(f"corrupt chunk {name}: {type(e).__name__}: {e}") from e
    missing = [k for k in ARRAY_NAMES if k not in arrays]
    if missing:
        raise ValueError(f"chunk {name} lacks arrays {missing}")

    E = arrays["episode_index"].shape[0] if arrays["episode_index"].ndim == 1 else -1
    F, N = n_frames, n_particles
    expected = {
        "particles": (E, F, N, 3),
        "grippers": (E, F, 2, 4),
        "handles": (E, F, 2, 3),
        "actions": (E, F - 1, 8),
        "residual": (E, F, 2),
        "episode_index": (E,),
    }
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
    if E < 1:
        raise ValueError(f"chunk {name} holds no episodes")
    if expected_index is not None and not np.array_equal(arrays["episode_index"], expected_index):
        raise ValueError(f"chunk {name}: episode_index {arrays['episode_index']} != {expected_index}")
    return arrays


def load_dataset(path: str) -> Dataset:
    """Load and validate a dataset directory written by :func:`generate`.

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
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{meta_path}: format version {meta.get('version')!r}, this code reads {FORMAT_VERSION}")
    try:
        n_eps, F, N = int(meta["n_episodes"]), int(meta["n_frames"]), int(meta["n_particles"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{meta_path}: missing or bad n_episodes / n_frames / n_particles ({e})") from e

    names = sorted(n for n in os.listdir(path) if _CHUNK_RE.match(n))
    parts = [_read_chunk(os.path.join(path, n), F, N) for n in names]
    if parts:
        stacked = {k: np.concatenate([p[k] for p in parts], axis=0) for k in ARRAY_NAMES}
    else:
        stacked = {
            "particles": np.zeros((0, F, N, 3), np.float32),
            "grippers": np.zeros((0, F, 2, 4), np.float32),
            "handles": np.zeros((0, F, 2, 3), np.float32),
            "actions": np.zeros((0, F - 1, 8), np.float32),
            "residual": np.zeros((0, F, 2), np.float32),
            "episode_index": np.zeros((0,), np.int64),
        }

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
    return Dataset(**stacked, meta=meta)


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
