"""Batched planning over several devices (see :mod:`soijax.distributed`).

:class:`ShardedController` solves many independent scenes at once, like
:meth:`soijax.control.Controller.solve_batch`, with the scenes split over a mesh's
``"data"`` axis: inside ``shard_map`` every device calls the controller's own
``solve_batch`` on its ``B / n_devices`` scenes, so whatever the controller does per
batch, each device does on its share (the learned model's parameters go to every
device whole). The batch is padded to a multiple of the device count by repeating
the last scene and the padding is stripped from the result. One compile per batch
size (and mesh); ``traces`` counts them.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from soijax import distributed as dist
from soijax.control.mpc import Controller
from soijax.models import gnn as model_lib
from soijax.planning.mpc import PlanResult


class ShardedController:
    """``solve_batch`` of a :class:`Controller`, with the scenes split over devices.

    Args:
      controller: the single-device controller whose ``solve_batch`` runs on each device.
      devices: ``0`` every device (all processes'), ``n`` the first ``n``; ignored when
        ``mesh`` is given.
      mesh: a 1-D mesh with axis ``axis`` (:func:`soijax.distributed.make_mesh`).
    """

    def __init__(self, controller: Controller, devices: int = 0, mesh: Optional[Mesh] = None, axis: str = dist.AXIS):
        self.controller = controller
        self.mesh = mesh if mesh is not None else dist.make_mesh(devices)
        self.axis = axis
        self.traces = 0

        def local(states, targets, keys, warm):
            self.traces += 1  # runs only while tracing
            return controller.solve_batch(states, targets, keys, warm)

        spec = P(axis)
        self._solve = jax.jit(
            jax.shard_map(local, mesh=self.mesh, in_specs=(spec, spec, spec, spec), out_specs=spec, check_vma=False)
        )

    @property
    def n_devices(self) -> int:
        return self.mesh.size

    def solve_batch(
        self, states: model_lib.DynState, targets: jax.Array, keys: jax.Array, warm: Optional[jax.Array] = None
    ) -> PlanResult:
        """Solve ``B`` independent scenes; same arguments and result as :meth:`Controller.solve_batch`.

        The result's arrays are split over the mesh along the scene axis (``B`` rows; in
        a multi-process run gather them with :func:`soijax.distributed.to_host`).
        """
        b = targets.shape[0]
        if warm is None:
            warm = jnp.zeros((b, self.controller.planner.horizon, 8), jnp.float32)
        args, _ = dist.pad_batch((states, targets, keys, warm), self.n_devices)
        out = self._solve(*dist.shard_batch(args, self.mesh, self.axis))
        return out if dist.padded_size(b, self.n_devices) == b else dist.unpad(out, b)


def solve_batch_sharded(controller: Controller, states, targets, keys, warm=None, devices: int = 0) -> PlanResult:
    """One sharded batched solve (builds a :class:`ShardedController`; keep one to reuse its compile)."""
    return ShardedController(controller, devices).solve_batch(states, targets, keys, warm)


__all__ = ["ShardedController", "solve_batch_sharded"]
