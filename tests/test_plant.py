"""The Plant protocol, one suite run against both simulators (C MuJoCo and MJX).

Every test below takes ``plant``, parametrized over the two backends of
:func:`soijax.sim.make_plant` on an 8-link loop (module-scoped: each backend is built,
and MJX compiled, once); each test starts with ``reset()``. C MuJoCo runs in float64
and is held to exact equality where the protocol promises it; MJX runs in float32 and
is held to ``TOL["mjx"]``. The last test holds the backends to each other, with the
bound of ``tests/test_sim.py`` (loop vertices within 0.5 mm).
"""

import mujoco
import numpy as np
import pytest

from soijax.sim import HostLoop, LoopParams, MjxLoop, Plant, SimParams, cphysics, make_plant, pose
from soijax.sim import cameras as C  # noqa: I001  (GL backend before mujoco renders)
from soijax.sim.host import resample_closed_np
from soijax.sim.scene import compile_model, dof, frame_boundaries, state_size, unpack_state

LOOP = LoopParams(n_links=8)
SIM = SimParams()
BACKENDS = ("mujoco", "mjx")
TOL = {"mujoco": 0.0, "mjx": 1e-5}  # float64 exact; float32 rounding of the positions (~0.5 m)
# per arm (dx, dy, dz, dyaw): pull apart, lift, turn; small enough to stay feasible
ACTIONS = np.array(
    [
        [0.010, 0.005, 0.000, 0.10, -0.010, 0.000, 0.005, -0.05],
        [0.000, -0.010, 0.010, -0.05, 0.005, 0.010, 0.000, 0.10],
        [-0.005, 0.000, -0.005, 0.00, 0.000, -0.005, 0.010, 0.05],
        [0.010, 0.010, 0.005, 0.05, -0.010, -0.010, 0.000, 0.00],
    ]
)
LAYOUT = compile_model(LOOP, SIM)[1]


@pytest.fixture(scope="module")
def plants():
    return {b: make_plant(b, LOOP, SIM) for b in BACKENDS}


@pytest.fixture(params=BACKENDS)
def backend(request):
    return request.param


@pytest.fixture
def plant(plants, backend):
    p = plants[backend]
    p.reset()
    return p


def _close(a, b, backend, scale=1.0):
    np.testing.assert_allclose(a, b, rtol=0, atol=TOL[backend] * scale)


def test_both_simulators_are_plants(plant, backend):
    assert isinstance(plant, Plant)
    assert isinstance(plant, {"mujoco": HostLoop, "mjx": MjxLoop}[backend])
    assert plant.params == LOOP and plant.sim == SIM
    assert isinstance(plant.mj_model, mujoco.MjModel)
    assert not isinstance(object(), Plant)


def test_shapes(plant):
    S = state_size(LOOP)
    assert dof(LOOP) == (plant.mj_model.nq, plant.mj_model.nv)  # the layout matches the model
    for name, shape in [
        ("gripper_pose", (2, 4)),
        ("handle_positions", (2, 3)),
        ("closing_residual", (2,)),
        ("state", (S,)),
    ]:
        out = getattr(plant, name)()
        assert isinstance(out, np.ndarray) and out.shape == shape and out.dtype == np.float64, name
        assert np.all(np.isfinite(out)), name
    for n in (64, 37):
        p = plant.particles(n)
        assert p.shape == (n, 3) and p.dtype == np.float64
    # the state's mocap parts are the grippers
    parts = unpack_state(LOOP, plant.state())
    np.testing.assert_array_equal(parts["mocap_pos"], plant.gripper_pose()[:, :3])


def test_reset_returns_to_the_rest_state(plant, backend):
    rest = cphysics.rest_state(plant.mj_model, SIM)
    _close(plant.state(), rest, backend, scale=0.1)
    s0, p0 = plant.state(), plant.particles()
    # at rest the loop hangs below its grippers (not the flat circle it is built as)
    assert p0[:, 2].min() < LOOP.height - 0.01
    plant.step(ACTIONS[0])
    assert np.abs(plant.particles() - p0).max() > 1e-3
    plant.reset()
    np.testing.assert_array_equal(plant.state(), s0)
    np.testing.assert_array_equal(plant.particles(), p0)


def test_step_moves_the_grippers_by_the_action(plant, backend):
    for a in ACTIONS:
        g0 = plant.gripper_pose()
        plant.step(a)
        np.testing.assert_allclose(plant.gripper_pose() - g0, a.reshape(2, 4), atol=1e-6)
        # the welded handles follow (tests/test_sim.py's bound)
        gap = np.linalg.norm(plant.handle_positions() - plant.gripper_pose()[:, :3], axis=-1)
        assert gap.max() < 0.5e-3


@pytest.mark.parametrize("frames", [1, 5])
def test_step_frames_ends_where_step_does(plant, backend, frames):
    plant.step(ACTIONS[0])  # off the rest pose, so that the action starts from a moving scene
    a = ACTIONS[1]
    g0 = plant.gripper_pose()
    grips, parts = [], []
    for _ in plant.step_frames(a, frames):
        grips.append(plant.gripper_pose())
        parts.append(plant.particles())
        assert plant.closing_residual().max() < 1e-3
    assert len(grips) == frames
    # after the chunk ending at physics step e the grippers are where step e - 1 put them
    for g, e in zip(grips, frame_boundaries(SIM.move_steps + SIM.settle_steps, frames)):
        np.testing.assert_allclose(g, pose.interpolate(g0, a.reshape(2, 4), e - 1, SIM.move_steps), atol=1e-6)
    if frames > 1:
        assert np.abs(parts[0] - parts[-1]).max() > 1e-4  # the frames see the loop move
    last = unpack_state(LOOP, plant.state())
    plant.reset()
    plant.step(ACTIONS[0])
    plant.step(a)
    want = unpack_state(LOOP, plant.state())
    for k in ("qpos", "mocap_pos", "mocap_quat"):
        _close(last[k], want[k], backend, scale=0.1)
    # XLA compiles a chunk's loop apart from the whole action's, so MJX's positions may
    # differ in the last bit, which 25 solver-limited steps amplify in the velocities
    # (2e-5 m/s measured with 5 chunks)
    _close(last["qvel"], want["qvel"], backend, scale=10.0)
    _close(parts[-1], plant.particles(), backend)


def test_state_round_trip(plant, backend):
    plant.step(ACTIONS[0])
    s, p, g = plant.state(), plant.particles(), plant.gripper_pose()
    plant.step(ACTIONS[1])
    assert np.abs(plant.particles() - p).max() > 1e-3
    plant.set_state(s)
    np.testing.assert_array_equal(plant.state(), s)
    _close(plant.particles(), p, backend)
    _close(plant.gripper_pose(), g, backend, scale=0.1)
    # a restored state replays exactly (warm starts cleared both times)
    plant.step(ACTIONS[1])
    once = plant.state()
    plant.set_state(s)
    plant.step(ACTIONS[1])
    np.testing.assert_array_equal(plant.state(), once)


def test_closing_residual_is_small(plant):
    res = [plant.closing_residual()]
    for a in ACTIONS:
        plant.step(a)
        res.append(plant.closing_residual())
    assert np.max(res) < 1e-3  # tests/test_sim.py's bound


def test_camera_inputs_agree_with_the_read_outs(plant, backend):
    """The MjData the cameras render has the plant's state, kinematics current."""
    plant.step(ACTIONS[0])
    d = plant.mj_data()
    assert isinstance(d, mujoco.MjData)
    tol = max(TOL[backend], 1e-12)  # C MuJoCo: the same numbers up to einsum's rounding
    np.testing.assert_allclose(cphysics.gripper_pose(d), plant.gripper_pose(), atol=tol)
    # kinematics current: the mocap bodies sit at the mocap poses, the links where the plant says
    np.testing.assert_allclose(d.xpos[LAYOUT.mocap_body], d.mocap_pos, atol=1e-12)
    np.testing.assert_allclose(d.xpos[LAYOUT.handle_body], plant.handle_positions(), atol=tol)
    xmat = d.xmat[LAYOUT.link_body].reshape(-1, 3, 3)
    verts = d.xpos[LAYOUT.link_body] + np.einsum("nij,nj->ni", xmat, LAYOUT.link_start)
    np.testing.assert_allclose(resample_closed_np(verts, 64), plant.particles(64), atol=tol)


def test_backends_agree(plants):
    """Same rest pose, same actions: MJX (float32) vs C MuJoCo (float64), and a state of
    either restores on the other."""
    host, mjx = plants["mujoco"], plants["mjx"]
    host.reset()
    mjx.reset()
    rest = host.particles()
    np.testing.assert_allclose(mjx.particles(), rest, atol=1e-5)
    for a in ACTIONS:
        host.step(a)
        mjx.step(a)
        np.testing.assert_allclose(mjx.particles(), host.particles(), atol=0.5e-3)
        np.testing.assert_allclose(mjx.gripper_pose(), host.gripper_pose(), atol=1e-5)
    assert np.abs(host.particles() - rest).max() > 0.01  # the scene moved: not two resting loops
    mjx.set_state(host.state())
    np.testing.assert_allclose(mjx.particles(), host.particles(), atol=1e-5)
    mjx.step(ACTIONS[0])
    host.set_state(mjx.state())
    np.testing.assert_allclose(host.particles(), mjx.particles(), atol=1e-5)


def test_both_backends_render_the_same_views(plants):
    """The cameras see a state alike on either backend (MJX's copy is float32)."""
    host, mjx = plants["mujoco"], plants["mjx"]
    host.reset()
    host.step(ACTIONS[0])
    state = host.state()
    rig = C.camera_rig(C.CameraConfig(width=64, height=48))
    a = C.render_state(host, state, rig)
    b = C.render_state(mjx, state, rig)
    for fa, fb in zip(a, b):
        assert (fa.depth > 0).any()
        assert np.mean(np.abs(fa.depth - fb.depth) > 1e-3) < 0.05  # only edge pixels may flip
        assert np.mean(np.abs(fa.rgb.astype(int) - fb.rgb.astype(int)) > 8) < 0.05
