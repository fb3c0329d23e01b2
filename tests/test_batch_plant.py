"""Batches of plants (soijax.sim.batch): every scene is the plant it stands for.

On the 8-link loop of ``tests/test_plant.py``: :class:`HostBatch` scenes are
:class:`HostLoop` plants to the bit; :class:`MjxBatch` scenes are :class:`MjxLoop` plants
to float32 rounding and C MuJoCo to ``test_plant.py``'s bound between backends. The MJX
batch is built (and its step compiled) once, 3 scenes 2 per vmap, so that the one
compile covers the grouped path that wide batches take on a CPU (padding included).
"""

import jax
import mujoco
import numpy as np
import pytest

from soijax.sim import (
    HostBatch,
    HostLoop,
    LoopParams,
    MjxBatch,
    MjxLoop,
    Plant,
    PlantBatch,
    SimParams,
    cphysics,
    make_batch,
)
from soijax.sim.scene import compile_model, state_size

LOOP = LoopParams(n_links=8)
SIM = SimParams()
B = 3
S = state_size(LOOP)
LAYOUT = compile_model(LOOP, SIM)[1]
# two rounds of one action per scene, every scene its own (test_plant.py's sizes)
ACTIONS = np.array(
    [
        [
            [0.010, 0.005, 0.000, 0.10, -0.010, 0.000, 0.005, -0.05],
            [0.000, -0.010, 0.010, -0.05, 0.005, 0.010, 0.000, 0.10],
            [-0.005, 0.000, -0.005, 0.00, 0.000, -0.005, 0.010, 0.05],
        ],
        [
            [0.010, 0.010, 0.005, 0.05, -0.010, -0.010, 0.000, 0.00],
            [-0.005, 0.005, 0.000, 0.05, 0.005, -0.005, 0.005, -0.10],
            [0.000, 0.000, 0.010, -0.10, 0.000, 0.010, -0.005, 0.00],
        ],
    ]
)
MJX_TOL = 1e-5  # test_plant.py's float32 rounding of the positions (~0.5 m)


@pytest.fixture(scope="module")
def host_loop():
    return HostLoop(LOOP, SIM)


@pytest.fixture(scope="module")
def mjx_loop():
    return MjxLoop(LOOP, SIM)


@pytest.fixture(scope="module")
def starts(host_loop):
    """(B, S) three different states: rest, and after different actions."""
    out = []
    for k in range(B):
        host_loop.reset()
        for a in ACTIONS[1, :k]:
            host_loop.step(a)
        out.append(host_loop.state())
    return np.stack(out)


@pytest.fixture(scope="module")
def batches():
    return {"mujoco": HostBatch(LOOP, SIM, B), "mjx": MjxBatch(LOOP, SIM, B, vmap_width=2)}


@pytest.fixture(params=("mujoco", "mjx"))
def batch(request, batches):
    b = batches[request.param]
    b.reset()
    return b


def _alone(plant, start, actions):
    """``plant`` set to ``start`` and stepped through ``actions`` on its own."""
    plant.set_state(start)
    for a in actions:
        plant.step(a)
    return plant


def _read(p):
    return dict(
        state=p.state(),
        particles=p.particles(),
        gripper_pose=p.gripper_pose(),
        handle_positions=p.handle_positions(),
        closing_residual=p.closing_residual(),
    )


def _read_batch(b):
    return dict(
        state=b.states(),
        particles=b.particles(),
        gripper_pose=b.gripper_pose(),
        handle_positions=b.handle_positions(),
        closing_residual=b.closing_residual(),
    )


def test_host_batch_scenes_are_host_loops(batches, host_loop, starts):
    hb = batches["mujoco"]
    assert len({s.tobytes() for s in starts}) == B  # three different states
    hb.set_states(starts)
    for a in ACTIONS:
        hb.step(a)
    got = _read_batch(hb)
    for i in range(B):
        want = _read(_alone(host_loop, starts[i], ACTIONS[:, i]))
        for k, v in want.items():
            np.testing.assert_array_equal(got[k][i], v, err_msg=f"scene {i}: {k}")
        assert hb.mj_data(i) is hb.plants[i].data
    # the scenes share the model, not their data
    assert len({id(p.model) for p in hb.plants}) == 1 and len({id(p.data) for p in hb.plants}) == B


def test_mjx_batch_matches_mjx_loops_and_c_mujoco(batches, mjx_loop, starts):
    hb, mb = batches["mujoco"], batches["mjx"]
    assert mb.vmap_width == 2  # 3 scenes: one group of 2, one of 1 padded
    hb.set_states(starts)
    mb.set_states(starts)
    np.testing.assert_allclose(mb.particles(), hb.particles(), atol=MJX_TOL)
    for a in ACTIONS:
        hb.step(a)
        mb.step(a)
        np.testing.assert_allclose(mb.particles(), hb.particles(), atol=0.5e-3)  # test_plant.py's bound
        np.testing.assert_allclose(mb.gripper_pose(), hb.gripper_pose(), atol=1e-5)
    got = _read_batch(mb)
    for i in range(B):
        want = _read(_alone(mjx_loop, starts[i], ACTIONS[:, i]))
        for k in ("particles", "gripper_pose", "handle_positions"):
            np.testing.assert_allclose(got[k][i], want[k], rtol=0, atol=MJX_TOL, err_msg=f"scene {i}: {k}")
        np.testing.assert_allclose(got["closing_residual"][i], want["closing_residual"], atol=MJX_TOL)
    assert got["closing_residual"].max() < 1e-3
    # the padding copy of the last scene is gone, and the scenes went their own ways
    assert got["state"].shape == (B, S)
    assert np.abs(got["particles"] - got["particles"][:1]).max(axis=(1, 2))[1:].min() > 1e-3


def test_read_outs(batch):
    for name, shape in [
        ("gripper_pose", (B, 2, 4)),
        ("handle_positions", (B, 2, 3)),
        ("closing_residual", (B, 2)),
        ("states", (B, S)),
    ]:
        out = getattr(batch, name)()
        assert isinstance(out, np.ndarray) and out.shape == shape and out.dtype == np.float64, name
        assert np.all(np.isfinite(out)), name
    p = batch.particles(37)
    assert p.shape == (B, 37, 3) and p.dtype == np.float64
    # every scene at rest, the rest state of C MuJoCo
    rest = cphysics.rest_state(batch.mj_model, SIM)
    np.testing.assert_allclose(batch.states(), np.broadcast_to(rest, (B, S)), atol=MJX_TOL * 0.1)
    # what the cameras get: a C MjData of scene i, kinematics current
    batch.step(ACTIONS[0])
    d = batch.mj_data(1)
    assert isinstance(d, mujoco.MjData) and isinstance(batch.mj_model, mujoco.MjModel)
    np.testing.assert_allclose(cphysics.gripper_pose(d), batch.gripper_pose()[1], atol=MJX_TOL)
    np.testing.assert_allclose(d.xpos[LAYOUT.mocap_body], d.mocap_pos, atol=1e-12)
    np.testing.assert_allclose(d.xpos[LAYOUT.handle_body], batch.handle_positions()[1], atol=MJX_TOL)
    with pytest.raises(IndexError, match="out of range"):
        batch.mj_data(B)


def test_states_round_trip_and_rows_are_plant_states(batch, host_loop, starts):
    batch.set_states(starts)
    np.testing.assert_array_equal(batch.states(), starts.astype(np.float32) if isinstance(batch, MjxBatch) else starts)
    batch.step(ACTIONS[0])
    s, p = batch.states(), batch.particles()
    batch.step(ACTIONS[1])
    batch.set_states(s)
    np.testing.assert_array_equal(batch.states(), s)
    tol = MJX_TOL if isinstance(batch, MjxBatch) else 0.0
    np.testing.assert_allclose(batch.particles(), p, atol=tol)
    # a row is a Plant state: it restores on a plant, and the plant sees the same loop
    for i in range(B):
        host_loop.set_state(s[i])
        np.testing.assert_allclose(host_loop.particles(), p[i], atol=tol)
    # and a plant's state is a row
    host_loop.set_state(starts[2])
    host_loop.step(ACTIONS[1, 0])
    rows = np.stack([starts[0], host_loop.state(), starts[1]])
    batch.set_states(rows)
    np.testing.assert_allclose(batch.particles()[1], host_loop.particles(), atol=tol)
    # reset: back to rest, every scene
    batch.reset()
    np.testing.assert_allclose(
        batch.states(), np.broadcast_to(cphysics.rest_state(batch.mj_model, SIM), (B, S)), atol=MJX_TOL * 0.1
    )


def test_protocol_and_shape_errors(batch, host_loop):
    assert isinstance(batch, PlantBatch) and not isinstance(batch, Plant)
    assert not isinstance(host_loop, PlantBatch)
    assert batch.size == B and batch.params == LOOP and batch.sim == SIM
    for bad in (np.zeros(8), np.zeros((B, 7)), np.zeros((B + 1, 8)), np.zeros((1, B, 8))):
        with pytest.raises(ValueError, match=rf"actions must be \(size, 8\) = \({B}, 8\), one action per scene"):
            batch.step(bad)
    for bad in (np.zeros(S), np.zeros((B, S + 1)), np.zeros((B - 1, S))):
        with pytest.raises(ValueError, match=rf"states must be \(size, {S}\) = \({B}, {S}\), one state vector"):
            batch.set_states(bad)


def test_make_batch():
    hb = make_batch("mujoco", LOOP, SIM, 2)
    assert isinstance(hb, HostBatch) and hb.size == 2 and hb.states().shape == (2, S)
    mb = make_batch("mjx", LOOP, SIM, 2)  # built, not stepped: no compile
    assert isinstance(mb, MjxBatch) and mb.size == 2 and mb.states().shape == (2, S)
    assert isinstance(make_batch("auto", LOOP, SIM, 1), HostBatch if jax.default_backend() == "cpu" else MjxBatch)
    with pytest.raises(ValueError, match="unknown simulator backend 'warp'"):
        make_batch("warp", LOOP, SIM, 2)
    for size in (0, -1):
        with pytest.raises(ValueError, match="at least 1"):
            make_batch("mujoco", LOOP, SIM, size)
    with pytest.raises(TypeError, match="must be an integer"):
        make_batch("mjx", LOOP, SIM, 2.5)
    with pytest.raises(ValueError, match="vmap_width must be at least 1"):
        MjxBatch(LOOP, SIM, 2, vmap_width=0)
