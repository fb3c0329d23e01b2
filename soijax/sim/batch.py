"""A batch of plants: many independent scenes of one loop, advanced together.

Evaluation runs many closed-loop trials on one scene; a :class:`PlantBatch` steps
``size`` of them with one call, one action each. Nothing couples the scenes: scene ``i``
behaves as one :class:`soijax.sim.Plant` would, and its state vectors are a plant's, so
that they restore on either. :class:`HostBatch` (C MuJoCo, float64, the reference and
the fast one on a CPU) and :class:`MjxBatch` (one jitted ``vmap``, float32, for
accelerators); :func:`make_batch` picks one by name. Read-outs are new float64 arrays,
leading axis ``size``.
"""

from __future__ import annotations

import copy
import functools
import operator
from typing import Optional, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from soijax import device
from soijax.scene import LoopParams, SimParams
from soijax.sim import cphysics
from soijax.sim import env as sim_env
from soijax.sim.host import HostLoop
from soijax.sim.scene import STATE_PARTS, state_size


@runtime_checkable
class PlantBatch(Protocol):
    """``size`` independent scenes of one loop, advanced in place together; actions ``(size, 8)``.

    Attributes:
      size: the number of scenes ``B``.
      params, sim: the loop and its integration settings, every scene's (:mod:`soijax.scene`).
      mj_model: the C ``mujoco.MjModel`` of the scene, for the cameras, with :meth:`mj_data`.
    """

    size: int
    params: LoopParams
    sim: SimParams
    mj_model: object  # mujoco.MjModel

    def reset(self) -> None:
        """Every scene back to the loop hanging at rest (:func:`soijax.sim.cphysics.rest_state`)."""

    def set_states(self, states) -> None:
        """Go to state vectors ``(B, S)``, row ``i`` for scene ``i`` (:meth:`Plant.set_state`)."""

    def states(self) -> np.ndarray:
        """(B, S) physics states, row ``i`` that of scene ``i`` (:meth:`Plant.state`)."""

    def step(self, actions) -> None:
        """Apply one action per scene, ``(B, 8)``; each scene as :meth:`Plant.step`."""

    def particles(self, n: int = 64) -> np.ndarray:
        """(B, n, 3) ground-truth particles of each scene (:meth:`Plant.particles`)."""

    def gripper_pose(self) -> np.ndarray:
        """(B, 2, 4) ``(x, y, z, yaw)`` of each scene's grippers."""

    def handle_positions(self) -> np.ndarray:
        """(B, 2, 3) centres of each scene's two handle links."""

    def closing_residual(self) -> np.ndarray:
        """(B, 2) gap, in metres, at each scene's two closing connects (≈ 0)."""

    def mj_data(self, i: int):
        """A C ``mujoco.MjData`` of scene ``i``, kinematics current (:meth:`Plant.mj_data`): read only."""


def _check_size(size, name: str = "size") -> int:
    try:
        size = operator.index(size)
    except TypeError:
        raise TypeError(f"a batch's {name} must be an integer, got {size!r}") from None
    if size < 1:
        raise ValueError(f"a batch's {name} must be at least 1 (scenes), got {name}={size}")
    return size


def _check_rows(x, size: int, width: int, what: str, row: str) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.shape != (size, width):
        raise ValueError(
            f"{what} must be (size, {width}) = ({size}, {width}), one {row} per scene; got shape {x.shape}"
        )
    return x


def _check_index(i, size: int) -> int:
    i = operator.index(i)
    if not -size <= i < size:
        raise IndexError(f"scene {i} out of range for a batch of {size}")
    return i % size


class HostBatch:
    """``size`` scenes in C MuJoCo, a :class:`PlantBatch`: :class:`~soijax.sim.host.HostLoop`
    plants (``self.plants``) sharing one ``MjModel`` and rest state, so that scene ``i`` is
    a :class:`HostLoop` to the bit.

    Stepped in turn, not in threads: an action interleaves its 50 ``mj_step`` calls with
    Python under the GIL, and two threads were no faster (``benchmarks/RESULTS.md``).
    """

    def __init__(self, loop: LoopParams = LoopParams(), sim: SimParams = SimParams(), size: int = 1):
        import mujoco

        size = _check_size(size)
        first = HostLoop(loop, sim)
        plants = [first]
        for _ in range(size - 1):
            # a HostLoop's state is its MjData; the model, layout and rest state are shared
            p = copy.copy(first)
            p.data = mujoco.MjData(first.model)
            p.reset()
            plants.append(p)
        self.plants = tuple(plants)
        self.size, self.params, self.sim = size, loop, sim
        self._S = state_size(loop)

    @property
    def mj_model(self):
        """The ``mujoco.MjModel`` every scene shares."""
        return self.plants[0].model

    def mj_data(self, i: int):
        """Scene ``i``'s own ``MjData`` (not a copy), kinematics current."""
        return self.plants[_check_index(i, self.size)].data

    def reset(self) -> None:
        for p in self.plants:
            p.reset()

    def set_states(self, states) -> None:
        states = _check_rows(states, self.size, self._S, "states", "state vector")
        for p, s in zip(self.plants, states):
            p.set_state(s)

    def states(self) -> np.ndarray:
        return np.stack([p.state() for p in self.plants])

    def step(self, actions) -> None:
        actions = _check_rows(actions, self.size, sim_env.ACTION_DIM, "actions", "action")
        for p, a in zip(self.plants, actions):
            p.step(a)

    def particles(self, n: int = 64) -> np.ndarray:
        return np.stack([p.particles(n) for p in self.plants])

    def gripper_pose(self) -> np.ndarray:
        return np.stack([p.gripper_pose() for p in self.plants])

    def handle_positions(self) -> np.ndarray:
        return np.stack([p.handle_positions() for p in self.plants])

    def closing_residual(self) -> np.ndarray:
        return np.stack([p.closing_residual() for p in self.plants])


class MjxBatch:
    """``size`` scenes in MJX, a :class:`PlantBatch`: one ``mjx.Data`` (``self.data``,
    float32, leading axis ``size``, kinematics current after each method).

    :meth:`step` is one jitted ``vmap`` of :func:`soijax.sim.env.step` over the scenes,
    compiled once per process for a given scene and size; the read-outs are jitted
    vmaps too. The rest state and the states the batch is set to are computed in C
    MuJoCo (:func:`soijax.sim.cphysics.state_data`), scene by scene, and stacked onto
    the device, which costs no XLA compile.

    Args:
      loop, sim: the scene.
      size: the number of scenes.
      vmap_width: scenes per ``vmap`` of :meth:`step`; wider batches run in groups of
        this many, one group after another (``lax.map``). Default: all of them at once,
        except on a CPU backend, where it is capped at
        :func:`soijax.sim.env.cholesky_safe_width` (jaxlib 0.10's CPU runtime can
        deadlock on wider batched Cholesky factorisations, see there).
    """

    def __init__(
        self,
        loop: LoopParams = LoopParams(),
        sim: SimParams = SimParams(),
        size: int = 1,
        vmap_width: Optional[int] = None,
    ):
        size = _check_size(size)
        self.size, self.params, self.sim = size, loop, sim
        self.loop, self.model = sim_env.make_loop(loop, sim)
        if vmap_width is None:
            vmap_width = size
            if not device.accelerated():
                vmap_width = min(size, sim_env.cholesky_safe_width(self.model.nv))
        else:
            vmap_width = min(_check_size(vmap_width, "vmap_width"), size)
        self.vmap_width = vmap_width
        self._step = _jit_step(self.vmap_width)
        self._S = state_size(loop)
        self._rest = None
        self.reset()

    @property
    def mj_model(self):
        """The ``mujoco.MjModel`` of the scene (what the cameras render)."""
        return self.model

    def _put(self, datas):
        """One batched ``mjx.Data`` on the default device from the C ``MjData`` of each scene.

        Each scene is converted by ``mjx.put_data`` onto the host CPU (on an accelerator,
        no round trip per scene), the scenes are stacked in numpy and put on the default
        device at once: no XLA compile.
        """
        from mujoco import mjx

        try:
            cpu = jax.devices("cpu")[0]
        except RuntimeError:  # JAX_PLATFORMS without the CPU: straight onto the default device
            cpu = None
        scenes = [mjx.put_data(self.model, d, device=cpu) for d in datas]
        if len(scenes) == 1:  # one state for every scene
            stacked = jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x)[None], self.size, 0), scenes[0])
        else:
            stacked = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *scenes)
        # committed to the device, as jitted outputs are: jit would compile anew for an
        # uncommitted input after a committed one
        return jax.device_put(stacked, jax.devices()[0])

    def reset(self) -> None:
        """Every scene back to the settled rest pose (:func:`soijax.sim.cphysics.rest_state`,
        computed once)."""
        if self._rest is None:
            rest = cphysics.rest_state(self.model, self.sim)
            self._rest = self._put([cphysics.state_data(self.model, self.params, rest)])
        self.data = self._rest

    def set_states(self, states) -> None:
        states = _check_rows(states, self.size, self._S, "states", "state vector")
        self.data = self._put([cphysics.state_data(self.model, self.params, s) for s in states])

    def states(self) -> np.ndarray:
        """(B, S) float32 values, as float64 (:meth:`soijax.sim.MjxLoop.state`, row by row)."""
        parts = [np.asarray(getattr(self.data, k)).reshape(self.size, -1) for k in STATE_PARTS]
        return np.concatenate(parts, axis=1).astype(np.float64)

    def step(self, actions) -> None:
        actions = _check_rows(actions, self.size, sim_env.ACTION_DIM, "actions", "action")
        self.data = self._step(self.loop, self.data, jnp.asarray(actions, jnp.float32))

    def particles(self, n: int = 64) -> np.ndarray:
        n = operator.index(n)
        return np.asarray(_jit_particles(self.loop, self.data, n), np.float64)

    def gripper_pose(self) -> np.ndarray:
        return np.asarray(_jit_read("gripper_pose")(self.loop, self.data), np.float64)

    def handle_positions(self) -> np.ndarray:
        return np.asarray(_jit_read("handle_positions")(self.loop, self.data), np.float64)

    def closing_residual(self) -> np.ndarray:
        return np.asarray(_jit_read("closing_residual")(self.loop, self.data), np.float64)

    def mj_data(self, i: int):
        """A new C ``mujoco.MjData`` of scene ``i``, recomputed in float64 (``mj_forward``,
        as :meth:`soijax.sim.MjxLoop.mj_data`)."""
        import mujoco
        from mujoco import mjx

        i = _check_index(i, self.size)
        scene = jax.tree_util.tree_map(lambda x: np.asarray(x)[i], self.data)
        d = mjx.get_data(self.model, scene)
        mujoco.mj_forward(self.model, d)
        return d


@functools.lru_cache(maxsize=None)
def _jit_step(width: int):
    """``step(loop, data (B, ...), actions (B, 8))``: :func:`soijax.sim.env.step` of every scene, then its kinematics.

    The scenes run ``width`` per ``vmap``; a wider batch is padded with copies of its last
    scene and mapped group by group (``lax.map``), so that no batched Cholesky is wider
    than ``width`` (:func:`soijax.sim.env.cholesky_safe_width`); the copies are dropped.
    """
    from mujoco import mjx

    def one(loop, data, action):
        return mjx.kinematics(loop.model, sim_env.step(loop, data, action))

    vone = jax.vmap(one, in_axes=(None, 0, 0))

    def step(loop, data, actions):
        size = actions.shape[0]
        if size <= width:
            return vone(loop, data, actions)
        groups = -(-size // width)
        pad = groups * width - size

        def fold(x):
            if pad:
                x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)])
            return x.reshape((groups, width) + x.shape[1:])

        out = jax.lax.map(lambda g: vone(loop, *g), jax.tree_util.tree_map(fold, (data, actions)))
        # explicit sizes: some fields have no elements (no constraint rows of a kind)
        return jax.tree_util.tree_map(lambda x: x.reshape((groups * width,) + x.shape[2:])[:size], out)

    return jax.jit(step)


@functools.partial(jax.jit, static_argnames="n")
def _jit_particles(loop, data, n):
    return jax.vmap(lambda d: sim_env.particles(loop, d, n))(data)


@functools.lru_cache(maxsize=None)
def _jit_read(name: str):
    """A jitted vmap of the read-out :mod:`soijax.sim.env` names ``name``."""
    fn = getattr(sim_env, name)
    return jax.jit(lambda loop, data: jax.vmap(lambda d: fn(loop, d))(data))


def make_batch(
    backend: str, loop: LoopParams = LoopParams(), sim: SimParams = SimParams(), size: int = 1
) -> PlantBatch:
    """A :class:`PlantBatch` of ``size`` scenes at rest: ``"mujoco"`` (:class:`HostBatch`),
    ``"mjx"`` (:class:`MjxBatch`), or ``"auto"`` (MJX on an accelerator, else C MuJoCo)."""
    if backend not in ("auto", "mujoco", "mjx"):
        raise ValueError(f"unknown simulator backend {backend!r} (want 'auto', 'mujoco' or 'mjx')")
    size = _check_size(size)
    backend = device.simulator(backend)
    return HostBatch(loop, sim, size) if backend == "mujoco" else MjxBatch(loop, sim, size)


__all__ = ["HostBatch", "MjxBatch", "PlantBatch", "make_batch"]
