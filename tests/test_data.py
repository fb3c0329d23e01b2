"""The data policy (feasible by rejection) and the dataset format (generate / load / split)."""

import dataclasses
import json
import os
import shutil

import numpy as np
import pytest

import jax
import jax.numpy as jnp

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
    sample_ball,
    cholesky_safe_width,
    split_episodes,
)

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
    dists = np.concatenate([
        rng.uniform(b.d_lb, b.d_ub, 4 * q),  # anywhere
        np.full(q, b.d_ub), np.full(q, b.d_lb),  # exactly on the bounds
        b.d_ub * (1 - rng.uniform(0, 1e-3, q)), b.d_lb * (1 + rng.uniform(0, 1e-3, q)),  # just inside
    ])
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


# ----------------------------------------------------------------------------- dataset

# MJX backend: one jitted, vmapped batch function, 2 episodes a call padded to the
# vmap width 4, the last call (1 episode) padded the same way.
CFG = GenerateConfig(n_episodes=3, actions_per_episode=4, n_particles=32, seed=7, batch_size=2, backend="mjx")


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
    assert (meta["n_episodes"], meta["n_frames"], meta["n_particles"], meta["n_actions"]) == (3, 5, 32, 4)
    assert meta["config"] == json.loads(json.dumps(config_to_dict(CFG)))
    assert config_from_dict(meta["config"]) == CFG
    assert meta["config"]["loop"]["n_links"] == 16 and meta["config"]["policy"]["z_min"] == 0.2
    assert "created" in meta and "soijax_version" in meta
    assert meta["backend"] == "mjx" and meta["vmap_width"] == cholesky_safe_width(54) == 4
    assert [c["n_episodes"] for c in meta["chunks"]] == [2, 1]  # last batch padded, written unpadded
    F, N = 5, 32
    expected = {
        "particles": ((2, F, N, 3), np.float32), "grippers": ((2, F, 2, 4), np.float32),
        "handles": ((2, F, 2, 3), np.float32), "actions": ((2, F - 1, 8), np.float32),
        "residual": ((2, F, 2), np.float32), "episode_index": ((2,), np.int64),
    }
    with np.load(os.path.join(a, "episodes_00000.npz")) as z:
        assert sorted(z.files) == sorted(expected)
        for k, (shape, dtype) in expected.items():
            assert z[k].shape == shape and z[k].dtype == dtype, k
        np.testing.assert_array_equal(z["episode_index"], [0, 1])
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
    assert (ds.n_episodes, ds.n_frames, ds.n_particles) == (3, 5, 32)
    assert ds.config == CFG
    np.testing.assert_array_equal(ds.episode_index, [0, 1, 2])
    for e in range(3):
        assert is_feasible(CFG.bounds, ds.grippers[e, 0], ds.actions[e])
        # the grippers moved by exactly the recorded actions
        np.testing.assert_allclose(ds.grippers[e, 1:] - ds.grippers[e, :-1], ds.actions[e].reshape(-1, 2, 4),
                                   atol=1e-5)
    np.testing.assert_allclose(ds.grippers[:, 0], np.broadcast_to(ds.grippers[0, 0], (3, 2, 4)))  # frame 0 = rest
    assert not np.array_equal(ds.actions[0], ds.actions[1])  # episodes differ
    assert np.all(np.any(ds.actions != 0, axis=-1))
    assert ds.residual.max() < 5e-3
    np.testing.assert_allclose(ds.handles, ds.grippers[..., :3], atol=2e-3)
    # particle 0 is the start of link 0, half a link from handle 0's centre
    half_link = CFG.loop.radius * np.sin(np.pi / CFG.loop.n_links)
    np.testing.assert_allclose(np.linalg.norm(ds.particles[:, :, 0] - ds.handles[:, :, 0], axis=-1),
                               half_link, atol=1e-3)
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


def test_mujoco_backend_matches_mjx(generated):
    """The C MuJoCo backend writes the same format, the same actions and nearly the same loop."""
    root, a = generated
    h = str(root / "host")
    generate(dataclasses.replace(CFG, backend="mujoco"), h, progress=False)
    host, mjx_ds = load_dataset(h), load_dataset(a)
    assert host.meta["backend"] == "mujoco"
    for k, v in mjx_ds.arrays().items():
        assert host.arrays()[k].shape == v.shape and host.arrays()[k].dtype == v.dtype, k
    np.testing.assert_allclose(host.actions, mjx_ds.actions, atol=1e-6)  # same random streams
    np.testing.assert_allclose(host.grippers, mjx_ds.grippers, atol=1e-5)
    np.testing.assert_allclose(host.particles, mjx_ds.particles, atol=1e-3)  # float64 vs float32 physics
    h3 = str(root / "host3")
    generate(dataclasses.replace(CFG, backend="mujoco", batch_size=3), h3, progress=False)
    for k, v in host.arrays().items():
        np.testing.assert_allclose(load_dataset(h3).arrays()[k], v, rtol=0, atol=1e-6)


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
    generate(CFG, d, progress=False)
    assert os.stat(p0).st_mtime_ns == before  # kept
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
