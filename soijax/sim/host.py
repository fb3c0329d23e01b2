"""The same loop simulator in C MuJoCo, host side: the CPU backend and the reference.

MJX pays off on a GPU (batches) and for gradients; on a CPU, C MuJoCo steps these
rings many times faster, and it also sidesteps a deadlock of jaxlib 0.10's CPU
runtime: MJX vmapped over more than a few scenes factorises batched matrices with
LAPACK's Cholesky split over the 2-thread pool, and both pool threads can end up
waiting on each other (seen here, every thread asleep, the result never ready; the
MJX generator maps over groups narrow enough to avoid it).
:class:`HostLoop` mirrors :mod:`soijax.sim.env` function for function — same scene,
same action semantics, same particle read-out — so data and closed loops can run on
either backend, and tests hold the two to each other.
"""

from __future__ import annotations

import numpy as np

from soijax.sim.scene import LoopParams, SimParams, compile_model, frame_boundaries


def _yaw(q: np.ndarray) -> np.ndarray:
    return 2.0 * np.arctan2(q[:, 3], q[:, 0])


def drive(model, data, start: np.ndarray, action, move_steps: int, first: int, last: int) -> None:
    """Physics steps ``first .. last-1`` of one action, in place on ``data``.

    The grippers move linearly from ``start`` (2, 4) by ``action`` (8,) over ``move_steps``
    steps, then hold: the C MuJoCo twin of :func:`soijax.sim.env.step`'s loop.
    """
    import mujoco

    action = np.asarray(action, np.float64).reshape(2, 4)
    for i in range(first, last):
        pose = start + min((i + 1) / move_steps, 1.0) * action
        data.mocap_pos[:] = pose[:, :3]
        half = pose[:, 3] / 2
        data.mocap_quat[:] = np.stack([np.cos(half), 0 * half, 0 * half, np.sin(half)], axis=1)
        mujoco.mj_step(model, data)


def resample_closed_np(vertices: np.ndarray, n: int) -> np.ndarray:
    """numpy twin of :func:`soijax.sim.env.resample_closed`."""
    nxt = np.roll(vertices, -1, axis=0)
    seg = np.linalg.norm(nxt - vertices, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(n) * (cum[-1] / n)
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(vertices) - 1)
    t = (s - cum[idx]) / np.maximum(seg[idx], 1e-12)
    return vertices[idx] + t[:, None] * (nxt[idx] - vertices[idx])


class HostLoop:
    """One scene in C MuJoCo. Mutable: :meth:`step` advances ``self.data`` in place."""

    def __init__(self, loop: LoopParams = LoopParams(), sim: SimParams = SimParams()):
        import mujoco

        self._mj = mujoco
        self.params, self.sim = loop, sim
        self.model, self.layout = compile_model(loop, sim)
        eq = self.layout.closing_eq
        self._closing = np.stack([self.model.eq_obj1id[eq], self.model.eq_obj2id[eq]], axis=1)
        self._anchors = np.stack([self.model.eq_data[eq, 0:3], self.model.eq_data[eq, 3:6]], axis=1)
        self.data = mujoco.MjData(self.model)
        self._rest = None
        self.reset()

    def reset(self) -> None:
        """Back to the loop hanging at rest (``sim.rest_actions`` zero actions from the flat circle)."""
        if getattr(self, "_rest", None) is None:
            self._mj.mj_resetData(self.model, self.data)
            self._mj.mj_forward(self.model, self.data)
            for _ in range(self.sim.rest_actions):
                self.step(np.zeros(8))
            self.data.time = 0.0
            self._rest = self.state()
        self.set_state(self._rest)

    def gripper_pose(self) -> np.ndarray:
        """(2, 4) ``(x, y, z, yaw)`` of the grippers."""
        return np.concatenate([self.data.mocap_pos, _yaw(self.data.mocap_quat)[:, None]], axis=1)

    def step_frames(self, action, frames: int = 1):
        """Apply one action (8,) in ``frames`` chunks (:func:`frame_boundaries`); a generator.

        It yields after each chunk with the kinematics of the state just integrated
        (``mj_step`` leaves those of the state before it), so read-outs see the new state.
        """
        start = self.gripper_pose()
        first = 0
        for end in frame_boundaries(self.sim.move_steps + self.sim.settle_steps, frames):
            drive(self.model, self.data, start, action, self.sim.move_steps, first, end)
            self._mj.mj_kinematics(self.model, self.data)
            first = end
            yield

    def step(self, action) -> None:
        """Apply one bimanual action (8,) and let the loop settle (as :func:`soijax.sim.step`)."""
        for _ in self.step_frames(action):
            pass

    def loop_vertices(self) -> np.ndarray:
        b = self.layout.link_body
        xmat = self.data.xmat[b].reshape(-1, 3, 3)
        return self.data.xpos[b] + np.einsum("nij,nj->ni", xmat, self.layout.link_start)

    def particles(self, n: int = 64) -> np.ndarray:
        """(n, 3) particles evenly spaced along the centre line (as :func:`soijax.sim.particles`)."""
        return resample_closed_np(self.loop_vertices(), n)

    def handle_positions(self) -> np.ndarray:
        return self.data.xpos[self.layout.handle_body].copy()

    def closing_residual(self) -> np.ndarray:
        pos = self.data.xpos[self._closing]
        mat = self.data.xmat[self._closing].reshape(2, 2, 3, 3)
        anchors = pos + np.einsum("abij,abj->abi", mat, self._anchors)
        return np.linalg.norm(anchors[:, 0] - anchors[:, 1], axis=-1)

    def state(self) -> np.ndarray:
        """Full physics state (qpos, qvel, mocap), enough to restore the scene exactly."""
        d = self.data
        return np.concatenate([d.qpos, d.qvel, d.mocap_pos.ravel(), d.mocap_quat.ravel()])

    def set_state(self, state: np.ndarray) -> None:
        d, m = self.data, self.model
        self._mj.mj_resetData(m, d)  # clears warm starts and forces, so a state replays exactly
        i = 0
        for arr, size in ((d.qpos, m.nq), (d.qvel, m.nv), (d.mocap_pos, 6), (d.mocap_quat, 8)):
            arr.reshape(-1)[:] = state[i : i + size]
            i += size
        self._mj.mj_forward(m, d)


def rest_mjx_data(loop: LoopParams = LoopParams(), sim: SimParams = SimParams(), mj_model=None):
    """``mjx.Data`` of the settled rest pose, computed in C MuJoCo (no XLA compile)."""
    from mujoco import mjx

    host = HostLoop(loop, sim)
    return mjx.put_data(mj_model if mj_model is not None else host.model, host.data)
