"""The MJCF scene of a :class:`~soijax.scene.LoopParams`: a closed loop of capsule links held at
two handles by two mocap grippers, and the layout of its state vector.

MJX's JAX backend has no flex objects, so the loop is rigid capsules joined by ball
joints. MJX unrolls its per-level work over the depth of the kinematic tree and XLA's
compile time grows with it, so the tree is kept shallow: each handle link is a root
(free joint, welded to its gripper's mocap body) with two short chains hanging off it,
one in each direction around the loop; the four chains meet in two closing ``connect``
equalities. With ``n_links`` links the depth is about ``n_links / 4``.

The loop starts as a horizontal circle. Ball-joint springs pull towards that rest shape,
which is what the bending stiffness means here; dry friction in the same joints
(``frictionloss``) holds a bend until the moment on it exceeds ``bend_friction``, and a
table under the loop (a plane; only loop–table contacts exist, the links never collide
with each other) holds what rests on it by friction. Those two make the settled shape
depend on the path that led to it.
"""

from __future__ import annotations

from typing import Dict, NamedTuple, Tuple

import numpy as np

from soijax.scene import LoopParams, SimParams

# ----------------------------------------------------------------------------- state vector
# A physics state is one flat vector: qpos, qvel, then the two grippers' mocap poses.
# This is the only place that knows its layout; HostLoop, MjxLoop and the dataset
# format all go through it.
STATE_PARTS = ("qpos", "qvel", "mocap_pos", "mocap_quat")


def dof(loop: LoopParams) -> Tuple[int, int]:
    """``(nq, nv)`` of the scene :func:`build_mjcf` makes: a free joint on each of the two
    handle links, a ball joint on every other link (tested against the compiled model)."""
    n_ball = loop.n_links - 2
    return 2 * 7 + 4 * n_ball, 2 * 6 + 3 * n_ball


def state_layout(loop: LoopParams) -> Dict[str, Tuple[int, int]]:
    """``[start, stop)`` of each of :data:`STATE_PARTS` in a state vector."""
    nq, nv = dof(loop)
    sizes = (nq, nv, 2 * 3, 2 * 4)
    out, start = {}, 0
    for name, size in zip(STATE_PARTS, sizes):
        out[name] = (start, start + size)
        start += size
    return out


def state_size(loop: LoopParams) -> int:
    """Length ``S`` of a state vector."""
    return state_layout(loop)["mocap_quat"][1]


def pack_state(data, xp=np):
    """(S,) state vector of an ``MjData`` (``xp=numpy``) or an ``mjx.Data`` (``xp=jax.numpy``)."""
    return xp.concatenate([xp.ravel(getattr(data, k)) for k in STATE_PARTS])


def unpack_state(loop: LoopParams, state) -> Dict[str, object]:
    """The parts of a state vector by name, shaped as in ``MjData`` (mocap ``(2, 3)`` / ``(2, 4)``)."""
    shapes = {"mocap_pos": (2, 3), "mocap_quat": (2, 4)}
    return {k: state[a:b].reshape(shapes.get(k, (-1,))) for k, (a, b) in state_layout(loop).items()}


class LoopLayout(NamedTuple):
    """Where the links are in the compiled model; host-side numpy.

    Attributes:
      link_body: (n_links,) body id of link ``i`` (links numbered around the loop).
      link_start: (n_links, 3) local coordinates, in link ``i``'s body frame, of the
        vertex that link ``i`` shares with link ``i - 1``.
      handle_links: (2,) link index of each handle.
      handle_body: (2,) body id of each handle.
      mocap_body: (2,) body id of each gripper.
      closing_eq: (2,) equality ids of the closing connects.
    """

    link_body: np.ndarray
    link_start: np.ndarray
    handle_links: np.ndarray
    handle_body: np.ndarray
    mocap_body: np.ndarray
    closing_eq: np.ndarray


def _frame(x_axis: np.ndarray) -> np.ndarray:
    """Rotation whose x axis is ``x_axis`` (horizontal) and whose z axis points up."""
    x = x_axis / np.linalg.norm(x_axis)
    z = np.array([0.0, 0.0, 1.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _quat(rot: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, rot.reshape(-1))
    return q


def fmt_mjcf(v) -> str:
    """Numbers of ``v`` (any shape) as an MJCF attribute value."""
    return " ".join(f"{float(a):.9g}" for a in np.ravel(v))


def rest_vertices(loop: LoopParams) -> np.ndarray:
    """(n_links, 3) vertices of the rest polygon; link ``i`` runs from vertex i to i+1.

    Handles sit on links 0 and n/2, centred on the x axis, so the grippers start at
    ``(±radius·cos(π/n), 0, height)``.
    """
    n = loop.n_links
    theta = 2 * np.pi * (np.arange(n) - 0.5) / n
    return np.stack([loop.radius * np.cos(theta), loop.radius * np.sin(theta), np.full(n, loop.height)], axis=1)


def build_mjcf(loop: LoopParams = LoopParams(), sim: SimParams = SimParams()) -> str:
    """MJCF text of the scene (see the module docstring for the tree's shape)."""
    n = loop.n_links
    v = rest_vertices(loop)
    seg = lambda i: (v[i % n], v[(i + 1) % n])  # noqa: E731
    link_len = float(np.linalg.norm(v[1] - v[0]))
    link_mass = loop.mass / n
    handles = (0, n // 2)
    q = n // 4  # links per chain (n/2 - 1 between handles, split between two chains)
    cr = loop.capsule_radius

    def geom(L0, L1, start):
        # the capsule never collides; a massless sphere at the link's start vertex (local x =
        # ``start``) touches the table: one contact a link, where a capsule on a plane makes two
        # and doubles the solver's rows
        return (
            f'<geom type="capsule" fromto="{fmt_mjcf([L0, 0, 0])} {fmt_mjcf([L1, 0, 0])}" size="{cr}" '
            f'mass="{link_mass:.9g}" material="rim" contype="0" conaffinity="0"/>'
            + (f'<geom type="sphere" pos="{fmt_mjcf([start, 0, 0])}" size="{cr}" mass="0" {touch}/>' if table else "")
        )

    friction = ""
    if loop.bend_friction > 0:
        d = sim.friction_impedance
        friction = f' frictionloss="{loop.bend_friction:.9g}" solimpfriction="{d:.9g} {1 - (1 - d) / 10:.9g} 0.001"'
    joint = (
        f'<joint type="ball" stiffness="{loop.bend_stiffness:.9g}" damping="{loop.damping:.9g}" armature="1e-5"'
        f"{friction}/>"
    )
    table = loop.table_height
    # only loop-table pairs collide: the contact spheres have contype 1 / conaffinity 0, the table the opposite
    touch = (
        f'contype="1" conaffinity="0" condim="3" friction="{loop.table_friction:.9g} 0.005 0.0001" '
        'rgba="0 0 0 0" group="3"'
    )

    def body(name, pos_w, rot_w, parent_pos, parent_rot, inner, extra=""):
        rel_p = parent_rot.T @ (pos_w - parent_pos)
        rel_q = _quat(parent_rot.T @ rot_w)
        return f'<body name="{name}" pos="{fmt_mjcf(rel_p)}" quat="{fmt_mjcf(rel_q)}">{extra}{inner}</body>'

    def chain(links, forward, parent_pos, parent_rot):
        """Nested bodies for ``links`` (in order away from the handle)."""
        if not links:
            return ""
        i = links[0]
        a, b = seg(i)
        if forward:  # frame at the shared start vertex, pointing along the loop
            pos, rot = a, _frame(b - a)
        else:  # frame at the end vertex, pointing back along the loop
            pos, rot = b, _frame(a - b)
        inner = joint + geom(0.0, link_len, 0.0 if forward else link_len) + chain(links[1:], forward, pos, rot)
        return body(f"link{i}", pos, rot, parent_pos, parent_rot, inner)

    world_rot = np.eye(3)
    bodies = []
    for k, h in enumerate(handles):
        a, b = seg(h)
        pos, rot = 0.5 * (a + b), _frame(b - a)
        fwd = [(h + 1 + j) % n for j in range(q)]
        bwd = [(h - 1 - j) % n for j in range(q - 1)]
        inner = (
            "<freejoint/>"
            + geom(-link_len / 2, link_len / 2, -link_len / 2).replace('material="rim"', 'material="handle"')
            + chain(fwd, True, pos, rot)
            + chain(bwd, False, pos, rot)
        )
        bodies.append(body(f"link{h}", pos, rot, np.zeros(3), world_rot, inner))
        bodies.append(
            f'<body name="grip{k}" mocap="true" pos="{fmt_mjcf(pos)}" quat="{fmt_mjcf(_quat(rot))}">'
            f'<geom type="box" size="0.01 0.01 0.01" contype="0" conaffinity="0" material="grip"/>'
            "</body>"
        )

    # Closing joints: forward chain of handle 0 ends at link q, backward chain of the
    # other handle ends at link q + 1; the same on the far side.
    closings = [(q, q + 1), (n // 2 + q, (n // 2 + q + 1) % n)]
    eqs = []
    for k, (i, j) in enumerate(closings):
        eqs.append(
            f'<connect name="close{k}" body1="link{i}" body2="link{j}" anchor="{link_len:.9g} 0 0" '
            f'solref="{sim.closing_solref:.9g} 1"/>'
        )
    for k, h in enumerate(handles):
        eqs.append(f'<weld name="hold{k}" body1="grip{k}" body2="link{h}" solref="{sim.weld_solref:.9g} 1"/>')

    table_geom = (
        ""
        if table is None
        else f'<geom name="table" type="plane" pos="0 0 {table:.9g}" size="0.8 0.8 0.01" material="table" '
        f'contype="0" conaffinity="1" condim="3" friction="{loop.table_friction:.9g} 0.005 0.0001"/>'
    )
    return f"""<mujoco model="soi_loop">
  <option timestep="{sim.timestep:.9g}" integrator="implicitfast" solver="Newton"
          iterations="{sim.iterations}" ls_iterations="{sim.ls_iterations}">
    {"" if table is not None else '<flag contact="disable"/>'}
  </option>
  <visual><quality shadowsize="0" offsamples="0"/></visual>
  <asset>
    <material name="rim" rgba="0.9 0.15 0.1 1"/>
    <material name="handle" rgba="0.1 0.3 0.95 1"/>
    <material name="grip" rgba="0.2 0.8 0.2 1"/>
    <material name="floor" rgba="0.8 0.8 0.8 1"/>
    <material name="table" rgba="0.55 0.45 0.35 1"/>
  </asset>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1 1 0.01" material="floor" contype="0" conaffinity="0"/>
    {table_geom}
    {"".join(bodies)}
  </worldbody>
  <equality>{"".join(eqs)}</equality>
</mujoco>
"""


def compile_model(loop: LoopParams = LoopParams(), sim: SimParams = SimParams()):
    """Compiled ``mujoco.MjModel`` and its :class:`LoopLayout`."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(build_mjcf(loop, sim))
    n = loop.n_links
    v = rest_vertices(loop)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    link_body = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"link{i}") for i in range(n)])
    # Local coordinates of each link's start vertex, from the rest pose.
    starts = []
    for i in range(n):
        b = link_body[i]
        rot = data.xmat[b].reshape(3, 3)
        starts.append(rot.T @ (v[i] - data.xpos[b]))
    handle_links = np.array([0, n // 2])
    layout = LoopLayout(
        link_body=link_body,
        link_start=np.array(starts),
        handle_links=handle_links,
        handle_body=link_body[handle_links],
        mocap_body=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"grip{k}") for k in range(2)]),
        closing_eq=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, f"close{k}") for k in range(2)]),
    )
    return model, layout


def frame_boundaries(n_steps: int, frames: int) -> tuple[int, ...]:
    """Physics steps into an action after which each of its ``frames`` frames is taken.

    ``floor(j · n_steps / frames)`` for ``j = 1 .. frames``: evenly spaced, the last one
    at the action's end (``n_steps = move_steps + settle_steps``).
    """
    n_steps, frames = int(n_steps), int(frames)
    if not 1 <= frames <= n_steps:
        raise ValueError(f"frames per action must be in [1, {n_steps}] (the physics steps of an action), got {frames}")
    return tuple((j * n_steps) // frames for j in range(1, frames + 1))
