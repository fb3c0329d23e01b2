"""The device-dependent defaults of the commands, decided in one place.

An accelerator runs the paper's planner and model, MJX scenes and one batched solve of
every trial at once; a CPU the light planner (:data:`soijax.planning.mpc.PRESETS`
``"cpu"``), the small model, C MuJoCo and one solve per trial, 4 trials a chunk (on two
cores a batch of 4 took as long as 4 solves and twice as long to compile: 105 s against
63 s). ``soijax demo``, ``evaluate`` and ``plan`` print :func:`describe` when they start.
"""

from __future__ import annotations

import os
from typing import NamedTuple


class DeviceDefaults(NamedTuple):
    """What ``"auto"`` (or an unset option) means on this machine.

    Attributes:
      platform: JAX's default backend (``cpu``, ``gpu``, ``tpu``).
      device: the first device's kind (e.g. ``NVIDIA H100 80GB HBM3``, ``cpu``).
      count: local devices.
      cores: CPU cores this process may use.
      backend: the simulator, ``mjx`` or ``mujoco``.
      solver: ``batch`` (one batched solve a step) or ``each`` (one solve per scene).
      planner: the :meth:`~soijax.planning.PlannerConfig.preset` name, ``paper`` or ``cpu``.
      model_size: the shipped GNN's size, ``paper`` or ``small``.
      chunk: trials run at once by ``soijax evaluate``; 0: all of them.
    """

    platform: str
    device: str
    count: int
    cores: int
    backend: str
    solver: str
    planner: str
    model_size: str
    chunk: int

    @property
    def accelerator(self) -> bool:
        return self.platform != "cpu"


def accelerated() -> bool:
    """Whether JAX's default backend is an accelerator (imports JAX)."""
    import jax

    return jax.default_backend() != "cpu"


def simulator(backend: str, cameras: bool = False) -> str:
    """A simulator backend with ``"auto"`` resolved: MJX on an accelerator; C MuJoCo on a CPU,
    where it is faster for one scene, or when cameras render (MJX has no renderer)."""
    if backend == "auto":
        return "mjx" if accelerated() and not cameras else "mujoco"
    return backend


def defaults() -> DeviceDefaults:
    """The defaults of the machine this process runs on (imports JAX)."""
    import jax

    platform = jax.default_backend()
    fast = accelerated()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return DeviceDefaults(
        platform=platform,
        device=jax.devices()[0].device_kind,
        count=jax.local_device_count(),
        cores=cores,
        backend=simulator("auto"),
        solver="batch" if fast else "each",
        planner="paper" if fast else "cpu",
        model_size="paper" if fast else "small",
        chunk=0 if fast else 4,
    )


def describe(d: DeviceDefaults) -> str:
    """One line: the device and what the defaults chose on it."""
    where = f"{d.count} × {d.device}" if d.accelerator else f"cpu ({d.cores} cores)"
    chunk = "all trials" if d.chunk == 0 else f"{d.chunk} trials"
    return (
        f"device: {where}; defaults: backend {d.backend}, solver {d.solver}, planner {d.planner}, "
        f"model {d.model_size}, chunk {chunk}"
    )


def announce(echo=print) -> DeviceDefaults:
    """:func:`defaults`, after printing :func:`describe` of them: what a command starts with."""
    d = defaults()
    echo(describe(d))
    return d


__all__ = ["DeviceDefaults", "accelerated", "announce", "defaults", "describe", "simulator"]
