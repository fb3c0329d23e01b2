"""The data policy (feasible by rejection) and the dataset format (generate / load / split)."""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax.constraints import Bounds, is_feasible
from soijax.data import (
    CHUNK_PATTERN,
    FORMAT_NAME,
    FORMAT_VERSION,
    GenerateConfig,
    PolicyConfig,
    config_from_dict,
    config_to_dict,
    generate,
    load_dataset,
    random_action,
    render_observations,
    sample_ball,
    split_episodes,
)
from soijax.scene import LoopParams, SceneSpec
from soijax.sim import cholesky_safe_width
from soijax.sim.cameras import CameraConfig, camera_rig
from soijax.sim.host import HostLoop

BOUNDS = Bounds()
POLICY = PolicyConfig()
N_STATES = 4096


# ----------------------------------------------------------------------------- policy


def _draw(bounds=BOUNDS, policy=POLICY, check=None, max_tries=None):
    return jax.jit(jax.vmap(lambda k, g: random_action(k, bounds, g, max_tries, policy=policy, check=check)))


@pytest.fixture(scope="module")
def draw():
    return _draw()


def _states(rng, n, dist, z0=None):
    """(n, 2, 4) gripper poses exactly ``dist`` apart (array or scalar), random direction and yaw.

    Both grippers stay above the floor clearance; ``z0`` puts gripper 0 at that height
    (gripper 1 then sits at or above it).
    """
    dist = np.broadcast_to(np.asarray(dist, np.float64), (n,))
    z = rng.uniform(0.45, 0.8, n) if z0 is None else np.broadcast_to(np.asarray(z0, np.float64), (n,))
    p0 = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n), z], 1)
    phi = rng.uniform(-np.pi, np.pi, n)
    theta = rng.uniform(-0.5, 0.5, n) if z0 is None else rng.uniform(0.0, 0.5, n)
    u = np.stack([np.cos(phi) * np.cos(theta), np.sin(phi) * np.cos(theta), np.sin(theta)], 1)
    g = np.zeros((n, 2, 4))
    g[:, 0, :3], g[:, 1, :3] = p0, p0 + dist[:, None] * u
    g[:, :, 3] = rng.uniform(-np.pi, np.pi, (n, 2))
    return g.astype(np.float32)


def _dist(g):
    g = np.asarray(g, np.float64)
    return np.linalg.norm(g[..., 0, :3] - g[..., 1, :3], axis=-1)


def test_policy_always_feasible(draw):
    rng = np.random.default_rng(0)
    b = BOUNDS
    q = N_STATES // 8
    dists = np.concatenate(
        [
            rng.uniform(b.d_lb, b.d_ub, 4 * q),  # anywhere
            np.full(q, b.d_ub),
            np.full(q, b.d_lb),  # exactly on the bounds
            b.d_ub * (1 - rng.uniform(0, 1e-3, q)),
            b.d_lb * (1 + rng.uniform(0, 1e-3, q)),  # just inside
        ]
    )
    g = _states(rng, N_STATES, dists)
    g[-q:] = _states(rng, q, dists[-q:], z0=POLICY.z_min)  # some grippers on the floor clearance too
    keys = jax.random.split(jax.random.PRNGKey(0), N_STATES)
    acts = np.asarray(draw(keys, jnp.asarray(g)))
    assert acts.shape == (N_STATES, 8) and np.all(np.isfinite(acts))
    bad = [i for i in range(N_STATES) if not is_feasible(b, g[i], acts[i][None])]
    assert not bad, f"{len(bad)} infeasible actions, e.g. state {g[bad[0]]} action {acts[bad[0]]}"
    z_after = g[:, :, 2] + acts.reshape(-1, 2, 4)[:, :, 2]
    assert z_after.min() >= POLICY.z_min - 1e-6
    # the zero fallback is rare: rejection keeps most proposals
    nonzero = np.any(acts != 0, axis=1)
    assert nonzero.mean() > 0.95


def test_policy_is_uniform_in_ball_where_nothing_is_rejected(draw):
    """Far from every bound the first candidate is returned as is: no projection, no scaling."""
    n = 1024
    g = _states(np.random.default_rng(1), n, 0.26)
    g[:, :, 2] = 0.6
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    acts = np.asarray(draw(keys, jnp.asarray(g)))
    cands = np.asarray(jax.vmap(lambda k: sample_ball(k, BOUNDS, POLICY.max_tries))(keys))
    np.testing.assert_allclose(acts, cands[:, 0], rtol=1e-5, atol=1e-9)  # equal up to float32 rounding
    r = np.linalg.norm(acts * BOUNDS.weights, axis=1) / BOUNDS.eps
    assert r.max() <= 1.0
    # uniform in an 8-ball: P(r <= x) = x^8, mean 8/9
    assert abs(r.mean() - 8 / 9) < 0.01
    assert abs(np.mean(r <= 0.9) - 0.9**8) < 0.04
    # every direction is used: per-coordinate means ~ 0, both signs present
    assert np.abs(acts.mean(0)).max() < 0.1 * np.abs(acts).mean(0).max()


def test_rejection_at_upper_bound(draw):
    """From d = d_ub, no chosen action increases the distance, and it is the first such candidate."""
    n = 2048
    g = _states(np.random.default_rng(2), n, BOUNDS.d_ub)
    keys = jax.random.split(jax.random.PRNGKey(2), n)
    acts = np.asarray(draw(keys, jnp.asarray(g)))
    d0 = _dist(g)
    d1 = _dist(g + acts.reshape(-1, 2, 4))
    assert np.all(d1 <= d0 + 1e-6), f"distance increased by {np.max(d1 - d0):.3g} m"
    assert np.mean(d1 < d0 - 1e-4) > 0.9  # and they do move (inwards), not just stay
    # rejection, not projection: the action is a candidate, the first one that moves inwards
    cands = np.asarray(jax.vmap(lambda k: sample_ball(k, BOUNDS, POLICY.max_tries))(keys))
    d_c = _dist(g[:, None] + cands.reshape(n, -1, 2, 4))  # (n, K)
    clear = np.all(np.abs(d_c - d0[:, None]) > 1e-5, axis=1)  # no borderline candidate
    first = np.argmax(d_c < d0[:, None], axis=1)
    has = np.any(d_c < d0[:, None], axis=1)
    sel = clear & has
    assert sel.mean() > 0.9
    np.testing.assert_allclose(acts[sel], cands[sel, first[sel]], rtol=1e-5, atol=1e-9)
    # candidates that would increase the distance were there to be rejected
    assert np.mean(first[sel] > 0) > 0.3


def test_rejection_at_lower_bound_and_floor(draw):
    n = 1024
    rng = np.random.default_rng(3)
    g = _states(rng, n, BOUNDS.d_lb, z0=POLICY.z_min)  # both bounds active: gripper 0 on the floor limit
    acts = np.asarray(draw(jax.random.split(jax.random.PRNGKey(3), n), jnp.asarray(g)))
    after = g + acts.reshape(-1, 2, 4)
    assert np.all(_dist(after) >= _dist(g) - 1e-6)
    assert np.all(acts.reshape(-1, 2, 4)[:, 0, 2] >= 0.0)  # gripper 0 never goes lower
    assert np.mean(np.any(acts != 0, axis=1)) > 0.9


def test_policy_ceiling_and_check_hook():
    n = 256
    g = _states(np.random.default_rng(4), n, 0.25)
    g[:, :, 2] = 0.6
    keys = jax.random.split(jax.random.PRNGKey(4), n)
    # ceiling at the grippers' height: no gripper goes up
    acts = np.asarray(_draw(policy=PolicyConfig(z_max=0.6))(keys, jnp.asarray(g)))
    assert np.all(acts.reshape(-1, 2, 4)[:, :, 2] <= 1e-7)
    assert np.mean(np.any(acts != 0, axis=1)) > 0.9
    # a hook that rejects everything: the zero action
    none = _draw(check=lambda grippers, c: jnp.zeros(c.shape[0], bool))(keys, jnp.asarray(g))
    np.testing.assert_array_equal(np.asarray(none), 0.0)
    # a hook that keeps arm 0 moving in +x; max_tries overrides the config
    plus = np.asarray(_draw(check=lambda grippers, c: c[:, 0] > 0, max_tries=4)(keys, jnp.asarray(g)))
    chosen = np.any(plus != 0, axis=1)
    assert np.all(plus[chosen, 0] > 0)
    assert 0.8 < chosen.mean() < 1.0  # 1 - 2^-4 expected


def test_policy_config_validation():
    with pytest.raises(ValueError):
        PolicyConfig(max_tries=0)
    with pytest.raises(ValueError):
        PolicyConfig(z_min=0.5, z_max=0.4)


def test_generate_config_is_a_scene_and_a_run():
    cfg = GenerateConfig(n_particles=16, object="bag", seed=3, loop=LoopParams(n_links=12))
    assert type(cfg.scene) is SceneSpec
    assert cfg.scene == SceneSpec(loop=LoopParams(n_links=12), n_particles=16, object="bag")
    assert GenerateConfig().scene == SceneSpec()  # one default for every scene field (64 particles)
    assert config_from_dict(config_to_dict(cfg)) == cfg
    assert config_to_dict(cfg)["n_particles"] == 16 and config_to_dict(cfg)["loop"]["n_links"] == 12
    with pytest.raises(ValueError, match="GenerateConfig.n_particles must be at least 1, got 0"):
        GenerateConfig(n_particles=0)


# ----------------------------------------------------------------------------- dataset

# MJX backend: one jitted, vmapped batch function, 2 episodes a call padded to the
# vmap width 4, the last call (1 episode) padded the same way; two frames per action
# (the only MJX compile of this file: every MJX test shares it).
CFG = GenerateConfig(
    n_episodes=3, actions_per_episode=4, n_particles=32, seed=7, batch_size=2, backend="mjx", frames_per_action=2
)
F_CFG, S_CFG = 4 * 2 + 1, 70 + 54 + 14  # frames; state size of the 16-link loop (nq + nv + mocap)


def _load_chunks(path):
    names = sorted(n for n in os.listdir(path) if n.startswith("episodes_") and n.endswith(".npz"))
    out = {}
    for n in names:
        with np.load(os.path.join(path, n)) as z:
            for k in z.files:
                out.setdefault(k, []).append(z[k])
    return names, {k: np.concatenate(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    a = str(root / "a")
    generate(CFG, a, progress=False)
    return root, a


def test_generate_writes_the_format(generated):
    _, a = generated
    names = sorted(os.listdir(a))
    assert names == ["episodes_00000.npz", "episodes_00001.npz", "meta.json"]  # no temp files left
    with open(os.path.join(a, "meta.json")) as f:
        meta = json.load(f)
    assert meta["format"] == FORMAT_NAME and meta["version"] == FORMAT_VERSION
    assert meta["complete"] is True
    assert (meta["n_episodes"], meta["n_frames"], meta["n_particles"], meta["n_actions"]) == (3, F_CFG, 32, 4)
    assert meta["frames_per_action"] == 2 and meta["action_frame"] == [0, 2, 4, 6]
    assert meta["frame_steps"] == [25, 50]  # halfway (the end of the motion) and the end of the settling
    assert meta["state_size"] == S_CFG and meta["state_layout"]["mocap_quat"] == [S_CFG - 8, S_CFG]
    assert meta["observations"] is None and len(meta["cameras"]) == 4
    np.testing.assert_allclose(meta["cameras"][0]["K"], camera_rig(CFG.cameras)[0].K)
    assert meta["config"] == json.loads(json.dumps(config_to_dict(CFG)))
    assert config_from_dict(meta["config"]) == CFG
    assert meta["config"]["loop"]["n_links"] == 16 and meta["config"]["policy"]["z_min"] == 0.2
    assert "created" in meta and "soijax_version" in meta
    assert meta["backend"] == "mjx" and meta["vmap_width"] == cholesky_safe_width(54) == 4
    assert [c["n_episodes"] for c in meta["chunks"]] == [2, 1]  # last batch padded, written unpadded
    F, N = F_CFG, 32
    expected = {
        "particles": ((2, F, N, 3), np.float32),
        "grippers": ((2, F, 2, 4), np.float32),
        "handles": ((2, F, 2, 3), np.float32),
        "actions": ((2, 4, 8), np.float32),
        "residual": ((2, F, 2), np.float32),
        "state": ((2, F, S_CFG), np.float64),
        "episode_index": ((2,), np.int64),
        "physics": ((2, 6), np.float64),  # fixed physics: every row the scene's
    }
    assert meta["physics_fields"] == [
        "bend_stiffness",
        "damping",
        "bend_friction",
        "mass",
        "table_friction",
        "table_below",
    ]
    with np.load(os.path.join(a, "episodes_00000.npz")) as z:
        assert sorted(z.files) == sorted(expected)
        for k, (shape, dtype) in expected.items():
            assert z[k].shape == shape and z[k].dtype == dtype, k
        np.testing.assert_array_equal(z["episode_index"], [0, 1])
        np.testing.assert_array_equal(z["physics"], [[0.02, 0.004, 0.0, 0.08, 1.0, 0.0]] * 2)
    with np.load(os.path.join(a, "episodes_00001.npz")) as z:
        assert z["particles"].shape == (1, F, N, 3)
        np.testing.assert_array_equal(z["episode_index"], [2])


def test_load_round_trips_and_content_is_sane(generated):
    _, a = generated
    ds = load_dataset(a)
    _, raw = _load_chunks(a)
    for k, v in ds.arrays().items():
        np.testing.assert_array_equal(v, raw[k])
        assert v.dtype == raw[k].dtype
    assert (ds.n_episodes, ds.n_frames, ds.n_particles, ds.n_actions) == (3, F_CFG, 32, 4)
    assert ds.config == CFG and ds.frames_per_action == 2
    np.testing.assert_array_equal(ds.action_frame, [0, 2, 4, 6])
    np.testing.assert_array_equal(ds.episode_index, [0, 1, 2])
    particles, grippers, actions = ds.action_frames()
    assert particles.shape == (3, 5, 32, 3) and grippers.shape == (3, 5, 2, 4) and actions is ds.actions
    np.testing.assert_array_equal(particles, ds.particles[:, ::2])
    for e in range(3):
        assert is_feasible(CFG.bounds, grippers[e, 0], ds.actions[e])
        # the grippers moved by exactly the recorded actions, from boundary to boundary
        np.testing.assert_allclose(grippers[e, 1:] - grippers[e, :-1], ds.actions[e].reshape(-1, 2, 4), atol=1e-5)
        # the frame inside each action is at physics step 25 = move_steps: the motion is over, the loop settling
        np.testing.assert_allclose(ds.grippers[e, 1::2], grippers[e, 1:], atol=1e-6)
        assert np.abs(ds.particles[e, 1::2] - particles[e, 1:]).max() > 1e-5
    # the saved state holds the mocap poses (float32 widened)
    np.testing.assert_allclose(
        ds.state[..., S_CFG - 14 : S_CFG - 8].reshape(3, F_CFG, 2, 3), ds.grippers[..., :3], atol=1e-7
    )
    np.testing.assert_allclose(ds.grippers[:, 0], np.broadcast_to(ds.grippers[0, 0], (3, 2, 4)))  # frame 0 = rest
    assert not np.array_equal(ds.actions[0], ds.actions[1])  # episodes differ
    assert np.all(np.any(ds.actions != 0, axis=-1))
    assert ds.residual.max() < 5e-3
    np.testing.assert_allclose(ds.handles[:, ::2], ds.grippers[:, ::2, :, :3], atol=2e-3)  # settled
    np.testing.assert_allclose(ds.handles, ds.grippers[..., :3], atol=5e-3)  # the welds lag mid-action
    # particle 0 is the start of link 0, half a link from handle 0's centre
    half_link = CFG.loop.radius * np.sin(np.pi / CFG.loop.n_links)
    np.testing.assert_allclose(
        np.linalg.norm(ds.particles[:, :, 0] - ds.handles[:, :, 0], axis=-1), half_link, atol=1e-3
    )
    sub = ds.subset([2, 0])
    np.testing.assert_array_equal(sub.episode_index, [2, 0])
    np.testing.assert_array_equal(sub.particles[1], ds.particles[0])


def test_same_seed_same_data_any_batch_size(generated):
    root, a = generated
    b, c = str(root / "b"), str(root / "c")
    generate(CFG, b, progress=False)  # same config: the compiled batch function is reused
    ref, same = load_dataset(a), load_dataset(b)
    for k, v in ref.arrays().items():
        np.testing.assert_array_equal(v, same.arrays()[k])
    generate(dataclasses.replace(CFG, batch_size=3), c, progress=False)  # same compiled function
    other = load_dataset(c)
    assert len([n for n in os.listdir(c) if n.endswith(".npz")]) == 1
    # every episode runs at the same vmap width whatever the batch: bit-identical
    for k, v in ref.arrays().items():
        np.testing.assert_array_equal(other.arrays()[k], v)


@pytest.fixture(scope="module")
def host_sets(generated):
    """C MuJoCo datasets of CFG's seed: 1, 2 (as CFG) and 3 frames per action."""
    root, _ = generated
    out = {}
    for fpa in (1, 2, 3):
        d = str(root / f"host_fpa{fpa}")
        generate(dataclasses.replace(CFG, backend="mujoco", frames_per_action=fpa), d, progress=False)
        out[fpa] = load_dataset(d)
    return out


def test_mujoco_backend_matches_mjx(generated, host_sets):
    """The C MuJoCo backend writes the same format, the same actions and nearly the same loop."""
    root, a = generated
    host, mjx_ds = host_sets[2], load_dataset(a)
    assert host.meta["backend"] == "mujoco"
    for k, v in mjx_ds.arrays().items():
        assert host.arrays()[k].shape == v.shape and host.arrays()[k].dtype == v.dtype, k
    np.testing.assert_allclose(host.actions, mjx_ds.actions, atol=1e-6)  # same random streams
    np.testing.assert_allclose(host.grippers, mjx_ds.grippers, atol=1e-5)
    np.testing.assert_allclose(host.particles, mjx_ds.particles, atol=1e-3)  # float64 vs float32 physics
    np.testing.assert_allclose(host.state, mjx_ds.state, atol=5e-2)  # velocities are the loosest
    np.testing.assert_allclose(host.state[..., :70], mjx_ds.state[..., :70], atol=1e-3)  # positions
    h3 = str(root / "host3")
    generate(dataclasses.replace(CFG, backend="mujoco", batch_size=3), h3, progress=False)
    for k, v in host.arrays().items():
        np.testing.assert_allclose(load_dataset(h3).arrays()[k], v, rtol=0, atol=1e-6)


def test_more_frames_per_action_only_adds_frames(host_sets):
    """Same seed, C MuJoCo: 1 or 3 frames per action run the same physics, bit for bit."""
    one, three = host_sets[1], host_sets[3]
    assert (one.n_frames, three.n_frames) == (5, 13) and three.meta["frame_steps"] == [16, 33, 50]
    np.testing.assert_array_equal(three.action_frame, [0, 3, 6, 9])
    for k, v in one.arrays().items():
        if k in ("actions", "episode_index", "physics"):
            np.testing.assert_array_equal(three.arrays()[k], v)
        else:  # the action boundaries
            np.testing.assert_array_equal(three.arrays()[k][:, ::3], v, err_msg=k)
    p3, g3, a3 = three.action_frames()
    p1, g1, a1 = one.action_frames()
    np.testing.assert_array_equal(p3, p1)
    np.testing.assert_array_equal(g3, g1)
    # the frames in between follow the gripper interpolation: min(step / move_steps, 1) of the action
    frac = np.minimum(np.array([16, 33]) / CFG.sim.move_steps, 1.0)
    for j, f in enumerate(frac, start=1):
        expect = g1[:, :-1] + f * one.actions.reshape(3, 4, 2, 4)
        np.testing.assert_allclose(three.grippers[:, j::3][:, :4], expect, atol=1e-5)
    assert np.abs(three.particles[:, 1::3] - three.particles[:, 3::3]).max() > 1e-3  # the loop moves


def test_saved_state_reproduces_its_frame(host_sets, generated):
    """set_state of a saved frame gives back exactly that frame (C MuJoCo); the MJX states to float32."""
    ds = host_sets[3]
    host = HostLoop(CFG.loop, CFG.sim)
    for e in range(ds.n_episodes):
        for t in range(ds.n_frames):
            host.set_state(ds.state[e, t])
            np.testing.assert_array_equal(host.state(), ds.state[e, t])
            np.testing.assert_array_equal(host.particles(32).astype(np.float32), ds.particles[e, t])
            np.testing.assert_array_equal(host.gripper_pose().astype(np.float32), ds.grippers[e, t])
            np.testing.assert_array_equal(host.handle_positions().astype(np.float32), ds.handles[e, t])
            np.testing.assert_array_equal(host.closing_residual().astype(np.float32), ds.residual[e, t])
    mjx_ds = load_dataset(generated[1])
    for t in (0, 3, F_CFG - 1):
        host.set_state(mjx_ds.state[1, t])
        np.testing.assert_allclose(host.particles(32), mjx_ds.particles[1, t], atol=2e-6)


SMALL_CAMS = CameraConfig(width=40, height=30)


@pytest.fixture(scope="module")
def with_images(generated):
    root, _ = generated
    cfg = dataclasses.replace(CFG, backend="auto", camera_every=3, cameras=SMALL_CAMS)
    d = str(root / "images")
    t0 = time.perf_counter()
    generate(cfg, d, progress=False)
    return cfg, load_dataset(d), time.perf_counter() - t0


def test_camera_observations(with_images, host_sets):
    cfg, ds, _ = with_images
    assert ds.meta["backend"] == "mujoco"  # auto picks the backend that renders
    np.testing.assert_array_equal(ds.obs_frame, [0, 3, 6])  # every 3rd of the 9 frames
    obs = ds.meta["observations"]
    assert obs == {
        "camera_every": 3,
        "obs_frame": [0, 3, 6],
        "n_views": 4,
        "height": 30,
        "width": 40,
        "depth_dtype": "float16",
    }
    for cam, m in zip(camera_rig(SMALL_CAMS), ds.meta["cameras"]):
        np.testing.assert_allclose(m["K"], cam.K)
        np.testing.assert_allclose(m["T_world_cam"], cam.T_world_cam)
    # images do not change the physics
    for k, v in host_sets[2].arrays().items():
        np.testing.assert_array_equal(ds.arrays()[k], v, err_msg=k)
    with np.load(os.path.join(ds.path, "episodes_00000.npz")) as z:
        assert z["rgb"].shape == (2, 3, 4, 30, 40, 3) and z["rgb"].dtype == np.uint8
        assert z["depth"].shape == (2, 3, 4, 30, 40) and z["depth"].dtype == np.float16
        np.testing.assert_array_equal(z["obs_frame"], [0, 3, 6])
    o = ds.observations(2)
    rgb, depth = o["rgb"], o["depth"]
    assert rgb.shape == (3, 4, 30, 40, 3) and depth.shape == (3, 4, 30, 40)
    seen = depth[depth > 0].astype(np.float32)
    assert seen.size > 0.1 * depth.size and 0.2 <= seen.min() and seen.max() <= 4.0
    assert rgb.std() > 5  # not a blank image
    assert not np.array_equal(rgb[0], rgb[2])  # the loop moved
    # regenerated from the saved state: the stored images exactly, noise included
    for e, j in ((2, 0), (2, 2), (0, 1)):
        r = render_observations(ds, e, int(ds.obs_frame[j]))
        np.testing.assert_array_equal(r["rgb"], ds.observations(e)["rgb"][j])
        np.testing.assert_array_equal(r["depth"], ds.observations(e)["depth"][j])
    # the noise stream depends on episode and frame; a frame without stored images renders too
    a, b = render_observations(ds, 0, 0), render_observations(ds, 1, 0)
    np.testing.assert_array_equal(a["rgb"], b["rgb"])  # the same rest state
    assert not np.array_equal(a["depth"], b["depth"])
    assert render_observations(ds, 0, 1, CameraConfig(width=20, height=16))["rgb"].shape == (4, 16, 20, 3)
    sub = ds.subset([2, 0])  # a subset still finds its episodes' images
    np.testing.assert_array_equal(sub.observations(0)["rgb"], rgb)


def test_observations_are_refused_on_mjx_and_need_states(generated, tmp_path):
    with pytest.raises(ValueError, match="C MuJoCo"):
        dataclasses.replace(CFG, camera_every=2)
    ds = load_dataset(generated[1])
    with pytest.raises(ValueError, match="no camera observations"):
        ds.observations(0)
    r = render_observations(ds, 1, 4, SMALL_CAMS)  # an MJX dataset renders from its states
    assert r["rgb"].shape == (4, 30, 40, 3) and r["depth"].dtype == np.float16


def test_chunk_with_wrong_image_shape(with_images, tmp_path):
    _, ds, _ = with_images
    d = str(tmp_path / "bad_images")
    shutil.copytree(ds.path, d)
    p = os.path.join(d, "episodes_00001.npz")
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(p, **dict(arrays, rgb=arrays["rgb"][:, :, :, :-1]))
    with pytest.raises(ValueError, match="episodes_00001.npz.*rgb"):
        load_dataset(d)


def test_version1_dataset_loads_as_one_frame_per_action(host_sets, tmp_path):
    """A dataset written before frames per action and states existed."""
    src = host_sets[1]
    d = tmp_path / "v1"
    d.mkdir()
    meta = {
        k: v
        for k, v in src.meta.items()
        if k
        in (
            "format",
            "n_episodes",
            "n_frames",
            "n_particles",
            "n_actions",
            "created",
            "soijax_version",
            "complete",
            "chunks",
            "backend",
        )
    }
    meta["version"] = 1
    newer = ("frames_per_action", "camera_every", "cameras", "physics")
    meta["config"] = {k: v for k, v in src.meta["config"].items() if k not in newer}
    (d / "meta.json").write_text(json.dumps(meta))
    for name in sorted(os.listdir(src.path)):
        if name.endswith(".npz"):
            with np.load(os.path.join(src.path, name)) as z:
                np.savez(d / name, **{k: z[k] for k in z.files if k not in ("state", "physics")})
    old = load_dataset(str(d))
    assert (
        old.state is None
        and old.frames_per_action == 1
        and old.config == dataclasses.replace(src.config, frames_per_action=1)
    )
    assert "state" not in old.arrays()
    np.testing.assert_array_equal(old.physics, src.physics)  # the scene's, as recorded
    p, g, a = old.action_frames()
    np.testing.assert_array_equal(p, src.particles)
    np.testing.assert_array_equal(a, src.actions)
    with pytest.raises(ValueError, match="no saved states"):
        render_observations(old, 0, 0)


def test_generate_keeps_valid_chunks_and_redoes_broken_ones(generated):
    root, a = generated
    d = str(root / "resume")
    shutil.copytree(a, d)
    p0, p1 = (os.path.join(d, CHUNK_PATTERN.format(i)) for i in (0, 1))
    with open(p1, "r+b") as f:  # a chunk broken in place
        f.truncate(100)
    with pytest.raises(ValueError, match="episodes_00001.npz"):
        load_dataset(d)
    before = os.stat(p0).st_mtime_ns
    written = []
    generate(CFG, d, progress=False, on_chunk=lambda chunk, done: written.append((chunk, done)))
    assert os.stat(p0).st_mtime_ns == before  # kept
    assert written == [(1, CFG.n_episodes)]  # only the redone chunk is reported
    ds, ref = load_dataset(d), load_dataset(a)
    for k, v in ref.arrays().items():
        np.testing.assert_array_equal(ds.arrays()[k], v)
    with pytest.raises(ValueError, match="different config"):
        generate(dataclasses.replace(CFG, seed=8), d, progress=False)


@pytest.fixture
def copy(generated, tmp_path):
    _, a = generated
    d = str(tmp_path / "ds")
    shutil.copytree(a, d)
    return d


def test_truncated_chunk(copy):
    p = os.path.join(copy, "episodes_00000.npz")
    size = os.path.getsize(p)
    with open(p, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(ValueError, match="episodes_00000.npz"):
        load_dataset(copy)


def test_garbage_chunk(copy):
    with open(os.path.join(copy, "episodes_00001.npz"), "wb") as f:
        f.write(b"not a zip file at all" * 10)
    with pytest.raises(ValueError, match="episodes_00001.npz"):
        load_dataset(copy)


def test_chunk_with_wrong_shape_or_nan(copy):
    p = os.path.join(copy, "episodes_00001.npz")
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    bad = dict(arrays, particles=arrays["particles"][:, :, :-1])
    np.savez(p, **bad)
    with pytest.raises(ValueError, match="episodes_00001.npz.*particles"):
        load_dataset(copy)
    nan = dict(arrays)
    nan["handles"] = arrays["handles"].copy()
    nan["handles"][0, 2, 1, 0] = np.nan
    np.savez(p, **nan)
    with pytest.raises(ValueError, match="episodes_00001.npz.*NaN"):
        load_dataset(copy)
    np.savez(p, **{k: v for k, v in arrays.items() if k != "residual"})
    with pytest.raises(ValueError, match="episodes_00001.npz.*residual"):
        load_dataset(copy)


def test_missing_and_duplicated_episodes(copy):
    shutil.copy(os.path.join(copy, "episodes_00000.npz"), os.path.join(copy, "episodes_00002.npz"))
    with pytest.raises(ValueError, match="duplicated"):
        load_dataset(copy)
    os.remove(os.path.join(copy, "episodes_00002.npz"))
    os.remove(os.path.join(copy, "episodes_00001.npz"))
    with pytest.raises(ValueError, match="missing"):
        load_dataset(copy)


def test_stray_temp_file_is_ignored(copy):
    with open(os.path.join(copy, ".episodes_00001.npz.abc.tmp"), "wb") as f:
        f.write(b"half a file")  # what a killed writer leaves behind
    assert load_dataset(copy).n_episodes == 3


def test_missing_meta_or_directory(copy, tmp_path):
    with pytest.raises(FileNotFoundError, match="no dataset directory"):
        load_dataset(str(tmp_path / "nowhere"))
    os.remove(os.path.join(copy, "meta.json"))
    with pytest.raises(FileNotFoundError, match="meta.json"):
        load_dataset(copy)


def test_wrong_format_or_version(copy):
    path = os.path.join(copy, "meta.json")
    with open(path) as f:
        meta = json.load(f)
    for change in ({"format": "something-else"}, {"version": FORMAT_VERSION + 1}):
        with open(path, "w") as f:
            json.dump(dict(meta, **change), f)
        with pytest.raises(ValueError):
            load_dataset(copy)
    with open(path, "w") as f:
        f.write("{not json")
    with pytest.raises(ValueError):
        load_dataset(copy)


# ----------------------------------------------------------------------------- kill and resume

KILL_CFG = GenerateConfig(
    n_episodes=6,
    actions_per_episode=3,
    batch_size=2,
    backend="mujoco",
    n_particles=16,
    seed=3,
    frames_per_action=2,
    camera_every=2,
    cameras=CameraConfig(width=32, height=24),
)

# run in a subprocess, so that the test can SIGKILL it between chunks: the driver calls
# generate(), and SOIJAX_KILL_AT (soijax.faults) kills it where the test says
DRIVER = """
import json, os, sys

import jax

jax.config.update("jax_compilation_cache_dir", os.environ["SOIJAX_JAX_CACHE"])
from soijax.data import config_from_dict, generate

out, config = sys.argv[1], config_from_dict(json.loads(sys.argv[2]))
generate(config, out, progress=False)
"""


def _generate_in_subprocess(out, cwd, kill_at=None):
    driver = os.path.join(cwd, "driver.py")
    with open(driver, "w") as f:
        f.write(DRIVER)
    env = {k: v for k, v in os.environ.items() if k != "SOIJAX_KILL_AT"}
    env.setdefault("SOIJAX_JAX_CACHE", "/tmp/soijax_jax_cache")
    if kill_at is not None:
        env["SOIJAX_KILL_AT"] = kill_at
    log = open(os.path.join(cwd, "stderr.log"), "ab")
    config = json.dumps(config_to_dict(KILL_CFG))
    return subprocess.Popen(
        [sys.executable, driver, str(out), config], cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=log
    )


def test_killed_run_resumes_to_the_same_dataset(tmp_path):
    out = tmp_path / "killed"
    proc = _generate_in_subprocess(out, tmp_path, kill_at="generate.chunk:1")  # killed once chunk 0 is on disk
    proc.wait(timeout=300)  # a hang guard only
    assert proc.returncode == -signal.SIGKILL, (tmp_path / "stderr.log").read_text()
    first = out / "episodes_00000.npz"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] is False and meta["config"] == json.loads(json.dumps(config_to_dict(KILL_CFG)))
    assert sorted(p.name for p in out.glob("episodes_*.npz")) == ["episodes_00000.npz"]
    with pytest.raises(ValueError, match="missing.*did not complete"):
        load_dataset(str(out))
    (out / ".episodes_00001.npz.x1y2.tmp").write_bytes(b"half a chunk")  # as if killed mid-write
    kept = first.stat().st_mtime_ns

    assert _generate_in_subprocess(out, tmp_path).wait(timeout=300) == 0, (tmp_path / "stderr.log").read_text()
    assert first.stat().st_mtime_ns == kept  # the finished chunk was kept, not recomputed
    assert sorted(p.name for p in out.iterdir()) == [f"episodes_0000{i}.npz" for i in range(3)] + ["meta.json"]
    resumed = load_dataset(str(out))  # validates: no episode missing or duplicated
    assert resumed.meta["complete"] is True
    np.testing.assert_array_equal(resumed.episode_index, np.arange(6))

    ref_dir = str(tmp_path / "uninterrupted")
    generate(KILL_CFG, ref_dir, progress=False)  # the same seed, in one go, in this process
    ref = load_dataset(ref_dir)
    assert resumed.config == ref.config == KILL_CFG
    for k, v in ref.arrays().items():
        np.testing.assert_array_equal(resumed.arrays()[k], v, err_msg=k)
    for e in range(6):
        for k in ("rgb", "depth"):
            np.testing.assert_array_equal(resumed.observations(e)[k], ref.observations(e)[k])


# ----------------------------------------------------------------------------- splits


@pytest.mark.parametrize("n", [3, 4, 5, 10, 101, 1000])
def test_split_episodes(n):
    tr, va, te = split_episodes(n)
    assert min(len(tr), len(va), len(te)) >= 1
    both = np.concatenate([tr, va, te])
    assert len(both) == n and set(both.tolist()) == set(range(n))  # disjoint and covering
    for a, b in zip((tr, va, te), split_episodes(n)):
        np.testing.assert_array_equal(a, b)  # deterministic
    if n >= 100:
        assert abs(len(tr) - 0.7 * n) <= 1 and abs(len(va) - 0.15 * n) <= 1
        assert not np.array_equal(split_episodes(n, seed=1)[1], va)  # the seed matters
        assert not np.array_equal(tr, np.arange(len(tr)))  # shuffled, not the first episodes


def test_split_episodes_errors():
    with pytest.raises(ValueError, match="at least 3"):
        split_episodes(2)
    with pytest.raises(ValueError):
        split_episodes(10, fractions=(0.5, 0.5, 0.0))
    with pytest.raises(ValueError):
        split_episodes(10, fractions=(0.5, 0.3, 0.3))
