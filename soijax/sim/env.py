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

from soijax.sim.host import drive
from soijax.sim.scene import LoopParams, SimParams, compile_model, frame_boundaries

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
    """Compile the scene for MJX. Returns ``(Loop, mujoco.MjModel)``.

    The C ``MjModel`` comes back too: it is the reference simulator in tests and the
    source of renderings.
    """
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
    :func:`soijax.sim.host.rest_mjx_data`.
    """
    from mujoco import mjx

    data = mjx.make_data(loop.model)
    return mjx.forward(loop.model, data)


def _yaw_quat(angle):
    return jnp.stack([jnp.cos(angle / 2), 0.0 * angle, 0.0 * angle, jnp.sin(angle / 2)], axis=-1)


def _quat_mul(a, b):
    w1, x1, y1, z1 = jnp.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def gripper_pose(loop: Loop, data) -> jax.Array:
    """(2, 4) gripper poses ``(x, y, z, yaw)``, yaw in radians about the world z axis."""
    del loop
    q = data.mocap_quat
    yaw = 2.0 * jnp.arctan2(q[:, 3], q[:, 0])
    return jnp.concatenate([data.mocap_pos, yaw[:, None]], axis=1)


def set_grippers(data, pose: jax.Array):
    """Place the mocap grippers at ``pose`` (2, 4)."""
    return data.replace(mocap_pos=pose[:, :3], mocap_quat=_yaw_quat(pose[:, 3]))


def _action_physics(loop: Loop, data, action: jax.Array):
    """``physics(i, d)``: physics step ``i`` of ``action`` (8,) from the grippers of ``data``.

    The grippers move linearly over ``move_steps`` steps, then hold for ``settle_steps``.
    """
    from mujoco import mjx

    action = jnp.asarray(action).reshape(2, 4)
    start = gripper_pose(loop, data)
    n_move = loop.move_steps

    def physics(i, d):
        frac = jnp.minimum((i + 1) / n_move, 1.0)
        d = set_grippers(d, start + frac * action)
        return mjx.step(loop.model, d)

    return physics


def step(loop: Loop, data, action: jax.Array):
    """Apply one bimanual action ``(8,)`` and let the loop settle. Returns the new data."""
    physics = _action_physics(loop, data, action)
    return jax.lax.fori_loop(0, loop.move_steps + loop.settle_steps, physics, data)


def step_frames(loop: Loop, data, action: jax.Array, frames: int, observe=None):
    """:func:`step`, stopping ``frames`` times on the way (``frames`` static).

    The same physics steps as :func:`step`, split into ``frames`` chunks ending at
    :func:`frame_boundaries`; the last chunk ends where :func:`step` does. Returns
    ``(data, per_frame)``: the data after the action and ``observe(d)`` of the data ``d``
    after each chunk, stacked on a leading axis of length ``frames`` (``observe=None``:
    the ``mjx.Data`` itself). Note that after ``mjx.step`` the kinematics (``xpos``,
    ``xmat``, ...) are those of the state *before* its integration; ``observe`` may call
    ``mjx.kinematics`` first to read positions of the state it is given.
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


def step_reference(mj_model, mj_data, action, move_steps: int, settle_steps: int) -> None:
    """:func:`step` in C MuJoCo, in place on ``mj_data``: the reference for MJX.

    Like :func:`step`, it leaves the kinematics of the state before the last physics step.
    """
    q = mj_data.mocap_quat
    start = np.concatenate([mj_data.mocap_pos, 2.0 * np.arctan2(q[:, 3], q[:, 0])[:, None]], axis=1)
    drive(mj_model, mj_data, start, action, move_steps, 0, move_steps + settle_steps)


class MjxLoop:
    """A stateful MJX scene with the interface of :class:`soijax.sim.host.HostLoop`.

    The closed loop drives either one; this one keeps an ``mjx.Data`` and a jitted
    :func:`step` (compiled once per process for a given scene).
    """

    def __init__(self, loop: LoopParams = LoopParams(), sim: SimParams = SimParams()):
        self.params, self.sim = loop, sim
        self.loop, self.model = make_loop(loop, sim)
        self._step = _jit_step()
        self.reset()

    def reset(self) -> None:
        """Back to the settled rest pose (computed once in C MuJoCo, as :class:`HostLoop` does)."""
        from soijax.sim.host import rest_mjx_data

        if getattr(self, "_rest", None) is None:
            self._rest = rest_mjx_data(self.params, self.sim, self.model)
        self.data = self._rest

    def gripper_pose(self) -> np.ndarray:
        return np.asarray(gripper_pose(self.loop, self.data), np.float64)

    def step(self, action) -> None:
        self.data = self._step(self.loop, self.data, jnp.asarray(action, jnp.float32))

    def particles(self, n: int = 64) -> np.ndarray:
        return np.asarray(_particles_jit(self.loop, self.data, n), np.float64)

    def handle_positions(self) -> np.ndarray:
        return np.asarray(handle_positions(self.loop, self.data), np.float64)

    def closing_residual(self) -> np.ndarray:
        return np.asarray(closing_residual(self.loop, self.data), np.float64)


@functools.lru_cache(maxsize=1)
def _jit_step():
    from mujoco import mjx

    # mjx.step leaves the kinematics of the state before it; read-outs want the new one
    return jax.jit(lambda loop, data, action: mjx.kinematics(loop.model, step(loop, data, action)))


def make_plant(backend: str, loop: LoopParams = LoopParams(), sim: SimParams = SimParams()):
    """A stateful scene: ``"mujoco"`` (C, host), ``"mjx"``, or ``"auto"`` (MJX on an accelerator, else C)."""
    from soijax.sim.host import HostLoop

    if backend == "auto":
        backend = "mujoco" if jax.default_backend() == "cpu" else "mjx"
    if backend == "mujoco":
        return HostLoop(loop, sim)
    if backend == "mjx":
        return MjxLoop(loop, sim)
    raise ValueError(f"unknown simulator backend {backend!r} (want 'auto', 'mujoco' or 'mjx')")
