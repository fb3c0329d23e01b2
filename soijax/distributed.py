"""More than one device: meshes, sharded batches and multi-host start-up.

Everything that runs on several devices does it one way: a 1-D :class:`jax.sharding.Mesh`
with one axis, ``"data"`` (:func:`make_mesh`), the batch axis split over it
(:func:`shard_batch`, padded by :func:`pad_batch`) and the rest replicated
(:func:`replicate`): MJX data generation (with several processes chunk ``c`` goes to process
``c mod process_count``), data-parallel training (:mod:`soijax.models.parallel`) and batched
planning (:class:`soijax.control.ShardedController`). ``devices``: ``0`` is every device of
every process, ``n > 0`` the first ``n``; one device runs the single-device code.

Several hosts: every process calls :func:`initialize` first (the ``soijax`` command does
when ``SOIJAX_COORDINATOR`` or ``JAX_COORDINATOR_ADDRESS`` is set) and runs the same program
on the same inputs, e.g. ``SOIJAX_COORDINATOR=10.0.0.1:8476 SOIJAX_NUM_PROCESSES=2
SOIJAX_PROCESS_ID=0 soijax train data/ --out m.msgpack`` on one host and ``..._ID=1`` on the
other. Each builds the same global batch, :func:`shard_batch` takes only its local rows, and
process 0 alone writes files. ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` gives
one CPU process ``N`` devices: how the tests check sharded against single-device results.
"""

from __future__ import annotations

import os
from typing import Any, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "data"

ENV_COORDINATOR = "SOIJAX_COORDINATOR"
ENV_NUM_PROCESSES = "SOIJAX_NUM_PROCESSES"
ENV_PROCESS_ID = "SOIJAX_PROCESS_ID"


def initialize(
    coordinator_address: Optional[str] = None,
    num_processes: Optional[int] = None,
    process_id: Optional[int] = None,
    local_device_ids: Optional[Sequence[int]] = None,
    auto: bool = False,
) -> bool:
    """Join a multi-process JAX run (:func:`jax.distributed.initialize`); call before any other JAX work.

    Arguments left ``None`` come from ``SOIJAX_COORDINATOR`` (``host:port`` of process 0),
    ``SOIJAX_NUM_PROCESSES``, ``SOIJAX_PROCESS_ID``, then JAX's ``JAX_*`` equivalents. Without
    a coordinator nothing happens, unless ``auto`` asks JAX's cluster detection (SLURM, Open
    MPI, Kubernetes, TPU pods); a second call does nothing. CPU processes talk through gloo.
    Returns whether this process is part of a multi-process run.
    """
    from jax._src import distributed as _dist  # the only record of an earlier initialize

    if getattr(_dist.global_state, "client", None) is not None:
        return jax.process_count() > 1
    env = os.environ

    def pick(value, *names):
        if value is not None:
            return value
        for n in names:
            if env.get(n):
                return env[n]
        return None

    coordinator_address = pick(coordinator_address, ENV_COORDINATOR, "JAX_COORDINATOR_ADDRESS")
    num_processes = pick(num_processes, ENV_NUM_PROCESSES, "JAX_NUM_PROCESSES")
    process_id = pick(process_id, ENV_PROCESS_ID, "JAX_PROCESS_ID")
    if coordinator_address is None and not auto:
        return False
    try:  # CPU processes need a collectives backend to reduce across hosts
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except Exception:  # noqa: BLE001 - an option this jax does not have
        pass
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=None if num_processes is None else int(num_processes),
        process_id=None if process_id is None else int(process_id),
        local_device_ids=local_device_ids,
    )
    return jax.process_count() > 1


def resolve_devices(n_devices: Optional[int] = 0, local: bool = False) -> list:
    """The devices a ``devices`` setting means: ``0``/``None`` all, ``n`` the first ``n``.

    ``local``: only this process's devices (per-process work, e.g. data generation), else
    all processes'. ValueError for more devices than exist, or a negative count.
    """
    avail = jax.local_devices() if local else jax.devices()
    n = len(avail) if not n_devices else int(n_devices)
    if n < 0:
        raise ValueError(f"devices must be 0 (all) or positive, got {n_devices}")
    if n > len(avail):
        kind = "local " if local else ""
        raise ValueError(
            f"devices={n} but only {len(avail)} {kind}{jax.default_backend()} devices exist "
            "(on a CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N makes N)"
        )
    if not local and n < len(avail) and jax.process_count() > 1 and n % jax.process_count():
        raise ValueError(f"devices={n} must be a multiple of the {jax.process_count()} processes")
    if not local and jax.process_count() > 1 and n < len(avail):
        per = n // jax.process_count()  # the same number from every process
        return [d for p in range(jax.process_count()) for d in [d for d in avail if d.process_index == p][:per]]
    return list(avail[:n])


def device_count(n_devices: Optional[int] = 0, local: bool = False) -> int:
    """How many devices ``n_devices`` resolves to (see :func:`resolve_devices`)."""
    return len(resolve_devices(n_devices, local))


def make_mesh(n_devices: Optional[int] = 0, axis: str = AXIS, local: bool = False) -> Mesh:
    """A 1-D mesh named ``axis`` over the devices of :func:`resolve_devices`."""
    return Mesh(np.asarray(resolve_devices(n_devices, local)), (axis,))


def batch_sharding(mesh: Mesh, axis: str = AXIS) -> NamedSharding:
    """Leading axis split over ``axis``, the rest whole."""
    return NamedSharding(mesh, P(axis))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """The same value on every device of ``mesh``."""
    return NamedSharding(mesh, P())


def _put(x, sharding: NamedSharding):
    x = np.asarray(x) if not isinstance(x, jax.Array) or not x.is_fully_addressable else x
    if isinstance(x, jax.Array) and x.sharding == sharding:
        return x
    if sharding.is_fully_addressable:
        return jax.device_put(x, sharding)
    # multi-process: every process holds the whole host value and hands over its devices' part
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def shard_batch(tree, mesh: Mesh, axis: str = AXIS):
    """Put every leaf of ``tree`` on ``mesh``, split along its leading axis.

    The leading size must be a multiple of the mesh size (:func:`pad_batch`). In a
    multi-process run every process passes the same global value.
    """
    n = mesh.size
    for x in jax.tree_util.tree_leaves(tree):
        if np.shape(x)[0] % n:
            raise ValueError(f"leading axis {np.shape(x)[0]} is not a multiple of the {n} devices (pad_batch)")
    sharding = batch_sharding(mesh, axis)
    return jax.tree_util.tree_map(lambda x: _put(x, sharding), tree)


def replicate(tree, mesh: Mesh):
    """Put every leaf of ``tree`` whole on every device of ``mesh``."""
    sharding = replicated_sharding(mesh)
    return jax.tree_util.tree_map(lambda x: _put(x, sharding), tree)


def padded_size(n: int, multiple: int) -> int:
    """``n`` rounded up to a multiple of ``multiple``."""
    return -(-int(n) // int(multiple)) * int(multiple)


def pad_batch(tree, multiple: int) -> Tuple[Any, int]:
    """Pad every leaf's leading axis to a multiple of ``multiple`` by repeating its last row.

    Returns ``(padded tree, original size)``; :func:`unpad` strips the padding again.
    """
    sizes = {int(np.shape(x)[0]) for x in jax.tree_util.tree_leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"leaves disagree on the batch size: {sorted(sizes)}")
    (b,) = sizes
    extra = padded_size(b, multiple) - b
    if not extra:
        return tree, b

    def pad(x):
        xp = jnp if isinstance(x, jax.Array) else np
        return xp.concatenate([x, xp.repeat(x[-1:], extra, axis=0)], axis=0)

    return jax.tree_util.tree_map(pad, tree), b


def unpad(tree, n: int):
    """The first ``n`` rows of every leaf (undoes :func:`pad_batch`)."""
    return jax.tree_util.tree_map(lambda x: x[:n], tree)


def to_host(tree):
    """Every leaf as a numpy array on this host, gathered from all processes if need be."""

    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(jax.device_get(x))

    return jax.tree_util.tree_map(get, tree)


def is_main_process() -> bool:
    """Process 0: the one that writes files."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait for every process to get here (nothing with one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


__all__ = [
    "AXIS",
    "ENV_COORDINATOR",
    "ENV_NUM_PROCESSES",
    "ENV_PROCESS_ID",
    "barrier",
    "batch_sharding",
    "device_count",
    "initialize",
    "is_main_process",
    "make_mesh",
    "pad_batch",
    "padded_size",
    "replicate",
    "replicated_sharding",
    "resolve_devices",
    "shard_batch",
    "to_host",
    "unpad",
]
