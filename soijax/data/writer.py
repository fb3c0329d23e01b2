"""Writing a dataset: :func:`generate` runs the episodes chunk by chunk, resumably, on
either physics backend and over several devices or processes.

A rerun into the same directory with the same config keeps the chunks that load cleanly
(a killed run's temporary files removed, its ``created`` time kept) and computes the
rest; a directory of another config is refused unless ``overwrite=True``. Before any
episode, the directory is checked writable with room for the chunks still to write
(:func:`dataset_bytes`), else an :class:`~soijax.fileio.OutputError` names the fix.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from typing import Any, Callable, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from soijax import device, faults
from soijax import distributed as dist
from soijax.data import format as fmt
from soijax.data.config import GenerateConfig
from soijax.data.host import generate_batch_host
from soijax.data.mjx_gen import episode_scenes, make_batch_fn, rest_data, varying_leaves
from soijax.data.sharded import make_sharded_batch_fn
from soijax.fileio import check_writable
from soijax.sim import env as sim_env
from soijax.sim.host import HostLoop
from soijax.sim.scene import dof

# ``on_chunk(chunk, episodes_done)``: called after each chunk this process writes
ChunkCallback = Callable[[int, int], None]


def _holds_config(meta_path: str, cfg_dict: Dict[str, Any]) -> bool:
    """Whether ``meta_path`` is a readable meta of this format version and config."""
    try:
        with open(meta_path) as f:
            old = json.load(f)
    except (OSError, ValueError):
        return False
    return (
        isinstance(old, dict)
        and old.get("format") == fmt.FORMAT_NAME
        and old.get("version") == fmt.FORMAT_VERSION
        and old.get("config") == cfg_dict
    )


def dataset_bytes(config: GenerateConfig, n_episodes: Optional[int] = None) -> int:
    """Bytes of the arrays of ``n_episodes`` (default all) episodes of ``config``'s dataset.

    The sum of :mod:`soijax.data.format`'s arrays at their dtypes (images included when
    ``camera_every > 0``), without the few hundred bytes of ``.npz`` headers a chunk adds.
    """
    lay = fmt.config_layout(config)
    schema = fmt.array_schema(config.camera_every)
    sizes = {"E": 1, "F": lay.F, "A": lay.A, "N": lay.N, "S": lay.S or 0}
    if lay.obs is not None:
        frames, views, height, width = lay.obs
        sizes.update(F_obs=len(frames), V=views, H=height, W=width)
    per_episode = 0
    for name, spec in schema.items():
        if name == "obs_frame":  # once per chunk, not per episode
            continue
        per_episode += int(np.prod([sizes.get(d, d) for d in spec["shape"]])) * np.dtype(spec["dtype"]).itemsize
    return per_episode * (config.n_episodes if n_episodes is None else n_episodes)


def _created(meta_path: str, cfg_dict: Dict[str, Any]) -> Optional[str]:
    """The ``created`` time of the same config's dataset at ``meta_path``, if there is one."""
    if not _holds_config(meta_path, cfg_dict):
        return None
    with open(meta_path) as f:
        return json.load(f).get("created")


def _prepare_dir(out_dir: str, config: GenerateConfig, overwrite: bool, main_process: bool) -> None:
    """Make ``out_dir`` ready to resume into: refuse (or with ``overwrite`` clear) another
    config's chunks, and remove the temporary files a killed run left."""
    os.makedirs(out_dir, exist_ok=True)
    meta_path = os.path.join(out_dir, fmt.META_FILE)
    if os.path.exists(meta_path) and not _holds_config(meta_path, fmt.json_config(config)):
        if not overwrite:
            raise ValueError(
                f"{out_dir} already holds a dataset with a different config (or an unreadable "
                f"{fmt.META_FILE}); choose another directory or pass overwrite=True"
            )
        for name in os.listdir(out_dir) if main_process else ():
            if fmt.CHUNK_RE.match(name):
                os.remove(os.path.join(out_dir, name))
    for name in os.listdir(out_dir) if main_process else ():  # half-written chunks of a killed run
        if fmt.TMP_RE.match(name):
            try:
                os.remove(os.path.join(out_dir, name))
            except OSError:
                pass


def _mjx_width(config: GenerateConfig, n_dev: int) -> Tuple[int, int]:
    """``(vmap_width, padded batch)`` of the MJX backend: episodes per vmap, and the chunk
    size rounded up to a multiple of ``vmap_width · n_dev``."""
    bsz = config.batch_size
    safe = sim_env.cholesky_safe_width(dof(config.loop)[1])
    # the cap matters on a CPU only; an accelerator vectorises the whole batch
    width = config.vmap_width or (-(-bsz // n_dev) if device.accelerated() else safe)
    if width > safe and not device.accelerated():
        warnings.warn(
            f"vmap_width={width} > {safe}: jaxlib 0.10's parallel batched Cholesky can deadlock "
            "on CPU at this width (see soijax.sim.cholesky_safe_width)",
            RuntimeWarning,
            stacklevel=3,
        )
    return width, -(-bsz // (width * n_dev)) * width * n_dev


def _mjx_runner(config: GenerateConfig, width: int, n_dev: int) -> Callable[[np.ndarray], Dict[str, Any]]:
    """``run(indices (P,)) -> dict of (P, ...) host arrays`` on MJX, ``P`` the padded batch."""
    loop_model, mj_model = sim_env.make_loop(config.loop, config.sim)
    base_key = jax.random.PRNGKey(config.seed)
    varying = varying_leaves(config) if config.physics.varied else ()
    sizes = (
        config.actions_per_episode,
        config.n_particles,
        config.bounds,
        config.policy,
        width,
        config.frames_per_action,
    )
    if n_dev > 1:
        batch_fn = make_sharded_batch_fn(*sizes, dist.make_mesh(n_dev, local=True), varying=varying)
    else:
        batch_fn = make_batch_fn(*sizes, varying=varying)
    if not varying:  # one scene and rest state for every episode (what physics varies changes nothing here)
        data0 = rest_data(mj_model, config)
        return lambda idx: jax.device_get(batch_fn(loop_model, data0, base_key, jnp.asarray(idx, jnp.uint32)))

    def run(idx):  # each episode's own scene values and rest state
        leaves, data0 = episode_scenes(config, idx, varying)
        return jax.device_get(batch_fn(loop_model, data0, base_key, jnp.asarray(idx, jnp.uint32), leaves))

    return run


def _host_runner(config: GenerateConfig) -> Callable[[np.ndarray], Dict[str, Any]]:
    """``run(indices (B,)) -> dict of (B, ...) arrays`` on C MuJoCo, one scene per episode of a batch
    (built for each episode when its physics is drawn, :func:`~soijax.data.host.generate_batch_host`)."""
    loops = None if config.physics.varied else [HostLoop(config.loop, config.sim) for _ in range(config.batch_size)]
    return lambda idx: generate_batch_host(config, idx, loops=loops)


def _chunk_arrays(config: GenerateConfig, out: Dict[str, Any], first: int, count: int) -> Dict[str, np.ndarray]:
    """The arrays of the chunk of episodes ``[first, first + count)`` from a (padded) batch output."""
    schema = fmt.array_schema(config.camera_every)
    arrays = {k: np.asarray(v[:count], dtype=schema[k]["dtype"]) for k, v in out.items()}
    arrays["episode_index"] = np.arange(first, first + count, dtype=np.int64)
    arrays["physics"] = np.stack([fmt.physics_row(config.episode_loop(i)) for i in range(first, first + count)])
    if config.camera_every:
        arrays["obs_frame"] = config.obs_frame.astype(np.int64)
    return {k: arrays[k] for k in schema}


def generate(
    config: GenerateConfig,
    out_dir: str,
    progress: bool = True,
    overwrite: bool = False,
    devices: Optional[int] = 0,
    on_chunk: Optional[ChunkCallback] = None,
) -> str:
    """Generate ``config.n_episodes`` episodes into ``out_dir`` (:mod:`soijax.data.format`).

    One chunk per ``batch_size`` episodes. On MJX one memoised jitted batch function
    (:func:`soijax.data.make_batch_fn`) serves every chunk, the last one padded rather than
    recompiled; on C MuJoCo only the policy is jitted. Returns ``out_dir``.

    On MJX the episodes of a chunk are split over ``devices`` local devices (``0``: all;
    ``1``: the single-device path; :func:`soijax.data.sharded.make_sharded_batch_fn`), and
    on an accelerator an unset ``vmap_width`` becomes the per-device share of the batch;
    C MuJoCo ignores ``devices``. In a multi-process run chunk ``c`` is computed by process
    ``c mod process_count`` and process 0 writes ``meta.json``.

    Args:
      on_chunk: ``on_chunk(c, episodes_done)``, called after chunk ``c`` is written (not
        for chunks kept from an earlier run), ``episodes_done`` the episodes of chunks ``0 .. c``.

    Raises:
      ValueError: ``out_dir`` holds a dataset with another config and not ``overwrite``;
        camera observations asked of the MJX backend.
    """
    from tqdm.auto import tqdm

    backend = device.simulator(config.backend, cameras=bool(config.camera_every))
    if backend == "mjx" and config.camera_every:
        raise ValueError("camera_every > 0 needs the C MuJoCo backend")
    main_process, n_proc, proc = jax.process_index() == 0, jax.process_count(), jax.process_index()
    n_dev = dist.device_count(devices, local=True) if backend == "mjx" else 1
    meta_path = os.path.join(out_dir, fmt.META_FILE)
    have = 0  # bytes of chunks already on disk: a resumed run needs room only for the rest
    if os.path.isdir(out_dir):
        have = sum(os.path.getsize(os.path.join(out_dir, name)) for name in fmt.chunk_files(out_dir))
    check_writable(out_dir, max(0, dataset_bytes(config) - have), "dataset")
    created = _created(meta_path, fmt.json_config(config))
    _prepare_dir(out_dir, config, overwrite, main_process)

    n, bsz = config.n_episodes, config.batch_size
    layout = fmt.config_layout(config)
    meta = fmt.build_meta(config, backend)
    if created:  # resuming: the dataset is the first run's
        meta["created"] = created
    width, padded = 1, bsz
    if backend == "mjx":
        width, padded = _mjx_width(config, n_dev)
        meta["vmap_width"] = width
        if n_dev > 1:
            meta["devices"] = n_dev
    if n_proc > 1:
        meta["processes"] = n_proc
    if main_process:
        fmt.write_meta(meta_path, meta)
    dist.barrier("soijax.generate.start")
    chunks = []
    run = None  # built at the first chunk to compute: a fully resumed run compiles nothing
    with tqdm(total=n, desc="episodes", unit="ep", disable=not progress) as bar:
        for c in range(math.ceil(n / bsz)):
            first, count = c * bsz, min(bsz, n - c * bsz)
            name = fmt.CHUNK_PATTERN.format(c)
            path = os.path.join(out_dir, name)
            chunks.append({"file": name, "first_episode": first, "n_episodes": count})
            if c % n_proc != proc:  # another process's chunk
                bar.update(count)
                continue
            if os.path.exists(path):
                try:
                    fmt.read_chunk(path, layout, expected_index=np.arange(first, first + count))
                    bar.update(count)
                    continue
                except ValueError:
                    pass  # recompute it
            if run is None:
                run = _host_runner(config) if backend == "mujoco" else _mjx_runner(config, width, n_dev)
            idx = np.arange(first, first + padded)
            idx[count:] = first + count - 1  # pad by repeating the last episode
            out = run(idx[:count] if backend == "mujoco" else idx)
            fmt.write_chunk(path, _chunk_arrays(config, out, first, count))
            faults.checkpoint("generate.chunk")
            bar.update(count)
            if on_chunk is not None:
                on_chunk(c, first + count)

    dist.barrier("soijax.generate.done")
    meta["complete"] = True
    meta["chunks"] = chunks
    if main_process:
        fmt.write_meta(meta_path, meta)
    dist.barrier("soijax.generate.meta")
    return out_dir


__all__ = ["ChunkCallback", "dataset_bytes", "generate"]
