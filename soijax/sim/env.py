"""The loop simulator in MJX: pure functions of a :class:`Loop` and an ``mjx.Data``.

Write for one scene; ``jax.vmap`` over ``mjx.Data`` (and actions) at the call site.

Actions are per arm ``(dx, dy, dz, drz)`` in the world frame, both arms stacked into
one ``(8,)`` vector. One action moves the grippers (mocap bodies) linearly over
``move_steps`` physics steps, then holds them for ``settle_steps`` so that the loop
settles: the quasi-static regime of the paper, one action every 0.1 s by default.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from soijax.scene import LoopParams, SimParams
from soijax.sim import cphysics
from soijax.sim.pose import interpolate, pose_of, yaw_quat
from soijax.sim.scene import compile_model, frame_boundaries, pack_state

ACTION_DIM = 8  # (dx, dy, dz, drz) for each of the two arms


class Loop(NamedTuple):
    """A compiled scene: the MJX model plus the arrays needed to read the loop off it.

    Build it with :func:`make_loop`; it is a pytree, so it can be passed to ``jit``.
    """

    model: object  # mjx.Model
    link_body: jax.Array  # (n_links,)
    link_start: jax.Array  # (n_links, 3)
    handle_body: jax.Array  # (2,)
    mocap_body: jax.Array  # (2,)
    closing: jax.Array  # (2, 2) body ids of each closing connect
    closing_anchor: jax.Array  # (2, 2, 3) local anchors on each body
    move_steps: int
    settle_steps: int


def make_loop(loop: LoopParams = LoopParams(), sim: SimParams = SimParams()):
    """``(Loop, mujoco.MjModel)``: the scene compiled for MJX, and in C (the reference and the renderer's)."""
    from mujoco import mjx

    mj_model, layout = compile_model(loop, sim)
    eq = layout.closing_eq
    closing = np.stack([mj_model.eq_obj1id[eq], mj_model.eq_obj2id[eq]], axis=1)
    anchors = np.stack([mj_model.eq_data[eq, 0:3], mj_model.eq_data[eq, 3:6]], axis=1)
    return (
        Loop(
            model=mjx.put_model(mj_model),
            link_body=jnp.asarray(layout.link_body),
            link_start=jnp.asarray(layout.link_start),
            handle_body=jnp.asarray(layout.handle_body),
            mocap_body=jnp.asarray(layout.mocap_body),
            closing=jnp.asarray(closing),
            closing_anchor=jnp.asarray(anchors),
            move_steps=sim.move_steps,
            settle_steps=sim.settle_steps,
        ),
        mj_model,
    )


jax.tree_util.register_pytree_node(
    Loop,
    lambda s: (tuple(s[:7]), (s.move_steps, s.settle_steps)),
    lambda aux, ch: Loop(*ch, *aux),
)


def reset(loop: Loop):
    """``mjx.Data`` at the built pose (the flat circle), kinematics computed.

    The settled rest pose that episodes start from is
    :func:`soijax.sim.cphysics.rest_mjx_data`.
    """
    from mujoco import mjx

    data = mjx.make_data(loop.model)
    return mjx.forward(loop.model, data)


def gripper_pose(loop: Loop, data) -> jax.Array:
    """(2, 4) gripper poses ``(x, y, z, yaw)``, yaw in radians about the world z axis."""
    del loop
    return pose_of(data.mocap_pos, data.mocap_quat, jnp)


def set_grippers(data, pose: jax.Array):
    """Place the mocap grippers at ``pose`` (2, 4)."""
    return data.replace(mocap_pos=pose[:, :3], mocap_quat=yaw_quat(pose[:, 3], jnp))


def _physics(loop: Loop, start: jax.Array, action: jax.Array):
    """``physics(i, d)``: physics step ``i`` of ``action`` (8,) from gripper poses ``start`` (2, 4).

    The grippers move linearly over ``move_steps`` steps, then hold for ``settle_steps``
    (:func:`soijax.sim.pose.interpolate`).
    """
    from mujoco import mjx

    action = jnp.asarray(action).reshape(2, 4)

    def physics(i, d):
        d = set_grippers(d, interpolate(start, action, i, loop.move_steps, jnp))
        return mjx.step(loop.model, d)

    return physics


def _action_physics(loop: Loop, data, action: jax.Array):
    """``physics(i, d)``: physics step ``i`` of ``action`` (8,) from the grippers of ``data``."""
    return _physics(loop, gripper_pose(loop, data), action)


def step(loop: Loop, data, action: jax.Array):
    """Apply one bimanual action ``(8,)`` and let the loop settle. Returns the new data."""
    physics = _action_physics(loop, data, action)
    return jax.lax.fori_loop(0, loop.move_steps + loop.settle_steps, physics, data)


def step_frames(loop: Loop, data, action: jax.Array, frames: int, observe=None):
    """:func:`step` in ``frames`` (static) chunks ending at :func:`frame_boundaries`.

    Returns ``(data, per_frame)``: the data after the action and ``observe(d)`` after each
    chunk, stacked on a leading axis ``frames`` (``observe=None``: the ``mjx.Data``). After
    ``mjx.step`` the kinematics are those of the state before it, so that ``observe``
    reading positions calls ``mjx.kinematics`` first.
    """
    physics = _action_physics(loop, data, action)
    ends = jnp.asarray((0,) + frame_boundaries(loop.move_steps + loop.settle_steps, frames), jnp.int32)

    def chunk(d, j):
        d = jax.lax.fori_loop(ends[j], ends[j + 1], physics, d)
        return d, (d if observe is None else observe(d))

    return jax.lax.scan(chunk, data, jnp.arange(frames))


def rollout(loop: Loop, data, actions: jax.Array):
    """Apply ``actions`` (T, 8) in turn; returns the final data and the states after each."""

    def body(d, a):
        d = step(loop, d, a)
        return d, d

    return jax.lax.scan(body, data, actions)


def loop_vertices(loop: Loop, data) -> jax.Array:
    """(n_links, 3) world positions of the polygon vertices (joint centres) around the loop."""
    xpos = data.xpos[loop.link_body]
    xmat = data.xmat[loop.link_body]
    return xpos + jnp.einsum("nij,nj->ni", xmat, loop.link_start)


def resample_closed(vertices: jax.Array, n: int) -> jax.Array:
    """(n, 3) points spaced evenly by arc length along the closed polygon ``vertices``."""
    nxt = jnp.roll(vertices, -1, axis=0)
    seg = jnp.linalg.norm(nxt - vertices, axis=1)
    cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])
    s = jnp.arange(n) * (cum[-1] / n)
    idx = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, vertices.shape[0] - 1)
    t = (s - cum[idx]) / jnp.maximum(seg[idx], 1e-12)
    return vertices[idx] + t[:, None] * (nxt[idx] - vertices[idx])


@functools.partial(jax.jit, static_argnames="n")
def _particles_jit(loop, data, n):
    return resample_closed(loop_vertices(loop, data), n)


def particles(loop: Loop, data, n: int = 64) -> jax.Array:
    """(n, 3) ground-truth particles of the loop: evenly spaced along its centre line.

    Particle 0 sits at the start of link 0 (a handle), so the ground truth has a
    correspondence across frames; the learning code never relies on it.
    """
    return resample_closed(loop_vertices(loop, data), n)


def handle_positions(loop: Loop, data) -> jax.Array:
    """(2, 3) centres of the two handle links."""
    return data.xpos[loop.handle_body]


def closing_residual(loop: Loop, data) -> jax.Array:
    """(2,) gap, in metres, at each of the two closing connects."""
    b = loop.closing
    pos = data.xpos[b]  # (2, 2, 3)
    mat = data.xmat[b]
    anchors = pos + jnp.einsum("abij,abj->abi", mat, loop.closing_anchor)
    return jnp.linalg.norm(anchors[:, 0] - anchors[:, 1], axis=-1)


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


class MjxLoop:
    """One scene in MJX, a :class:`soijax.sim.Plant`: ``self.data`` (float32, kinematics current),
    ``self.loop`` and the C ``self.model``.

    Its rest pose and set states are computed in C MuJoCo and put on the device, so that
    they cost no XLA compile; :meth:`step` is compiled once per process for a scene.
    """

    def __init__(self, loop: LoopParams = LoopParams(), sim: SimParams = SimParams()):
        self.params, self.sim = loop, sim
        self.loop, self.model = make_loop(loop, sim)
        self._step, self._chunk = _jit_step(), _jit_chunk()
        self._rest = None
        self.reset()

    @property
    def mj_model(self):
        """The ``mujoco.MjModel`` (what the cameras render)."""
        return self.model

    def mj_data(self):
        """A new C ``mujoco.MjData`` of the current state, recomputed in float64.

        ``mj_forward``, not just ``mj_kinematics``: the renderer also reads the light
        poses, which MuJoCo places after the kinematics (``mj_camlight``).
        """
        import mujoco
        from mujoco import mjx

        d = mjx.get_data(self.model, self.data)
        mujoco.mj_forward(self.model, d)
        return d

    def reset(self) -> None:
        """Back to the settled rest pose (:func:`soijax.sim.cphysics.rest_state`, as
        :class:`HostLoop` has it, once)."""
        if self._rest is None:
            self.set_state(cphysics.rest_state(self.model, self.sim))
            self._rest = self.data
        self.data = self._rest

    def gripper_pose(self) -> np.ndarray:
        """(2, 4) ``(x, y, z, yaw)`` of the grippers."""
        return np.asarray(gripper_pose(self.loop, self.data), np.float64)

    def step(self, action) -> None:
        """Apply one bimanual action (8,) and let the loop settle (:func:`step`)."""
        self.data = self._step(self.loop, self.data, jnp.asarray(action, jnp.float32))

    def step_frames(self, action, frames: int = 1):
        """Apply one action (8,) in ``frames`` chunks (:func:`frame_boundaries`), yielding after each."""
        action = jnp.asarray(action, jnp.float32)
        start = gripper_pose(self.loop, self.data)
        first = 0
        for end in frame_boundaries(self.sim.move_steps + self.sim.settle_steps, frames):
            self.data = self._chunk(self.loop, self.data, start, action, first, end)
            first = end
            yield

    def particles(self, n: int = 64) -> np.ndarray:
        """(n, 3) particles evenly spaced along the centre line (:func:`particles`)."""
        return np.asarray(_particles_jit(self.loop, self.data, n), np.float64)

    def handle_positions(self) -> np.ndarray:
        """(2, 3) centres of the two handle links."""
        return np.asarray(handle_positions(self.loop, self.data), np.float64)

    def closing_residual(self) -> np.ndarray:
        """(2,) gap, in metres, at each of the two closing connects."""
        return np.asarray(closing_residual(self.loop, self.data), np.float64)

    def state(self) -> np.ndarray:
        """(S,) physics state (:func:`soijax.sim.scene.pack_state`): float32 values, as float64."""
        return np.asarray(pack_state(self.data), np.float64)

    def set_state(self, state) -> None:
        """Go to a state vector (S,): restored in C MuJoCo (:func:`soijax.sim.cphysics.state_data`,
        which clears warm starts as :meth:`HostLoop.set_state` does), then put on the device."""
        from mujoco import mjx

        self.data = mjx.put_data(self.model, cphysics.state_data(self.model, self.params, state))


@functools.lru_cache(maxsize=1)
def _jit_step():
    from mujoco import mjx

    # mjx.step leaves the kinematics of the state before it; read-outs want the new one
    return jax.jit(lambda loop, data, action: mjx.kinematics(loop.model, step(loop, data, action)))


@functools.lru_cache(maxsize=1)
def _jit_chunk():
    """Physics steps ``first .. last-1`` of an action from gripper poses ``start``; the
    bounds are traced, so one compile serves every chunk of every ``frames``."""
    from mujoco import mjx

    def chunk(loop, data, start, action, first, last):
        data = jax.lax.fori_loop(first, last, _physics(loop, start, action), data)
        return mjx.kinematics(loop.model, data)

    return jax.jit(chunk)
