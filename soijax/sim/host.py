"""The same loop simulator in C MuJoCo, host side: the CPU backend and the reference.

MJX pays off on an accelerator (batches) and for gradients; on a CPU, C MuJoCo steps
these loops faster and has no batched-Cholesky deadlock
(:func:`soijax.sim.env.cholesky_safe_width`). :class:`HostLoop` mirrors
:mod:`soijax.sim.env` (same scene, actions and read-outs), so that data and closed loops
run on either backend and the tests hold the two to each other.
"""

from __future__ import annotations

import numpy as np

from soijax.scene import LoopParams, SimParams
from soijax.sim import cphysics
from soijax.sim.scene import compile_model, pack_state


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
    """One scene in C MuJoCo, a :class:`soijax.sim.Plant`, advancing ``self.data`` (kinematics current) in place."""

    def __init__(self, loop: LoopParams = LoopParams(), sim: SimParams = SimParams()):
        import mujoco

        self.params, self.sim = loop, sim
        self.model, self.layout = compile_model(loop, sim)
        eq = self.layout.closing_eq
        self._closing = np.stack([self.model.eq_obj1id[eq], self.model.eq_obj2id[eq]], axis=1)
        self._anchors = np.stack([self.model.eq_data[eq, 0:3], self.model.eq_data[eq, 3:6]], axis=1)
        self.data = mujoco.MjData(self.model)
        self._rest = None
        self.reset()

    @property
    def mj_model(self):
        """The ``mujoco.MjModel`` (what the cameras render)."""
        return self.model

    def mj_data(self):
        """The ``mujoco.MjData`` itself (not a copy), kinematics current."""
        return self.data

    def reset(self) -> None:
        """Back to the loop hanging at rest (:func:`soijax.sim.cphysics.rest_state`, once)."""
        if self._rest is None:
            self._rest = cphysics.rest_state(self.model, self.sim)
        self.set_state(self._rest)

    def gripper_pose(self) -> np.ndarray:
        """(2, 4) ``(x, y, z, yaw)`` of the grippers."""
        return cphysics.gripper_pose(self.data)

    def step_frames(self, action, frames: int = 1):
        """Apply one action (8,) in ``frames`` chunks (:func:`frame_boundaries`); a generator.

        It yields after each chunk with the kinematics of the state just integrated
        (``mj_step`` leaves those of the state before it), so read-outs see the new state.
        """
        return cphysics.step_frames(self.model, self.data, action, self.sim, frames)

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
        """(2, 3) centres of the two handle links."""
        return self.data.xpos[self.layout.handle_body].copy()

    def closing_residual(self) -> np.ndarray:
        """(2,) gap, in metres, at each of the two closing connects."""
        pos = self.data.xpos[self._closing]
        mat = self.data.xmat[self._closing].reshape(2, 2, 3, 3)
        anchors = pos + np.einsum("abij,abj->abi", mat, self._anchors)
        return np.linalg.norm(anchors[:, 0] - anchors[:, 1], axis=-1)

    def state(self) -> np.ndarray:
        """(S,) float64 physics state (:func:`~soijax.sim.scene.pack_state`), enough to restore it exactly."""
        return pack_state(self.data)

    def set_state(self, state) -> None:
        """Restore a :meth:`state` vector (S,) exactly (:func:`soijax.sim.cphysics.load_state`)."""
        cphysics.load_state(self.model, self.data, self.params, state)
